"""Observation and action layouts of DESIGN §4, and the maps between [-1, 1] and physical units.

These are the only definitions: the trainer, the policy nodes and the policy files use them.
"""
from __future__ import annotations

import math

import numpy as np

from .config import Config

LAYOUT_VERSION = 1


def action_to_velocity(a: np.ndarray, cfg: Config) -> np.ndarray:
    """Agent action in [-1, 1]^2 → (v [m/s], ω [rad/s]) within the robot's bounds."""
    r = cfg.robot
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    v = r.v_min_mps + (a[..., 0] + 1.0) * 0.5 * (r.v_max_mps - r.v_min_mps)
    w = a[..., 1] * r.omega_max_radps
    return np.stack([v, w], axis=-1)


def velocity_to_action(vel: np.ndarray, cfg: Config) -> np.ndarray:
    """(v, ω) → scaled [-1, 1]^2 (clipped): the inverse of `action_to_velocity`."""
    r = cfg.robot
    vel = np.asarray(vel, dtype=np.float64)
    a0 = 2.0 * (vel[..., 0] - r.v_min_mps) / (r.v_max_mps - r.v_min_mps) - 1.0
    a1 = vel[..., 1] / r.omega_max_radps
    return np.clip(np.stack([a0, a1], axis=-1), -1.0, 1.0)


def _obstacle_weight_ends(cfg: Config) -> tuple[float, float, bool]:
    s = cfg.shield
    return s.w_min, s.w_max, s.w_scale == "log"


def is_first_weight_map(layout: dict | None) -> bool:
    """Whether a stored supervisor layout is of the first generation (obstacle weights linear on
    [0, w_max], before w_min existed)."""
    return isinstance(layout, dict) and layout.get("agent") == "supervisor" and "w_min" not in layout


def first_map_note(path: str, cfg: Config) -> str:
    """What loaders say of a first-generation supervisor file."""
    return (f"{path}: trained with the first weight map (obstacle weights linear on [0, {cfg.shield.w_max}]); "
            f"its weights are raised to shield.w_min={cfg.shield.w_min} so that no obstacle is switched off")


def supervisor_action_to_weights(a: np.ndarray, cfg: Config, first_map: bool = False) -> np.ndarray:
    """Supervisor action in [-1, 1]^(2+M) → (r_v, r_ω, ω_1..ω_M).

    R0 entries on a log scale in [r0_min, r0_max]; obstacle weights in [w_min, w_max] (linear, or
    log with shield.w_scale), w_min > 0 so that no action switches an obstacle off.
    `first_map`: a policy of the first generation, trained with ω_j linear on [0, w_max]: that map,
    its weights then raised to w_min (never an obstacle switched off).
    """
    s = cfg.shield
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    lo, hi = math.log(s.r0_min), math.log(s.r0_max)
    r0 = np.exp(lo + (a[..., :2] + 1.0) * 0.5 * (hi - lo))
    w_lo, w_hi, log = _obstacle_weight_ends(cfg)
    t = (a[..., 2:] + 1.0) * 0.5
    if first_map:
        w = np.maximum(t * w_hi, w_lo)
    elif log:
        w = np.exp(math.log(w_lo) + t * (math.log(w_hi) - math.log(w_lo)))
    else:
        w = w_lo + t * (w_hi - w_lo)
    return np.concatenate([r0, w], axis=-1)


def weights_to_supervisor_action(weights: np.ndarray, cfg: Config) -> np.ndarray:
    """Inverse of `supervisor_action_to_weights` (clipped to [-1, 1])."""
    s = cfg.shield
    weights = np.asarray(weights, dtype=np.float64)
    lo, hi = math.log(s.r0_min), math.log(s.r0_max)
    r0 = 2.0 * (np.log(np.maximum(weights[..., :2], 1e-300)) - lo) / (hi - lo) - 1.0
    w_lo, w_hi, log = _obstacle_weight_ends(cfg)
    om = weights[..., 2:]
    if w_hi <= w_lo:
        w = -np.ones_like(om)
    elif log:
        w = 2.0 * (np.log(np.maximum(om, 1e-300)) - math.log(w_lo)) / (math.log(w_hi) - math.log(w_lo)) - 1.0
    else:
        w = 2.0 * (om - w_lo) / (w_hi - w_lo) - 1.0
    return np.clip(np.concatenate([r0, w], axis=-1), -1.0, 1.0)


def goal_features(pose: np.ndarray, goal: np.ndarray, cfg: Config) -> np.ndarray:
    """(distance / d_max, bearing / π) of the goal relative to pose (x, y, θ); d_max = arena diagonal."""
    d_max = cfg.world.arena_size_m * math.sqrt(2.0)
    dx, dy = float(goal[0] - pose[0]), float(goal[1] - pose[1])
    dist = math.hypot(dx, dy)
    bearing = wrap_angle(math.atan2(dy, dx) - float(pose[2]))
    return np.array([min(dist / d_max, 1.0), bearing / math.pi])


