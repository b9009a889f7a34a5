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
    finally:
        node.destroy_node()
    with pytest.raises(ValueError, match="shield.horizon"):  # an integer parameter still takes only integers
        ShieldNode(context=ros_args("-p", "shield.horizon:=10.5"))


def test_no_node_accepts_a_parameter_it_would_ignore(ros_args):
    """Every node reads its parameters once, at start-up: a later `ros2 param set` of any of them
    is refused as read-only and the value stays what is in force (before, it was accepted, shown by
    `ros2 param get` and ignored)."""
    nodes = [ShieldNode(context=ros_args()), TaskPolicyNode(context=ros_args()), RosbotSimNode(context=ros_args())]
    try:
        for node in nodes:
            names = [n for n in node._parameters if n != "use_sim_time"]  # rclpy's own, which rclpy applies
            assert len(names) > 5, node.get_name()
            for name in names:
                before = node.get_parameter(name).value
                result = node.set_parameters([Parameter(name, value=before)])[0]
                assert not result.successful and "read-only" in result.reason, (node.get_name(), name, result)
                assert node.get_parameter(name).value == before
    finally:
        nodes[2].close()
        for node in nodes:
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


@pytest.mark.parametrize("arg, named", [("topics.cmd_vel:=bad topic", "bad topic"),
                                        ("robot.v_min_mps:=0.2", "robot.v_min_mps=0.2: expected <= 0"),
                                        ("weights_wait_s:=0.6", "weights_wait_s=0.6: expected below velocity_timeout_s")])
def test_a_bad_start_up_parameter_is_one_line_and_exit_2(arg, named, capfd, monkeypatch):
    """Through the main() every node shares: a topic name rclpy refuses (it raised its own exception
    class, a traceback), bounds that leave no stop, a wait that outlasts the task command's timeout."""
    from dynshield_ros.ros.run import run_node  # noqa: PLC0415

    monkeypatch.setenv("ROS_DOMAIN_ID", str(unique_domain_id()))
    capfd.readouterr()
    assert run_node(ShieldNode, "doc", ["shield_node", "--ros-args", "-p", arg]) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err and named in err and err.startswith("error: "), err


def test_a_mistyped_parameter_is_named_with_the_nearest_declared_one(tmp_path, capfd, monkeypatch):
    """Through the main() every node shares: `-p horizon:=-3` (the real name is shield.horizon) and a
    typo in the node's section of a parameters file are each warned about once, with the nearest
    name; a wildcard section's values for other nodes are not (the robot profile gives every node
    world.arena_size_m)."""
    from dynshield_ros.ros.run import run_node  # noqa: PLC0415

    class Interrupted:  # an executor that is Ctrl-C'd as soon as it spins
        def add_node(self, node):
            self.node = node

        def spin(self):
            raise KeyboardInterrupt

    f = tmp_path / "params.yaml"
    f.write_text("/**:\n  ros__parameters:\n    world:\n      arena_size_m: 9.0\n    stop_at_goal: true\n"
                 "shield:\n  ros__parameters:\n    scan_timout_s: 0.3\n    shield:\n      min_clearance_m: 0.05\n")
    monkeypatch.setenv("ROS_DOMAIN_ID", str(unique_domain_id()))
    argv = ["shield_node", "--ros-args", "-p", "horizon:=-3", "-p", "shield.horizn:=5", "-p", "shield.horizon:=8",
            "-p", "qqqq_zzzz:=x", "--params-file", str(f)]
    capfd.readouterr()
    assert run_node(ShieldNode, "doc", argv, executor=Interrupted()) == 0
    warned = [line for line in capfd.readouterr().err.splitlines() if "is not a parameter of shield" in line]
    by_name = {line.split("'")[1]: line for line in warned}
    assert sorted(by_name) == ["horizon", "qqqq_zzzz", "scan_timout_s", "shield.horizn"], warned
    assert len(warned) == 4 and "[WARN]" in warned[0]
    assert "did you mean 'shield.horizon'?" in by_name["horizon"]
    assert "did you mean 'shield.horizon'?" in by_name["shield.horizn"]
    assert "did you mean 'scan_timeout_s'?" in by_name["scan_timout_s"]
    assert "did you mean" not in by_name["qqqq_zzzz"]  # nothing near: no guess


def test_shared_names_are_those_only_wildcard_sections_set(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    a: 1\n    b: {c: 2}\n    d: 3\n"
                 "/**/shield:\n  ros__parameters:\n    e: 1\n"
                 "ns:\n  shield:\n    ros__parameters:\n      d: 4\n")
    argv = ["x", "--ros-args", "--params-file", str(f), "-p", "a:=2", "--", "--params-file", "/nonexistent"]
    assert parameters.shared_parameter_names(argv) == {"b.c", "e"}
    assert parameters.nearest_name("horizon", ["mode", "shield.horizon", "scan_timeout_s"]) == "shield.horizon"
    assert parameters.nearest_name("qqqqqq", ["mode", "shield.horizon"]) is None


def test_the_demo_gives_each_node_only_parameters_it_declares(ros_context, tmp_path):
    from argparse import Namespace  # noqa: PLC0415

    from dynshield_ros.cli import demo  # noqa: PLC0415
    from dynshield_ros.cli.demo_monitor import _in_process_nodes  # noqa: PLC0415
    from dynshield_ros.core.config import default_config  # noqa: PLC0415
    from policy_files import make_policy_files  # noqa: PLC0415

    pol = make_policy_files(str(tmp_path / "pol"), default_config("env1"))
    args = Namespace(env="env1", seed=0, mode="dynamic", supervisor=True, policy=pol, weight_smoothing=0.5)
    nodes = _in_process_nodes({n: demo.node_params(args, n) for n in demo.graph_nodes(args)}, ros_context)
    try:
        assert {n.get_name(): n.undeclared_overrides() for n in nodes} == {
            "rosbot_sim": [], "task_policy": [], "supervisor": [], "shield": []}
    finally:
        for n in nodes:
            if hasattr(n, "close"):
                n.close()
            n.destroy_node()
