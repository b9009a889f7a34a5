"""task_policy_node and supervisor_node with rclpy executors."""
import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Twist
from policy_files import make_policy_files
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosutil import Collector, spin_until
from std_msgs.msg import Float32MultiArray, String

from dynshield_ros.core.config import default_config, from_dict
from dynshield_ros.core.pipeline import (
    WeightSmoother,
    observe,
    supervisor_step,
    task_step,
)
from dynshield_ros.core.sac import load_policy
from dynshield_ros.core.world import World
from dynshield_ros.nodes.policy_nodes import SupervisorNode, TaskPolicyNode
from dynshield_ros.ros import convert, diagnostics, qos

CFG = default_config("env1")


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    return make_policy_files(str(tmp_path_factory.mktemp("pol")), CFG)


@pytest.fixture
def graph(ros_context):
    made = []

    def make(cls, **params):
        node = cls(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        made.append(node)
        return node

    probe = Node("probe", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(probe)
    yield make, probe, ex
    ex.shutdown()
    for n in made:
        n.destroy_node()
    probe.destroy_node()


def _world_msgs(seed=0):
    w = World(CFG)
    res = w.reset(seed)
    res = w.step(0.2, 0.1)
    stamp = convert.ns_to_stamp(200_000_000)
    msgs = (convert.make_scan_msg(res.ranges, stamp, "laser", CFG), convert.make_odom_msg(res.pose, res.velocity, stamp),
            convert.make_goal_msg(res.goal, stamp))
    w.close()
    return res, msgs


def _task_rig(graph, policies, **params):
    """A task node, a collector of its /task/cmd_vel and matched /scan, /odom, /goal_pose publishers."""
    make, probe, ex = graph
    node = make(TaskPolicyNode, policy_path=f"{policies}/task.pt", **params)
    ex.add_node(node)
    out = Collector(probe, Twist, "/task/cmd_vel", qos.CMD_QOS)
    scan, odom, goal = _world_msgs()[1]
    pubs = {t: probe.create_publisher(type(m), t, q) for t, m, q in
            (("/scan", scan, qos.SENSOR_QOS), ("/odom", odom, qos.ODOM_QOS), ("/goal_pose", goal, qos.GOAL_QOS))}
    assert spin_until(ex, lambda: all(p.get_subscription_count() > 0 for p in pubs.values()))
    return node, out, pubs, ex


def test_task_node_publishes_once_per_scan_the_core_action(graph, policies):
    _node, out, pubs, ex = _task_rig(graph, policies)
    res, (scan, odom, goal) = _world_msgs()
    pubs["/goal_pose"].publish(goal)
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)
    assert spin_until(ex, lambda: len(out.msgs) == 1)
    for _ in range(20):
        ex.spin_once(timeout_sec=0.01)
    assert len(out.msgs) == 1  # once per tick, not per message
    scan01, _ = observe(res.ranges, CFG)
    want = task_step(load_policy(f"{policies}/task.pt"), scan01, res.velocity, res.pose, res.goal, CFG)[2]
    got = convert.twist_to_vel(out.msgs[0])
    np.testing.assert_allclose(got, want, atol=1e-5)
    # a scan without a new odometry message: no output (per-tick inputs must both be new)
    pubs["/scan"].publish(scan)
    for _ in range(30):
        ex.spin_once(timeout_sec=0.01)
    assert len(out.msgs) == 1


def test_task_node_publishes_nothing_from_stale_odom(graph, policies):
    node, out, pubs, ex = _task_rig(graph, policies, odom_timeout_s=0.05)
    _, (scan, odom, goal) = _world_msgs()
    pubs["/goal_pose"].publish(goal)
    pubs["/odom"].publish(odom)
    spin_until(ex, lambda: False, timeout_s=0.3)  # odom is now 0.3 s old > 0.05 s
    pubs["/scan"].publish(scan)
    spin_until(ex, lambda: False, timeout_s=0.3)
    assert out.msgs == []
    assert node.stats["stale"] == 1 and "odom" in node.last_problem


def test_layout_mismatch_is_refused_naming_the_field(graph, tmp_path):
    make, _probe, _ex = graph
    other = from_dict({"robot": {"v_max_mps": 0.8}}, CFG)
    folder = make_policy_files(str(tmp_path), other)
    with pytest.raises(ValueError, match="v_max_mps"):
        make(TaskPolicyNode, policy_path=f"{folder}/task.pt")
    with pytest.raises(ValueError, match="no such file"):
        make(TaskPolicyNode, policy_path=str(tmp_path / "missing.pt"))


def _supervisor_tick(graph, policies, task_cmd, **params):
    """A supervisor node fed one tick (task command first, then odom and scan); the last item is
    a function that feeds it another tick with a given task command."""
    make, probe, ex = graph
    node = make(SupervisorNode, policy_path=f"{policies}/supervisor.pt", **params)
    ex.add_node(node)
    out = Collector(probe, Float32MultiArray, "/shield/weights", qos.CMD_QOS)
    res, (scan, odom, _goal) = _world_msgs()
    ps = probe.create_publisher(type(scan), "/scan", qos.SENSOR_QOS)
    po = probe.create_publisher(type(odom), "/odom", qos.ODOM_QOS)
    pt = probe.create_publisher(Twist, "/task/cmd_vel", qos.CMD_QOS)
    assert spin_until(ex, lambda: ps.get_subscription_count() and po.get_subscription_count() and pt.get_subscription_count())

    def tick(cmd):
        pt.publish(convert.make_twist(*cmd))  # arrives before the scan: still paired with it
        po.publish(odom)
        ps.publish(scan)

    tick(task_cmd)
    return node, out, res, ex, tick


def test_supervisor_node_weights_match_core(graph, policies):
    node, out, res, ex, _tick = _supervisor_tick(graph, policies, (0.3, -0.2))
    assert spin_until(ex, lambda: len(out.msgs) == 1)
    w = np.array(out.msgs[0].data)
    assert w.shape == (2 + CFG.lidar.n_sectors,)
    scan01, sectors = observe(res.ranges, CFG)
    want = supervisor_step(load_policy(f"{policies}/supervisor.pt"), scan01, np.array([0.3, -0.2]), res.velocity,
                           sectors, CFG)[2]
    np.testing.assert_allclose(w, want, rtol=1e-5)
    s = CFG.shield
    assert np.all((w[:2] >= s.r0_min * 0.999) & (w[:2] <= s.r0_max * 1.001)) and np.all((w[2:] >= 0) & (w[2:] <= s.w_max))


def test_supervisor_node_smooths_its_weights_like_the_core_and_a_reset_starts_over(graph, policies):
    node, out, res, ex, tick = _supervisor_tick(graph, policies, (0.3, -0.2), **{"shield.weight_smoothing": 0.5})
    assert spin_until(ex, lambda: len(out.msgs) == 1)
    tick((-0.3, 0.5))
    assert spin_until(ex, lambda: len(out.msgs) == 2)
    scan01, sectors = observe(res.ranges, CFG)
    pol = load_policy(f"{policies}/supervisor.pt")
    smoother = WeightSmoother(0.5)
    want = [supervisor_step(pol, scan01, np.array(c), res.velocity, sectors, CFG, smoother=smoother)[2]
            for c in ((0.3, -0.2), (-0.3, 0.5))]
    raw = supervisor_step(pol, scan01, np.array([-0.3, 0.5]), res.velocity, sectors, CFG)[2]
    np.testing.assert_allclose(np.array([m.data for m in out.msgs]), want, rtol=1e-5)
    assert not np.allclose(want[1], raw, rtol=1e-3)  # the second tick was smoothed
    # a reset event: the next tick's weights are the policy's own again
    pe = graph[1].create_publisher(String, "/episode/events", qos.EVENTS_QOS)
    assert spin_until(ex, lambda: pe.get_subscription_count() > 0)
    pe.publish(convert.event_msg("reset"))
    assert spin_until(ex, lambda: node.smoother._a is None)
    tick((-0.3, 0.5))
    assert spin_until(ex, lambda: len(out.msgs) == 3)
    np.testing.assert_allclose(out.msgs[2].data, raw, rtol=1e-5)


def test_supervisor_node_smoother_starts_over_after_a_bad_tick_and_after_a_gap(graph, policies):
    fast = {f"{n}_timeout_s": 0.5 for n in ("scan", "odom", "task", "cmd_vel")}
    node, out, res, ex, tick = _supervisor_tick(graph, policies, (0.3, -0.2), **{"shield.weight_smoothing": 0.5}, **fast)
    assert spin_until(ex, lambda: len(out.msgs) == 1)
    scan01, sectors = observe(res.ranges, CFG)
    pol = load_policy(f"{policies}/supervisor.pt")
    raw = supervisor_step(pol, scan01, np.array([-0.3, 0.5]), res.velocity, sectors, CFG)[2]
    tick((float("nan"), 0.0))  # no output: the next tick is not blended with the first
    assert spin_until(ex, lambda: node.stats["bad_input"] == 1)
    tick((-0.3, 0.5))
    assert spin_until(ex, lambda: len(out.msgs) == 2)
    np.testing.assert_allclose(out.msgs[1].data, raw, rtol=1e-5)
    spin_until(ex, lambda: False, timeout_s=1.2)  # longer than every input timeout without output
    tick((0.3, -0.2))
    assert spin_until(ex, lambda: len(out.msgs) == 3)
    first = supervisor_step(pol, scan01, np.array([0.3, -0.2]), res.velocity, sectors, CFG)[2]
    np.testing.assert_allclose(out.msgs[2].data, first, rtol=1e-5)


def test_weight_smoothing_out_of_range_is_refused_by_name(ros_context, policies):
    with pytest.raises(Exception, match="weight_smoothing"):
        SupervisorNode(context=ros_context, parameter_overrides=[
            Parameter("policy_path", value=f"{policies}/supervisor.pt"), Parameter("shield.weight_smoothing", value=1.0)])


def test_nan_task_command_gives_no_weights(graph, policies):
    node, out, _res, ex, _tick = _supervisor_tick(graph, policies, (float("nan"), 0.0))
    spin_until(ex, lambda: node.stats["bad_input"] > 0, timeout_s=2.0)
    assert out.msgs == [] and node.stats["bad_input"] == 1


def test_goal_in_another_frame_is_bad_input_not_driven_to(graph, policies):
    node, out, pubs, ex = _task_rig(graph, policies)
    _, (scan, odom, goal) = _world_msgs()
    goal.header.frame_id = "map"  # e.g. RViz with its fixed frame left at map
    pubs["/goal_pose"].publish(goal)
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)
    assert spin_until(ex, lambda: node.stats["bad_input"] == 1, timeout_s=2.0)
    assert out.msgs == [] and "goal frame_id 'map': expected 'odom'" in node.last_problem
    goal.header.frame_id = "/odom"  # the same frame as odom, with a leading slash
    scan.header.stamp = odom.header.stamp = convert.ns_to_stamp(400_000_000)  # the next tick
    pubs["/goal_pose"].publish(goal)
    # the new goal is taken before the tick's scan
    assert spin_until(ex, lambda: node.sync.slots["goal"].value.header.frame_id == "/odom")
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)
    assert spin_until(ex, lambda: len(out.msgs) == 1, timeout_s=2.0), (node.stats, node.last_problem)


