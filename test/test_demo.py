"""`dynshield demo` end to end at small size: separate processes, outputs, and a clean Ctrl-C."""
import json
import os
import signal
import subprocess
import sys
import time

from dynshield_ros.core.config import default_config
from dynshield_ros.recording import read_info, read_messages
from conftest import unique_domain_id
from policy_files import make_policy_files


def _env():
    return dict(os.environ, ROS_DOMAIN_ID=str(unique_domain_id()), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")


def _node_processes(domain_id: str) -> list[int]:
    """Live node processes started with this ROS_DOMAIN_ID (other tests use other domains)."""
    out = subprocess.run(["pgrep", "-f", "dynshield_ros.nodes"], capture_output=True, text=True).stdout.split()
    mine = []
    for pid in map(int, out):
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                if f"ROS_DOMAIN_ID={domain_id}".encode() in f.read().split(b"\0"):
                    mine.append(pid)
        except OSError:
            pass
    return mine


def _demo(pol: str, out, steps: int) -> dict:
    r = subprocess.run([sys.executable, "-m", "dynshield_ros.cli", "demo", "--policy", pol, "--steps", str(steps),
                        "--out", str(out), "--timeout", "240"], env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _trajectory(path) -> list[tuple[int, float, float]]:
    return [(t, m.pose.pose.position.x, m.pose.pose.position.y) for _topic, m, t in read_messages(path, ["/odom"])]


def test_demo_runs_the_graph_and_writes_outputs(tmp_path):
    pol = make_policy_files(str(tmp_path / "pol"), default_config("env1"))
    out = tmp_path / "out"
    summary = _demo(pol, out, 40)
    assert summary["steps"] == 40 and summary["stopped_by"] == "steps"
    assert summary["shield_solve_ms_median"] > 0
    assert (out / "demo.png").stat().st_size > 10_000
    info = read_info(out / "demo.mcap")
    assert info.complete
    for topic in ("/scan", "/odom", "/task/cmd_vel", "/shield/weights", "/cmd_vel"):
        assert info.topics[topic].count >= 40, topic  # a deep-queued recorder loses none
    # lockstep: a second run is the same run, tick for tick, and so is its tally
    again = _demo(pol, tmp_path / "again", 40)
    for key in ("steps", "episodes", "goals", "collisions", "stuck"):
        assert again[key] == summary[key], key
    assert _trajectory(out / "demo.mcap") == _trajectory(tmp_path / "again" / "demo.mcap")


def test_demo_ctrl_c_stops_children_and_still_writes(tmp_path):
    pol = make_policy_files(str(tmp_path / "pol"), default_config("env1"))
    out = tmp_path / "out"
    env = _env()
    proc = subprocess.Popen([sys.executable, "-m", "dynshield_ros.cli", "demo", "--policy", pol, "--steps", "100000",
                             "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(12)
    assert len(_node_processes(env["ROS_DOMAIN_ID"])) == 4
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert stdout.strip(), f"rc {proc.returncode}\n{stderr[-3000:]}"
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["stopped_by"] == "interrupted"
    # exit code 1 only when the interrupt came before the first step (a slow start on a busy machine)
    assert proc.returncode == (0 if summary["steps"] > 0 else 1), stderr[-3000:]
    assert (out / "demo.mcap").exists() and (out / "demo.png").exists()
    time.sleep(0.5)
    assert _node_processes(env["ROS_DOMAIN_ID"]) == [], "orphan node processes"
