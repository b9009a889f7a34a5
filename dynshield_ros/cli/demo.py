"""`dynshield demo`: the shielded policies drive the simulated ROSbot XL through the node graph.

Starts rosbot_sim_node (lockstep), task_policy_node, supervisor_node and shield_node as separate
processes (`--in-process`: all in this process on a multi-threaded executor), runs until N goals
or M steps, and prints goals, collisions, their ratio, the shield's solve-time statistics and
fallbacks. Writes an MCAP recording of the run and a PNG like the paper's real-robot figure: the
trajectory with obstacles and goals, and the supervisor's obstacle weights and R0 over time.
A policy folder without a supervisor (`mpc_tuned`, `sac*`) runs, unless `--mode` says otherwise,
behind the tuned shield, with no supervisor_node, as bringup runs it on the robot. Ends
cleanly, also on Ctrl-C (children are stopped, outputs still written).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from ..core import config as core_config
from . import bringup, json_line, positive_int
from .demo_figure import counted
from .graph import node_command, start, stop_processes

NODES = {  # executable module -> node-specific parameters
    # /cmd_vel is TwistStamped with the stamp of the scan it answers: the simulator steps only on the
    # answer to its latest observation, so a shield that answers a repeated first observation twice
    # steps it once. The task command and the weights carry no stamp: a task or supervisor node
    # answering the repeat too late would have its answer paired with the next scan, so the repeat
    # waits 5 s (a loaded machine's first tick takes well under that; a lost first scan costs 5 s)
    "rosbot_sim_node": {"mode": "lockstep", "goal_every_tick": True, "min_scan_subscribers": 4,
                        "cmd_vel_stamped": True, "lockstep_timeout_s": 5.0},
    "task_policy_node": {"goal_per_tick": True, "cmd_vel_stamped": True},
    "supervisor_node": {"cmd_vel_stamped": True},
    "shield_node": {"cmd_vel_stamped": True, "cmd_vel_stamp": "scan"},
}
# Lockstep: the simulator waits for the loop, so the nodes' wall-clock deadlines (made for a robot
# at 5 Hz) would only let a loaded machine change the run, a late tick becoming a fallback. They are
# widened here, to well above the simulator's start-up repeat (lockstep_timeout_s, 5 s), so that no
# node acts on its own before the simulator has repeated a lost first observation. The shield's
# tests hold them at their real-time defaults.
LOCKSTEP_WAIT_S = 10.0
WALL_DEADLINES = {
    "rosbot_sim_node": {},
    "task_policy_node": {k: LOCKSTEP_WAIT_S for k in ("scan_timeout_s", "odom_timeout_s", "cmd_vel_timeout_s")},
    "supervisor_node": {k: LOCKSTEP_WAIT_S for k in ("scan_timeout_s", "odom_timeout_s", "task_timeout_s",
                                                     "cmd_vel_timeout_s")},
    "shield_node": {**{k: LOCKSTEP_WAIT_S for k in ("scan_timeout_s", "odom_timeout_s", "weights_timeout_s")},
                    # a tick waits up to LOCKSTEP_WAIT_S for its weights: its task command may not be older
                    "velocity_timeout_s": 2 * LOCKSTEP_WAIT_S,
                    "shield.time_budget_s": 1.0, "pair_window_s": 1.0},  # both at the top of their range
}


def resolve_mode(args) -> str:
    """Set args.mode (unless given: as bringup runs the policy folder, `dynamic` with a supervisor,
    `tuned` without one) and args.supervisor; returns what is wrong with the folder, or ''."""
    nodes = bringup.graph(args.policy, sim=False)
    args.mode = args.mode or nodes["shield_node"].get("mode", "dynamic")
    args.supervisor = args.mode == "dynamic" and "supervisor_node" in nodes
    if args.supervisor and not os.path.exists(os.path.join(args.policy, "supervisor.pt")):
        return (f"no supervisor.pt in {args.policy}, and its config.json does not record a method trained without "
                "one (mpc_tuned, sac*); pass the folder with it, or --mode tuned or passthrough")
    return ""


def node_params(args, name: str) -> dict:
    # world.* is declared by the simulator and the policy nodes; the shield has no environment
    p = {**({"world.env": args.env} if name != "shield_node" else {}), **NODES[name], **WALL_DEADLINES[name]}
    if name == "rosbot_sim_node":
        p["seed"] = args.seed
        if args.mode == "passthrough" or not args.supervisor:
            p["min_scan_subscribers"] = 3
    if name in ("task_policy_node", "supervisor_node"):
        p["policy_path"] = os.path.join(args.policy, "task.pt" if name == "task_policy_node" else "supervisor.pt")
    if name == "supervisor_node" and args.weight_smoothing:
        p["shield.weight_smoothing"] = args.weight_smoothing
    if name == "shield_node":
        p["mode"] = args.mode
        if args.supervisor:  # the tick waits for the weights (without a supervisor they never come)
            p["weights_wait_s"] = LOCKSTEP_WAIT_S
    return p


def run_metadata(args, config_files: list[str]) -> dict:
    """What the demo run is (recorded in demo.mcap and summary.json): its arguments, the code, and
    the config the nodes resolve (defaults, their config files, the section parameters given above)."""
    files = [f for f in config_files if os.path.exists(f)]
    overrides: dict = {}
    for name in graph_nodes(args):
        for key, value in node_params(args, name).items():
            section, _, field_name = key.partition(".")
            if section in core_config.SECTIONS and field_name:
                overrides.setdefault(section, {})[field_name] = value
    cfg = core_config.load_config(*files, overrides=overrides)
    return {"source": "dynshield demo", "env": args.env, "seed": args.seed, "mode": args.mode,
            "policy": args.policy, "weight_smoothing": args.weight_smoothing,
            "code_version": core_config.code_version(), "config": cfg.to_dict()}


def graph_nodes(args) -> list[str]:
    names = ["rosbot_sim_node", "task_policy_node", "shield_node"]
    if args.supervisor:
        names.insert(2, "supervisor_node")
    return names


def start_processes(args, env: dict) -> list[subprocess.Popen]:
    procs = []
    for name in graph_nodes(args):
        cmd = node_command(name, node_params(args, name))
        procs.append(start(cmd, env, stdout=subprocess.DEVNULL if not args.verbose else None,
                           stderr=None if args.verbose else subprocess.PIPE))
    return procs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="env1", choices=core_config.ENVIRONMENTS)
    p.add_argument("--goals", type=positive_int, default=10, help="stop after this many goals")
    p.add_argument("--steps", type=positive_int, default=1000, help="stop after this many control steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default=None, help="folder with task.pt/supervisor.pt (default: policies/<env>/ours)")
    p.add_argument("--mode", default=None, choices=["dynamic", "tuned", "passthrough"],
                   help="shield mode (default: as bringup runs the policy folder, dynamic with a supervisor, "
                        "tuned without one)")
    p.add_argument("--weight-smoothing", type=float, default=0.0, metavar="ALPHA",
                   help="low-pass the supervisor's weights (shield.weight_smoothing, 0 to 0.99; 0: as trained)")
    p.add_argument("--out", default="demo_out", help="folder for demo.mcap, demo.png, summary.json")
    p.add_argument("--in-process", action="store_true", help="all nodes in this process (multi-threaded executor)")
    p.add_argument("--timeout", type=float, default=600.0, help="wall-clock limit [s]")
    p.add_argument("--verbose", action="store_true", help="show the nodes' output")
    args = p.parse_args(argv)
    args.policy = args.policy or os.path.join(core_config.share_dir(), "policies", args.env, "ours")
    if not os.path.exists(os.path.join(args.policy, "task.pt")):
        print(f"error: no task policy in {args.policy}; train one (dynshield train) or pass --policy", file=sys.stderr)
        return 2
    problem = resolve_mode(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:  # the config's own range check, the one the supervisor node applies
        core_config.from_dict({"shield": {"weight_smoothing": args.weight_smoothing}})
    except ValueError as exc:
        print(f"error: --weight-smoothing: {exc}", file=sys.stderr)
        return 2
    if args.weight_smoothing and not args.supervisor:
        print(f"error: --weight-smoothing {args.weight_smoothing}: expected a supervisor to smooth "
              f"(the dynamic shield and {os.path.join(args.policy, 'supervisor.pt')})", file=sys.stderr)
        return 2
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from ..ros.parameters import default_config_files  # noqa: PLC0415 (rclpy only when running)
    from .demo_monitor import run_graph  # noqa: PLC0415

    # the config the nodes resolve (the simulator's step length among it): the same files
    meta = run_metadata(args, default_config_files())
    params = {name: node_params(args, name) for name in graph_nodes(args)}
    summary = run_graph(args, meta, params, start_processes, stop_processes)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "summary.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=2)
    print(f"{args.env}: {summary['steps']} steps, {counted(summary['goals'], 'goal')}, "
          f"{counted(summary['collisions'], 'collision')}, "
          f"ratio {summary['goals_to_collisions']:.2f}, shield solve median {summary['shield_solve_ms_median']:.3g} ms "
          f"(p99 {summary['shield_solve_ms_p99']:.3g}), fallbacks {summary['shield_fallbacks']}")
    print(f"recording: {summary['recording']}\nfigure:    {summary['figure']}")
    print(json_line(summary))
    return 0 if summary["steps"] > 0 else 1
