"""The control loop on the ROSbot XL: `ros2 launch dynshield_ros rosbot_xl.launch.py
[profile:=FILE] [policy:=DIR]` starts task_policy_node, supervisor_node and shield_node, each with
the robot profile (default: the installed config/rosbot_xl.yaml) and the policy folder's files
(default: policies/env1/ours), and shuts all of them down when one exits. `dynshield bringup`
starts the same graph where `launch` is not installed (and `--sim` rehearses it in simulation)."""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node

NODES = {  # executable -> its policy file (None: no policy)
    "task_policy_node": "task.pt",
    "supervisor_node": "supervisor.pt",
    "shield_node": None,
}


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("dynshield_ros")
    profile, policy = LaunchConfiguration("profile"), LaunchConfiguration("policy")
    actions = [
        DeclareLaunchArgument("profile", default_value=os.path.join(share, "config", "rosbot_xl.yaml"),
                              description="ROS parameters file for every node"),
        DeclareLaunchArgument("policy", default_value=os.path.join(share, "policies", "env1", "ours"),
                              description="folder with task.pt and supervisor.pt"),
    ]
    for exe, policy_file in NODES.items():
        params = [profile] + ([{"policy_path": PathJoinSubstitution([policy, policy_file])}] if policy_file else [])
        actions.append(Node(package="dynshield_ros", executable=exe, output="screen", emulate_tty=True,
                            parameters=params, on_exit=Shutdown(reason=f"{exe} exited")))
    return LaunchDescription(actions)
