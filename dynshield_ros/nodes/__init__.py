"""The rclpy nodes: thin glue around dynshield_ros.core.

EXECUTABLES is the one table of them: setup.py installs each as `lib/dynshield_ros/<name>` (what
`ros2 run dynshield_ros <name>` starts), `dynshield demo`/`bringup` start them as processes, and
`dynshield params` documents their parameters. This file imports nothing (setup.py reads it
without importing the package)."""

EXECUTABLES = {  # name: (module in dynshield_ros.nodes, its main, the class or declare() of its parameters)
    "shield_node": ("shield_node", "main", "ShieldNode"),
    "task_policy_node": ("policy_nodes", "task_main", "TaskPolicyNode"),
    "supervisor_node": ("policy_nodes", "supervisor_main", "SupervisorNode"),
    "rosbot_sim_node": ("rosbot_sim_node", "main", "RosbotSimNode"),
    "trainer_node": ("trainer_node", "main", "declare"),
    "replay_node": ("replay_node", "main", "declare"),
}


def entry_point(name: str) -> str:
    """`module:function` of the executable `name` (a KeyError names an unknown one)."""
    module, main, _params = EXECUTABLES[name]
    return f"dynshield_ros.nodes.{module}:{main}"
