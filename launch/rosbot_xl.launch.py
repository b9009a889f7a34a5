"""The control loop on the ROSbot XL: `ros2 launch dynshield_ros rosbot_xl.launch.py
[profile:=FILE] [policy:=DIR]` starts task_policy_node, supervisor_node and shield_node, each with
the robot profile (default: the installed config/rosbot_xl.yaml) and the policy folder's files
(default: policies/env1/ours), and shuts all of them down when one exits. The nodes and their
parameters are `dynshield bringup`'s (`dynshield_ros.cli.bringup.graph`): a folder without a
supervisor starts none, and its shield runs the pre-tuned `mode:=tuned`. `dynshield bringup` starts
the same graph where `launch` is not installed (and `--sim` rehearses it in simulation)."""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from dynshield_ros.cli.bringup import graph


def control_loop(context) -> list:
    """The graph's nodes for the profile and policy folder given (resolved at launch time)."""
    profile = LaunchConfiguration("profile").perform(context)
    policy = LaunchConfiguration("policy").perform(context)
    return [Node(package="dynshield_ros", executable=exe, output="screen", emulate_tty=True,
                 parameters=[profile, params] if params else [profile], on_exit=Shutdown(reason=f"{exe} exited"))
            for exe, params in graph(policy, sim=False).items()]


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("dynshield_ros")
    return LaunchDescription([
        DeclareLaunchArgument("profile", default_value=os.path.join(share, "config", "rosbot_xl.yaml"),
                              description="ROS parameters file for every node"),
        DeclareLaunchArgument("policy", default_value=os.path.join(share, "policies", "env1", "ours"),
                              description="policy folder: task.pt, and supervisor.pt where it has one"),
        OpaqueFunction(function=control_loop),
    ])
