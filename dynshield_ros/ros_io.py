"""ROS glue shared by every node: QoS, message ↔ array conversion, parameters, diagnostics.

Nothing here computes; it converts and calls `dynshield_ros.core`.
"""
from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import json
import math
import os
from typing import Any, Iterable

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from .core import config as core_config
from .core.config import Config
from .core.scan import adapt_scan, sector_points

# ----- QoS (DESIGN §3) ---------------------------------------------------------------------------
SENSOR_QOS = qos_profile_sensor_data
ODOM_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
CMD_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
GOAL_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
EVENTS_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)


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


# parameter → (default, description, range)
MOUNT_PARAMS = {
    "lidar_yaw_offset_rad": (0.0, "lidar mounting yaw in base_link", -3.1416, 3.1416),
    "lidar_offset_xy_m": ([0.0, 0.0], "lidar position [x, y] in base_link [m], each within ±2 m (the laser joint's "
                          "origin in the URDF); returns are re-centred on base_link"),
    "frames.scan": ("", "required frame_id of /scan (the frame the mounting values describe); empty: any"),
}


def _is_float(v: Any) -> bool:
    """A ROS double: a parameter declared 0.0 refuses 0 (an integer) at start-up."""
    return isinstance(v, float) and math.isfinite(v)


def lidar_mount(values: dict) -> LidarMount:
    """A LidarMount from parameter values (missing ones: the defaults), checked as strictly as the
    nodes declare them; ValueError names a bad one."""
    v = {n: values.get(n, d[0]) for n, d in MOUNT_PARAMS.items()}
    xy, yaw, frame = v["lidar_offset_xy_m"], v["lidar_yaw_offset_rad"], v["frames.scan"]
    if not isinstance(xy, (str, bytes, dict)) and hasattr(xy, "__len__"):
        xy = list(xy)  # a list, or array.array('d') from a parameters file
    if not (isinstance(xy, list) and len(xy) == 2 and all(_is_float(c) and abs(c) <= 2.0 for c in xy)):
        raise ValueError(f"parameter lidar_offset_xy_m={xy!r}: expected [x, y] in metres as floats, each within "
                         "±2 m (write 0.0, not 0)")
    if not (_is_float(yaw) and abs(yaw) <= 3.1416):
        raise ValueError(f"parameter lidar_yaw_offset_rad={yaw!r}: expected radians as a float within ±3.1416 "
                         "(write 0.0, not 0)")
    if not isinstance(frame, str):
        raise ValueError(f"parameter frames.scan={frame!r}: expected a frame id (a string; empty: any)")
    return LidarMount(float(yaw), (float(xy[0]), float(xy[1])), frame)


def declare_lidar_mount(node) -> LidarMount:
    """Declare the mounting parameters on `node` and return them."""
    return lidar_mount({n: node.declare_parameter(n, d[0], describe(n, d[1], *d[2:])).value
                        for n, d in MOUNT_PARAMS.items()})


def scan_msg_to_arrays(msg: LaserScan, cfg: Config, mount: LidarMount = LidarMount()):
    """LaserScan → (scan01 (N,), sector points (M, 2)) in base_link. Raises ValueError for a malformed
    scan, and with `mount.frame` for a scan stamped in another frame (the mount is that frame's)."""
    if mount.frame and not same_frame(msg.header.frame_id, mount.frame):
        raise ValueError(f"scan frame_id {msg.header.frame_id!r}: expected {mount.frame!r} (frames.scan, the frame "
                         "lidar_yaw_offset_rad and lidar_offset_xy_m describe)")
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


