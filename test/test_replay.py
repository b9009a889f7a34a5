"""Replay of MCAP recordings: timing and order on real topics (rclpy executors), filters, the
replay_node, `dynshield replay --info` and `--reshield`."""
from __future__ import annotations

import json
import math
import sys
import threading
import time
import types

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("mcap")

from geometry_msgs.msg import PoseStamped, Twist  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import LaserScan  # noqa: E402
from std_msgs.msg import Float32MultiArray, String  # noqa: E402

from dynshield_ros.cli import replay  # noqa: E402
from dynshield_ros.ros import convert, diagnostics, qos  # noqa: E402
from dynshield_ros.ros.recording import EpisodeRecorder  # noqa: E402
from dynshield_ros.ros.replay import RecordingPlayer  # noqa: E402

DT_NS = 200_000_000


def scan_msg(i: int, n: int = 100) -> LaserScan:
    s = LaserScan()
    s.header.frame_id = "laser"
    s.angle_min, s.angle_increment = -math.pi, 2 * math.pi / n
    s.angle_max = -math.pi + (n - 1) * s.angle_increment
    s.range_min, s.range_max = 0.1, 5.0
    s.ranges = [4.0] * n
    s.ranges[(i * 7) % n] = 0.6 + 0.01 * i  # one near obstacle that moves around
    return s


def make_recording(path, seconds: float = 10.0, with_events: bool = True) -> int:
    """A 5 Hz episode of `seconds` sim seconds; /cmd_vel linear.x is the tick index."""
    rec = EpisodeRecorder()
    rec.begin_episode(path, {"method": "ours", "env": "env1", "seed": 1, "step_start": 0})
    goal = PoseStamped()
    goal.pose.position.x = 2.0
    rec.write("/goal_pose", goal, 0)
    n = round(seconds / 0.2) + 1
    for i in range(n):
        t = i * DT_NS
        rec.write("/scan", scan_msg(i), t)
        task = Twist()
        task.linear.x, task.angular.z = 0.5, 0.2
        rec.write("/task/cmd_vel", task, t)
        rec.write("/shield/weights", Float32MultiArray(data=[1.0, 1.0, 0.2, 0.2, 0.2, 0.2]), t)
        cmd = Twist()
        cmd.linear.x = float(i)
        rec.write("/cmd_vel", cmd, t)
    if with_events:
        rec.write("/episode/events", convert.event_msg("goal_reached", step=3), 3 * DT_NS)
    rec.end_episode([{"event": "time_limit", "step": n - 1}], step_end=n - 1)
    return n


def spin_in_background(executor):
    stop = threading.Event()

    def run():
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.01)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return stop, th


def test_ten_seconds_at_rate_two_replay_in_about_five_seconds_in_order(tmp_path, ros_context):
    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=10.0)
    import rclpy

    sub_node = rclpy.create_node("listener", context=ros_context)
    play_node = rclpy.create_node("player", context=ros_context)
    got_cmd, got_clock, got_scan = [], [], []
    sub_node.create_subscription(Twist, "/cmd_vel", lambda m: got_cmd.append((time.monotonic(), m.linear.x)), 100)
    sub_node.create_subscription(Clock, "/clock", lambda m: got_clock.append(convert.stamp_to_ns(m.clock)), 100)
    sub_node.create_subscription(LaserScan, "/scan", lambda m: got_scan.append(m), qos.SENSOR_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sub_node)
    stop, th = spin_in_background(executor)
    try:
        player = RecordingPlayer(play_node, str(path), rate=2.0)
        # discovery both ways before the first message (volatile topics do not resend)
        assert player.wait_for_subscribers(10.0, ["/cmd_vel", "/scan"])
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(
                sub_node.count_publishers(t) > 0 for t in ("/cmd_vel", "/scan", "/clock")):
            time.sleep(0.01)
        time.sleep(0.2)
        stats = player.play()
        deadline = time.monotonic() + 3.0
        # /cmd_vel is taken first of a batch: wait for the last /clock too
        while (len(got_cmd) < n or not got_clock or got_clock[-1] != (n - 1) * DT_NS) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set()
        th.join()
        executor.shutdown()
    assert 4.0 <= stats.wall_s <= 7.0, stats
    assert [x for _, x in got_cmd] == [float(i) for i in range(n)]  # all, in order
    span = got_cmd[-1][0] - got_cmd[0][0]
    assert 4.0 <= span <= 7.0, span
    assert got_clock == sorted(got_clock) and got_clock[-1] == (n - 1) * DT_NS
    assert len(got_scan) >= 0.5 * n, len(got_scan)  # best effort: may drop under load
    assert stats.per_topic["/cmd_vel"] == n and stats.per_topic["/goal_pose"] == 1


