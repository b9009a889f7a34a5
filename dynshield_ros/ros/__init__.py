"""ROS I/O: message conversion, QoS, parameters, diagnostics, MCAP recording and replay. Imports
`dynshield_ros.core` and ROS; never the nodes or the CLI."""
