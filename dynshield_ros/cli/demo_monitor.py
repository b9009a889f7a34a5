"""The demo's observer: records every topic of the loop, counts events, stops the run, draws it."""
from __future__ import annotations

import bisect
import math
import os
import signal
import time
from collections.abc import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32MultiArray, String

from ..ros import convert, qos
from ..ros.recording import EpisodeRecorder
from ..ros.run import DrainingExecutor
from .demo_figure import ENDS, RunTrace, draw, event_ns

GRAPH_SETTLE_S = 1.0


def _deep(qos: QoSProfile) -> QoSProfile:
    """A QoS compatible with the publisher's (its reliability and durability) with a deep queue: a
    recorder that falls behind for a moment must not lose messages (the loop does not wait for it)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=qos.reliability,
                      durability=qos.durability)


class PublishTimes:
    """Sim time of the loop's messages that carry no sim-time stamp (/task/cmd_vel and
    /shield/weights are Twist and Float32MultiArray; a watchdog's /cmd_vel is stamped with the
    shield's clock, a tick's with the scan it answers): the sim time of the newest /clock *published* before
    each was published, by the DDS source timestamps (one host, one wall clock). The time at which
    the monitor happens to take a message is no good: its executor takes ready subscriptions in its
    own order, not the order they were sent in, so an answer to tick k was often taken after the
    /clock of tick k+1 and recorded a tick late (`replay --reshield` then paired it with the next
    scan).

    A message published after the newest /clock seen so far waits: a /clock sent before it may
    still be queued. It is released, with its time, by the next /clock, or by `flush`."""

    def __init__(self) -> None:
        self._src: list[int] = []   # source timestamps of the /clock messages, in order [ns]
        self._sim: list[int] = []   # their sim times [ns]
        self._pending: list[tuple[int, Callable[[int], None]]] = []

    def sim_at(self, src_ns: int) -> int:
        """Sim time of the newest /clock published at or before `src_ns` (0 before the first)."""
        i = bisect.bisect_right(self._src, src_ns) - 1
        return self._sim[i] if i >= 0 else 0

    def clock(self, src_ns: int, sim_ns: int) -> None:
        """A /clock message, published at wall time `src_ns`, of sim time `sim_ns`."""
        if self._src and src_ns < self._src[-1]:  # out of order: one publisher, reliable; never expected
            src_ns = self._src[-1]
        self._src.append(src_ns)
        self._sim.append(sim_ns)
        waiting, self._pending = self._pending, []
        for src, deliver in waiting:
            self.put(src, deliver)

    def put(self, src_ns: int, deliver: Callable[[int], None]) -> None:
        """Call `deliver(sim_ns)` for a message published at `src_ns`, once its sim time is known."""
        if self._src and src_ns < self._src[-1]:
            deliver(self.sim_at(src_ns))
        else:
            self._pending.append((src_ns, deliver))

    def flush(self) -> None:
        """Deliver every waiting message at the newest sim time (no /clock will follow)."""
        waiting, self._pending = self._pending, []
        for src, deliver in waiting:
            deliver(self.sim_at(src))


def _source_ns(info) -> int:
    """The DDS source timestamp of a message [ns], from rclpy's message info."""
    return int(info["source_timestamp"])


