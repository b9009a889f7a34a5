"""The one scan adapter (DESIGN §4): any LaserScan geometry → N beams over 360° in base_link.

Beam i of the output looks at angle −π + i·2π/N in `base_link` and holds the minimum of the raw
returns whose bearing from the base_link origin (after the lidar's mounting yaw and, for a return,
its mounting position) falls in its bin [θ_i − Δ/2, θ_i + Δ/2).
Raw values: NaN or below the message's range_min → no return (range_max); −inf (REP 117: an
object nearer than range_min) → an obstacle at range_min on that bearing (the message's range_min,
or lidar.range_min_m where the message gives none), never a point at the robot's centre;
+inf → range_max. The result is clipped to [0, range_max_m] and divided by
range_max_m (the configured lidar range, not the message's). Bins that no raw beam covers (a
partial field of view) read as no return. Limits that contradict each other (range_max <=
range_min) or a range_min beyond range_max_m, which would turn every return into free space,
are a ValueError, and so is a range_min at or beyond robot.radius_m (an obstacle at the robot's
edge would be dropped as too near). `check_scan_geometry` refuses a message whose ranges do not
span its own angle_min..angle_max (cut short) or that covers less than MIN_FIELD_OF_VIEW_RAD.
"""
from __future__ import annotations

import math

import numpy as np

from .config import Config


MIN_FIELD_OF_VIEW_RAD = math.pi / 2
"""The least a scan may cover (its ranges × |angle_increment|): a front-facing 180° lidar passes,
a message whose increment crowds every beam into one direction does not."""


def check_scan_geometry(n_ranges: int, angle_min: float, angle_max: float, angle_increment: float) -> None:
    """ValueError naming the fields when a LaserScan's geometry contradicts itself or covers too
    little. Its ranges must run from angle_min to angle_max in steps of angle_increment, within
    1.5 steps (drivers differ by one beam in where they end): a message cut short, or one with a
    wrong increment, would otherwise read as free space wherever its missing beams look."""
    for name, value in (("angle_min", angle_min), ("angle_max", angle_max), ("angle_increment", angle_increment)):
        if not math.isfinite(value):
            raise ValueError(f"scan {name}={value!r}: expected a finite number")
    if n_ranges < 1:
        raise ValueError(f"scan has {n_ranges} ranges: expected at least 1")
    end = angle_min + (n_ranges - 1) * angle_increment
    if abs(angle_max - end) > 1.5 * abs(angle_increment) + 1e-6 * max(1.0, abs(angle_max)):
        raise ValueError(f"scan angle_max={angle_max!r}, but its {n_ranges} ranges from angle_min={angle_min!r} "
                         f"in steps of angle_increment={angle_increment!r} end at {end!r}: expected angle_max = "
                         "angle_min + (ranges - 1)·angle_increment (a truncated or inconsistent scan)")
    fov = n_ranges * abs(angle_increment)
    if fov < MIN_FIELD_OF_VIEW_RAD:
        raise ValueError(f"scan covers {math.degrees(fov):.3g}° ({n_ranges} ranges × |angle_increment|="
                         f"{abs(angle_increment)!r} rad): expected at least {math.degrees(MIN_FIELD_OF_VIEW_RAD):.0f}°")


def beam_angles(n_beams: int) -> np.ndarray:
    """Angles [rad] of the adapted beams in base_link: −π + i·2π/N."""
    return -math.pi + np.arange(n_beams) * (2.0 * math.pi / n_beams)