def test_topic_filter_start_offset_and_loop(tmp_path, ros_context):
    import rclpy

    path = tmp_path / "ep.mcap"
    make_recording(path, seconds=2.0)  # 11 ticks, 0 .. 2 s
    node = rclpy.create_node("player", context=ros_context)
    p = RecordingPlayer(node, str(path), rate=20.0, topics=["/cmd_vel"], start_offset_s=1.0)
    assert sorted(p.publishers) == ["/cmd_vel"]
    stats = p.play()
    assert stats.per_topic == {"/cmd_vel": 6} and stats.loops == 1  # t = 1.0 .. 2.0 s
    assert 0.03 <= stats.wall_s <= 1.0  # 1 s of sim time at rate 20

    looping = RecordingPlayer(node, str(path), rate=50.0, topics=["/cmd_vel", "/scan"], loop=True)
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    stats = looping.play(stop)
    assert stats.stopped and stats.loops >= 3

    with pytest.raises(ValueError, match=r"\['/nope'\] are not in .*; it has \['/cmd_vel'"):
        RecordingPlayer(node, str(path), topics=["/nope"])
    with pytest.raises(ValueError, match="rate=0"):
        RecordingPlayer(node, str(path), rate=0.0)


def test_truncated_file_plays_what_is_readable(tmp_path, ros_context):
    import rclpy

    path = tmp_path / "ep.mcap"
    make_recording(path, seconds=10.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    node = rclpy.create_node("player", context=ros_context)
    problems = []
    p = RecordingPlayer(node, str(cut), rate=100.0, on_problem=problems.append)
    assert len(problems) == 1 and "cut off" in problems[0]
    assert 0 < len(p.messages) < 51 * 4
    assert p.play().published == len(p.messages)


def test_replay_node_plays_and_shuts_down(tmp_path, ros_context):
    import os

    import rclpy

    from dynshield_ros.nodes.replay_node import ReplayNode

    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=2.0)
    # the listener lives in its own context (like another process): the node shuts its own down
    listener_ctx = rclpy.Context()
    rclpy.init(context=listener_ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        listener = rclpy.create_node("listener", context=listener_ctx)
        got = []
        listener.create_subscription(Twist, "/cmd_vel", lambda m: got.append(m.linear.x), 100)
        from diagnostic_msgs.msg import DiagnosticArray
        diags = []
        listener.create_subscription(DiagnosticArray, "/diagnostics",
                                     lambda m: diags.extend(st for st in m.status if st.name == "replay"), 10)
        listener_exec = SingleThreadedExecutor(context=listener_ctx)
        listener_exec.add_node(listener)
        stop, th = spin_in_background(listener_exec)
        node = ReplayNode(context=ros_context, parameter_overrides=[
            Parameter("path", value=str(path)), Parameter("rate", value=4.0), Parameter("delay", value=1.0),
            Parameter("topics", value=["/cmd_vel", "/scan"])])
        executor = SingleThreadedExecutor(context=ros_context)
        executor.add_node(node)
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < 20.0:  # until the node shuts the context down at the end
                executor.spin_once(timeout_sec=0.05)
        except ExternalShutdownException:
            pass
        node.close()
        end = time.monotonic() + 2.0
        while (len(got) < n or not (diags and diags[-1].message == "done")) and time.monotonic() < end:
            time.sleep(0.01)
        stop.set()
        th.join()
    finally:
        listener_ctx.try_shutdown()
    assert not ros_context.ok()
    assert node.stats is not None and node.stats.per_topic == {"/cmd_vel": n, "/scan": n}
    assert got == [float(i) for i in range(n)]
    assert diags and diags[-1].level == diagnostics.OK and diags[-1].message == "done"  # the final count
    values = {kv.key: kv.value for kv in diags[-1].values}
    assert values["path"] == str(path) and int(values["messages"]) == int(values["published"]) == 2 * n


def test_replay_node_refuses_a_missing_path(ros_context):
    from dynshield_ros.nodes.replay_node import ReplayNode

    with pytest.raises(ValueError, match="path is empty"):
        ReplayNode(context=ros_context)


def _events_recording(path, goal_reached: dict) -> None:
    """A demo-like recording: its events on /episode/events and again in the episode record."""
    rec = EpisodeRecorder()
    rec.begin_episode(path, {"source": "dynshield demo", "env": "env1"})
    events = [{"event": "reset", "step": 0, "goal": [1.0, 2.0], "sim_time_s": 0.0},
              {"event": "goal_reached", "step": 5, "sim_time_s": 1.0, **goal_reached},
              {"event": "collision", "step": 9, "goal": goal_reached.get("next_goal", goal_reached["goal"]),
               "sim_time_s": 1.8}]
    for ev in events:
        rec.write("/episode/events", String(data=json.dumps(ev)), int(round(ev["sim_time_s"] * 1e9)))
    rec.end_episode([e for e in events if e["event"] != "reset"] + [{"type": "time_limit", "step": 12}],
                    goals=1, collisions=1)


def test_info_lists_each_event_once_with_the_goal_reached_and_the_next(tmp_path, capsys):
    path = tmp_path / "demo.mcap"
    _events_recording(path, {"goal": [1.0, 2.0], "next_goal": [-3.0, 0.5]})
    assert replay.main(["--info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "end event" not in out
    listed = [line for line in out.splitlines() if line.startswith("  t=") or line.startswith("  (episode record)")]
    shown = [json.loads(line[line.index("{"):]) for line in listed]
    assert [e.get("event", e.get("type")) for e in shown] == ["reset", "goal_reached", "collision", "time_limit"]
    assert listed[-1].startswith("  (episode record)")  # once each; time_limit is only in the record
    reached = shown[1]
    assert reached["goal"] == [1.0, 2.0] and reached["next_goal"] == [-3.0, 0.5]
    assert "events:    3 on /episode/events, 1 more in the episode record only" in out


def test_info_reads_a_goal_reached_of_an_older_recording_which_held_the_next_goal(tmp_path, capsys):
    path = tmp_path / "old.mcap"
    _events_recording(path, {"goal": [-3.0, 0.5]})  # before next_goal: `goal` was the new goal
    assert replay.main(["--info", str(path), "--json"]) == 0
    events = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["events"]
    assert events[1]["event"] == "goal_reached"
    assert events[1]["goal"] == [1.0, 2.0] and events[1]["next_goal"] == [-3.0, 0.5]  # the reset's goal was reached


def test_cli_info_prints_topics_counts_run_and_events(tmp_path, capsys):
    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=2.0)
    assert replay.main(["--info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "status:    complete" in out and "duration:  2.000 s" in out
    assert "/cmd_vel" in out and "geometry_msgs/msg/Twist" in out and "best_effort" in out
    assert "method=ours" in out and "env=env1" in out
    assert "goal_reached" in out and "time_limit" in out
    assert replay.main(["--info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["topics"]["/scan"]["count"] == n and info["events"][0]["event"] == "goal_reached"

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-200])
    assert replay.main(["--info", str(cut)]) == 0
    assert "DAMAGED" in capsys.readouterr().out
    assert replay.main(["--info", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot read recording" in capsys.readouterr().err


def test_cli_plays_a_file(tmp_path, ros_context, capsys):
    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=2.0)
    assert replay.main([str(path), "--rate", "20", "--delay", "0", "--topics", "/cmd_vel"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["per_topic"] == {"/cmd_vel": n} and not res["stopped"]


def test_cli_skips_channels_that_are_not_ros_messages(tmp_path, ros_context, capsys):
    from mcap.writer import Writer

    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=1.0)
    mixed = tmp_path / "mixed.mcap"
    with open(path, "rb") as f, open(mixed, "wb") as out:  # the episode plus a JSON channel
        from mcap.reader import make_reader

        w = Writer(out)
        w.start(profile="ros2", library="test")
        ids = {}
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid, channel.metadata)
            w.add_message(ids[channel.topic], msg.log_time, msg.data, msg.publish_time)
        log = w.register_channel("/log", "json", 0)
        w.add_message(log, 0, b'{"note": 1}', 0)
        w.finish()
    assert replay.main([str(mixed), "--rate", "20", "--delay", "0"]) == 0
    out = capsys.readouterr()
    assert "not played (not CDR-encoded ROS messages): /log" in out.err
    res = json.loads(out.out.strip().splitlines()[-1])
    assert "/log" not in res["per_topic"] and res["per_topic"]["/cmd_vel"] == n
    assert replay.main([str(mixed), "--topics", "/log"]) == 2
    assert "are not CDR-encoded ROS messages" in capsys.readouterr().err


def test_longest_gap_finds_a_clock_jump():
    from dynshield_ros.ros.recording import RawMessage

    msgs = [RawMessage("/cmd_vel", "geometry_msgs/msg/Twist", b"", t) for t in (0, DT_NS, 2**62, 2**62 + DT_NS)]
    assert replay.longest_gap(msgs) == (2**62 - DT_NS, DT_NS)
    assert replay.longest_gap(msgs[:1]) == (0, 0)


@pytest.mark.parametrize("flag", ["--rate", "--start-offset", "--delay"])
def test_cli_infinite_times_are_usage_errors(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        replay.main([str(tmp_path / "ep.mcap"), flag, "inf"])
    assert e.value.code == 2 and "'inf': expected a finite number" in capsys.readouterr().err


class _FakeResult:
    def __init__(self, action):
        self.action = action


class _FakeShield:
    """Stands in for core.shield: caps v at 0.3 and, in dynamic mode, scales ω by weight 0."""

    def __init__(self, cfg):
        self.cfg = cfg

    def solve(self, a_rl, obstacles, weights=None, scan_points=None):
        assert obstacles.shape == (self.cfg.lidar.n_sectors, 2)
        w = 1.0 if weights is None else float(weights[0])
        return _FakeResult(np.array([min(a_rl[0], 0.3), a_rl[1] * w]))


def test_reshield_pairs_each_cmd_vel_with_its_inputs(tmp_path, monkeypatch, capsys):
    fake = types.ModuleType("dynshield_ros.core.shield")
    fake.DynamicShield = fake.TunedShield = _FakeShield
    monkeypatch.setitem(sys.modules, "dynshield_ros.core.shield", fake)
    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=2.0)
    res = replay.reshield(str(path), "tuned")
    # recorded /cmd_vel: v = i, ω = 0; shield: v = 0.3, ω = 0.2 (the task action's)
    dv = np.abs(0.3 - np.arange(n))
    assert res["steps"] == n and res["skipped"] == 0
    assert res["mean_abs_dv"] == pytest.approx(dv.mean()) and res["max_abs_dv"] == pytest.approx(dv.max())
    assert res["mean_abs_dw"] == pytest.approx(0.2) and res["frac_differ"] == 1.0
    assert replay.main(["--reshield", str(path), "--mode", "dynamic"]) == 0
    cap = capsys.readouterr()
    assert "holds no run config" in cap.err  # this recording has no config to re-run with: said, not silent
    out = cap.out.strip().splitlines()
    last = json.loads(out[-1])
    assert last["mode"] == "dynamic" and last["steps"] == n and last["default_weight_steps"] == 0
    with pytest.raises(ValueError, match="mode='fast'"):
        replay.reshield(str(path), "fast")


def test_reshield_with_the_real_shield(tmp_path):
    shield = pytest.importorskip("dynshield_ros.core.shield")
    modes = [m for m, cls in (("tuned", "TunedShield"), ("dynamic", "DynamicShield")) if hasattr(shield, cls)]
    if not modes:
        pytest.skip("dynshield_ros.core.shield has no TunedShield/DynamicShield yet")
    path = tmp_path / "ep.mcap"
    n = make_recording(path, seconds=1.0)
    for mode in modes:
        res = replay.reshield(str(path), mode)
        assert res["steps"] == n and res["skipped"] == 0
        # recorded v = tick index; the shield keeps v within [v_min, v_max]
        assert res["max_abs_dv"] >= n - 1 - 0.5 - 1e-6
        assert np.isfinite([res["mean_abs_dv"], res["max_abs_dw"], res["mean_solve_ms"]]).all()
