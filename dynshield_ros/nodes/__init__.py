"""The rclpy nodes: thin glue around dynshield_ros.core."""
