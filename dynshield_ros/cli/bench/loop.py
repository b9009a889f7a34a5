"""`dynshield bench loop`: /scan publish → /cmd_vel receipt across separate node processes.

This process plays the robot: it publishes /odom, /goal_pose and /scan of a simulated world, waits
for the shield's /cmd_vel, steps the world with it and publishes the next tick. task_policy_node,
supervisor_node and shield_node run as three separate processes. Reports median and p99 latency
over the ticks (target p99 ≤ 15 ms; the 5 Hz budget is 200 ms).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from .. import json_line
from . import run_record


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench loop", description=__doc__)
    p.add_argument("--ticks", type=int, default=1000)
    p.add_argument("--env", default="env1")
    p.add_argument("--mode", default="dynamic", choices=["dynamic", "tuned", "passthrough"])
    p.add_argument("--policy", default=None, help="policy folder (default: shipped, else fresh policies)")
    p.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")) or 42)
    args = p.parse_args(argv)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    import subprocess  # noqa: PLC0415

    import rclpy  # noqa: PLC0415
    from geometry_msgs.msg import (
        PoseStamped,  # noqa: PLC0415
        Twist,  # noqa: PLC0415
    )
    from nav_msgs.msg import Odometry  # noqa: PLC0415
    from sensor_msgs.msg import LaserScan  # noqa: PLC0415

    from ...core import config as core_config  # noqa: PLC0415
    from ...core.world import World  # noqa: PLC0415
    from ...ros import convert, qos  # noqa: PLC0415
    from ..graph import node_command, stop_processes  # noqa: PLC0415

    cfg = core_config.default_config(args.env)
    policy = args.policy or os.path.join(core_config.share_dir(), "policies", args.env, "ours")
    fresh = not os.path.exists(os.path.join(policy, "task.pt"))
    if fresh:  # no shipped policy yet: freshly initialised files (timing does not depend on training)
        from ...core import spaces  # noqa: PLC0415
        from ...core.sac import Agent  # noqa: PLC0415

        policy = tempfile.mkdtemp(prefix="dynshield-bench-")
        for agent, dim, act in (("task", spaces.task_obs_dim(cfg), 2),
                                ("supervisor", spaces.supervisor_obs_dim(cfg), 2 + cfg.lidar.n_sectors)):
            Agent(dim, act, seed=0).save_policy(os.path.join(policy, f"{agent}.pt"),
                                                {"layout": spaces.layout(cfg, agent), "method": "ours",
                                                 "env": args.env, "seed": 0, "steps": 0})
    names = ["task_policy_node", "shield_node"] + (["supervisor_node"] if args.mode == "dynamic" else [])
    procs = []
    for name in names:
        params = {"world.env": args.env}
        if name != "shield_node":
            params["policy_path"] = os.path.join(policy, "task.pt" if name == "task_policy_node" else "supervisor.pt")
        else:
            params["mode"] = args.mode
        procs.append(subprocess.Popen(node_command(name, params), start_new_session=True,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    rclpy.init()
    node = rclpy.create_node("bench_loop")
    got: list[tuple[float, np.ndarray]] = []  # (receipt time, (v, ω))
    node.create_subscription(Twist, "/cmd_vel", lambda m: got.append((time.perf_counter(), convert.twist_to_vel(m))),
                             qos.CMD_QOS)
    from diagnostic_msgs.msg import DiagnosticArray  # noqa: PLC0415

    diags: dict[str, dict[str, str]] = {}
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: diags.update({s.name: {kv.key: kv.value for kv in s.values} for s in m.status}), 10)
    pub_scan = node.create_publisher(LaserScan, "/scan", qos.SENSOR_QOS)
    pub_odom = node.create_publisher(Odometry, "/odom", qos.ODOM_QOS)
    pub_goal = node.create_publisher(PoseStamped, "/goal_pose", qos.GOAL_QOS)
    world = World(cfg)
    res = world.reset(0)
    lat, lost = [], 0
    try:
        deadline = time.monotonic() + 60
        while pub_scan.get_subscription_count() < len(names) or node.count_publishers("/cmd_vel") < 1:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise RuntimeError("the nodes did not come up")
        time.sleep(1.0)
        for k in range(args.ticks + 20):
            stamp = convert.ns_to_stamp((k + 1) * 200_000_000)
            pub_goal.publish(convert.make_goal_msg(res.goal, stamp))
            pub_odom.publish(convert.make_odom_msg(res.pose, res.velocity, stamp))
            n = len(got)
            t0 = time.perf_counter()
            pub_scan.publish(convert.make_scan_msg(res.ranges, stamp, "laser", cfg))
            end = t0 + 0.5
            while len(got) == n and time.perf_counter() < end:
                rclpy.spin_once(node, timeout_sec=0.05)  # returns as soon as a message is in
            if len(got) == n:
                lost += 1
                v = np.zeros(2)
            else:
                if k >= 20:  # warm-up ticks are not counted
                    lat.append((got[-1][0] - t0) * 1e3)
                v = got[-1][1]
            res = world.step(*v) if not (res.terminated or res.truncated) else world.reset()
            time.sleep(0.002)  # let the late /goal_pose etc. of this tick settle
        end = time.monotonic() + 1.5  # one more round of the nodes' 1 Hz diagnostics
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        stop_processes(procs)
        node.destroy_node()
        rclpy.try_shutdown()
        world.close()
    lat_a = np.array(lat)
    out = {"bench": "loop", **run_record(), "mode": args.mode, "ticks": len(lat), "lost": lost,
           "fresh_policies": fresh, "median_ms": round(float(np.median(lat_a)), 3),
           "p99_ms": round(float(np.percentile(lat_a, 99)), 3), "max_ms": round(float(lat_a.max()), 3),
           "node_diagnostics": {name: {k: v for k, v in d.items() if "ms" in k} for name, d in diags.items()}}
    print(f"scan → cmd_vel over {len(lat)} ticks: median {out['median_ms']} ms, p99 {out['p99_ms']} ms, lost {lost}")
    print(json_line(out))
    return 0