class Monitor(Node):
    """Records and counts. The run's tally is by sim time: events up to `cutoff_ns` (the stopping
    tick), wherever the observer happens to be when it decides to stop, so that a lockstep run
    reports the same numbers every time."""

    def __init__(self, recording_path: str, dt_s: float, metadata: dict, need_weights: bool = True, **kwargs):
        super().__init__("demo_monitor", **kwargs)
        self.rec = EpisodeRecorder()
        self.rec.begin_episode(recording_path, metadata)
        self.clock_ns = 0
        self.publish_times = PublishTimes()
        self.dt_ns = int(round(dt_s * 1e9))
        self.cutoff_ns: int | None = None
        self.trace = RunTrace(self.dt_ns)  # what the figure is drawn from
        self.shield_diag: dict[str, str] = {}
        self.shield_diag_count = 0
        self.events: list[dict] = []
        self.alive = True
        self.need_weights = need_weights
        sub = self.create_subscription
        sub(Clock, "/clock", self._on_clock, _deep(qos.CMD_QOS))
        sub(Odometry, "/odom", self._on_odom, _deep(qos.ODOM_QOS))
        sub(PoseStamped, "/goal_pose", self._on_goal, _deep(qos.GOAL_QOS))
        sub(Twist, "/task/cmd_vel", self._on_task, _deep(qos.CMD_QOS))
        sub(Float32MultiArray, "/shield/weights", self._on_weights, _deep(qos.CMD_QOS))
        sub(TwistStamped, "/cmd_vel", self._on_cmd, _deep(qos.CMD_QOS))
        sub(String, "/episode/events", self._on_event, _deep(qos.EVENTS_QOS))
        sub(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        # The simulator starts once /scan has all its subscribers, this monitor included: subscribe
        # /scan only when every other topic has its publisher, so the recording misses nothing.
        self._needed = ["/odom", "/goal_pose", "/task/cmd_vel", "/cmd_vel", "/episode/events"] + \
            (["/shield/weights"] if need_weights else [])
        self._graph: tuple | None = None  # (publisher and subscriber counts of the loop's topics, since)
        self._scan_timer = self.create_timer(0.05, self._subscribe_scan_when_ready)

    def _subscribe_scan_when_ready(self) -> None:
        """Once every output of the loop has its publisher, and the loop's endpoints have stayed the
        same for GRAPH_SETTLE_S (discovery has caught up: a node's first message is not sent before
        its subscribers are matched, which would stall or change the run's first tick)."""
        if not all(self.count_publishers(t) > 0 for t in self._needed):
            self._graph = None
            return
        counts = tuple((self.count_publishers(t), self.count_subscribers(t)) for t in ["/scan", *self._needed])
        now = time.monotonic()
        if self._graph is None or self._graph[0] != counts:
            self._graph = (counts, now)
            return
        if now - self._graph[1] < GRAPH_SETTLE_S:
            return
        self._scan_timer.cancel()
        self.create_subscription(LaserScan, "/scan", lambda m: self._write("/scan", m, convert.stamp_to_ns(m.header.stamp)),
                                 _deep(qos.SENSOR_QOS))

    @property
    def end_ns(self) -> int:
        """Sim time the run is counted to: the cutoff, or what has been seen so far."""
        return self.clock_ns if self.cutoff_ns is None else self.cutoff_ns

    @property
    def steps(self) -> int:
        return self.end_ns // self.dt_ns

    @property
    def goal_times(self) -> list[int]:
        """Sim time [ns] of each goal event seen."""
        return [event_ns(e) for e in self.events if e.get("event") == "goal_reached"]

    def answered(self, t_ns: int) -> bool:
        """Whether the loop's outputs for the tick at sim time `t_ns` (task command, weights where a
        supervisor runs, shielded command) have all been taken."""
        traces = [self.trace.task, self.trace.applied] + ([self.trace.weights] if self.need_weights else [])
        return all(any(e[0] == t_ns for e in tr) for tr in traces)

    def tally(self) -> dict[str, int]:
        """Episodes started, goals, collisions and stuck events up to the cutoff."""
        end = self.end_ns
        counts = {"reset": 0, "goal_reached": 0, "collision": 0, "stuck": 0}
        for ev in self.events:
            if ev.get("event") in counts and event_ns(ev) <= end:
                counts[ev["event"]] += 1
        return {"episodes": counts["reset"], "goals": counts["goal_reached"], "collisions": counts["collision"],
                "stuck": counts["stuck"]}

    def _write(self, topic, msg, t_ns) -> None:
        if self.rec.recording and (self.cutoff_ns is None or t_ns <= self.cutoff_ns):
            self.rec.write(topic, msg, max(int(t_ns), 0))

    def _on_clock(self, m: Clock, info) -> None:
        self.clock_ns = max(self.clock_ns, convert.stamp_to_ns(m.clock))
        self._write("/clock", m, self.clock_ns)
        self.publish_times.clock(_source_ns(info), self.clock_ns)

    def _on_odom(self, m: Odometry) -> None:
        t = convert.stamp_to_ns(m.header.stamp)
        self._write("/odom", m, t)
        p = m.pose.pose.position
        self.trace.poses.append((t, p.x, p.y))

    def _on_goal(self, m: PoseStamped) -> None:
        t = convert.stamp_to_ns(m.header.stamp)
        self._write("/goal_pose", m, t)
        g = (m.pose.position.x, m.pose.position.y)
        if not self.trace.goals or self.trace.goals[-1][1:] != g:  # published every tick; kept when it changes
            self.trace.goals.append((t, *g))

    def _on_task(self, m: Twist, info) -> None:
        self._unstamped("/task/cmd_vel", m, info, self.trace.task, (m.linear.x, m.angular.z))

    def _on_weights(self, m: Float32MultiArray, info) -> None:
        self._unstamped("/shield/weights", m, info, self.trace.weights, (list(m.data),))

    def _on_cmd(self, m: TwistStamped, info) -> None:
        """A shielded command: at the sim time of the scan it answers (its stamp), so that a late
        second answer to a repeated first observation is the first tick's; one stamped otherwise
        (a watchdog's, by the node's clock) at the sim time it was published in."""
        values = (m.twist.linear.x, m.twist.angular.z)
        t = convert.stamp_to_ns(m.header.stamp)
        if t <= self.clock_ns + self.dt_ns:
            self._record("/cmd_vel", m, self.trace.applied, values, t)
        else:
            self._unstamped("/cmd_vel", m, info, self.trace.applied, values)

    def _record(self, topic: str, m, trace: list, values: tuple, t_ns: int) -> None:
        """Record a loop message at sim time `t_ns` and append (t_ns, *values) to `trace`."""
        self._write(topic, m, t_ns)
        trace.append((t_ns, *values))

    def _unstamped(self, topic: str, m, info, trace: list, values: tuple) -> None:
        """Record a stampless message once its sim time is known (see PublishTimes)."""
        self.publish_times.put(_source_ns(info), lambda t_ns: self._record(topic, m, trace, values, t_ns))

    def _on_event(self, m: String) -> None:
        ev = convert.parse_event(m)
        if ev is None:  # not an episode event: ignored, the demo goes on
            return
        t = event_ns(ev)
        self._write("/episode/events", m, t)
        self.events.append({k: v for k, v in ev.items() if k != "obstacles"})
        self.trace.events = self.events
        kind, pose = ev.get("event"), ev.get("pose")
        if kind in ENDS and isinstance(pose, list) and len(pose) >= 2:
            self.trace.end_poses.append((t, float(pose[0]), float(pose[1])))  # the final pose has no /odom
        if kind == "reset":
            self.trace.obstacles.append((t, ev.get("obstacles") or {}))

    def _on_diag(self, m: DiagnosticArray) -> None:
        for st in m.status:
            if "shield" in st.name:
                self.shield_diag = {kv.key: kv.value for kv in st.values}
                self.shield_diag_count += 1

    def finish(self) -> str:
        self.publish_times.flush()
        t, end = self.tally(), self.end_ns
        return self.rec.end_episode([e for e in self.events if e.get("event") != "reset" and event_ns(e) <= end],
                                    goals=t["goals"], collisions=t["collisions"], steps=self.steps)


def stop_point(goal_times: list[int], clock_ns: int, goals: int, steps: int, dt_ns: int) -> tuple[int, str] | None:
    """Where a run with these limits stops, by sim time, from what has been seen so far: at the
    `goals`-th goal or after `steps` steps, whichever comes first in sim time; None before either."""
    step_ns = steps * dt_ns
    if len(goal_times) >= goals:
        goal_ns = sorted(goal_times)[goals - 1]
        if goal_ns <= step_ns:
            return goal_ns, "goals"
    if clock_ns >= step_ns:
        return step_ns, "steps"
    return None


def _diag_value(diag: dict, *words: str) -> float:
    for k, v in diag.items():
        if all(w in k for w in words):
            try:
                return float(v)
            except ValueError:
                pass
    return math.nan


def _in_process_nodes(node_params: dict[str, dict], context):
    from ..nodes.policy_nodes import SupervisorNode, TaskPolicyNode  # noqa: PLC0415
    from ..nodes.rosbot_sim_node import RosbotSimNode  # noqa: PLC0415
    from ..nodes.shield_node import ShieldNode  # noqa: PLC0415

    classes = {"rosbot_sim_node": RosbotSimNode, "task_policy_node": TaskPolicyNode,
               "supervisor_node": SupervisorNode, "shield_node": ShieldNode}
    nodes = [classes[n](context=context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
             for n, params in node_params.items()]
    for node in nodes:  # as each node's main() does
        node.warn_undeclared_overrides()
    return nodes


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
        # a second Ctrl-C changes nothing: the winding down is bounded (children get SIGKILL after 5 s)
        self.received = self.received or signal.Signals(signum).name

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def run_graph(args, meta: dict, node_params: dict[str, dict], start_processes, stop_processes) -> dict:
    """Run the demo's graph (`node_params`: each node's parameters, in start order; `meta`: the run's
    metadata with its resolved config) until a limit or a signal, recording and drawing it."""
    with _StopSignals() as stop:
        return _run_graph(args, meta, node_params, start_processes, stop_processes, stop)


def _run_graph(args, meta: dict, node_params: dict[str, dict], start_processes, stop_processes,
               stop: _StopSignals) -> dict:
    os.makedirs(args.out, exist_ok=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    dt_s = meta["config"]["robot"]["dt_s"]
    mon = Monitor(os.path.join(args.out, "demo.mcap"), dt_s, meta, need_weights=args.supervisor, context=ctx)
    procs, nodes = [], []
    if args.in_process:
        nodes = _in_process_nodes(node_params, ctx)
        ex = DrainingExecutor(num_threads=4, context=ctx)
        for n in nodes:
            ex.add_node(n)
    else:
        procs = start_processes(args, dict(os.environ))
        ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(mon)
    t0 = time.monotonic()
    reason = ""
    limits = (args.goals, args.steps, mon.dt_ns)
    try:
        while True:
            ex.spin_once(timeout_sec=0.05)
            if stop.received:
                reason = "interrupted"
                break
            point = stop_point(mon.goal_times, mon.clock_ns, *limits)
            if point:
                mon.cutoff_ns, reason = point
                break
            if time.monotonic() - t0 > args.timeout:
                reason = "timeout"
                break
            dead = [p for p in procs if p.poll() is not None]
            if dead:
                err = dead[0].stderr.read().decode(errors="replace")[-3000:] if dead[0].stderr else ""
                reason = f"a node exited with code {dead[0].returncode}: {err.strip()}"
                break
        # the shield's statistics come at 1 Hz on /diagnostics: take one that covers the whole run.
        # Meanwhile the rest of the stopping tick's messages arrive (topics race: a goal event may
        # come after the clock that passed the step limit, the stopping tick's /cmd_vel after the
        # next tick's /clock), and the stop is decided again on them.
        seen, end = mon.shield_diag_count, time.monotonic() + 2.5

        def stopping_tick_open() -> bool:
            return mon.cutoff_ns is not None and (mon.clock_ns <= mon.cutoff_ns or not mon.answered(mon.cutoff_ns))

        while (mon.shield_diag_count == seen or stopping_tick_open()) \
                and time.monotonic() < end and not reason.startswith("a node") and not stop.received:
            ex.spin_once(timeout_sec=0.05)
        if mon.cutoff_ns is not None:
            mon.cutoff_ns, reason = stop_point(mon.goal_times, mon.clock_ns, *limits)
    except (KeyboardInterrupt, ExternalShutdownException):
        reason = reason or "interrupted"
    finally:
        stop_processes(procs)
        ex.shutdown()  # no callback runs after this (--in-process: the nodes' executor threads)
        wall = time.monotonic() - t0
        if mon.cutoff_ns is None:  # interrupted, timed out or a node died: up to what was seen
            mon.cutoff_ns = mon.clock_ns
        recording = mon.finish()
        mon.trace.cutoff_ns = mon.cutoff_ns
        figure = draw(mon.trace, os.path.join(args.out, "demo.png"), args.env, args.mode, mon.tally(), mon.steps)
        for n in nodes:
            if hasattr(n, "close"):
                n.close()
            n.destroy_node()
        mon.destroy_node()
        ctx.try_shutdown()
    t = mon.tally()
    d = mon.shield_diag
    return {"env": args.env, "mode": args.mode, "seed": args.seed, "policy": args.policy,
            "weight_smoothing": args.weight_smoothing, "code_version": meta["code_version"],
            "in_process": bool(args.in_process), "stopped_by": reason,
            "steps": mon.steps, **t, "goals_to_collisions": t["goals"] / max(t["collisions"], 1),
            "shield_solve_ms_median": _diag_value(d, "solve", "median"),
            "shield_solve_ms_p99": _diag_value(d, "solve", "p99"),
            "shield_fallbacks": _diag_value(d, "fallback"), "shield_diagnostics": d,
            "wall_s": wall, "steps_per_wall_s": mon.steps / max(wall, 1e-9),
            "recording": recording, "figure": figure, "config": meta["config"]}
