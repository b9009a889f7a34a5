"""QoS profiles of the package's topics (DESIGN §3)."""
from __future__ import annotations

from rclpy.qos import (
                      DurabilityPolicy,
                      HistoryPolicy,
                      QoSProfile,
                      ReliabilityPolicy,
                      qos_profile_sensor_data,
)

SENSOR_QOS = qos_profile_sensor_data
ODOM_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
CMD_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
GOAL_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
EVENTS_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
