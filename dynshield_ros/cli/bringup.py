"""`dynshield bringup`: the control loop's nodes on a robot, started and stopped together.

    dynshield bringup --profile config/rosbot_xl.yaml --policy policies/env1/ours
    dynshield bringup --sim                      # the same, against rosbot_sim_node in the robot profile
    dynshield bringup --sim --duration 30        # stop after 30 s (a rehearsal)

Starts task_policy_node, supervisor_node and shield_node, each with `--params-file PROFILE` and
its policy file. A policy folder without a supervisor (`mpc_tuned`, the `sac*` baselines) starts
no supervisor_node, and its shield runs `mode:=tuned`, the pre-tuned shield, which needs no
weights (`mpc_tuned` was trained behind it; the `sac*` policies were trained with no shield, and
on a robot they get this one). With --sim also
rosbot_sim_node with the same profile and `robot_profile:=true` (it then publishes what the
robot's drivers do and takes goals only from /goal_pose). Every line the nodes print is prefixed
with the node's name. When one node exits, the others are stopped and bringup exits 1 naming it;
Ctrl-C (or SIGTERM, or --duration) stops all of them and exits 0. `launch/rosbot_xl.launch.py`
is the same graph for `ros2 launch` on a Jazzy install.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time

from ..core import config as core_config
from ..core import manifest
from .graph import node_command, start, stop_processes

POLL_S = 0.1


def graph(policy: str, sim: bool, env: str | None = None, seed: int = 0) -> dict[str, dict]:
    """executable -> its -p parameters (after the profile), in start order; see the doc for the
    policy folder without a supervisor (`manifest.supervised`)."""
    nodes: dict[str, dict] = {}
    if sim:
        nodes["rosbot_sim_node"] = {"robot_profile": True, "mode": "realtime", "seed": seed,
                                    **({"world.env": env} if env else {})}
    nodes["task_policy_node"] = {"policy_path": os.path.join(policy, "task.pt")}
    if manifest.supervised(policy):
        nodes["supervisor_node"] = {"policy_path": os.path.join(policy, "supervisor.pt")}
        nodes["shield_node"] = {}
    else:
        nodes["shield_node"] = {"mode": "tuned"}
    return nodes


def _forward(name: str, stream, out, lock: threading.Lock) -> None:
    """Copy a node's output to `out`, each line prefixed with [name]."""
    for raw in iter(stream.readline, b""):
        line = raw.decode("utf-8", "replace").rstrip("\n")
        with lock:
            print(f"[{name}] {line}", file=out, flush=True)
    stream.close()


class _Stop:
    """SIGINT/SIGTERM set a flag the supervising loop reads."""

    def __init__(self):
        self.signal: str | None = None

    def __call__(self, signum, _frame) -> None:
        self.signal = self.signal or signal.Signals(signum).name


def run(nodes: dict[str, dict], profile: str, duration_s: float | None = None, out=sys.stdout,
        env: dict | None = None) -> int:
    """Start `nodes` (graph()) with the profile, forward their output, supervise them; see the doc."""
    env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}  # lines as they are printed
    lock = threading.Lock()
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    procs: dict[str, subprocess.Popen] = {}
    threads = []
    try:
        for name, params in nodes.items():
            p = start(node_command(name, params, (profile,)), env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            procs[name] = p
            t = threading.Thread(target=_forward, args=(name, p.stdout, out, lock), daemon=True)
            t.start()
            threads.append(t)
        with lock:
            print(f"bringup: started {', '.join(f'{n} (pid {p.pid})' for n, p in procs.items())} "
                  f"with {profile}", file=out, flush=True)
        t0 = time.monotonic()
        dead = None
        while dead is None and stop.signal is None:
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                stop.signal = f"--duration {duration_s:g} s"
                break
            dead = next(((n, p.returncode) for n, p in procs.items() if p.poll() is not None), None)
            time.sleep(POLL_S)
    finally:
        stop_processes(list(procs.values()))
        for t in threads:
            t.join(timeout=2.0)
        for s, h in old.items():
            signal.signal(s, h)
    if dead is not None:
        name, rc = dead
        others = [n for n in procs if n != name]
        print(f"error: {name} exited with code {rc}; stopped {', '.join(others) or 'nothing else'}",
              file=sys.stderr)
        return 1
    print(f"bringup: {stop.signal}: stopped {', '.join(procs)}", file=out, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bringup", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    share = core_config.share_dir()
    p.add_argument("--profile", default=os.path.join(share, "config", "rosbot_xl.yaml"),
                   help="ROS parameters file for every node (default: the installed config/rosbot_xl.yaml)")
    p.add_argument("--policy", default=os.path.join(share, "policies", "env1", "ours"),
                   help="folder with task.pt (and supervisor.pt); default: policies/env1/ours")
    p.add_argument("--sim", action="store_true", help="also start rosbot_sim_node in the robot profile")
    p.add_argument("--env", default=None, choices=core_config.ENVIRONMENTS, help="--sim: the simulated world")
    p.add_argument("--seed", type=int, default=0, help="--sim: the world's seed")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop everything after S seconds")
    args = p.parse_args(argv)
    for path, what in ((args.profile, "--profile"), (os.path.join(args.policy, "task.pt"), "--policy")):
        if not os.path.isfile(path):
            print(f"error: {what}: {path} does not exist", file=sys.stderr)
            return 2
    if args.duration is not None and not args.duration > 0:
        print(f"error: --duration {args.duration}: expected seconds > 0", file=sys.stderr)
        return 2
    return run(graph(args.policy, args.sim, args.env, args.seed), args.profile, args.duration)
