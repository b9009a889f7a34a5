"""`dynshield preflight --profile config/rosbot_xl.yaml --policy policies/env1/ours`

Checks, before the robot moves, that the profile is valid, the policy files load with a layout
that matches it, the shield's solvers are the compiled ones (a C compiler is there), and the
robot's topics are there with the right types and fresh, sane data: the lidar scan adapts to the
trained geometry, odometry's pose and twist are finite, something subscribes to /cmd_vel. A policy
folder without a supervisor is checked as bringup runs it, behind the tuned shield. Prints one
line per check and exits non-zero if any fails. Publishes nothing.
"""
from __future__ import annotations

import argparse
import math
import os
import time

import yaml

from ..core import config as core_config
from ..core import spaces
from ..core.safety import stamp_age_problem
from ..core.scan import beam_angles
from ..core.sync import ScanDecimator, tick_min_interval_ns
from . import bringup, json_line


def load_profile(path: str, node_name: str = "") -> dict:
    """ROS 2 params file → {param: value} for `node_name` (the `/**` section, then the node's)."""
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    flat: dict = {}

    def walk(prefix: str, d: dict) -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(key + ".", v)
            else:
                flat[key] = v

    for section in ("/**", node_name):
        params = (data.get(section) or {}).get("ros__parameters", {}) if section else {}
        walk("", params)
    return flat


def profile_config(params: dict) -> core_config.Config:
    sections: dict = {}
    for key, value in params.items():
        head, _, rest = key.partition(".")
        if head in core_config.SECTIONS and rest:
            sections.setdefault(head, {})[rest] = value
    return core_config.from_dict(sections, core_config.default_config())


def check_policies(policy_dir: str, cfg: core_config.Config) -> list[tuple[str, bool, str]]:
    """The policy files bringup's graph would start, loaded against the profile."""
    from ..core.sac import load_policy  # noqa: PLC0415

    out = []
    nodes = bringup.graph(policy_dir, sim=False)
    for agent in ("task", "supervisor"):
        path = os.path.join(policy_dir, f"{agent}.pt")
        if agent == "supervisor" and "supervisor_node" not in nodes:
            out.append(("policy supervisor", True, f"none in {policy_dir} (its config.json records a method trained "
                                                   "without one): bringup and the launch file start no "
                                                   f"supervisor_node and run the shield mode:={nodes['shield_node']['mode']}"))
            continue
        if not os.path.exists(path):
            out.append((f"policy {agent}", False, f"{path}: missing"))
            continue
        try:
            load_policy(path, lambda meta, agent=agent: spaces.expected_layout(cfg, agent, meta))
            out.append((f"policy {agent}", True, path))
        except Exception as exc:  # the reason is the message
            out.append((f"policy {agent}", False, str(exc)))
    return out


def check_solver(params: dict, cfg: core_config.Config) -> list[tuple[str, bool, str]]:
    """The shield's solvers as the node will build them: compiled (gcc or $CC), or the far slower
    fallback without a C compiler, which would miss shield.time_budget_s on the robot."""
    from ..core.pipeline import make_shield  # noqa: PLC0415

    mode = str(params.get("mode", "dynamic"))
    modes = [mode] + (["tuned"] if mode == "dynamic" else [])
    try:
        backends = {m: make_shield(m, cfg).backend for m in modes if m != "passthrough"}
    except Exception as exc:  # noqa: BLE001 — what stops the node stops the check
        return [("shield solver", False, f"could not be built: {exc}")]
    slow = [m for m, b in backends.items() if b != "compiled-c"]
    text = ", ".join(f"{m}: {b}" for m, b in backends.items()) or "passthrough (no solver)"
    if slow:
        text += " — no working C compiler: install build-essential (or set $CC)"
    return [("shield solver", not slow, text)]


