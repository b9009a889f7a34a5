"""The real-robot profile config/rosbot_xl.yaml: every parameter in it is one the nodes declare
(a typo would be ignored silently by ROS), its values are valid, and the shipped policies fit it."""
import math
import os

import pytest
from rclpy.parameter import Parameter

from dynshield_ros.cli import preflight
from dynshield_ros.nodes.policy_nodes import SupervisorNode, TaskPolicyNode
from dynshield_ros.nodes.shield_node import ShieldNode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROFILE = os.path.join(ROOT, "config", "rosbot_xl.yaml")
POLICY = os.path.join(ROOT, "policies", "env1", "ours")
NODES = {"task_policy": (TaskPolicyNode, "task"), "supervisor": (SupervisorNode, "supervisor"),
         "shield": (ShieldNode, None)}


def _make(ros_context, name):
    cls, agent = NODES[name]
    params = preflight.load_profile(PROFILE, name)
    if agent:
        params["policy_path"] = os.path.join(POLICY, f"{agent}.pt")
    node = cls(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    return node, params


def test_every_profile_parameter_is_declared_and_applied(ros_context):
    declared_anywhere = set()
    for name in NODES:
        node, params = _make(ros_context, name)
        try:
            names = set(node._parameters)
            declared_anywhere |= names
            topics = {t for t, _ in node.get_topic_names_and_types()} | \
                {s.topic_name for s in node.subscriptions} | {p.topic_name for p in node.publishers}
            for key, value in params.items():
                if not node.has_parameter(key):
                    continue
                head, _, rest = key.partition(".")
                if head in ("robot", "lidar", "world", "shield") and rest:  # applied to the node's config
                    assert getattr(getattr(node.cfg, head), rest) == value, f"{name}: {key}"
                elif head == "topics":  # the node really uses the topic
                    assert value in topics, f"{name}: {key}={value} not among {sorted(topics)}"
            section = preflight.load_profile(PROFILE, name).keys() - preflight.load_profile(PROFILE).keys()
            assert section <= names, f"{name}: undeclared {sorted(section - names)}"
        finally:
            node.destroy_node()
    shared = preflight.load_profile(PROFILE).keys()
    assert shared <= declared_anywhere, f"no node declares {sorted(shared - declared_anywhere)}"


@pytest.mark.parametrize("name", ["task_policy", "supervisor"])
def test_the_policy_nodes_take_the_profile_as_a_real_robot_needs(ros_context, name):
    node, _ = _make(ros_context, name)
    try:
        assert node.stamped and node.prev_source == "cmd_vel"
        assert node.mount.yaw_rad == pytest.approx(3.14159) and node.mount.xy_m == (0.0, 0.0)
        assert node.get_parameter("use_sim_time").value is False
    finally:
        node.destroy_node()


def test_shipped_policies_match_the_profile():
    cfg = preflight.profile_config(preflight.load_profile(PROFILE))
    results = preflight.check_policies(POLICY, cfg)
    assert [ok for _, ok, _ in results] == [True, True], results
    # and a profile whose limits differ from training is refused, naming the field
    params = dict(preflight.load_profile(PROFILE), **{"robot.v_max_mps": 0.8})
    bad = preflight.check_policies(POLICY, preflight.profile_config(params))
    assert not any(ok for _, ok, _ in bad) and all("v_max" in text for _, _, text in bad), bad


def test_a_policy_folder_without_a_supervisor_is_checked_as_bringup_runs_it(monkeypatch):
    """mpc_tuned has no supervisor.pt: preflight passes its supervisor check, saying that bringup
    runs the tuned shield, and checks the tuned shield's solver, whatever the profile's mode."""
    tuned = os.path.join(os.path.dirname(POLICY), "mpc_tuned")
    cfg = preflight.profile_config(preflight.load_profile(PROFILE))
    (_, ok_task, _), (name, ok, text) = preflight.check_policies(tuned, cfg)
    assert ok_task and ok and name == "policy supervisor" and "mode:=tuned" in text
    modes = []
    monkeypatch.setattr(preflight, "check_solver", lambda params, cfg: modes.append(params.get("mode")) or [])
    assert preflight.main(["--profile", PROFILE, "--policy", tuned, "--no-topics"]) == 0
    assert preflight.main(["--profile", PROFILE, "--policy", POLICY, "--no-topics"]) == 0
    assert modes == ["tuned", preflight.load_profile(PROFILE, "shield").get("mode")]


def test_preflight_checks_the_node_sections_of_a_profile(tmp_path, capsys):
    bad = tmp_path / "profile.yaml"
    bad.write_text(open(PROFILE, encoding="utf-8").read().replace("weight_smoothing: 0.0", "weight_smoothing: 1.5"))
    assert preflight.main(["--profile", str(bad), "--policy", POLICY, "--no-topics"]) == 1
    out = capsys.readouterr().out
    assert "section supervisor" in out and "shield.weight_smoothing=1.5: expected in [0, 0.99]" in out
    rc = preflight.main(["--profile", PROFILE, "--policy", POLICY, "--no-topics"])
    out = capsys.readouterr().out
    # passes where a C compiler is found (the compiled solvers), fails on the solver check alone otherwise
    compiled = "[PASS] shield solver: dynamic: compiled-c, tuned: compiled-c" in out
    assert rc == (0 if compiled else 1) and out.count("[FAIL]") == (0 if compiled else 1)


def test_preflight_fails_without_the_compiled_solver(monkeypatch):
    """No C compiler: the shield would solve ≈ 200× slower than with it; preflight says so."""
    from dynshield_ros.core.shield import solver

    monkeypatch.setattr(solver, "compile_library", lambda *a, **k: None)
    params = preflight.load_profile(PROFILE, "shield")
    (name, ok, text), = preflight.check_solver(params, preflight.profile_config(params))
    assert not ok and "build-essential" in text and "compiled-c" not in text


def test_the_profile_loop_starts_without_a_cmd_vel_and_then_uses_it(ros_context):
    """prev_action_source=cmd_vel: the first tick cannot wait for the loop's own output. With no
    /cmd_vel within cmd_vel_timeout_s, a_prev is zero; once one comes, it is a_prev."""
    import numpy as np
    from geometry_msgs.msg import PoseStamped, TwistStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rosutil import Collector, spin_until
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Float32MultiArray

    from dynshield_ros.core.pipeline import task_step
    from dynshield_ros.core.sac import load_policy
    from dynshield_ros.core.world import World
    from dynshield_ros.ros import convert, qos

    task, params = _make(ros_context, "task_policy")
    sup, _ = _make(ros_context, "supervisor")
    probe = Node("probe", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (task, sup, probe):
        ex.add_node(n)
    try:
        out = Collector(probe, convert.twist_type(False), "/task/cmd_vel", qos.CMD_QOS)
        weights = Collector(probe, Float32MultiArray, "/shield/weights", qos.CMD_QOS)
        pubs = {"scan": probe.create_publisher(LaserScan, params["topics.scan"], qos.SENSOR_QOS),
                "odom": probe.create_publisher(Odometry, params["topics.odom"], qos.ODOM_QOS),
                "goal": probe.create_publisher(PoseStamped, params["topics.goal"], qos.GOAL_QOS),
                "cmd": probe.create_publisher(TwistStamped, params["topics.cmd_vel"], qos.CMD_QOS)}
        assert spin_until(ex, lambda: all(p.get_subscription_count() > 0 for p in pubs.values()))
        w = World(task.cfg)
        res = w.reset(0)
        w.close()
        goal = res.goal
        pubs["goal"].publish(convert.make_goal_msg(goal, convert.ns_to_stamp(0)))
        policy = load_policy(params["policy_path"])

        def tick(k):
            stamp = convert.ns_to_stamp(k * 200_000_000)
            scan = convert.make_scan_msg(res.ranges, stamp, "laser", task.cfg)
            pubs["odom"].publish(convert.make_odom_msg(res.pose, res.velocity, stamp))
            pubs["scan"].publish(scan)
            scan01, _ = convert.scan_msg_to_arrays(scan, task.cfg, task.mount)
            return scan01

        scan01 = tick(1)
        assert spin_until(ex, lambda: len(out.msgs) == 1 and len(weights.msgs) == 0, timeout_s=5.0), task.stats
        assert task.stats["prev_action_zero"] == 1
        want = task_step(policy, scan01, np.zeros(2), res.pose, goal, task.cfg)[2]
        np.testing.assert_allclose(convert.twist_to_vel(out.msgs[0]), want, atol=1e-5)
        assert spin_until(ex, lambda: len(weights.msgs) == 1, timeout_s=5.0), sup.stats  # no /cmd_vel either

        cmd = TwistStamped()
        cmd.twist.linear.x, cmd.twist.angular.z = 0.3, 0.2
        pubs["cmd"].publish(cmd)  # the shield's answer to the first tick
        assert spin_until(ex, lambda: task.sync.slots["cmd"].value is not None)
        scan01 = tick(2)
        assert spin_until(ex, lambda: len(out.msgs) == 2, timeout_s=5.0), task.stats
        want = task_step(policy, scan01, np.array([0.3, 0.2]), res.pose, goal, task.cfg)[2]
        np.testing.assert_allclose(convert.twist_to_vel(out.msgs[1]), want, atol=1e-5)
        assert task.stats["prev_action_zero"] == 1 and task.last_problem == ""  # answered: nothing to report
    finally:
        ex.shutdown()
        for n in (task, sup, probe):
            n.destroy_node()


@pytest.mark.parametrize("lidar_hz, tick_at_dt, loop_hz, note", [
    (10.0, True, 5.0, ""), (5.0, True, 5.0, ""), (20.0, True, 5.0, ""), (7.0, True, 3.5, "does not divide"),
    (None, True, 0.0, "do not advance"), (10.0, False, 10.0, "trained at dt = 0.2 s")])
def test_preflight_reports_the_loop_rate_the_task_node_will_tick_at(lidar_hz, tick_at_dt, loop_hz, note):
    stamps = [0] * 12 if lidar_hz is None else [int(round(k * 1e9 / lidar_hz)) for k in range(12)]
    rate, why = preflight.loop_rate(stamps, 0.2, tick_at_dt)
    assert rate == pytest.approx(loop_hz, rel=1e-6) and (note in why if note else why == "")


def test_the_profile_drives_the_simulated_robot_in_realtime(ros_context):
    """The three nodes with the real-robot profile (TwistStamped, a_prev from /cmd_vel, the
    profile's topics and timeouts, stop_at_goal), wall clock, no lockstep: the simulator stands
    in for the robot's drivers. The loop must start on its own and keep the robot moving."""
    import numpy as np
    from geometry_msgs.msg import TwistStamped
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rosutil import Collector, spin_until

    from dynshield_ros.nodes.rosbot_sim_node import RosbotSimNode
    from dynshield_ros.ros import qos
    from dynshield_ros.ros.run import DrainingExecutor

    # the simulated lidar is mounted without a turn and stamps with sim time (from 0), not this clock
    sim_yaw = {"lidar_yaw_offset_rad": 0.0, "scan_stamp_max_age_s": 0.0}
    params = preflight.load_profile(PROFILE, "task_policy")
    nodes = []
    for name in NODES:
        cls, agent = NODES[name]
        p = {**preflight.load_profile(PROFILE, name), **sim_yaw}
        if agent:
            p["policy_path"] = os.path.join(POLICY, f"{agent}.pt")
        nodes.append(cls(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in p.items()]))
    sim = RosbotSimNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in {
        "mode": "realtime", "cmd_vel_stamped": True, "topics.odom": params["topics.odom"], "seed": 0}.items()])
    nodes.append(sim)
    probe = Node("probe", context=ros_context)
    cmds = Collector(probe, TwistStamped, params["topics.cmd_vel"], qos.CMD_QOS)
    odoms = Collector(probe, Odometry, params["topics.odom"], qos.ODOM_QOS)
    ex = DrainingExecutor(num_threads=4, context=ros_context)  # rclpy's shutdown does not wait for running callbacks
    for n in nodes + [probe]:
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: sum(c.twist.linear.x > 0.05 for c in cmds.msgs) >= 10, timeout_s=30.0), \
            (len(cmds.msgs), nodes[0].stats)
        task_node = nodes[0]
        assert task_node.stats["prev_action_zero"] >= 1  # the first tick, before any /cmd_vel
        assert task_node.stats["published"] > task_node.stats["prev_action_zero"]  # then the shield's
        xy = np.array([[o.pose.pose.position.x, o.pose.pose.position.y] for o in odoms.msgs])
        assert np.max(np.linalg.norm(xy - xy[0], axis=1)) > 0.2  # the robot moved
    finally:
        ex.shutdown()
        for n in nodes + [probe]:
            n.destroy_node()


