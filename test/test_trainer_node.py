"""trainer_node: trains in-process and publishes its episodes' events, ending when training ends."""
import json
import os

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosutil import Collector, spin_until
from std_msgs.msg import String

from dynshield_ros.nodes.trainer_node import TrainerNode
from dynshield_ros.ros import qos

TERMINAL = {"collision", "stuck", "time_limit"}  # goal_reached moves the goal on


def _train(ros_context, topic, tmp_path, **params):
    """Run a trainer node to its end; its events, in order, and the node."""
    probe = Node("probe", context=ros_context)
    got = Collector(probe, String, topic, qos.EVENTS_QOS)
    params = {"method": "sac", "env": "env1", "seed": 3, "steps": 700, "out": str(tmp_path / "run"),
              "record_every": 0, "steps_per_callback": 50, "topics.events": topic, **params}
    node = TrainerNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(probe)
    try:
        assert spin_until(ex, lambda: probe.count_subscribers(topic) and node.count_subscribers(topic), 10.0)
        try:
            spin_until(ex, lambda: node.trainer.done, 120.0)
        except SystemExit as exc:  # the node ends itself when training is done
            assert exc.code == 0
        assert node.trainer.done and os.path.exists(tmp_path / "run" / "checkpoint.pt")
        n_episodes = node.trainer.episodes
        spin_until(ex, lambda: sum(json.loads(m.data)["event"] == "reset" for m in got.msgs) > n_episodes, 5.0)
    finally:
        ex.shutdown()
        node.destroy_node()
        probe.destroy_node()
    return [json.loads(m.data) for m in got.msgs], n_episodes


def test_the_trainer_node_publishes_the_episodes_events(ros_context, tmp_path):
    topic = f"/t{os.getpid()}/episode/events"
    events, n_episodes = _train(ros_context, topic, tmp_path)
    kinds = [e["event"] for e in events]
    assert kinds[0] == "reset" and events[0]["step"] == 0
    assert n_episodes >= 1  # 700 steps: at least one episode ended (at the latest by its time limit)
    # every episode starts with a reset and ends in a terminal event; the last one is still running
    assert kinds.count("reset") == n_episodes + 1
    assert sum(k in TERMINAL for k in kinds) >= n_episodes
    for i, k in enumerate(kinds[1:], 1):
        if k == "reset":
            assert kinds[i - 1] in TERMINAL, kinds[max(0, i - 3):i + 1]
    assert all(isinstance(e["sim_time_s"], float) for e in events)
    assert [e["sim_time_s"] for e in events if e["event"] == "reset"][1] > 0  # the world's time goes on


def test_a_resumed_trainer_node_announces_no_reset_in_mid_episode(ros_context, tmp_path):
    topic = f"/t{os.getpid()}/resumed/episode/events"
    first, _ = _train(ros_context, topic, tmp_path, steps=10)  # stops within its first episode
    assert [e["event"] for e in first] == ["reset"], first
    resumed, _ = _train(ros_context, topic, tmp_path, steps=700, resume=True)
    kinds = [e["event"] for e in resumed]
    assert kinds and kinds[0] in TERMINAL  # the interrupted episode goes on to its end, then the next one
