"""rosbot_sim_node in plain pytest with an rclpy executor (lockstep mode)."""
import json
import math

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from rosutil import Collector, spin_until
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from dynshield_ros.nodes.rosbot_sim_node import RosbotSimNode
from dynshield_ros.ros import convert, qos


@pytest.fixture
def sim(ros_context):
    def make(**params):
        overrides = [Parameter(k, value=v) for k, v in {"mode": "lockstep", "seed": 3, **params}.items()]
        node = RosbotSimNode(context=ros_context, parameter_overrides=overrides)
        probe = Node("probe", context=ros_context)
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        ex.add_node(probe)
        col = {
            "scan": Collector(probe, LaserScan, "/scan", qos.SENSOR_QOS),
            "odom": Collector(probe, Odometry, "/odom", qos.ODOM_QOS),
            "clock": Collector(probe, Clock, "/clock", 10),
            "events": Collector(probe, String, "/episode/events", qos.EVENTS_QOS),
        }
        pub = probe.create_publisher(convert.twist_type(params.get("cmd_vel_stamped", False)), "/cmd_vel", qos.CMD_QOS)
        made.append((node, probe, ex))
        # wait until the probe is matched so no command is lost
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0 and node.pub_scan.get_subscription_count() > 0)
        assert spin_until(ex, lambda: col["scan"].msgs)  # the first observation: a lockstep step answers it
        return node, ex, col, pub

    made = []
    yield make
    for node, probe, ex in made:
        ex.shutdown()
        node.close()
        node.destroy_node()
        probe.destroy_node()


def drive(node, ex, col, pub, v, w, steps):
    """Send one command per new scan, as a controller in lockstep would."""
    start = node.sim_steps
    while node.sim_steps < start + steps:
        n = node.sim_steps
        pub.publish(convert.make_twist(v, w))
        assert spin_until(ex, lambda: node.sim_steps > n, timeout_s=5.0)
    spin_until(ex, lambda: len(col["odom"].msgs) > 0 and convert.stamp_to_ns(col["odom"].msgs[-1].header.stamp)
               == node.sim_time_ns(), timeout_s=2.0)


def test_drive_forward_0p3_for_10_steps_moves_0p6(sim):
    node, ex, col, pub = sim()
    node.world.circles = np.zeros((0, 3))  # open floor in front of the robot
    node.world._box_array = node.world._box_array[:0]
    start = node.world.pose.copy()
    drive(node, ex, col, pub, 0.3, 0.0, 10)
    p = convert.odom_to_pose(col["odom"].msgs[-1])
    assert math.dist(p[:2], start[:2]) == pytest.approx(0.6, abs=1e-6)
    assert col["odom"].msgs[-1].twist.twist.linear.x == pytest.approx(0.3)


def test_lockstep_sim_time_advances_exactly_dt(sim):
    node, ex, col, pub = sim()
    drive(node, ex, col, pub, 0.0, 0.5, 5)
    stamps = [convert.stamp_to_ns(m.header.stamp) for m in col["scan"].msgs]
    diffs = np.diff(stamps)
    assert len(diffs) >= 4 and np.all(diffs == int(0.2e9)) and stamps[-1] == 5 * int(0.2e9)
    assert spin_until(ex, lambda: convert.stamp_to_ns(col["clock"].msgs[-1].clock) == 5 * int(0.2e9), 3.0)


def test_lockstep_timeout_publishes_the_observation_again_without_stepping(sim):
    node, ex, col, pub = sim(lockstep_timeout_s=0.2)
    assert spin_until(ex, lambda: len(col["scan"].msgs) >= 3, timeout_s=5.0)  # first one + two repeats
    assert node.sim_steps == 0 and node.counts["republished"] >= 2
    assert {convert.stamp_to_ns(m.header.stamp) for m in col["scan"].msgs} == {0}
    assert len(col["scan"].msgs[0].ranges) == len(col["scan"].msgs[-1].ranges)
    assert list(col["scan"].msgs[0].ranges) == list(col["scan"].msgs[-1].ranges)
    ex.spin_once(timeout_sec=0.3)
    # events are not repeated (the first "reset" may go out before this probe is matched)
    assert [json.loads(m.data)["event"] for m in col["events"].msgs] in ([], ["reset"])
    drive(node, ex, col, pub, 0.2, 0.0, 1)  # the loop answers: one step, as usual
    assert node.sim_steps == 1 and convert.stamp_to_ns(col["odom"].msgs[-1].header.stamp) == int(0.2e9)


def test_lockstep_with_stamped_commands_steps_only_on_the_answer_to_the_latest_observation(sim):
    node, ex, col, pub = sim(cmd_vel_stamped=True, lockstep_timeout_s=0.2)
    assert spin_until(ex, lambda: node.counts["republished"] >= 1, timeout_s=5.0)  # the first observation, twice
    send = lambda stamp_ns: pub.publish(convert.make_twist(0.2, 0.0, True, convert.ns_to_stamp(stamp_ns)))  # noqa: E731
    send(0)  # the answer to the first observation
    assert spin_until(ex, lambda: node.sim_steps == 1, timeout_s=5.0)
    send(0)  # the late second answer (to its repeat), then a watchdog's stop, stamped by the node's clock
    assert spin_until(ex, lambda: node.counts["stale_cmd"] == 1, timeout_s=5.0)
    send(1_700_000_000 * 10**9)
    assert spin_until(ex, lambda: node.counts["stale_cmd"] == 2, timeout_s=5.0)
    ex.spin_once(timeout_sec=0.2)
    assert node.sim_steps == 1 and node.obs_ns == int(0.2e9)  # neither stepped it
    send(int(0.2e9))  # the answer to the latest observation
    assert spin_until(ex, lambda: node.sim_steps == 2, timeout_s=5.0)
    assert spin_until(ex, lambda: convert.stamp_to_ns(col["scan"].msgs[-1].header.stamp) == int(0.4e9))


