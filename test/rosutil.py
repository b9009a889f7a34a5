"""Helpers for node tests: spin an executor until a condition holds."""
from __future__ import annotations

import time


def spin_until(executor, cond, timeout_s: float = 10.0, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        executor.spin_once(timeout_sec=step_s)
    return cond()


class Collector:
    """Subscribes a topic on a helper node and keeps every message."""

    def __init__(self, node, msg_type, topic, qos=10):
        self.msgs = []
        node.create_subscription(msg_type, topic, self.msgs.append, qos)
