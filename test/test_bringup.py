"""The real-robot path rehearsed in simulation: README steps 3-5 against rosbot_sim_node in the
robot profile (preflight, `dynshield bringup`, a goal on /goal_pose), and bringup's supervision."""
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from conftest import unique_domain_id  # noqa: E402
from geometry_msgs.msg import PoseStamped, Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from dynshield_ros.cli import bringup  # noqa: E402
from dynshield_ros.cli.graph import node_command, start, stop_processes  # noqa: E402
from dynshield_ros.cli.preflight import load_profile  # noqa: E402
from dynshield_ros.core import config as core_config  # noqa: E402
from dynshield_ros.core.world import World  # noqa: E402
from dynshield_ros.ros import convert, qos  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROFILE = os.path.join(ROOT, "config", "rosbot_xl.yaml")
POLICY = os.path.join(ROOT, "policies", "env1", "ours")
SEED = 3


def _env(domain: int) -> dict:
    return {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
            "PYTHONUNBUFFERED": "1"}


def _cli(*args: str, env: dict, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dynshield_ros.cli", *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True, **kw)


class _Lines:
    """Reads a process's output in a thread, keeps every line."""

    def __init__(self, proc):
        self.lines: list[str] = []
        self._t = threading.Thread(target=lambda: [self.lines.append(ln.rstrip("\n")) for ln in proc.stdout],
                                   daemon=True)
        self._t.start()

    def wait_for(self, pattern: str, timeout_s: float) -> str | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            hit = next((ln for ln in self.lines if re.search(pattern, ln)), None)
            if hit:
                return hit
            time.sleep(0.1)
        return None


def _profile_cfg():
    p = load_profile(PROFILE)
    return core_config.from_dict({s: {k.split(".", 1)[1]: v for k, v in p.items() if k.startswith(s + ".")}
                                  for s in ("robot", "lidar", "world")}, core_config.default_config())


def _fails_for_rate_alone(line: str) -> bool:
    """Whether a preflight FAIL line is the scan check failing only for its rate (below the
    `need ≥` it names, in wall-clock arrivals or by stamps), not for the stamps' age or anything else."""
    m = re.match(r"scan /scan: .* ([\d.]+) Hz, loop ([\d.]+) Hz \(need ≥ ([\d.]+)", line)
    if not m or "the shield would stop" in line or "do not advance" in line:
        return False
    rate, loop, need = float(m[1]), float(m[2]), float(m[3])
    return min(rate, loop) < need and min(rate, loop) >= need / 2  # a tick or two missed, not a stalled lidar


def test_the_robot_path_rehearsed_in_simulation(ros_context):
    """README steps 3-5, literally: the simulator in the robot profile stands in for the drivers;
    preflight passes, bringup starts the three nodes, a goal sent on /goal_pose (transient local,
    odom) is reached and the task node publishes zero there."""
    domain = int(os.environ["ROS_DOMAIN_ID"])
    env = _env(domain)
    sim = start(node_command("rosbot_sim_node", {"robot_profile": True, "mode": "realtime", "seed": SEED},
                             (PROFILE,)), env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    procs = [sim]
    try:
        # step 3: preflight against it
        pre = subprocess.run([sys.executable, "-m", "dynshield_ros.cli", "preflight", "--profile", PROFILE,
                              "--policy", POLICY], env=env, capture_output=True, text=True, timeout=120)
        print(pre.stdout)
        # every check passes but the scan rate, which is the simulator's wall-clock rate: a loaded
        # test machine may make it miss a tick (preflight is right to fail it then; this test is not
        # about the machine's speed), so a scan that fails for its rate alone is let through
        fails = re.findall(r"^\[FAIL\] (.*)$", pre.stdout, re.M)
        slow = [f for f in fails if _fails_for_rate_alone(f)]
        assert pre.returncode == (1 if fails else 0) and fails == slow, pre.stdout + pre.stderr
        assert re.search(r"\[PASS\] odom /odometry/filtered", pre.stdout)
        assert re.search(r"\[(PASS|FAIL)\] scan /scan: .*stamps [+-]0\.\d+ s behind this clock", pre.stdout)
        # step 4: bringup
        up = _cli("bringup", "--profile", PROFILE, "--policy", POLICY, env=env)
        procs.append(up)
        out = _Lines(up)
        assert out.wait_for(r"^bringup: started task_policy_node .*supervisor_node .*shield_node", 30), out.lines
        # step 5: a goal in the odom frame, transient local; the world's own first goal is a free point
        world = World(_profile_cfg())
        first = world.reset(SEED)
        goal = first.goal
        world.close()
        import rclpy  # noqa: PLC0415

        node = rclpy.create_node("rehearsal", context=ros_context)
        poses, task_cmds = [], []
        node.create_subscription(Odometry, "/odometry/filtered", lambda m: poses.append(convert.odom_to_pose(m)),
                                 qos.ODOM_QOS)
        node.create_subscription(Twist, "/task/cmd_vel", lambda m: task_cmds.append(convert.twist_to_vel(m)),
                                 qos.CMD_QOS)
        pub = node.create_publisher(PoseStamped, "/goal_pose", qos.GOAL_QOS)
        pub.publish(convert.make_goal_msg(goal, node.get_clock().now().to_msg(), "odom"))
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        tol = _profile_cfg().world.goal_tolerance_m
        reached_at = None
        t_goal = time.monotonic()
        end = t_goal + 90
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
            if poses and reached_at is None and math.dist(poses[-1][:2], goal) <= tol:
                reached_at = len(task_cmds)
                print(f"rehearsal: goal {np.round(goal, 3).tolist()} reached {time.monotonic() - t_goal:.1f} s after "
                      f"it was sent, at pose {np.round(poses[-1], 3).tolist()}")
            if reached_at is not None and len(task_cmds) >= reached_at + 3:
                break
        print("\n".join(out.lines[-40:]))
        assert poses, "no odometry from the simulator"
        assert reached_at is not None, f"goal {goal.tolist()} not reached; last pose {poses[-1].tolist()}"
        assert np.allclose(task_cmds[-1], 0.0), f"task command at the goal {task_cmds[-1].tolist()}: expected zero"
        print(f"rehearsal: task command there {task_cmds[-1].tolist()}")
        assert "collision" not in "\n".join(ln for ln in out.lines if ln.startswith("[rosbot_sim"))
        node.destroy_node()
    finally:
        stop_processes(procs)
        print((sim.stdout.read() or "")[-3000:])


def test_bringup_sim_runs_in_realtime_and_stops_cleanly():
    env = _env(unique_domain_id())
    up = _cli("bringup", "--sim", "--duration", "30", env=env)
    out = _Lines(up)
    rc = up.wait(timeout=90)
    text = "\n".join(out.lines)
    assert rc == 0, text[-3000:]
    assert re.search(r"^bringup: started rosbot_sim_node .*task_policy_node .*supervisor_node .*shield_node", text,
                     re.M)
    for name in ("rosbot_sim_node", "task_policy_node", "supervisor_node", "shield_node"):
        assert re.search(rf"^\[{name}\] ", text, re.M), f"no output of {name}"
    assert re.search(r"^\[supervisor_node\] .*loaded \S*policies/env1/ours/supervisor.pt \(method ours, env env1.*"
                     r"manifest verified\)", text, re.M), "the supervisor does not say which policy it drives with"
    assert "bringup: --duration 30 s: stopped rosbot_sim_node, task_policy_node, supervisor_node, shield_node" in text
    assert "Traceback" not in text


def _bringup_sim() -> tuple[subprocess.Popen, _Lines, dict[str, int]]:
    """`dynshield bringup --sim` started, with its output and each node's pid (from its first line)."""
    up = _cli("bringup", "--sim", env=_env(unique_domain_id()))
    out = _Lines(up)
    line = out.wait_for(r"^bringup: started ", 30)
    assert line, out.lines
    return up, out, {n: int(p) for n, p in re.findall(r"(\w+_node) \(pid (\d+)\)", line)}


def _all_gone(pids) -> None:
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)  # the process group is gone


def test_killing_one_node_stops_the_rest_and_names_it():
    up, out, pids = _bringup_sim()
    time.sleep(3)
    os.killpg(pids["shield_node"], signal.SIGKILL)
    rc = up.wait(timeout=30)
    text = "\n".join(out.lines)
    assert rc == 1, text[-2000:]
    assert re.search(r"error: shield_node exited with code -9; stopped rosbot_sim_node, task_policy_node, "
                     r"supervisor_node", text), text[-2000:]
    _all_gone(pids.values())


def test_bringup_graph_and_bad_arguments(tmp_path, capsys):
    nodes = bringup.graph(POLICY, sim=False)
    assert list(nodes) == ["task_policy_node", "supervisor_node", "shield_node"]
    assert nodes["task_policy_node"]["policy_path"].endswith("env1/ours/task.pt")
    assert nodes["shield_node"] == {}
    # a folder whose config records a method without a supervisor: the pre-tuned shield
    (tmp_path / "task.pt").write_bytes(b"")
    (tmp_path / "config.json").write_text('{"method": "mpc_tuned"}')
    nodes = bringup.graph(str(tmp_path), sim=True)
    assert list(nodes) == ["rosbot_sim_node", "task_policy_node", "shield_node"]
    assert nodes["shield_node"] == {"mode": "tuned"}
    (tmp_path / "config.json").write_text('{"method": "sac_pid"}')  # trained with no shield at all
    assert bringup.graph(str(tmp_path), sim=False)["shield_node"] == {"mode": "tuned"}
    # anything else keeps the supervisor, whose node then refuses the missing file by name, rather
    # than the robot quietly running behind another shield: a manifest that lists supervisor.pt, a
    # config of a supervised method, an unreadable config, no config
    with_sup = ["task_policy_node", "supervisor_node", "shield_node"]
    (tmp_path / "manifest.json").write_text('{"sha256": {"task.pt": "0", "supervisor.pt": "0"}}')
    assert list(bringup.graph(str(tmp_path), sim=False)) == with_sup
    (tmp_path / "manifest.json").unlink()
    for config in ('{"method": "ours"}', '{"method": "ours_v2"}', '{"method": "ours"', None):
        if config is None:
            (tmp_path / "config.json").unlink()
        else:
            (tmp_path / "config.json").write_text(config)
        assert list(bringup.graph(str(tmp_path), sim=False)) == with_sup, config
    assert bringup.main(["--profile", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml does not exist" in capsys.readouterr().err
    assert bringup.main(["--duration", "0"]) == 2
    assert "--duration 0.0: expected seconds > 0" in capsys.readouterr().err


def test_ctrl_c_stops_every_node():
    up, out, pids = _bringup_sim()
    time.sleep(2)
    os.killpg(up.pid, signal.SIGINT)
    assert up.wait(timeout=30) == 0, "\n".join(out.lines[-20:])
    assert out.wait_for(r"^bringup: SIGINT: stopped rosbot_sim_node, task_policy_node, supervisor_node, shield_node", 5)
    _all_gone(pids.values())
