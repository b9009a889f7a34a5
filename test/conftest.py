"""Shared fixtures. ROS tests get their own rclpy Context on a unique domain id (DESIGN: tests
isolated so they can run in parallel) with discovery limited to localhost."""
from __future__ import annotations

import itertools
import os

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

_counter = itertools.count()


def unique_domain_id() -> int:
    """A domain id for one test: xdist workers get disjoint ranges, and within a range the id
    depends on the process id, so concurrent pytest runs on one machine rarely meet."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    w = int("".join(c for c in worker if c.isdigit()) or 0) % 2
    return 1 + 115 * w + (os.getpid() * 7 + next(_counter)) % 115


@pytest.fixture
def ros_context():
    """A fresh, initialised rclpy Context on its own domain id; shut down afterwards."""
    rclpy = pytest.importorskip("rclpy")
    ctx = rclpy.Context()
    domain = unique_domain_id()
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    rclpy.init(context=ctx, domain_id=domain)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()