def test_stamps_round_trip_and_clamp_to_the_int32_seconds_of_a_time_message():
    t = convert.ns_to_stamp(1_700_000_000_123_456_789)
    assert (t.sec, t.nanosec) == (1_700_000_000, 123_456_789) and convert.stamp_to_ns(t) == 1_700_000_000_123_456_789
    bad_clock = convert.stamp_to_ns(Time(sec=2**31 - 1, nanosec=2**32 - 1))  # nanosec beyond a second
    t = convert.ns_to_stamp(bad_clock)
    assert (t.sec, t.nanosec) == (2**31 - 1, 999_999_999)
    assert convert.ns_to_stamp(-(10**30)).sec == -(2**31)


@pytest.mark.parametrize("tick_at_dt, expected", [(True, 5), (False, 10)])
def test_task_node_ticks_at_dt_whatever_the_lidar_rate(graph, policies, tick_at_dt, expected):
    """A 10 Hz lidar (scans 0.1 s apart): the loop keeps the trained 5 Hz; the same stamp again
    (the lockstep simulator repeating an unanswered observation) is answered."""
    node, out, pubs, ex = _task_rig(graph, policies, tick_at_dt=tick_at_dt)
    _, (scan, odom, goal) = _world_msgs()
    pubs["/goal_pose"].publish(goal)
    for k in range(10):
        scan.header.stamp = odom.header.stamp = convert.ns_to_stamp(k * 100_000_000)
        pubs["/odom"].publish(odom)
        pubs["/scan"].publish(scan)
        assert spin_until(ex, lambda: node.stats["published"] + node.stats["scans_skipped"] == k + 1, timeout_s=3.0), (k, node.stats)
        assert spin_until(ex, lambda: len(out.msgs) == node.stats["published"], timeout_s=3.0)  # depth 1: one at a time
    assert len(out.msgs) == expected and node.stats["scans_skipped"] == 10 - expected
    scan.header.stamp = odom.header.stamp = convert.ns_to_stamp((8 if tick_at_dt else 9) * 100_000_000)
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)  # the stamp of the last scan answered, again
    assert spin_until(ex, lambda: len(out.msgs) == expected + 1, timeout_s=3.0)


