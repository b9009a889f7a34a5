"""The real-robot profile config/rosbot_xl.yaml: every parameter in it is one the nodes declare
(a typo would be ignored silently by ROS), its values are valid, and the shipped policies fit it."""
import os

import pytest
from rclpy.parameter import Parameter

from dynshield_ros import preflight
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
        assert node.yaw_offset == pytest.approx(3.14159)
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


def test_preflight_checks_the_node_sections_of_a_profile(tmp_path, capsys):
    bad = tmp_path / "profile.yaml"
    bad.write_text(open(PROFILE, encoding="utf-8").read().replace("weight_smoothing: 0.0", "weight_smoothing: 1.5"))
    assert preflight.main(["--profile", str(bad), "--policy", POLICY, "--no-topics"]) == 1
    out = capsys.readouterr().out
    assert "section supervisor" in out and "shield.weight_smoothing=1.5: expected in [0, 0.99]" in out
    assert preflight.main(["--profile", PROFILE, "--policy", POLICY, "--no-topics"]) == 0
