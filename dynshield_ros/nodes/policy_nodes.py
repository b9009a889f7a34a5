"""task_policy_node and supervisor_node: a trained policy file between topics, once per scan.

task_policy_node:  /scan, /odom, /goal_pose            → /task/cmd_vel (a_RL)
supervisor_node:   /scan, /task/cmd_vel, /odom, /episode/events → /shield/weights (r_v, r_ω, ω_1..ω_M)

Both load `policy_path` (default: the shipped policy of the configured environment), check its
recorded layout against this configuration and refuse a mismatch. They publish once per tick when
every per-tick input has arrived anew (core.sync.TickSync) and no input is stale; otherwise they
publish nothing and say why on /diagnostics. The previously applied action a_prev is the twist of
/odom (`prev_action_source:=odom`, stamped with the scan it belongs to and zero after a reset) or
the last /cmd_vel (`prev_action_source:=cmd_vel`), which reads as zero while none has come within
`cmd_vel_timeout_s` (at start-up, or after the shield stopped publishing): the loop's own output
cannot hold back its first tick.

The loop runs at the trained rate 1/robot.dt_s with a faster lidar: task_policy_node skips a
scan stamped less than 0.9·dt after the last scan it used (`tick_at_dt`, on by default; a scan
with the same stamp, which the lockstep simulator repeats, is used). The supervisor and the shield
tick on its output, so they follow. A 10 Hz lidar gives a 5 Hz loop; a lidar whose period does
not divide dt gives a slower one (`dynshield preflight` reports it).

supervisor_node passes the policy's action through core.pipeline.WeightSmoother
(`shield.weight_smoothing`, 0: off, as trained), reset by a `reset` on /episode/events, after a
tick without output and when its last output is older than the longest input timeout.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, String

from ..core import config as core_config
from ..core import spaces
from ..core.pipeline import WeightSmoother, supervisor_step, task_step
from ..core.sac import load_policy
from ..core.sync import ScanDecimator, TickSync, tick_min_interval_ns
from ..ros import convert, diagnostics, parameters, qos
from ..ros.run import run_node


def default_policy_path(env: str, method: str, agent: str) -> str:
    return os.path.join(core_config.share_dir(), "policies", env, method, f"{agent}.pt")


# input name -> (message type, topic parameter, default topic, QoS)
INPUTS = {
    "scan": (LaserScan, "scan", "/scan", qos.SENSOR_QOS),
    "odom": (Odometry, "odom", "/odom", qos.ODOM_QOS),
    "goal": (PoseStamped, "goal", "/goal_pose", qos.GOAL_QOS),
    "task": (Twist, "task_cmd_vel", "/task/cmd_vel", qos.CMD_QOS),
    "cmd": (None, "cmd_vel", "/cmd_vel", qos.CMD_QOS),  # Twist or TwistStamped by parameter
}


class PolicyNode(parameters.ParameterNode):
    """What both policy nodes share: parameters, policy loading, the tick gate, diagnostics.

    Subclasses define AGENT, OUTPUT, TICKS_ON_SCAN, `input_spec()` → (per-tick inputs, latest inputs),
    `compute(values)` and `publish(out)`.
    """

    AGENT = ""
    TICKS_ON_SCAN = False
    """The node's tick follows the scan alone (it heads the loop): it keeps the loop at 1/dt."""
    OUTPUT: tuple = ()
    """(message type, topic parameter, default topic) of what the node publishes."""

    def __init__(self, name: str, **kwargs):
        super().__init__(name, **kwargs)
        self.cfg = parameters.declare_config(self, core_config.SECTIONS)
        d = parameters.describe
        p = lambda n, v, text, *r: self.declare_parameter(n, v, d(n, text, *r)).value  # noqa: E731
        self.method = p("method", "ours", "method whose shipped policy is the default")
        path = p("policy_path", "", "policy file; empty: policies/<world.env>/<method>/<agent>.pt")
        self.policy_path = path or default_policy_path(self.cfg.world.env, self.method, self.AGENT)
        self.deterministic = bool(p("deterministic", True, "use the policy's mean action"))
        self.prev_source = p("prev_action_source", "odom", "odom (twist of /odom) or cmd_vel (last /cmd_vel)")
        if self.prev_source not in ("odom", "cmd_vel"):
            raise ValueError(f"parameter prev_action_source={self.prev_source!r}: expected 'odom' or 'cmd_vel'")
        self.stamped = bool(p("cmd_vel_stamped", False, "/cmd_vel is TwistStamped"))
        self.goal_per_tick = bool(p("goal_per_tick", False, "wait for a /goal_pose every tick (lockstep simulation)"))
        self.decimator = ScanDecimator(tick_min_interval_ns(self.cfg.robot.dt_s) if self.TICKS_ON_SCAN and bool(
            p("tick_at_dt", True, "skip scans stamped less than 0.9·robot.dt_s after the last one used")) else 0)
        self.mount = parameters.declare_lidar_mount(self)
        max_age = {"scan": float(p("scan_timeout_s", 0.5, "max age of /scan", 0.01, 60.0)),
                   "odom": float(p("odom_timeout_s", 0.5, "max age of /odom", 0.01, 60.0)),
                   "task": float(p("task_timeout_s", 0.5, "max age of /task/cmd_vel", 0.01, 60.0)),
                   "cmd": float(p("cmd_vel_timeout_s", 1.0, "max age of /cmd_vel (a_prev)", 0.01, 60.0))}
        if self.prev_source == "cmd_vel" and max_age["cmd"] <= 2.0 * self.cfg.robot.dt_s:
            raise ValueError(f"parameter cmd_vel_timeout_s={max_age['cmd']}: expected > 2·robot.dt_s = "
                             f"{2.0 * self.cfg.robot.dt_s:g} (a_prev is the shield's answer to the tick before, "
                             "one tick old, and a tick may take up to 2·dt with a lidar whose period does not divide dt)")
        threads = int(p("torch_threads", 1, "torch threads for inference (1: no thread-pool wake-ups for a tiny network)", 1, 64))
        import torch  # noqa: PLC0415

        torch.set_num_threads(threads)
        self.policy = self._load_policy()
        meta, verified = self.policy.metadata or {}, self.policy.verified
        what = ", ".join(f"{k} {meta[k]}" for k in ("method", "env", "seed", "steps", "code_version") if k in meta)
        self.get_logger().info(f"loaded {self.policy_path} ({what or 'no training metadata'}; "
                               f"{'manifest verified' if verified else 'unverified'})")
        if not verified:
            self.get_logger().warning(f"{self.policy_path}: no manifest.json beside it: loaded unverified "
                                      f"(`dynshield manifest FOLDER` writes one)")
        if spaces.is_first_weight_map(self.policy.layout):
            self.get_logger().warning(spaces.first_map_note(self.policy_path, self.cfg))
        # the output exists before any input is subscribed: whoever waits for our subscriptions
        # (the lockstep simulator) finds the publisher already there
        msg_type, param, default = self.OUTPUT
        self.pub = self.create_publisher(msg_type, p(f"topics.{param}", default, "output topic"), qos.CMD_QOS)
        self.subscribe_events(p)  # before the inputs: a reset is handled before the reset's scan
        per_tick, latest = self.input_spec()
        # a_prev from /cmd_vel: none within its timeout reads as zero (the robot is not being driven)
        defaults = {"cmd": convert.twist_type(self.stamped)()} if "cmd" in per_tick + latest else {}
        self.sync = TickSync(per_tick, latest, max_age, defaults)
        self.max_gap_s = max(max_age.values())  # longer without output: the state kept across ticks is dropped
        self._last_out_t = -float("inf")
        for name in per_tick + latest:
            msg_type, param, default, profile = INPUTS[name]
            topic = p(f"topics.{param}", default, f"topic of the {name} input")
            self.create_subscription(msg_type or convert.twist_type(self.stamped), topic,
                                     lambda m, n=name: self._put(n, m), profile)
        self.stats = {"published": 0, "stale": 0, "bad_input": 0, "prev_action_zero": 0, "scans_skipped": 0}
        self.infer_ms: list[float] = []
        self.last_problem = ""
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # steady: with use_sim_time a paused /clock, or a system clock stepped back, would stop it
        self.create_timer(1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def subscribe_events(self, p) -> None:
        """Subscribe to /episode/events where the node keeps state across ticks (none here)."""

    def forget(self) -> None:
        """Drop the state kept across ticks (a tick without output, an episode reset)."""

    def status_note(self) -> str:
        """What the diagnostics say while all is well ("" → "ok")."""
        return ""

    def prev_input(self) -> str:
        return "odom" if self.prev_source == "odom" else "cmd"

    def _load_policy(self):
        if not os.path.exists(self.policy_path):
            raise ValueError(f"policy_path={self.policy_path!r}: no such file; train one with "
                             f"`dynshield train` or pass -p policy_path:=FILE")
        return load_policy(self.policy_path, lambda meta: spaces.expected_layout(self.cfg, self.AGENT, meta))

    def _put(self, name: str, msg) -> None:
        now = time.monotonic()
        if name == "scan" and self.decimator.skip(convert.stamp_to_ns(msg.header.stamp)):
            self.stats["scans_skipped"] += 1
            return
        self.sync.put(name, msg, now)
        if not self.sync.ready(now):
            return
        defaulted = self.sync.defaulted(now)
        values = self.sync.take(now)
        stale = self.sync.stale(now)
        if stale:
            self.stats["stale"] += 1
            self.last_problem = f"stale or missing input: {', '.join(stale)}"
            self.forget()
            return
        if now - self._last_out_t > self.max_gap_s:
            self.forget()
        elif defaulted:  # the loop runs, yet no answer came: a wrong topic or type, or the shield is down
            self.last_problem = ("a_prev read as zero: no /cmd_vel within cmd_vel_timeout_s while this node "
                                 "publishes (check the shield, topics.cmd_vel and cmd_vel_stamped)")
            self.get_logger().warn(self.last_problem, throttle_duration_sec=5.0)
        if defaulted:
            self.stats["prev_action_zero"] += 1
        t0 = time.perf_counter()
        try:
            out = self.compute(values)
        except ValueError as exc:  # malformed message: report, publish nothing
            self.stats["bad_input"] += 1
            self.last_problem = f"bad input: {exc}"
            self.forget()
            self.get_logger().warn(self.last_problem, throttle_duration_sec=1.0)
            return
        self.infer_ms.append((time.perf_counter() - t0) * 1e3)
        self.publish(out)
        self._last_out_t = now
        self.stats["published"] += 1

    @staticmethod
    def goal_xy(values: dict) -> np.ndarray:
        """The goal's (x, y), which must be stamped in the frame of the odometry it is used with."""
        return convert.goal_to_xy(values["goal"], values["odom"].header.frame_id)

    def prev_action(self, values: dict) -> np.ndarray:
        if self.prev_source == "odom":
            t = values["odom"].twist.twist
            vel = np.array([t.linear.x, t.angular.z])
        else:
            vel = convert.twist_to_vel(values["cmd"])
        if not np.all(np.isfinite(vel)):
            raise ValueError(f"previous action {vel.tolist()}: expected finite values")
        return vel

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        ms = np.array(self.infer_ms[-500:]) if self.infer_ms else np.array([np.nan])
        stale = self.sync.stale(now)
        level = diagnostics.OK if not stale and not self.last_problem else diagnostics.WARN
        values = {"policy": self.policy_path, "inference_ms_median": float(np.median(ms)),
                  "inference_ms_p99": float(np.percentile(ms, 99)), **self.stats,
                  **{f"age_{n}_s": self.sync.age(n, now) for n in self.sync.slots}}
        msg = self.last_problem or ("stale or missing input: " + ", ".join(stale) if stale else self.status_note() or "ok")
        self.last_problem = ""
        self.pub_diag.publish(diagnostics.diagnostic_array(
            self.get_clock().now().to_msg(), [diagnostics.diagnostic(self.get_name(), level, msg, values)]))


class TaskPolicyNode(PolicyNode):
    AGENT = "task"
    TICKS_ON_SCAN = True
    OUTPUT = (Twist, "task_cmd_vel", "/task/cmd_vel")

    def __init__(self, **kwargs):
        super().__init__("task_policy", **kwargs)
        parameters.warn_if_smoothing_set(self, self.cfg)
        self.stop_at_goal = bool(self.declare_parameter("stop_at_goal", False, parameters.describe(
            "stop_at_goal", "within world.goal_tolerance_m of the goal publish zero, not the policy's action "
            "(a real robot; the simulator moves the goal on instead)")).value)
        self.stats["at_goal"] = 0
        self.at_goal = False

    def status_note(self) -> str:
        return f"at the goal (within {self.cfg.world.goal_tolerance_m:g} m): publishing zero" if self.at_goal else ""

    def input_spec(self):
        # the pose comes from /odom, so /odom is always per-tick (pose and scan of one tick)
        per_tick = list(dict.fromkeys(["scan", "odom", self.prev_input()]))
        return (per_tick + ["goal"], []) if self.goal_per_tick else (per_tick, ["goal"])

    def compute(self, values: dict) -> np.ndarray:
        scan01, _sectors = convert.scan_msg_to_arrays(values["scan"], self.cfg, self.mount)
        pose = convert.odom_to_pose(values["odom"])
        goal = self.goal_xy(values)
        self.at_goal = self.stop_at_goal and np.hypot(*(goal - pose[:2])) <= self.cfg.world.goal_tolerance_m
        if self.at_goal:  # the policy never learnt to stand at a goal: in training it was moved on
            self.stats["at_goal"] += 1
            return np.zeros(2)
        _obs, _a, a_vel = task_step(self.policy, scan01, self.prev_action(values), pose, goal, self.cfg,
                                    deterministic=self.deterministic)
        return a_vel

    def publish(self, a_vel: np.ndarray) -> None:
        self.pub.publish(convert.make_twist(float(a_vel[0]), float(a_vel[1])))


class SupervisorNode(PolicyNode):
    AGENT = "supervisor"
    OUTPUT = (Float32MultiArray, "weights", "/shield/weights")

    def __init__(self, **kwargs):
        super().__init__("supervisor", **kwargs)

    def subscribe_events(self, p) -> None:
        self.smoother = WeightSmoother(self.cfg.shield.weight_smoothing)
        self.create_subscription(String, p("topics.events", "/episode/events", "episode events (a reset resets the smoother)"),
                                 self._on_event, qos.EVENTS_QOS)

    def _on_event(self, msg: String) -> None:
        ev = convert.parse_event(msg)
        if ev is not None and ev.get("event") == "reset":
            self.forget()

    def forget(self) -> None:
        self.smoother.reset()

    @property
    def with_goal(self) -> bool:
        return bool(self.policy.layout.get("with_goal", False))

    def input_spec(self):
        per_tick = list(dict.fromkeys(["scan", "task", self.prev_input()]))
        if self.with_goal:  # the ablation's supervisor also sees the goal
            per_tick = list(dict.fromkeys(per_tick + ["odom"]))
            return (per_tick + ["goal"], []) if self.goal_per_tick else (per_tick, ["goal"])
        return per_tick, []

    def compute(self, values: dict) -> np.ndarray:
        scan01, sectors = convert.scan_msg_to_arrays(values["scan"], self.cfg, self.mount)
        a_rl = convert.twist_to_vel(values["task"])
        if not np.all(np.isfinite(a_rl)):
            raise ValueError(f"/task/cmd_vel {a_rl.tolist()}: expected finite values")
        goal_feat = None
        if self.with_goal:
            goal_feat = spaces.goal_features(convert.odom_to_pose(values["odom"]), self.goal_xy(values), self.cfg)
        _obs, _a, weights = supervisor_step(self.policy, scan01, a_rl, self.prev_action(values), sectors, self.cfg,
                                            goal_feat, deterministic=self.deterministic, smoother=self.smoother)
        return weights

    def publish(self, weights: np.ndarray) -> None:
        msg = Float32MultiArray()
        msg.layout.dim = [MultiArrayDimension(label="r_v,r_w,w_1..w_M", size=len(weights), stride=len(weights))]
        msg.data = [float(x) for x in weights]
        self.pub.publish(msg)


def task_main(args=None) -> int:
    return run_node(TaskPolicyNode, __doc__, args)


def supervisor_main(args=None) -> int:
    return run_node(SupervisorNode, __doc__, args)


if __name__ == "__main__":
    sys.exit(task_main())