def test_task_node_stops_at_the_goal_when_asked(graph, policies):
    node, out, pubs, ex = _task_rig(graph, policies, stop_at_goal=True)
    res, (scan, odom, goal) = _world_msgs()
    near = convert.make_goal_msg(res.pose[:2] + np.array([0.2, 0.1]), goal.header.stamp)  # 0.22 m < 0.3 m
    pubs["/goal_pose"].publish(near)
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)
    assert spin_until(ex, lambda: len(out.msgs) == 1)
    assert convert.twist_to_vel(out.msgs[0]).tolist() == [0.0, 0.0] and node.stats["at_goal"] == 1
    assert "at the goal" in node.status_note()
    pubs["/goal_pose"].publish(goal)  # a goal farther away: the policy drives again
    assert spin_until(ex, lambda: node.sync.slots["goal"].value.pose.position.x == goal.pose.position.x)
    scan.header.stamp = odom.header.stamp = convert.ns_to_stamp(400_000_000)
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)
    assert spin_until(ex, lambda: len(out.msgs) == 2)
    assert np.any(convert.twist_to_vel(out.msgs[1]) != 0) and node.status_note() == ""


def test_a_cmd_vel_that_never_answers_is_reported_and_a_too_short_timeout_refused(graph, policies):
    node, out, pubs, ex = _task_rig(graph, policies, prev_action_source="cmd_vel")  # nobody publishes /cmd_vel
    _, (scan, odom, goal) = _world_msgs()
    pubs["/goal_pose"].publish(goal)
    for k in (1, 2):
        scan.header.stamp = odom.header.stamp = convert.ns_to_stamp(k * 200_000_000)
        pubs["/odom"].publish(odom)
        pubs["/scan"].publish(scan)
        assert spin_until(ex, lambda: node.stats["published"] == k, timeout_s=3.0)
        # the first tick of a loop has no answer to wait for; the second should have had one
        assert ("a_prev read as zero" in node.last_problem) == (k == 2)
    assert node.stats["prev_action_zero"] == 2
    with pytest.raises(ValueError, match="cmd_vel_timeout_s=0.4: expected > 2·robot.dt_s = 0.4"):
        graph[0](TaskPolicyNode, policy_path=f"{policies}/task.pt", prev_action_source="cmd_vel", cmd_vel_timeout_s=0.4)


