"""dynshield_ros: a dynamic MPC safety shield for safe RL navigation on ROS 2 Jazzy."""
__version__ = "0.1.0"