def odom_to_pose(msg: Odometry) -> np.ndarray:
    """(x, y, yaw) from an Odometry message. Raises ValueError if not finite."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    pose = np.array([p.x, p.y, quat_to_yaw(o.x, o.y, o.z, o.w)])
    if not np.all(np.isfinite(pose)):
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


# ----- diagnostics -------------------------------------------------------------------------------
def diagnostic(name: str, level: int, message: str, values: dict[str, Any] | None = None,
               hardware_id: str = "dynshield") -> DiagnosticStatus:
    st = DiagnosticStatus()
    st.level = bytes([level]) if isinstance(level, int) else level
    st.name, st.message, st.hardware_id = name, message, hardware_id
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in (values or {}).items()]
    return st


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def diagnostic_array(stamp: Time, statuses: Iterable[DiagnosticStatus]) -> DiagnosticArray:
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = list(statuses)
    return arr


# ----- parameters --------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The one-line docstrings written under dataclass fields (used as parameter descriptions)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(getattr(b, "value", None), ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = b.value.value.strip()
    return docs


# Ranges for the ROS parameter descriptors (cross-field checks live in core.config.validate).
_RANGES = {
    "robot.radius_m": (0.01, 2.0), "robot.v_min_mps": (-2.0, 2.0), "robot.v_max_mps": (0.0, 5.0),
    "robot.omega_max_radps": (0.01, 10.0), "robot.dt_s": (0.01, 2.0),
    "lidar.n_beams": (4, 4000), "lidar.range_min_m": (0.0, 10.0), "lidar.range_max_m": (0.1, 100.0),
    "lidar.n_sectors": (1, 100), "lidar.noise_std_m": (0.0, 1.0), "lidar.dropout_prob": (0.0, 0.99),
    "world.max_steps": (1, 1_000_000), "world.stuck_steps": (1, 10_000),
    "world.goal_tolerance_m": (0.01, 5.0), "world.arena_size_m": (2.5, 100.0),
    "world.stuck_motion_m": (0.0, 1.0), "world.wall_thickness_m": (0.01, 2.0),
    "world.obstacle_height_m": (0.01, 10.0), "world.clearance_m": (0.0, 10.0),
    "world.min_goal_distance_m": (0.0, 100.0), "lidar.height_m": (0.01, 5.0),
    "shield.horizon": (2, 100), "shield.dist_eps_m": (1e-4, 1.0), "shield.w_max": (0.0, 1e4),
    "shield.w_min": (0.0, 1e4), "shield.min_clearance_m": (0.0, 1.0),
    "shield.time_budget_s": (1e-4, 1.0), "shield.tuned_clearance_m": (0.0, 2.0),
    "shield.weight_smoothing": (0.0, 0.99),
}


def describe(name: str, description: str, lo=None, hi=None, read_only: bool = False) -> ParameterDescriptor:
    d = ParameterDescriptor(name=name, description=description, read_only=read_only)
    if isinstance(lo, float) or isinstance(hi, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    elif lo is not None:
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def warn_if_smoothing_set(node, cfg: Config) -> None:
    """shield.weight_smoothing is declared with every shield setting but only supervisor_node
    applies it: a node that ignores it says so rather than seem to smooth."""
    if cfg.shield.weight_smoothing:
        node.get_logger().warn(f"shield.weight_smoothing={cfg.shield.weight_smoothing}: applied by supervisor_node, "
                               f"not by {node.get_name()}; set it there")


def default_config_files() -> list[str]:
    return [core_config.config_path(n) for n in ("sim.yaml", "shield.yaml")]


def declare_config(node, sections: Iterable[str] = core_config.SECTIONS) -> Config:
    """Declare `config_file` and every `section.key` parameter (with description and range),
    then build the validated Config: defaults ← config files ← parameters.

    Raises ValueError with the offending parameter named; the node should log it and exit.
    """
    files_param = node.declare_parameter(
        "config_files", [p for p in default_config_files() if os.path.exists(p)],
        describe("config_files", "YAML files overlaid on the built-in defaults, in order")).value
    cfg = core_config.load_config(*files_param)
    overrides: dict[str, dict[str, Any]] = {}
    for section in sections:
        values = getattr(cfg, section)
        cls = type(values)
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            name = f"{section}.{f.name}"
            default = getattr(values, f.name)
            if isinstance(default, tuple):
                default = [float(x) for x in default]
            lo_hi = _RANGES.get(name, (None, None))
            desc = describe(name, docs.get(f.name, ""), *lo_hi)
            try:
                value = node.declare_parameter(name, default, desc).value
            except Exception as exc:  # out of range or wrong type from --ros-args
                raise ValueError(f"parameter {name}: {exc}") from exc
            if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
                value = list(value)
            overrides.setdefault(section, {})[f.name] = value
    return core_config.from_dict(overrides, cfg)


# ----- node entry points -------------------------------------------------------------------------
def run_node(node_factory, doc: str, args: list[str] | None = None, executor=None) -> int:
    """The whole `main()` of a node: --help, init, construct (ValueError → clear error, exit 2),
    spin until Ctrl-C or shutdown, clean up."""
    import sys  # noqa: PLC0415

    import rclpy  # noqa: PLC0415
    from rclpy.exceptions import ParameterException  # noqa: PLC0415
    from rclpy.executors import ExternalShutdownException  # noqa: PLC0415

    argv = list(sys.argv if args is None else args)
    if "-h" in argv or "--help" in argv:
        print(doc.strip())
        print("\nParameters are set with --ros-args -p name:=value or --params-file FILE; all of them, with\n"
              "defaults and ranges: `dynshield params` (docs/parameters.md).")
        return 0
    try:
        rclpy.init(args=argv)
    except Exception as exc:  # noqa: BLE001 — e.g. a parameters file rcl cannot parse ([0.1, 0]: mixed types)
        print(f"error: the ROS arguments or parameters file could not be read: {exc}", file=sys.stderr)
        return 2
    node = None
    try:
        node = node_factory()
    except (ValueError, ParameterException, FileExistsError) as exc:  # a bad parameter or an occupied run folder
        print(f"error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        if executor is None:
            rclpy.spin(node)
        else:
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        close = getattr(node, "close", None)
        if callable(close):
            close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
