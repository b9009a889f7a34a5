"""`dynshield demo` end to end at small size: separate processes, outputs, and a clean Ctrl-C."""
import json
import os
import signal
import subprocess
import sys
import time

from conftest import unique_domain_id
from policy_files import make_policy_files

from dynshield_ros.cli import replay
from dynshield_ros.cli.demo_monitor import PublishTimes, stop_point
from dynshield_ros.core.config import default_config
from dynshield_ros.ros.recording import read_info, read_messages

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


def _demo(pol: str, out, steps: int, *extra: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "dynshield_ros.cli", "demo", "--policy", pol, "--steps", str(steps),
                        "--out", str(out), "--timeout", "240", *extra], env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    # a clean end: no callback left to fail on a destroyed handle, nothing unhandled
    assert "never retrieved" not in r.stderr and "Traceback" not in r.stderr, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _trajectory(path) -> dict[int, tuple[float, float]]:
    """Pose by sim time (a first observation the simulator had to repeat appears twice)."""
    return {t: (m.pose.pose.position.x, m.pose.pose.position.y) for _topic, m, t in read_messages(path, ["/odom"])}


def test_stop_point_is_decided_by_sim_time_whatever_arrives_first():
    dt = 200
    assert stop_point([], 1000, goals=2, steps=10, dt_ns=dt) is None
    assert stop_point([400, 800], 800, goals=2, steps=10, dt_ns=dt) == (800, "goals")
    assert stop_point([800, 400, 1200], 1200, goals=2, steps=10, dt_ns=dt) == (800, "goals")  # by time, not arrival
    assert stop_point([400], 2000, goals=2, steps=10, dt_ns=dt) == (2000, "steps")
    # the second goal is past the step limit: the run stops at the limit, even if that goal is seen first
    assert stop_point([400, 2400], 1800, goals=2, steps=10, dt_ns=dt) is None
    assert stop_point([400, 2400], 2000, goals=2, steps=10, dt_ns=dt) == (2000, "steps")
    assert stop_point([400, 2000], 2000, goals=2, steps=10, dt_ns=dt) == (2000, "goals")


def test_a_stampless_message_gets_the_sim_time_of_the_clock_published_before_it():
    got = []
    times = PublishTimes()
    times.put(50, lambda t: got.append(("before any clock", t)))
    times.clock(100, 0)              # tick 0's /clock, sent at wall 100
    times.put(130, lambda t: got.append(("answer to tick 0", t)))  # after the newest clock: waits
    assert got == [("before any clock", 0)]
    times.clock(200, 200_000_000)    # tick 1's /clock releases it at tick 0
    times.put(150, lambda t: got.append(("taken late, sent in tick 0", t)))  # the race the old rule lost
    times.put(230, lambda t: got.append(("answer to tick 1", t)))
    times.flush()
    assert got[1:] == [("answer to tick 0", 0), ("taken late, sent in tick 0", 0),
                       ("answer to tick 1", 200_000_000)]
    assert times.sim_at(99) == 0 and times.sim_at(200) == 200_000_000