def check_topics(params: dict, cfg: core_config.Config, timeout_s: float,
                 tick_at_dt: bool = True) -> list[tuple[str, bool, str]]:
    import numpy as np  # noqa: PLC0415
    import rclpy  # noqa: PLC0415
    from rclpy.node import Node  # noqa: PLC0415

    from ..ros import convert, parameters, qos  # noqa: PLC0415

    topics = {k.split(".", 1)[1]: v for k, v in params.items() if k.startswith("topics.")}
    scan_t, odom_t, cmd_t = topics.get("scan", "/scan"), topics.get("odom", "/odom"), topics.get("cmd_vel", "/cmd_vel")
    stamped = bool(params.get("cmd_vel_stamped", False))
    mount = parameters.lidar_mount(params)
    rclpy.init()
    node = Node("dynshield_preflight")
    got: dict = {"scan": [], "odom": []}
    from nav_msgs.msg import Odometry  # noqa: PLC0415
    from sensor_msgs.msg import LaserScan  # noqa: PLC0415

    clock = node.get_clock()
    node.create_subscription(LaserScan, scan_t, lambda m: got["scan"].append(
        (time.monotonic(), m, convert.stamp_age_s(clock, convert.stamp_to_ns(m.header.stamp))[0])), qos.SENSOR_QOS)
    node.create_subscription(Odometry, odom_t, lambda m: got["odom"].append((time.monotonic(), m)), qos.ODOM_QOS)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and (len(got["scan"]) < 12 or len(got["odom"]) < 5):
        rclpy.spin_once(node, timeout_sec=0.05)
    results = []
    if got["scan"]:
        m = got["scan"][-1][1]
        try:
            scan01, sectors = convert.scan_msg_to_arrays(m, cfg, mount)
            rate = (len(got["scan"]) - 1) / max(got["scan"][-1][0] - got["scan"][0][0], 1e-9)
            near = float(scan01.min() * cfg.lidar.range_max_m)
            bearing = math.degrees(float(beam_angles(len(scan01))[int(np.argmin(scan01))]))
            loop, why = loop_rate([convert.stamp_to_ns(s.header.stamp) for _, s, _ in got["scan"]], cfg.robot.dt_s,
                                  tick_at_dt)
            need = 0.9 / cfg.robot.dt_s
            ages = [a for _, _, a in got["scan"]]
            worst = max(ages, key=abs)
            refused = stamp_age_problem(worst, float(params.get("scan_stamp_max_age_s", 0.0)))
            age_ok = not refused
            age_text = f"stamps {np.median(ages):+.3f} s behind this clock (worst {worst:+.3f}" + (
                f"; the shield would stop: {refused})" if refused else ")")
            ok = len(got["scan"]) > 1 and rate >= need and not why and age_ok
            results.append((f"scan {scan_t}", ok, f"frame {m.header.frame_id!r}, {len(m.ranges)} raw beams, {math.degrees(m.angle_increment):.2f}° step, "
                            f"{rate:.1f} Hz, loop {loop:.1f} Hz (need ≥ {need:.1f}{why}), {age_text}, " + (
                                f"nearest {near:.2f} m at {bearing:+.0f}° in base_link (0° ahead, +90° left: "
                                "check lidar_yaw_offset_rad with an object in front)" if scan01.min() < 1.0 else
                                f"no return within {cfg.lidar.range_max_m:g} m")))
        except ValueError as exc:
            results.append((f"scan {scan_t}", False, str(exc)))
    else:
        results.append((f"scan {scan_t}", False, f"no LaserScan within {timeout_s:.0f} s"))
    if got["odom"]:
        m = got["odom"][-1][1]
        problem = convert.odom_problem(m)
        results.append((f"odom {odom_t}", not problem, problem or (
            f"pose {np.round(convert.odom_to_pose(m), 3).tolist()}, "
            f"twist ({m.twist.twist.linear.x:.3f} m/s, {m.twist.twist.angular.z:.3f} rad/s)")))
    else:
        results.append((f"odom {odom_t}", False, f"no Odometry within {timeout_s:.0f} s"))
    subs = node.get_subscriptions_info_by_topic(cmd_t)
    want = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
    types = sorted({s.topic_type for s in subs})
    results.append((f"cmd_vel {cmd_t}", bool(subs) and all(t == want for t in types),
                    f"subscribers {len(subs)} of {types or 'none'}; profile publishes {want}"))
    node.destroy_node()
    rclpy.try_shutdown()
    return results


def loop_rate(stamps_ns: list[int], dt_s: float, tick_at_dt: bool = True) -> tuple[float, str]:
    """The rate [Hz] the task node ticks at from scans with these header stamps (with `tick_at_dt`,
    after its decimation by stamp), and a note when that is not the trained 1/dt."""
    dec = ScanDecimator(tick_min_interval_ns(dt_s) if tick_at_dt else 0)
    used = [t for t in stamps_ns if not dec.skip(t)]
    span_s = (used[-1] - used[0]) * 1e-9 if len(used) > 1 else 0.0
    if span_s <= 0:
        return 0.0, "; the scans' stamps do not advance"
    rate = (len(used) - 1) / span_s
    if rate < 0.9 / dt_s:
        return rate, f"; below 1/dt = {1 / dt_s:g} Hz: a lidar period that does not divide dt, or scans lost"
    if rate > 1.1 / dt_s:
        return rate, f"; above 1/dt = {1 / dt_s:g} Hz: the policies were trained at dt = {dt_s:g} s (tick_at_dt)"
    return rate, ""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield preflight", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default=core_config.config_path("rosbot_xl.yaml"))
    p.add_argument("--policy", default=None, help="folder with task.pt / supervisor.pt (default: policies/<env>/ours)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for topics")
    p.add_argument("--no-topics", action="store_true", help="check only the profile and policy files")
    args = p.parse_args(argv)
    results: list[tuple[str, bool, str]] = []
    try:
        params = load_profile(args.profile, "shield")
        cfg = profile_config(params)
        from ..ros import parameters  # noqa: PLC0415

        parameters.lidar_mount(params)  # the mounting values, refused by name as the nodes would
        for node in ("task_policy", "supervisor"):  # their sections are checked the same way
            try:
                profile_config(load_profile(args.profile, node))
            except ValueError as exc:
                raise ValueError(f"{args.profile}, section {node}: {exc}") from None
        results.append(("profile", True, args.profile))
    except (OSError, ValueError, yaml.YAMLError) as exc:
        results.append(("profile", False, str(exc)))
        params, cfg = {}, None
    if cfg is not None:
        policy = args.policy or os.path.join(core_config.share_dir(), "policies", cfg.world.env, "ours")
        results += check_policies(policy, cfg)
        results += check_solver({**params, **bringup.graph(policy, sim=False)["shield_node"]}, cfg)
        if not args.no_topics:
            decimate = bool(load_profile(args.profile, "task_policy").get("tick_at_dt", True))
            results += check_topics(params, cfg, args.timeout, decimate)
    for name, ok, text in results:
        print(f"[{'PASS' if ok else 'FAIL'}] {name}: {text}")
    failed = [n for n, ok, _ in results if not ok]
    print(json_line({"preflight": "pass" if not failed else "fail", "failed": failed}))
    return 0 if not failed else 1
