"""What every node does with the parameters it is given: integers for doubles are accepted, from the
command line, a parameters file and parameter_overrides alike."""
import os

import pytest
import rclpy
from conftest import unique_domain_id
from rclpy.parameter import Parameter

from dynshield_ros.nodes.policy_nodes import TaskPolicyNode
from dynshield_ros.nodes.rosbot_sim_node import RosbotSimNode
from dynshield_ros.nodes.shield_node import ShieldNode
from dynshield_ros.ros import parameters


@pytest.fixture
def ros_args():
    """ros_args(*argv) → a Context initialised with `--ros-args argv` on its own domain id."""
    made = []

    def init(*argv: str):
        ctx = rclpy.Context()
        domain = unique_domain_id()
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        rclpy.init(context=ctx, domain_id=domain, args=["node", "--ros-args", *argv])
        made.append(ctx)
        return ctx

    yield init
    for ctx in made:
        ctx.try_shutdown()


def _value(node, name):
    p = node.get_parameter(name)
    return p.type_, p.value


def test_integers_are_accepted_for_double_parameters(ros_args, tmp_path):
    """`-p scan_timeout_s:=0`-style values: rcl reads them as integers, the node as the doubles it declared."""
    f = tmp_path / "params.yaml"
    f.write_text("shield:\n  ros__parameters:\n    odom_timeout_s: 2\n    shield:\n      dist_eps_m: 1\n")
    ctx = ros_args("-p", "scan_timeout_s:=1", "-p", "lidar_yaw_offset_rad:=0", "-p", "lidar_offset_xy_m:=[0, 1]",
                   "--params-file", str(f))
    node = ShieldNode(context=ctx, parameter_overrides=[Parameter("velocity_timeout_s", value=3)])
    try:
        D, DA = Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY
        assert _value(node, "scan_timeout_s") == (D, 1.0) and node.params.scan_timeout_s == 1.0
        assert _value(node, "odom_timeout_s") == (D, 2.0)  # parameters file
        assert _value(node, "velocity_timeout_s") == (D, 3.0)  # parameter_overrides
        assert _value(node, "shield.dist_eps_m") == (D, 1.0) and node.cfg.shield.dist_eps_m == 1.0
        assert _value(node, "lidar_yaw_offset_rad") == (D, 0.0)
        assert _value(node, "lidar_offset_xy_m")[0] == DA and node.mount.xy_m == (0.0, 1.0)
        # set later (ros2 param set), too; the range still holds
        assert node.set_parameters([Parameter("scan_timeout_s", value=4)])[0].successful
        assert _value(node, "scan_timeout_s") == (D, 4.0)
        assert not node.set_parameters([Parameter("scan_timeout_s", value=100)])[0].successful
        # an integer parameter still takes only integers
        assert not node.set_parameters([Parameter("shield.horizon", value=10.5)])[0].successful
    finally:
        node.destroy_node()


def test_integers_for_doubles_in_the_other_nodes_and_ranges_still_hold(ros_args):
    ctx = ros_args("-p", "lockstep_timeout_s:=3", "-p", "world.goal_tolerance_m:=1", "-p", "robot.radius_m:=1")
    sim = RosbotSimNode(context=ctx)
    try:
        assert sim.lockstep_timeout_s == 3.0 and sim.cfg.world.goal_tolerance_m == 1.0 and sim.cfg.robot.radius_m == 1.0
    finally:
        sim.close()
        sim.destroy_node()
    task = TaskPolicyNode(context=ros_args("-p", "scan_timeout_s:=2", "-p", "cmd_vel_timeout_s:=5"))
    try:
        assert task.sync.max_age_s["scan"] == 2.0 and _value(task, "cmd_vel_timeout_s") == (Parameter.Type.DOUBLE, 5.0)
    finally:
        task.destroy_node()
    with pytest.raises(ValueError, match="scan_timeout_s"):  # out of range, integer or not
        ShieldNode(context=ros_args("-p", "scan_timeout_s:=100"))


def test_the_lidar_mount_accepts_integers():
    mount = parameters.lidar_mount({"lidar_yaw_offset_rad": 0, "lidar_offset_xy_m": [0, 1]})
    assert mount.yaw_rad == 0.0 and mount.xy_m == (0.0, 1.0) and isinstance(mount.xy_m[1], float)
    for bad in ({"lidar_yaw_offset_rad": True}, {"lidar_offset_xy_m": [0, 3]}, {"lidar_offset_xy_m": [0]}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            parameters.lidar_mount(bad)
