"""shield_node: the MPC safety shield between the task agent and the robot, failing safe.

    /scan, /odom, /task/cmd_vel (a_RL), /shield/weights (r_v, r_ω, ω_1..ω_M), /episode/events
        → /cmd_vel (a_MPC; Twist, or TwistStamped with cmd_vel_stamped:=true, stamped with the
          node's clock, or with cmd_vel_stamp:=scan the stamp of the scan a tick's command answers)
        + /shield/plan (nav_msgs/Path, base_link), /shield/obstacles (MarkerArray), /diagnostics (1 Hz)

One /cmd_vel per scan with a fresh task command (plus the supervisor's weights in `dynamic`
mode). `mode`: dynamic (paper Eq. mpc_mod, weights from the supervisor), tuned (Eq. mpc, hard
clearance) or passthrough (a_RL clipped to the bounds). A watchdog publishes only when something
is wrong: /scan or /odom missing, stale or malformed → zero velocity for stop_publish_duration_s
(ERROR); /task/cmd_vel older than velocity_timeout_s → decelerate to zero within the limits
(WARN); weights missing or invalid → weights_fallback (WARN); solver failure or over
shield.time_budget_s → the tuned shield, else stop. Every decision and its reason, the solve
time, the in-node latency and the input ages are on /diagnostics. The rules live in
dynshield_ros.core.safety; this node converts messages and publishes.

    ros2 run dynshield_ros shield_node --ros-args -p mode:=dynamic -p weights_fallback:=tuned
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import LaserScan
from std_msgs.msg import ColorRGBA, Float32MultiArray, String
from visualization_msgs.msg import Marker, MarkerArray

from ..core import safety
from ..core.pipeline import make_shield
from ..core.scan import scan_points
from ..ros import convert, diagnostics, parameters, qos
from ..ros.run import run_node


class ShieldNode(parameters.ParameterNode):
    def __init__(self, **kwargs):
        super().__init__("shield", **kwargs)
        self.cfg = parameters.declare_config(self, ("robot", "lidar", "shield"))
        parameters.warn_if_smoothing_set(self, self.cfg)
        self.params = self._declare_safety_params()
        d = parameters.describe
        p = lambda n, v, text, *r: self._declare(n, v, d(n, text, *r))
        self.stamped = bool(p("cmd_vel_stamped", False, "publish /cmd_vel as TwistStamped"))
        self.stamp_from = p("cmd_vel_stamp", "now", "with cmd_vel_stamped: the stamp of /cmd_vel, now (the node's "
                            "clock) or scan (a tick's command carries its scan's stamp, a watchdog command the node's "
                            "clock; the lockstep simulator steps only on a command stamped with its latest observation)")
        if self.stamp_from not in ("now", "scan"):
            raise ValueError(f"parameter cmd_vel_stamp={self.stamp_from!r}: expected 'now' or 'scan'")
        if self.stamp_from == "scan" and not self.stamped:
            self.get_logger().warn("cmd_vel_stamp:=scan without cmd_vel_stamped:=true: a Twist has no stamp")
        self.mount = parameters.declare_lidar_mount(self)
        self.base_frame = p("frames.base", "base_link", "frame of /cmd_vel, /shield/plan and /shield/obstacles")
        self.publish_viz = bool(p("publish_plan", True, "publish /shield/plan and /shield/obstacles"))
        topic = lambda name, default: p(f"topics.{name}", default, f"topic of {default}")

        mode = self.params.mode
        primary = make_shield(mode, self.cfg)
        needs_tuned = mode == "dynamic" and ("tuned" in (self.params.weights_fallback, self.params.solver_fallback))
        tuned = primary if mode == "tuned" else (make_shield("tuned", self.cfg) if needs_tuned else None)
        self.layer = safety.SafetyLayer(self.cfg, self.params, primary, tuned)

        self.pub_cmd = self.create_publisher(convert.twist_type(self.stamped), topic("cmd_vel", "/cmd_vel"), qos.CMD_QOS)
        self.pub_plan = self.create_publisher(Path, topic("plan", "/shield/plan"), 10)
        self.pub_obstacles = self.create_publisher(MarkerArray, topic("obstacles", "/shield/obstacles"), 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # events first: a reset is handled before the reset observation's scan in the same batch
        self.create_subscription(String, topic("events", "/episode/events"), self._on_event, qos.EVENTS_QOS)
        self.create_subscription(LaserScan, topic("scan", "/scan"), self._on_scan, qos.SENSOR_QOS)
        self.create_subscription(Odometry, topic("odom", "/odom"), self._on_odom, qos.ODOM_QOS)
        self.create_subscription(convert.twist_type(False), topic("task_cmd_vel", "/task/cmd_vel"), self._on_task,
                                 qos.CMD_QOS)
        self.create_subscription(Float32MultiArray, topic("weights", "/shield/weights"), self._on_weights,
                                 qos.CMD_QOS)
        steady = Clock(clock_type=ClockType.STEADY_TIME)  # sim time may stand still; the watchdog must not
        self.create_timer(1.0 / self.params.watchdog_rate_hz, self._on_watchdog, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        # which solver runs: the compiled C one, or without a C compiler the ≈ 200× slower fallback
        self.backends = {k: getattr(v, "backend", "none") for k, v in (("primary", primary), ("tuned", tuned))
                         if v is not None}
        self.get_logger().info(f"shield mode {mode}, weights fallback {self.params.weights_fallback}, "
                               f"solver fallback {self.params.solver_fallback}, solver backends {self.backends}")
        slow = {k: b for k, b in self.backends.items() if b in ("sx-vm", "ipopt")}
        if slow:
            self.get_logger().warn(f"solver backends {slow}: no working C compiler (gcc or $CC), so the shield "
                                   "solves without it, far slower than shield.time_budget_s allows; install "
                                   "build-essential (the compiled solver is cached in ~/.cache/dynshield_ros)")

    # ----- parameters ---------------------------------------------------------------------------
    def _declare(self, name, default, descriptor):
        try:
            return self.declare_parameter(name, default, descriptor).value
        except Exception as exc:  # out of range or wrong type from --ros-args / overrides
            raise ValueError(f"parameter {name}: {exc}") from exc

    def _declare_safety_params(self) -> safety.SafetyParams:
        docs = parameters.field_docs(safety.SafetyParams)
        values = {}
        for f in dataclasses.fields(safety.SafetyParams):
            lo, hi = safety.RANGES.get(f.name, (None, None))
            text = docs.get(f.name, "")
            if f.name in safety.CHOICES:
                text += f" (one of {', '.join(safety.CHOICES[f.name])})"
            values[f.name] = self._declare(f.name, f.default, parameters.describe(f.name, text, lo, hi))
        return safety.validate_params(safety.SafetyParams(**values))

    # ----- inputs → layer -----------------------------------------------------------------------
    def _on_scan(self, msg: LaserScan) -> None:
        t0 = time.perf_counter()
        try:
            scan01, sectors = convert.scan_msg_to_arrays(msg, self.cfg, self.mount)
            problem = "" if np.all(np.isfinite(sectors)) else "non-finite sector points"
            # the same adapted scan as the sectors: finite with them
            points = scan_points(scan01, self.cfg) if self.cfg.shield.check_scan_returns else None
        except Exception as exc:  # noqa: BLE001 — a malformed scan is a bad source, never a crash
            sectors, points, problem = None, None, f"malformed: {exc}"
        if problem:
            sectors = points = None
        stamp_ns = convert.stamp_to_ns(msg.header.stamp)
        age_s, unset = convert.stamp_age_s(self.get_clock(), stamp_ns)
        scan = safety.ScanInput(sectors, problem, stamp_ns, age_s, unset, points)
        self._publish(self.layer.put_scan(time.monotonic(), scan), t0)

    def _on_odom(self, msg: Odometry) -> None:
        self.layer.put_odom(time.monotonic(), convert.odom_problem(msg))

    def _on_task(self, msg) -> None:
        t0 = time.perf_counter()
        self._publish(self.layer.put_task(time.monotonic(), convert.twist_to_vel(msg)), t0)

    def _on_weights(self, msg: Float32MultiArray) -> None:
        t0 = time.perf_counter()
        self._publish(self.layer.put_weights(time.monotonic(), np.asarray(msg.data, dtype=np.float64)), t0)

    def _on_event(self, msg: String) -> None:
        ev = convert.parse_event(msg)
        if ev is None:
            return
        kind, sim_time = str(ev.get("event", "")), ev.get("sim_time_s")
        try:
            sim_time = float(sim_time) if sim_time is not None else None
        except (ValueError, TypeError, OverflowError):  # not a time (e.g. a number too large for a float):
            sim_time = None  # the event still counts (a reset still drops the warm start)
        self.layer.event(time.monotonic(), kind, sim_time)

    def _on_watchdog(self) -> None:
        t0 = time.perf_counter()
        self._publish(self.layer.watchdog(time.monotonic()), t0)

    # ----- layer → outputs ----------------------------------------------------------------------
    def _publish(self, cmd: safety.Command | None, t0: float) -> None:
        if cmd is None:
            return
        v, w = float(cmd.action[0]), float(cmd.action[1])
        stamp = self.get_clock().now().to_msg()
        answers_scan = cmd.source == "tick" and cmd.scan_stamp_ns is not None
        cmd_stamp = convert.ns_to_stamp(cmd.scan_stamp_ns) if self.stamp_from == "scan" and answers_scan else stamp
        self.pub_cmd.publish(convert.make_twist(v, w, self.stamped, cmd_stamp, self.base_frame))
        self.layer.record_latency(cmd, time.perf_counter() - t0, time.monotonic())
        if cmd.level >= safety.WARN:
            self.get_logger().warn(f"{cmd.decision}: {', '.join(cmd.reasons)} {cmd.detail}".strip(),
                                   throttle_duration_sec=1.0)
        if self.publish_viz and cmd.obstacles is not None:
            viz_stamp = convert.ns_to_stamp(cmd.scan_stamp_ns) if cmd.scan_stamp_ns else stamp
            self.pub_obstacles.publish(self._markers(cmd.obstacles, viz_stamp))
            traj = getattr(cmd.result, "trajectory", None)
            if traj is not None:
                self.pub_plan.publish(self._path(np.asarray(traj), viz_stamp))

    def _path(self, traj: np.ndarray, stamp) -> Path:
        path = Path()
        path.header.stamp, path.header.frame_id = stamp, self.base_frame
        for x, y, th in traj:
            ps = PoseStamped()
            ps.header = path.header
            ps.pose.position.x, ps.pose.position.y = float(x), float(y)
            ps.pose.orientation.z, ps.pose.orientation.w = math.sin(th / 2.0), math.cos(th / 2.0)
            path.poses.append(ps)
        return path

    def _markers(self, sectors: np.ndarray, stamp) -> MarkerArray:
        m = Marker()
        m.header.stamp, m.header.frame_id = stamp, self.base_frame
        m.ns, m.id, m.type, m.action = "shield_obstacles", 0, Marker.SPHERE_LIST, Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 0.12
        m.color = ColorRGBA(r=1.0, g=0.3, b=0.1, a=0.9)
        m.points = [Point(x=float(x), y=float(y), z=0.0) for x, y in sectors]
        return MarkerArray(markers=[m])

    def _publish_diagnostics(self) -> None:
        level, message, values = self.layer.diagnostics(time.monotonic())
        values.update({f"backend_{k}": b for k, b in self.backends.items()})
        st = diagnostics.diagnostic(self.get_fully_qualified_name().lstrip("/"), level, message, values)
        self.pub_diag.publish(diagnostics.diagnostic_array(self.get_clock().now().to_msg(), [st]))


# ----------------------------------------------------------------------------- latency bench

def measure_node_latency(n: int = 500, mode: str = "dynamic", seed: int = 0, domain_id: int | None = None,
                         timeout_s: float = 120.0) -> dict:
    """In-node processing time of shield_node over `n` ticks, through real topics.

    A driver node publishes per tick a random scan (a few obstacles 0.3–5 m away), a task
    command and (dynamic mode) weights, and waits for the /cmd_vel. The node measures, per tick,
    the time from entering the callback that completes the tick to /cmd_vel published (`in_node`,
    includes conversion and the solve), the solve alone (`solve`) and their difference
    (`overhead`). Returns {"mode", "n", "fallbacks", and for each of in_node/solve/overhead/
    round_trip: "<name>_ms_median", "<name>_ms_p99", "<name>_ms_max"}; round_trip is publish of
    the scan → /cmd_vel received by the driver (includes DDS delivery both ways).
    Runs in its own rclpy Context on `domain_id` (default: one derived from the pid).
    """
    import os

    import rclpy
    from geometry_msgs.msg import Twist
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id if domain_id is not None else 150 + os.getpid() % 80)
    pre = f"/shield_latency_{os.getpid()}"  # private topics: other processes may share the domain
    topics = {k: pre + v for k, v in (("scan", "/scan"), ("odom", "/odom"), ("task_cmd_vel", "/task/cmd_vel"),
                                      ("weights", "/shield/weights"), ("cmd_vel", "/cmd_vel"),
                                      ("events", "/episode/events"), ("plan", "/shield/plan"),
                                      ("obstacles", "/shield/obstacles"))}
    params = {"mode": mode, "velocity_timeout_s": 60.0, "scan_timeout_s": 60.0, "odom_timeout_s": 60.0,
              **{f"topics.{k}": v for k, v in topics.items()}}
    node = ShieldNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    driver = Node("shield_latency_driver", context=ctx)
    got: list[float] = []
    driver.create_subscription(Twist, topics["cmd_vel"], lambda _m: got.append(time.perf_counter()), qos.CMD_QOS)
    pubs = {"scan": driver.create_publisher(LaserScan, topics["scan"], qos.SENSOR_QOS),
            "odom": driver.create_publisher(Odometry, topics["odom"], qos.ODOM_QOS),
            "task": driver.create_publisher(Twist, topics["task_cmd_vel"], qos.CMD_QOS),
            "weights": driver.create_publisher(Float32MultiArray, topics["weights"], qos.CMD_QOS)}
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(driver)
    cfg, rng = node.cfg, np.random.default_rng(seed)
    n_beams, r = cfg.lidar.n_beams, cfg.robot
    round_trip: list[float] = []

    def spin_until(cond, limit_s):
        end = time.monotonic() + limit_s
        while not cond() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.005)
        return cond()

    try:
        if not spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()) and
                          driver.count_publishers(topics["cmd_vel"]) > 0, 20.0):
            raise RuntimeError("shield_node did not connect")
        lay = node.layer
        for st in (lay.latency_stats, lay.solve_stats, lay.overhead_stats):
            st.x = type(st.x)(maxlen=max(n, 1))  # this run only
        deadline = time.monotonic() + timeout_s
        for i in range(n):
            ranges = np.full(n_beams, cfg.lidar.range_max_m)
            for _ in range(rng.integers(1, 6)):  # obstacles as bumps of a few beams
                c, width = rng.integers(n_beams), rng.integers(2, 8)
                ranges[np.arange(c, c + width) % n_beams] = rng.uniform(0.3 + r.radius_m, 5.0)
            stamp = convert.ns_to_stamp((i + 1) * 200_000_000)
            k = len(got)
            pubs["odom"].publish(convert.make_odom_msg(np.zeros(3), np.zeros(2), stamp))
            t_send = time.perf_counter()
            pubs["scan"].publish(convert.make_scan_msg(ranges, stamp, "laser", cfg))
            pubs["task"].publish(convert.make_twist(rng.uniform(r.v_min_mps, r.v_max_mps),
                                                   rng.uniform(-r.omega_max_radps, r.omega_max_radps)))
            if mode == "dynamic":
                s = cfg.shield
                w = np.concatenate([np.exp(rng.uniform(np.log(s.r0_min), np.log(s.r0_max), 2)),
                                    rng.uniform(s.w_min, s.w_max, cfg.lidar.n_sectors)])
                pubs["weights"].publish(Float32MultiArray(data=[float(x) for x in w]))
            if not spin_until(lambda k=k: len(got) > k, max(deadline - time.monotonic(), 0.0)):
                break
            round_trip.append(got[k] - t_send)
        out = {"mode": mode, "n": len(round_trip), "fallbacks": lay.counts["fallbacks"]}
        for name, st in (("in_node", lay.latency_stats), ("solve", lay.solve_stats), ("overhead", lay.overhead_stats)):
            for k, v in st.summary(1e3).items():
                out[f"{name}_ms_{k}"] = v
        rt = np.asarray(round_trip) * 1e3 if round_trip else np.array([np.nan])
        out.update(round_trip_ms_median=float(np.median(rt)), round_trip_ms_p99=float(np.percentile(rt, 99)),
                   round_trip_ms_max=float(np.max(rt)))
        return out
    finally:
        ex.shutdown()
        node.destroy_node()
        driver.destroy_node()
        ctx.try_shutdown()


def main(args=None) -> int:
    return run_node(ShieldNode, __doc__, args)


if __name__ == "__main__":
    sys.exit(main())