def test_demo_refuses_a_limit_below_one():
    r = subprocess.run([sys.executable, "-m", "dynshield_ros.cli", "demo", "--goals", "0"], env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--goals" in r.stderr and "expected 1 or more" in r.stderr


def test_weight_smoothing_goes_to_the_supervisor_node_only_and_is_range_checked(capsys):
    from argparse import Namespace  # noqa: PLC0415

    from dynshield_ros.cli import demo  # noqa: PLC0415

    args = Namespace(env="env1", seed=0, mode="dynamic", supervisor=True, policy="p", weight_smoothing=0.8)
    params = {n: demo.node_params(args, n) for n in demo.NODES}
    assert params["supervisor_node"]["shield.weight_smoothing"] == 0.8
    assert not any("shield.weight_smoothing" in params[n] for n in demo.NODES if n != "supervisor_node")
    for bad in (["--weight-smoothing", "1.5"], ["--weight-smoothing", "0.5", "--mode", "tuned"]):
        assert demo.main(bad) == 2
        assert "--weight-smoothing" in capsys.readouterr().err


def test_the_demo_runs_a_policy_folder_as_bringup_does(tmp_path, capsys):
    """Without --mode: the dynamic shield and the supervisor for a folder with one, the tuned shield
    and no supervisor for one without (mpc_tuned); a folder whose config has a supervisor but whose
    supervisor.pt is missing is refused by name, before anything starts."""
    from argparse import Namespace  # noqa: PLC0415

    from dynshield_ros.cli import demo  # noqa: PLC0415

    shipped = os.path.join(ROOT, "policies", "env1")
    for folder, mode, want in (("ours", None, ("dynamic", True)), ("mpc_tuned", None, ("tuned", False)),
                               ("mpc_tuned", "dynamic", ("dynamic", False)), ("ours", "passthrough", ("passthrough", False))):
        args = Namespace(policy=os.path.join(shipped, folder), mode=mode)
        assert demo.resolve_mode(args) == "" and (args.mode, args.supervisor) == want, (folder, mode)
        assert demo.graph_nodes(args) == ["rosbot_sim_node", "task_policy_node"] + (
            ["supervisor_node"] if want[1] else []) + ["shield_node"]
    (tmp_path / "task.pt").write_bytes(b"")
    (tmp_path / "config.json").write_text('{"method": "ours"}')
    assert demo.main(["--policy", str(tmp_path)]) == 2
    assert f"no supervisor.pt in {tmp_path}, and its config.json does not record" in capsys.readouterr().err
    (tmp_path / "config.json").unlink()  # a bare folder: the same, not a dynamic shield without weights
    assert demo.main(["--policy", str(tmp_path)]) == 2
    assert f"no supervisor.pt in {tmp_path}" in capsys.readouterr().err


def test_demo_runs_the_graph_and_writes_outputs(tmp_path):
    pol = make_policy_files(str(tmp_path / "pol"), default_config("env1"))
    out = tmp_path / "out"
    summary = _demo(pol, out, 40)
    assert summary["steps"] == 40 and summary["stopped_by"] == "steps"
    assert summary["shield_solve_ms_median"] > 0
    assert (out / "demo.png").stat().st_size > 10_000
    info = read_info(out / "demo.mcap")
    assert info.complete
    # the run is recorded in full: what the nodes resolved (the shield's widened lockstep budget too)
    assert info.run["seed"] == summary["seed"] and info.run["code_version"] == summary["code_version"]
    assert info.run["config"] == summary["config"] and summary["config"]["world"]["env"] == "env1"
    assert summary["config"]["shield"]["time_budget_s"] == 1.0
    for topic in ("/scan", "/odom", "/task/cmd_vel", "/shield/weights", "/cmd_vel"):
        assert info.topics[topic].count >= 40, topic  # a deep-queued recorder loses none
    # each tick's task command, weights and shielded command are recorded at that tick's sim time
    # (by when they were sent), so the shield re-run offline on the recording gives what it did
    per_tick: dict[int, list[str]] = {}
    loop = ["/scan", "/task/cmd_vel", "/shield/weights", "/cmd_vel"]
    for topic, _m, t in read_messages(out / "demo.mcap", loop):
        per_tick.setdefault(t, []).append(topic)
    last = max(per_tick)
    if per_tick[last] == ["/scan"]:
        del per_tick[last]  # the stopping tick's answer may come after the stop
    # the simulator may have published the first observation again while the graph came up; the
    # shield answers a repeat or drops an answer that came after the next repeat (it pairs each
    # scan with the task command and weights sent for it), but never commands without all three
    first = per_tick[0]
    assert set(first) == set(loop) and 1 <= first.count("/cmd_vel") <= min(first.count(t) for t in loop[:3]), first
    bad = {t: v for t, v in per_tick.items() if t > 0 and sorted(v) != sorted(loop)}
    assert not bad, (bad, sorted(per_tick)[-3:])
    res = replay.reshield(str(out / "demo.mcap"), "dynamic")
    assert res["steps"] >= 40 and res["frac_differ"] == 0.0, res
    # lockstep: a second run is the same run, tick for tick, and so is its tally, also with all
    # the nodes in one process on a multi-threaded executor
    again = _demo(pol, tmp_path / "again", 40, "--in-process")
    assert again["in_process"] and again["stopped_by"] == "steps"
    for key in ("steps", "episodes", "goals", "collisions", "stuck"):
        assert again[key] == summary[key], key
    assert _trajectory(out / "demo.mcap") == _trajectory(tmp_path / "again" / "demo.mcap")


def _wait_for_sim_time(env: dict, seconds: float, timeout_s: float) -> bool:
    """Spin a probe on the demo's domain until its /clock reaches `seconds` (the loop is running)."""
    import rclpy  # noqa: PLC0415
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415
    from rosgraph_msgs.msg import Clock  # noqa: PLC0415

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    try:
        node = rclpy.create_node("ctrl_c_probe", context=ctx)
        latest = [0.0]
        node.create_subscription(Clock, "/clock", lambda m: latest.__setitem__(0, m.clock.sec + 1e-9 * m.clock.nanosec), 10)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        end = time.monotonic() + timeout_s
        while latest[0] < seconds and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
        ex.shutdown()
        node.destroy_node()
        return latest[0] >= seconds
    finally:
        ctx.try_shutdown()


def test_demo_ctrl_c_stops_children_and_still_writes(tmp_path):
    pol = make_policy_files(str(tmp_path / "pol"), default_config("env1"))
    out = tmp_path / "out"
    env = _env()
    proc = subprocess.Popen([sys.executable, "-m", "dynshield_ros.cli", "demo", "--policy", pol, "--steps", "100000",
                             "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for_sim_time(env, 2.0, timeout_s=120.0), "the demo's loop did not start"
        assert len(_node_processes(env["ROS_DOMAIN_ID"])) == 4
    finally:
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0 and stdout.strip(), f"rc {proc.returncode}\n{stdout[-2000:]}\n{stderr[-3000:]}"
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["stopped_by"] == "interrupted" and summary["steps"] >= 1  # the observer may lag the loop
    assert (out / "demo.mcap").exists() and (out / "demo.png").exists()
    time.sleep(0.5)
    assert _node_processes(env["ROS_DOMAIN_ID"]) == [], "orphan node processes"