def test_nan_command_does_not_move_the_robot(sim):
    node, ex, col, pub = sim()
    start = node.world.pose.copy()
    drive(node, ex, col, pub, float("nan"), float("inf"), 3)
    np.testing.assert_allclose(node.world.pose, start)
    assert node.counts["rejected_cmd"] == 3


def test_collision_gives_event_and_reset(sim):
    node, ex, col, pub = sim()
    w = node.world
    px, py, pr = w.circles[0]
    w.pose = np.array([px - pr - 0.4, py, 0.0])
    for _ in range(20):
        drive(node, ex, col, pub, 0.5, 0.0, 1)
        if node.counts["collision"]:
            break
    spin_until(ex, lambda: sum('"reset"' in m.data for m in col["events"].msgs) >= 1, timeout_s=3)
    kinds = [json.loads(m.data)["event"] for m in col["events"].msgs]
    assert "collision" in kinds
    assert kinds[kinds.index("collision") + 1:].count("reset") == 1
    assert node.world.episode == 2


def test_reach_goal_gives_new_goal(sim):
    node, ex, col, pub = sim()
    w = node.world
    w.pose = np.array([w.goal[0] - 0.4, w.goal[1], 0.0])
    w.circles = np.zeros((0, 3))
    w._box_array = w._box_array[:0]
    old = w.goal.copy()
    drive(node, ex, col, pub, 0.5, 0.0, 2)
    spin_until(ex, lambda: any('"goal_reached"' in m.data for m in col["events"].msgs), timeout_s=3)
    (ev,) = [e for e in map(json.loads, (m.data for m in col["events"].msgs)) if e["event"] == "goal_reached"]
    assert not np.allclose(w.goal, old)
    # the event names the goal reached, and the next one under its own key
    np.testing.assert_allclose(ev["goal"], old, atol=1e-4)
    np.testing.assert_allclose(ev["next_goal"], w.goal, atol=1e-4)


def test_bad_parameter_is_a_clear_error(ros_context):
    with pytest.raises(ValueError, match="mode"):
        RosbotSimNode(context=ros_context, parameter_overrides=[Parameter("mode", value="fast")])


def test_robot_profile_publishes_as_the_robot_and_a_collision_stops_it(ros_context):
    """robot_profile:=true: odometry on the profile's topic with wall-clock stamps, a scan from the
    mounted lidar in its frame, no /goal_pose or /clock of its own, TwistStamped commands; driving
    into a wall stops the robot there (no reset, no teleport) and counts the collision."""
    import time  # noqa: PLC0415

    from geometry_msgs.msg import TwistStamped  # noqa: PLC0415

    params = {"robot_profile": True, "mode": "realtime", "seed": 3, "cmd_vel_stamped": True,
              "topics.odom": "/odometry/filtered", "lidar_yaw_offset_rad": math.pi, "frames.scan": "lidar"}
    node = RosbotSimNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    probe = Node("probe", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(probe)
    try:
        odom = Collector(probe, Odometry, "/odometry/filtered", qos.ODOM_QOS)
        scans = Collector(probe, LaserScan, "/scan", qos.SENSOR_QOS)
        events = Collector(probe, String, "/episode/events", qos.EVENTS_QOS)
        pub = probe.create_publisher(TwistStamped, "/cmd_vel", qos.CMD_QOS)
        assert node.pub_goal is None and node.pub_clock is None
        assert probe.count_publishers("/goal_pose") == 0 and probe.count_publishers("/clock") == 0
        assert spin_until(ex, lambda: odom.msgs and scans.msgs, timeout_s=10)
        age = time.time() - convert.stamp_to_ns(odom.msgs[-1].header.stamp) * 1e-9
        assert 0 <= age < 1.0, f"odometry stamped {age:.3f} s before the wall clock"
        assert scans.msgs[-1].header.frame_id == "lidar"
        # face the nearest wall from 0.5 m and drive on it at full speed
        half = node.cfg.world.arena_size_m / 2
        node.world.pose = np.array([half - node.cfg.robot.radius_m - 0.5, 0.0, 0.0])
        n_odom = len(odom.msgs)
        end = time.monotonic() + 6
        while time.monotonic() < end:
            pub.publish(convert.make_twist(0.5, 0.0, stamped=True, stamp=probe.get_clock().now().to_msg()))
            ex.spin_once(timeout_sec=0.05)
        xs = [convert.odom_to_pose(m)[0] for m in odom.msgs[n_odom:]]
        assert node.counts["collision"] >= 1
        assert max(xs) < half - node.cfg.robot.radius_m  # never into the wall
        assert xs[-1] > half - node.cfg.robot.radius_m - 0.2  # it drove up to it and stands there
        assert not any(json.loads(m.data)["event"] == "reset" for m in events.msgs)  # no new episode
    finally:
        ex.shutdown()
        node.close()
        node.destroy_node()
        probe.destroy_node()