def wrap_angle(a: float) -> float:
    """Angle in (−π, π]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def sector_features(sector_points: np.ndarray, cfg: Config) -> np.ndarray:
    """(distance / range_max, bearing / π) per sector obstacle point (M, 2) → (2M,)."""
    pts = np.asarray(sector_points, dtype=np.float64)
    d = np.hypot(pts[:, 0], pts[:, 1]) / cfg.lidar.range_max_m
    b = np.arctan2(pts[:, 1], pts[:, 0]) / math.pi
    return np.stack([np.clip(d, 0.0, 1.0), b], axis=-1).reshape(-1)


def task_obs(scan01: np.ndarray, a_prev_vel: np.ndarray, pose: np.ndarray, goal: np.ndarray,
             cfg: Config) -> np.ndarray:
    """Task agent obs (104): scan ‖ a_prev scaled ‖ goal (dist/d_max, bearing/π)."""
    return np.concatenate([scan01, velocity_to_action(a_prev_vel, cfg),
                           goal_features(pose, goal, cfg)]).astype(np.float32)


def supervisor_obs(scan01: np.ndarray, a_rl_vel: np.ndarray, a_prev_vel: np.ndarray,
                   sector_points: np.ndarray, cfg: Config,
                   goal_feat: np.ndarray | None = None) -> np.ndarray:
    """Supervisor obs (112): scan ‖ a_RL scaled ‖ a_prev scaled ‖ sectors; + goal pair (114) in the ablation."""
    parts = [scan01, velocity_to_action(a_rl_vel, cfg), velocity_to_action(a_prev_vel, cfg),
             sector_features(sector_points, cfg)]
    if goal_feat is not None:
        parts.append(np.asarray(goal_feat, dtype=np.float64))
    return np.concatenate(parts).astype(np.float32)


def task_obs_dim(cfg: Config) -> int:
    return cfg.lidar.n_beams + 4


def supervisor_obs_dim(cfg: Config, with_goal: bool = False) -> int:
    return cfg.lidar.n_beams + 4 + 2 * cfg.lidar.n_sectors + (2 if with_goal else 0)


def layout(cfg: Config, agent: str, with_goal: bool = False) -> dict:
    """The layout stored in a policy file and checked on load (DESIGN §7)."""
    r, l, s = cfg.robot, cfg.lidar, cfg.shield
    base = {
        "layout_version": LAYOUT_VERSION,
        "agent": agent,
        "n_beams": l.n_beams,
        "range_max_m": l.range_max_m,
        "n_sectors": l.n_sectors,
        "v_min_mps": r.v_min_mps,
        "v_max_mps": r.v_max_mps,
        "omega_max_radps": r.omega_max_radps,
        "dt_s": r.dt_s,
    }
    if agent == "task":
        base.update(obs_dim=task_obs_dim(cfg), act_dim=2, d_max_m=cfg.world.arena_size_m * math.sqrt(2.0))
    elif agent == "supervisor":
        base.update(obs_dim=supervisor_obs_dim(cfg, with_goal), act_dim=2 + l.n_sectors,
                    with_goal=with_goal, r0_min=s.r0_min, r0_max=s.r0_max, w_min=s.w_min, w_max=s.w_max,
                    w_scale=s.w_scale)
    else:
        raise ValueError(f"agent={agent!r}: expected 'task' or 'supervisor'")
    return base


def expected_layout(cfg: Config, agent: str, metadata: dict) -> dict:
    """The layout a policy file of `agent` must have under `cfg`; whether a supervisor sees the goal
    (the ablation) is the file's own (`metadata` as stored in it)."""
    stored = metadata.get("layout", {}) if isinstance(metadata, dict) else {}
    return layout(cfg, agent, with_goal=bool(isinstance(stored, dict) and stored.get("with_goal", False)))


FIRST_MAP_FIELDS = ("w_min", "w_scale")
"""Layout fields that supervisor files of the first generation lack: they map obstacle weights
linearly onto [0, w_max]; `supervisor_action_to_weights(first_map=True)` applies that map."""


def check_layout(stored: dict, expected: dict, source: str = "policy file") -> None:
    """Raise ValueError naming the first field whose value differs. A first-generation supervisor
    file (no w_min stored) is accepted: its weight map is applied at run time (`is_first_weight_map`)."""
    first = is_first_weight_map(stored)
    for key, want in expected.items():
        if key not in stored and first and key in FIRST_MAP_FIELDS:
            continue
        if key not in stored:
            raise ValueError(f"{source}: layout field {key!r} missing; expected {want!r}")
        got = stored[key]
        same = (math.isclose(float(got), float(want), rel_tol=1e-9, abs_tol=1e-12)
                if isinstance(want, float) else got == want)
        if not same:
            raise ValueError(f"{source}: layout field {key!r} is {got!r}; this configuration expects {want!r}")