@pytest.mark.parametrize("yaw, beam", [(3.14159, 0), (math.pi / 2, 25)])
def test_preflight_topic_checks_against_live_topics(ros_context, yaw, beam):
    """A 10 Hz lidar mounted backwards (the profile's yaw) or turned left, with an object 0.5 m
    ahead of the robot, odometry and a TwistStamped controller: every check passes, the loop is
    5 Hz and the object is reported ahead; scans stamped long ago fail the scan check, a Twist
    controller the cmd_vel check, a non-finite twist the odom check."""
    import threading

    import numpy as np
    from geometry_msgs.msg import Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import LaserScan

    from dynshield_ros.ros import convert, qos

    # the stamps count timer periods, which fall behind the clock on a loaded machine: a wide age limit
    params = dict(preflight.load_profile(PROFILE, "shield"), lidar_yaw_offset_rad=yaw, scan_stamp_max_age_s=5.0)
    cfg = preflight.profile_config(params)
    robot = Node("robot", context=ros_context)
    ranges = np.full(100, 4.0)
    ranges[beam] = 0.5  # raw beam at −180° (−90°) in the lidar's frame: straight ahead once turned by the yaw
    pub_scan = robot.create_publisher(LaserScan, params["topics.scan"], qos.SENSOR_QOS)
    pub_odom = robot.create_publisher(Odometry, params["topics.odom"], qos.ODOM_QOS)
    t = {"ns": robot.get_clock().now().nanoseconds}  # a driver stamps with the robot's clock
    vel = np.zeros(2)

    def publish():
        stamp = convert.ns_to_stamp(t["ns"])
        pub_scan.publish(convert.make_scan_msg(ranges, stamp, "laser", cfg))
        pub_odom.publish(convert.make_odom_msg(np.zeros(3), vel, stamp))
        t["ns"] += 100_000_000

    robot.create_timer(0.1, publish)

    def checks():
        """check_topics while the robot node spins in a thread (nothing is created meanwhile)."""
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(robot)
        spinning = threading.Thread(target=ex.spin, daemon=True)
        spinning.start()
        try:
            return {name.split()[0]: (ok, text) for name, ok, text in preflight.check_topics(params, cfg, 5.0)}
        finally:
            ex.shutdown()
            spinning.join(timeout=2.0)

    try:
        controller = robot.create_subscription(TwistStamped, params["topics.cmd_vel"], lambda m: None, 1)
        results = checks()
        assert all(ok for ok, _ in results.values()), results
        assert "loop 5.0 Hz" in results["scan"][1] and "nearest 0.50 m at +0°" in results["scan"][1]
        assert "behind this clock" in results["scan"][1]
        t["ns"] -= 20_000_000_000  # scans stamped 20 s ago: the shield (scan_stamp_max_age_s) would stop
        results = checks()
        assert not results["scan"][0] and "the shield would stop: stamp" in results["scan"][1]
        robot.destroy_subscription(controller)
        robot.create_subscription(Twist, params["topics.cmd_vel"], lambda m: None, 1)
        results = checks()
        assert not results["cmd_vel"][0] and "geometry_msgs/msg/Twist'" in results["cmd_vel"][1]
        assert results["odom"][0] and "twist (0.000 m/s, 0.000 rad/s)" in results["odom"][1]
        vel[1] = math.nan  # a tracker whose twist is not finite: the shield would stop on every tick
        results = checks()
        assert not results["odom"][0] and "odometry twist.angular.z=nan: expected finite values" in results["odom"][1]
    finally:
        robot.destroy_node()
