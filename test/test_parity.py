"""Parity: the node graph in lockstep and the in-process loop apply the same actions (≤ 1e-5).

Same seed, same policy files: rosbot_sim_node (lockstep) + task_policy_node + supervisor_node +
shield_node on one executor, against core.pipeline.control_tick driving core.world.World.
"""
import numpy as np
import pytest
from geometry_msgs.msg import Twist
from policy_files import make_policy_files
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosutil import spin_until

from dynshield_ros.cli.demo import LOCKSTEP_WAIT_S, WALL_DEADLINES
from dynshield_ros.core.config import default_config
from dynshield_ros.core.pipeline import control_tick, make_shield, observe
from dynshield_ros.core.sac import load_policy
from dynshield_ros.core.world import World
from dynshield_ros.ros import convert, qos

STEPS = 200
SEED = 5


def reference_actions(cfg, folder, mode, steps):
    task = load_policy(f"{folder}/task.pt")
    sup = load_policy(f"{folder}/supervisor.pt") if mode == "dynamic" else None
    shield = make_shield(mode, cfg)
    world = World(cfg)
    res = world.reset(SEED)
    out = []
    for _ in range(steps):
        scan01, sectors = observe(res.ranges, cfg)
        tick = control_tick(cfg, shield, task, sup, scan01, sectors, res.velocity, res.pose, res.goal)
        out.append(tick.applied)
        res = world.step(*tick.applied)
        if res.terminated or res.truncated:
            res = world.reset()
            if shield is not None:
                shield.reset()
    world.close()
    return np.array(out)


@pytest.mark.parametrize("mode", ["dynamic", "tuned"])
def test_node_graph_matches_in_process_loop(ros_context, tmp_path, mode):
    shield_node = pytest.importorskip("dynshield_ros.nodes.shield_node")
    from dynshield_ros.nodes.policy_nodes import SupervisorNode, TaskPolicyNode
    from dynshield_ros.nodes.rosbot_sim_node import RosbotSimNode

    cfg = default_config("env1")
    folder = make_policy_files(str(tmp_path), cfg, seed=2)
    want = reference_actions(cfg, folder, mode, STEPS)

    def mk(cls, **params):
        return cls(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])

    # the deadlines and the time budget are the node tests' subject; here, as in the demo, a stall
    # of a shared machine must not turn a late tick into a fallback (default weights, a watchdog stop)
    dl = WALL_DEADLINES
    wait = {"weights_wait_s": LOCKSTEP_WAIT_S} if mode == "dynamic" else {}
    nodes = [mk(RosbotSimNode, mode="lockstep", seed=SEED, goal_every_tick=True,
                min_scan_subscribers=3 if mode == "dynamic" else 2, lockstep_timeout_s=30.0),
             mk(TaskPolicyNode, policy_path=f"{folder}/task.pt", goal_per_tick=True, **dl["task_policy_node"]),
             mk(shield_node.ShieldNode, mode=mode, **dl["shield_node"], **wait)]
    if mode == "dynamic":
        nodes.append(mk(SupervisorNode, policy_path=f"{folder}/supervisor.pt", **dl["supervisor_node"]))
    probe = Node("probe", context=ros_context)
    got = []
    probe.create_subscription(Twist, "/cmd_vel", lambda m: got.append(convert.twist_to_vel(m)), qos.CMD_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in nodes + [probe]:
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: len(got) >= STEPS, timeout_s=240.0), f"only {len(got)} commands"
    finally:
        ex.shutdown()
        for n in nodes:
            getattr(n, "close", lambda: None)()
            n.destroy_node()
        probe.destroy_node()
    got = np.array(got[:STEPS])
    err = np.abs(got - want).max(axis=1)
    assert err.max() <= 1e-5, f"first divergence at step {int(np.argmax(err > 1e-5))}: {got[err > 1e-5][:3]} vs {want[err > 1e-5][:3]}"
