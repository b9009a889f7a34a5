"""The demo's observer: records every topic of the loop, counts events, stops the run, draws it."""
from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32MultiArray, String

from . import ros_io
from .recording import EpisodeRecorder


class Monitor(Node):
    def __init__(self, recording_path: str, need_weights: bool = True, **kwargs):
        super().__init__("demo_monitor", **kwargs)
        self.rec = EpisodeRecorder()
        self.rec.begin_episode(recording_path, {"source": "dynshield demo"})
        self.clock_ns = 0
        self.goals = self.collisions = self.stuck = self.episodes = 0
        self.poses: list[tuple[int, float, float]] = []  # (episode, x, y)
        self.goal_points: list[tuple[int, float, float, bool]] = []  # (episode, x, y, reached)
        self.obstacles: dict[int, dict] = {}
        self.weights: list[tuple[float, list[float]]] = []
        self.cmd: list[tuple[float, float, float]] = []
        self.shield_diag: dict[str, str] = {}
        self.shield_diag_count = 0
        self.events: list[dict] = []
        self.alive = True
        sub = self.create_subscription
        sub(Clock, "/clock", self._on_clock, 10)
        sub(Odometry, "/odom", self._on_odom, ros_io.ODOM_QOS)
        sub(PoseStamped, "/goal_pose", self._on_goal, ros_io.GOAL_QOS)
        sub(Twist, "/task/cmd_vel", lambda m: self._write("/task/cmd_vel", m, self.clock_ns), ros_io.CMD_QOS)
        sub(Float32MultiArray, "/shield/weights", self._on_weights, ros_io.CMD_QOS)
        sub(Twist, "/cmd_vel", self._on_cmd, ros_io.CMD_QOS)
        sub(String, "/episode/events", self._on_event, ros_io.EVENTS_QOS)
        sub(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        # The simulator starts once /scan has all its subscribers, this monitor included: subscribe
        # /scan only when every other topic has its publisher, so the recording misses nothing.
        self._needed = ["/odom", "/goal_pose", "/task/cmd_vel", "/cmd_vel", "/episode/events"] + \
            (["/shield/weights"] if need_weights else [])
        self._scan_timer = self.create_timer(0.05, self._subscribe_scan_when_ready)

    def _subscribe_scan_when_ready(self) -> None:
        if not all(self.count_publishers(t) > 0 for t in self._needed):
            return
        self._scan_timer.cancel()
        self.create_subscription(LaserScan, "/scan", lambda m: self._write("/scan", m, ros_io.stamp_to_ns(m.header.stamp)),
                                 ros_io.SENSOR_QOS)

    @property
    def steps(self) -> int:
        return len(self.cmd)

    def _write(self, topic, msg, t_ns) -> None:
        if self.rec.recording:
            self.rec.write(topic, msg, max(int(t_ns), 0))

    def _on_clock(self, m: Clock) -> None:
        self.clock_ns = max(self.clock_ns, ros_io.stamp_to_ns(m.clock))
        self._write("/clock", m, self.clock_ns)

    def _on_odom(self, m: Odometry) -> None:
        self._write("/odom", m, ros_io.stamp_to_ns(m.header.stamp))
        p = m.pose.pose.position
        self.poses.append((self.episodes, p.x, p.y))

    def _on_goal(self, m: PoseStamped) -> None:
        self._write("/goal_pose", m, ros_io.stamp_to_ns(m.header.stamp))
        g = (self.episodes, m.pose.position.x, m.pose.position.y, False)
        if not self.goal_points or self.goal_points[-1][:3] != g[:3]:
            self.goal_points.append(g)

    def _on_weights(self, m: Float32MultiArray) -> None:
        self._write("/shield/weights", m, self.clock_ns)
        self.weights.append((self.clock_ns * 1e-9, list(m.data)))

    def _on_cmd(self, m: Twist) -> None:
        self._write("/cmd_vel", m, self.clock_ns)
        self.cmd.append((self.clock_ns * 1e-9, m.linear.x, m.angular.z))

    def _on_event(self, m: String) -> None:
        self._write("/episode/events", m, self.clock_ns)
        ev = json.loads(m.data)
        self.events.append({k: v for k, v in ev.items() if k != "obstacles"})
        kind = ev.get("event")
        if kind in ("collision", "stuck", "time_limit") and len(ev.get("pose", [])) >= 2:
            self.poses.append((self.episodes, ev["pose"][0], ev["pose"][1]))  # the final pose has no /odom
        if kind == "reset":
            self.episodes += 1
            self.obstacles[self.episodes] = ev.get("obstacles", {})
        elif kind == "goal_reached":
            self.goals += 1
            self._mark_reached(ev)
        elif kind == "collision":
            self.collisions += 1
        elif kind == "stuck":
            self.stuck += 1

    def _mark_reached(self, ev: dict) -> None:
        """The goal that was active before this event is the one reached."""
        pose = ev.get("pose", [math.nan, math.nan])
        best = None
        for i, (e, x, y, _r) in enumerate(self.goal_points):
            if e == self.episodes and math.hypot(x - pose[0], y - pose[1]) < 0.5:
                best = i
        if best is not None:
            e, x, y, _ = self.goal_points[best]
            self.goal_points[best] = (e, x, y, True)

    def _on_diag(self, m: DiagnosticArray) -> None:
        for st in m.status:
            if "shield" in st.name:
                self.shield_diag = {kv.key: kv.value for kv in st.values}
                self.shield_diag_count += 1

    def finish(self) -> str:
        return self.rec.end_episode([e for e in self.events if e.get("event") != "reset"],
                                    goals=self.goals, collisions=self.collisions, steps=self.steps)


def _diag_value(diag: dict, *words: str) -> float:
    for k, v in diag.items():
        if all(w in k for w in words):
            try:
                return float(v)
            except ValueError:
                pass
    return math.nan


def draw(mon: Monitor, path: str, env: str) -> str:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.patches import Circle, Rectangle  # noqa: PLC0415
    from matplotlib.transforms import Affine2D  # noqa: PLC0415

    poses = np.array(mon.poses) if mon.poses else np.zeros((0, 3))
    eps = [int(e) for e in np.unique(poses[:, 0])] if len(poses) else []
    ep = max(eps, key=lambda e: int(np.sum(poses[:, 0] == e))) if eps else 1
    fig, (ax, axw) = plt.subplots(2, 1, figsize=(7, 10), gridspec_kw={"height_ratios": [3, 1.3]})
    obs = mon.obstacles.get(ep, {})
    for x, y, r in obs.get("circles", []):
        ax.add_patch(Circle((x, y), r, color="tab:blue", alpha=0.7))
    for cx, cy, hx, hy, yaw in obs.get("boxes", []):
        rect = Rectangle((-hx, -hy), 2 * hx, 2 * hy, color="tab:blue", alpha=0.7)
        rect.set_transform(Affine2D().rotate(yaw).translate(cx, cy) + ax.transData)
        ax.add_patch(rect)
    tr = poses[poses[:, 0] == ep] if len(poses) else poses
    if len(tr):
        ax.plot(tr[:, 1], tr[:, 2], "-", color="tab:purple", lw=2, label="trajectory")
        ax.plot(tr[0, 1], tr[0, 2], "o", color="k", label="start")
    for e, x, y, reached in mon.goal_points:
        if e == ep:
            ax.plot(x, y, "*", ms=14, color="tab:green" if reached else "tab:gray",
                    label="goal reached" if reached else "goal")
    h, lab = ax.get_legend_handles_labels()
    uniq = dict(zip(lab, h))
    ax.legend(uniq.values(), uniq.keys(), loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlim(-4.6, 4.6)
    ax.set_ylim(-4.6, 4.6)
    ax.set_title(f"{env}, episode {ep}: {mon.goals} goals, {mon.collisions} collisions in {mon.steps} steps")
    if mon.weights:
        t = np.array([w[0] for w in mon.weights])
        W = np.array([w[1] for w in mon.weights])
        names = ["behind-right", "front-right", "front-left", "behind-left"]
        for j in range(2, W.shape[1]):
            axw.plot(t, W[:, j], lw=1.5, label=f"ω_{j - 1} ({names[j - 2] if W.shape[1] == 6 else j - 1})")
        axw.set_ylabel("obstacle weight")
        axw.legend(fontsize=7, ncol=2)
    else:
        axw.text(0.5, 0.5, "no supervisor weights (shield mode without supervisor)", ha="center", transform=axw.transAxes)
    axw.set_xlabel("sim time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _in_process_nodes(args, context):
    from .demo import graph_nodes, node_params  # noqa: PLC0415
    from .nodes.policy_nodes import SupervisorNode, TaskPolicyNode  # noqa: PLC0415
    from .nodes.rosbot_sim_node import RosbotSimNode  # noqa: PLC0415
    from .nodes.shield_node import ShieldNode  # noqa: PLC0415

    classes = {"rosbot_sim_node": RosbotSimNode, "task_policy_node": TaskPolicyNode,
               "supervisor_node": SupervisorNode, "shield_node": ShieldNode}
    return [classes[n](context=context, parameter_overrides=[Parameter(k, value=v) for k, v in node_params(args, n).items()])
            for n in graph_nodes(args)]


class _StopSignals:
    """SIGINT/SIGTERM set a flag the run loop checks, instead of an exception at an arbitrary point
    (inside a recorder write, say): the run then ends the same way as on its step limit."""

    def __init__(self):
        self.received: str | None = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._on_signal)
        return self

    def _on_signal(self, signum, _frame) -> None:
        if self.received:  # a second Ctrl-C while the run is winding down: stop now
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def run_graph(args, start_processes, stop_processes) -> dict:
    with _StopSignals() as stop:
        return _run_graph(args, start_processes, stop_processes, stop)


def _run_graph(args, start_processes, stop_processes, stop: _StopSignals) -> dict:
    os.makedirs(args.out, exist_ok=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    mon = Monitor(os.path.join(args.out, "demo.mcap"), need_weights=args.supervisor, context=ctx)
    procs, nodes = [], []
    if args.in_process:
        nodes = _in_process_nodes(args, ctx)
        ex = MultiThreadedExecutor(num_threads=4, context=ctx)
        for n in nodes:
            ex.add_node(n)
    else:
        procs = start_processes(args, dict(os.environ))
        ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(mon)
    t0 = time.monotonic()
    reason = "steps"
    try:
        while True:
            ex.spin_once(timeout_sec=0.05)
            if stop.received:
                break
            if mon.goals >= args.goals:
                reason = "goals"
                break
            if mon.steps >= args.steps:
                break
            if time.monotonic() - t0 > args.timeout:
                reason = "timeout"
                break
            dead = [p for p in procs if p.poll() is not None]
            if dead:
                err = dead[0].stderr.read().decode(errors="replace")[-3000:] if dead[0].stderr else ""
                reason = f"a node exited with code {dead[0].returncode}: {err.strip()}"
                break
        # the shield's statistics come at 1 Hz on /diagnostics: take one that covers the whole run
        seen, end = mon.shield_diag_count, time.monotonic() + 2.5
        while mon.shield_diag_count == seen and time.monotonic() < end and not reason.startswith("a node") \
                and not stop.received:
            ex.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        stop.received = stop.received or "SIGINT"
    finally:
        stop_processes(procs)
        wall = time.monotonic() - t0
        recording = mon.finish()
        figure = draw(mon, os.path.join(args.out, "demo.png"), args.env)
        for n in nodes:
            if hasattr(n, "close"):
                n.close()
        ex.shutdown()
        ctx.try_shutdown()
    if stop.received:
        reason = "interrupted"
    d = mon.shield_diag
    return {"env": args.env, "mode": args.mode, "in_process": bool(args.in_process), "stopped_by": reason,
            "steps": mon.steps, "episodes": mon.episodes, "goals": mon.goals, "collisions": mon.collisions,
            "stuck": mon.stuck, "goals_to_collisions": mon.goals / max(mon.collisions, 1),
            "shield_solve_ms_median": _diag_value(d, "solve", "median"),
            "shield_solve_ms_p99": _diag_value(d, "solve", "p99"),
            "shield_fallbacks": _diag_value(d, "fallback"), "shield_diagnostics": d,
            "wall_s": wall, "steps_per_wall_s": mon.steps / max(wall, 1e-9),
            "recording": recording, "figure": figure}
