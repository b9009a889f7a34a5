"""Training recordings: read back message by message; a crash mid-episode keeps finished episodes."""
import os
import signal
import subprocess
import sys
import time
import warnings

import pytest
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32MultiArray, String

from dynshield_ros.core.config import default_config, from_dict
from dynshield_ros.core.train import Trainer, train_config_from
from dynshield_ros.ros import convert
from dynshield_ros.ros.recording import RecordingError, read_info, read_messages
from dynshield_ros.ros.train_record import TrainingRecorder

SMALL = dict(start_steps=1000, update_after=1000, metrics_every=50, checkpoint_every=0, buffer_size=2000,
             sac_common={"hidden": [16, 16], "batch_size": 16})
TYPES = {"/scan": LaserScan, "/odom": Odometry, "/task/cmd_vel": Twist, "/cmd_vel": Twist,
         "/shield/weights": Float32MultiArray, "/episode/events": String}


def test_trainer_recording_reads_back_with_types_and_sim_time(tmp_path):
    sink = TrainingRecorder(str(tmp_path / "rec"), every_k=1)
    cfg = from_dict({"world": {"max_steps": 40}}, default_config("env1"))
    t = Trainer(cfg, train_config_from(cfg, method="ours", total_steps=120, **SMALL), str(tmp_path / "run"), sink)
    sink.set_run_metadata(t.run_info())
    t.run()
    t.close()
    assert sink.written, "no episode finished in 120 steps"
    path = sink.written[0]
    info = read_info(path)
    assert info.complete and info.run["method"] == "ours" and info.run["env"] == "env1"
    assert int(info.run["step_start"]) == 1
    msgs = list(read_messages(path))
    for topic, msg, _t in msgs:
        if topic in TYPES:
            assert isinstance(msg, TYPES[topic]), topic
    scans = [(m, t_ns) for topic, m, t_ns in msgs if topic == "/scan"]
    stamps = [convert.stamp_to_ns(m.header.stamp) for m, _ in scans]
    assert stamps == [t_ns for _, t_ns in scans]  # log time = header stamp = sim time
    assert all(b - a == 200_000_000 for a, b in zip(stamps, stamps[1:]))
    assert len([1 for topic, *_ in msgs if topic == "/cmd_vel"]) == len(scans)
    assert any(topic == "/episode/events" for topic, *_ in msgs)


def test_killed_trainer_keeps_complete_episodes(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "dynshield_ros.cli", "train", "--method", "sac", "--env", "env1", "--steps", "100000",
           "--out", str(out), "--record", "--record-every", "1", "--no-progress",
           "--set", "start_steps=100000", "--set", "buffer_size=1000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    rec = out / "recordings"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list(rec.glob("*.mcap"))) < 3:
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = sorted(rec.glob("*.mcap"))
    assert len(done) >= 3, proc.stderr.read().decode()[-2000:]
    for path in done:  # every renamed file is a complete, readable episode
        info = read_info(path)
        assert info.complete and info.problem in (None, ""), (path, info.problem)
        assert info.topics["/scan"].count > 0
    leftovers = list(rec.glob("*.tmp"))
    for tmp in leftovers:  # the episode in progress, cut by the kill: readable up to the cut
        if os.path.getsize(tmp) < 8:  # killed before the header was out: a clear error, nothing to read
            with pytest.raises(RecordingError, match="not an MCAP file"):
                list(read_messages(tmp))
        else:  # cut mid-episode: a warning says where; killed after its last byte, before the rename: complete
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                list(read_messages(tmp))
            assert caught or read_info(tmp).complete, tmp
    assert all(os.path.getsize(p) > 0 for p in done)


def test_record_says_what_it_records_and_records_the_first_episode(tmp_path, capsys):
    """Issue 27 item 2: with the default --record-every 50 a short run used to write nothing."""
    from dynshield_ros.cli import train as train_cli
    from dynshield_ros.core.config import config_path

    (tmp_path / "short.yaml").write_text("world:\n  max_steps: 30\n")  # seed 0: episode 1 ends at its time limit
    files = [config_path(n) for n in ("sim.yaml", "shield.yaml", "train.yaml")] + [str(tmp_path / "short.yaml")]
    out = tmp_path / "run"
    assert train_cli.main(["--method", "sac", "--env", "env1", "--steps", "40", "--out", str(out), "--record",
                           "--no-progress", *[f"--config={f}" for f in files],
                           "--set", "start_steps=1000", "--set", "buffer_size=500"]) == 0
    err = capsys.readouterr().err
    assert (f"recording episodes 1, 51, 101, … (every 50) and every episode that ends in a collision to "
            f"{out}/recordings/episode_<n>.mcap") in err
    info = read_info(out / "recordings" / "episode_000001.mcap")
    kinds = {e.get("event") for e in info.events}
    assert info.complete and "time_limit" in kinds and "collision" not in kinds
    rec = TrainingRecorder(str(tmp_path), every_k=50)
    assert [n for n in range(1, 200) if rec.selects(n, ["time_limit"])] == [1, 51, 101, 151]
    assert rec.selects(7, ["collision"]) and not rec.selects(7, ["stuck"])
    assert TrainingRecorder(str(tmp_path), every_k=1).plan().startswith("recording every episode to ")