def test_diagnostics_keep_coming_while_sim_time_stands_still(graph, policies):
    from diagnostic_msgs.msg import DiagnosticArray

    make, probe, ex = graph
    node = make(TaskPolicyNode, policy_path=f"{policies}/task.pt", use_sim_time=True)  # no /clock at all
    ex.add_node(node)
    diags = Collector(probe, DiagnosticArray, "/diagnostics", 10)
    assert spin_until(ex, lambda: any(s.name == node.get_name() for m in diags.msgs for s in m.status), timeout_s=5.0)
    status = next(s for m in diags.msgs for s in m.status if s.name == node.get_name())
    assert status.level == diagnostics.WARN and "stale or missing input" in status.message


def test_a_scan_in_another_frame_than_frames_scan_is_bad_input(graph, policies):
    node, out, pubs, ex = _task_rig(graph, policies, **{"frames.scan": "laser"})
    _, (scan, odom, goal) = _world_msgs()
    scan.header.frame_id = "camera_depth_frame"
    pubs["/goal_pose"].publish(goal)
    pubs["/odom"].publish(odom)
    pubs["/scan"].publish(scan)
    assert spin_until(ex, lambda: node.stats["bad_input"] == 1, timeout_s=3.0)
    assert out.msgs == [] and "scan frame_id 'camera_depth_frame': expected 'laser'" in node.last_problem