def adapt_scan(ranges, angle_min: float, angle_increment: float, range_min: float,
               range_max: float, cfg: Config, yaw_offset_rad: float = 0.0,
               offset_xy_m: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Raw LaserScan fields → (N,) float64 in [0, 1], N = cfg.lidar.n_beams.

    `angle_increment` may be negative (a lidar scanning clockwise); `yaw_offset_rad` and
    `offset_xy_m` are the lidar's mounting yaw and position in base_link: each return becomes a
    point in base_link and is binned by its bearing and range from the base_link origin, as the
    simulated lidar at the robot's centre sees it (a ray without return stays free space in its
    direction). Raises ValueError for a geometry that cannot be a scan.
    """
    n_out = cfg.lidar.n_beams
    r_max = cfg.lidar.range_max_m
    raw = np.asarray(ranges, dtype=np.float64).reshape(-1)
    if raw.size == 0:
        raise ValueError("scan has 0 ranges: expected at least 1")
    tx, ty = (float(v) for v in offset_xy_m)
    for name, value in (("angle_min", angle_min), ("angle_increment", angle_increment),
                        ("yaw_offset_rad", yaw_offset_rad), ("offset_x_m", tx), ("offset_y_m", ty)):
        if not math.isfinite(value):
            raise ValueError(f"scan {name}={value!r}: expected a finite number")
    if raw.size > 1 and angle_increment == 0.0:
        raise ValueError(f"scan angle_increment=0 with {raw.size} ranges: expected non-zero")
    r_lo = range_min if math.isfinite(range_min) and range_min > 0 else 0.0
    r_hi = range_max if math.isfinite(range_max) and range_max > 0 else math.inf
    if r_hi <= r_lo:
        raise ValueError(f"scan range_max={range_max!r} <= range_min={range_min!r}: expected range_min < range_max")
    if r_lo >= r_max:
        raise ValueError(f"scan range_min={range_min!r}: expected below lidar.range_max_m={r_max} "
                         f"(every return would read as free space)")
    if r_lo >= cfg.robot.radius_m:
        raise ValueError(f"scan range_min={range_min!r}: expected below robot.radius_m={cfg.robot.radius_m} "
                         "(returns nearer than range_min are dropped: an obstacle at the robot's edge would "
                         "read as free space)")

    vals = raw.copy()
    neg_inf = np.isneginf(vals)
    no_return = np.isnan(vals) | (vals < r_lo)
    vals[no_return] = r_max
    vals[neg_inf] = r_lo if r_lo > 0.0 else min(cfg.lidar.range_min_m, r_max)
    vals = np.clip(vals, 0.0, r_max)  # +inf → r_max

    step = 2.0 * math.pi / n_out
    angles = angle_min + yaw_offset_rad + np.arange(raw.size) * angle_increment
    if not np.all(np.abs(angles) < 1e6):  # also catches inf/nan from huge fields
        raise ValueError(f"scan angles from angle_min={angle_min!r} and angle_increment={angle_increment!r} over "
                         f"{raw.size} ranges reach {float(np.max(np.abs(angles)))!r} rad: expected within ±1e6 rad")
    if tx or ty:  # returns seen from the base_link origin
        hit = (vals > 0.0) & (vals < r_max)
        x, y = vals * np.cos(angles) + tx, vals * np.sin(angles) + ty
        vals = np.where(hit, np.minimum(np.hypot(x, y), r_max), vals)
        angles = np.where(hit, np.arctan2(y, x), angles)
    idx = np.floor((angles + math.pi) / step + 0.5).astype(np.int64) % n_out
    out = np.full(n_out, r_max)
    np.minimum.at(out, idx, vals)
    return out / r_max


def sector_points(scan01: np.ndarray, cfg: Config) -> np.ndarray:
    """(M, 2) obstacle points (x, y) [m] in base_link: the nearest beam of each of M sectors.

    Sector j covers adapted beams [j·N/M, (j+1)·N/M), i.e. starts behind the robot at −π.
    """
    n, m = cfg.lidar.n_beams, cfg.lidar.n_sectors
    scan01 = np.asarray(scan01, dtype=np.float64)
    if scan01.shape != (n,):
        raise ValueError(f"scan shape {scan01.shape}: expected ({n},)")
    per = n // m
    blocks = scan01.reshape(m, per)
    j = np.argmin(blocks, axis=1)
    idx = np.arange(m) * per + j
    d = blocks[np.arange(m), j] * cfg.lidar.range_max_m
    theta = beam_angles(n)[idx]
    return np.stack([d * np.cos(theta), d * np.sin(theta)], axis=-1)


def scan_points(scan01: np.ndarray, cfg: Config) -> np.ndarray:
    """(K, 2) every return of the adapted scan as a point (x, y) [m] in base_link; beams without a
    return (at range_max) are left out."""
    scan01 = np.asarray(scan01, dtype=np.float64)
    hit = scan01 < 1.0
    d = scan01[hit] * cfg.lidar.range_max_m
    theta = beam_angles(cfg.lidar.n_beams)[hit]
    return np.stack([d * np.cos(theta), d * np.sin(theta)], axis=-1)
