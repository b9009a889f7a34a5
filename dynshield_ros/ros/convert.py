"""Message ↔ array conversion: stamps, LaserScan, Odometry, goals, Twist(Stamped), episode events.

Nothing here computes; the scan's adaptation is `dynshield_ros.core.scan`'s.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from ..core.config import Config
from ..core.scan import adapt_scan, check_scan_geometry, sector_points


# ----- time --------------------------------------------------------------------------------------
def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


_STAMP_NS_MIN, _STAMP_NS_MAX = -(2**31) * 1_000_000_000, (2**31 - 1) * 1_000_000_000 + 999_999_999


def ns_to_stamp(ns: int) -> Time:
    """Nanoseconds → builtin_interfaces/Time, clamped to what its int32 seconds can hold (a stamp
    from a bad clock must not wrap around to 1901 when it is published again)."""
    ns = min(max(int(ns), _STAMP_NS_MIN), _STAMP_NS_MAX)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_age_s(clock, stamp_ns: int) -> tuple[float, bool]:
    """(the clock's now minus the stamp [s], whether the clock is unset: sim time before any /clock)."""
    now = clock.now().nanoseconds
    return (now - int(stamp_ns)) * 1e-9, now == 0


def same_frame(a: str, b: str) -> bool:
    """Frame ids name the same frame: "/odom" is odom (a leading slash is ROS 1 style)."""
    return a.lstrip("/") == b.lstrip("/")


# ----- scan --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LidarMount:
    """Where the lidar sits on the robot (the node parameters below): its returns are turned into
    base_link, as the simulated lidar at the robot's centre saw them in training."""

    yaw_rad: float = 0.0
    xy_m: tuple[float, float] = (0.0, 0.0)
    frame: str = ""
    """The frame_id /scan must have (the frame the yaw and position describe); empty: any."""


def scan_msg_to_arrays(msg: LaserScan, cfg: Config, mount: LidarMount = LidarMount()):
    """LaserScan → (scan01 (N,), sector points (M, 2)) in base_link. Raises ValueError for a malformed
    scan (`check_scan_geometry`, `adapt_scan`), and with `mount.frame` for a scan stamped in another
    frame (the mount is that frame's)."""
    if mount.frame and not same_frame(msg.header.frame_id, mount.frame):
        raise ValueError(f"scan frame_id {msg.header.frame_id!r}: expected {mount.frame!r} (frames.scan, the frame "
                         "lidar_yaw_offset_rad and lidar_offset_xy_m describe)")
    check_scan_geometry(len(msg.ranges), float(msg.angle_min), float(msg.angle_max), float(msg.angle_increment))
    scan01 = adapt_scan(msg.ranges, float(msg.angle_min), float(msg.angle_increment),
                        float(msg.range_min), float(msg.range_max), cfg, mount.yaw_rad, mount.xy_m)
    return scan01, sector_points(scan01, cfg)


def make_scan_msg(ranges: np.ndarray, stamp: Time, frame_id: str, cfg: Config) -> LaserScan:
    """Simulated 360° lidar: beam i at −π + i·2π/N in the `laser` frame (aligned with base_link)."""
    n = len(ranges)
    inc = 2.0 * math.pi / n
    msg = LaserScan()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.angle_min = -math.pi
    msg.angle_max = -math.pi + (n - 1) * inc
    msg.angle_increment = inc
    msg.time_increment = 0.0
    msg.scan_time = cfg.robot.dt_s
    msg.range_min = cfg.lidar.range_min_m
    msg.range_max = cfg.lidar.range_max_m
    msg.ranges = np.asarray(ranges, dtype=np.float32).tolist()
    return msg


# ----- odometry and goal -------------------------------------------------------------------------
def yaw_to_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def quat_to_yaw(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def make_odom_msg(pose: np.ndarray, vel: np.ndarray, stamp: Time, odom_frame: str = "odom",
                  base_frame: str = "base_link") -> Odometry:
    msg = Odometry()
    msg.header.stamp = stamp
    msg.header.frame_id = odom_frame
    msg.child_frame_id = base_frame
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(pose[0]), float(pose[1])
    q = yaw_to_quat(float(pose[2]))
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    msg.twist.twist.linear.x = float(vel[0])
    msg.twist.twist.angular.z = float(vel[1])
    return msg


QUAT_NORM_TOL = 0.01
"""How far from 1 an odometry orientation's norm may be (float32 round trips stay far inside)."""


def odom_problem(msg: Odometry, twist: bool = True) -> str:
    """'' for an Odometry message the loop can use, else what is wrong with it: the components of its
    pose (x, y, orientation) and, with `twist`, of its twist (linear.x, angular.z) that are not
    finite, with their values, or an orientation that is not a unit quaternion."""
    p, o, t = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    values = [("x", p.x), ("y", p.y), ("orientation.x", o.x), ("orientation.y", o.y), ("orientation.z", o.z),
              ("orientation.w", o.w)] + ([("twist.linear.x", t.linear.x), ("twist.angular.z", t.angular.z)] if twist else [])
    bad = [f"{name}={value}" for name, value in values if not math.isfinite(value)]
    if bad:
        return f"odometry {', '.join(bad)}: expected finite values"
    norm = math.sqrt(o.x * o.x + o.y * o.y + o.z * o.z + o.w * o.w)
    if abs(norm - 1.0) > QUAT_NORM_TOL:  # an all-zero (unset) orientation would read as yaw 0
        return (f"odometry orientation (x, y, z, w) = ({o.x}, {o.y}, {o.z}, {o.w}) has norm {norm:.3g}: "
                f"expected a unit quaternion (within {QUAT_NORM_TOL})")
    return ""


def odom_to_pose(msg: Odometry) -> np.ndarray:
    """(x, y, yaw) from an Odometry message. Raises ValueError if the pose is not finite."""
    problem = odom_problem(msg, twist=False)
    if problem:
        raise ValueError(problem)
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    pose = np.array([p.x, p.y, quat_to_yaw(o.x, o.y, o.z, o.w)])
    if not np.all(np.isfinite(pose)):  # finite components whose yaw overflows
        raise ValueError(f"odometry pose {pose.tolist()}: expected finite values")
    return pose


def make_goal_msg(goal: np.ndarray, stamp: Time, frame_id: str = "odom") -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.pose.position.x, msg.pose.position.y = float(goal[0]), float(goal[1])
    msg.pose.orientation.w = 1.0
    return msg


def goal_to_xy(msg: PoseStamped, frame: str | None = None) -> np.ndarray:
    """The goal's (x, y). With `frame` (the /odom frame), a goal stamped in another frame is a
    ValueError: no transform is applied, so it would be driven to in the wrong place."""
    if frame and msg.header.frame_id and not same_frame(msg.header.frame_id, frame):
        raise ValueError(f"goal frame_id {msg.header.frame_id!r}: expected {frame!r} (the /odom frame; "
                         f"goals are not transformed)")
    g = np.array([msg.pose.position.x, msg.pose.position.y])
    if not np.all(np.isfinite(g)):
        raise ValueError(f"goal {g.tolist()}: expected finite values")
    return g


# ----- velocity commands -------------------------------------------------------------------------
def twist_type(stamped: bool):
    return TwistStamped if stamped else Twist


def make_twist(v: float, w: float, stamped: bool = False, stamp: Time | None = None,
               frame_id: str = "base_link"):
    t = Twist()
    t.linear.x, t.angular.z = float(v), float(w)
    if not stamped:
        return t
    msg = TwistStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.twist = t
    return msg


def twist_to_vel(msg) -> np.ndarray:
    """(v, ω) of a Twist or TwistStamped (may be non-finite: the caller decides)."""
    t = msg.twist if isinstance(msg, TwistStamped) else msg
    return np.array([t.linear.x, t.angular.z], dtype=np.float64)


def event_msg(kind: str, **fields: Any) -> String:
    return String(data=json.dumps({"event": kind, **fields}, sort_keys=True))


def parse_event(msg: String) -> dict | None:
    """The JSON object of an /episode/events message, or None for anything else (not JSON, not an
    object, or JSON nested too deep to decode): a subscriber ignores those and goes on."""
    try:
        ev = json.loads(msg.data)
    except (ValueError, RecursionError):
        return None
    return ev if isinstance(ev, dict) else None
