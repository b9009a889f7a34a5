"""The one training loop: every method trains briefly; kill-and-resume continues exactly."""
import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from dynshield_ros.core import config as core_config
from dynshield_ros.core import spaces
from dynshield_ros.core.pipeline import METHODS
from dynshield_ros.core.sac import load_policy
from dynshield_ros.core.train import make_trainer

SMALL = dict(start_steps=60, update_after=60, metrics_every=50, checkpoint_every=100, buffer_size=2000,
             sac_common={"hidden": [32, 32], "batch_size": 32})


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("method", METHODS)
def test_each_method_trains_and_writes_metrics_and_checkpoint(tmp_path, method):
    t = make_trainer(method, "env1", seed=1, steps=200, out_dir=str(tmp_path), **SMALL)
    row = t.run()
    t.close()
    assert row["step"] == 200
    rows = _rows(tmp_path / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [50, 100, 150, 200]
    assert int(rows[-1]["episodes"]) >= 1 or int(rows[-1]["collisions"]) >= 0
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 200
    pol = load_policy(str(tmp_path / "task.pt"), spaces.layout(t.cfg, "task"))
    assert pol.act(torch.zeros(104).numpy()).shape == (2,)
    has_sup = method in ("ours", "ours_goal")
    assert os.path.exists(tmp_path / "supervisor.pt") == has_sup
    if has_sup:  # one supervisor transition per step, collision/stuck ones stored 3 times
        terminal = t.totals["collision"] + t.totals["stuck"]
        pending = t._state is not None and t._state["pending_sup"] is not None
        assert len(t.sup_buf) == 200 + (t.tcfg.collision_copies - 1) * terminal - int(pending)


def test_sigkill_then_resume_keeps_counters_and_continues(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "dynshield_ros.cli", "train", "--method", "sac_lag", "--env", "env1",
           "--steps", "100000", "--out", str(out), "--no-progress"] + \
        [f"--set={k}={v}" for k, v in dict(SMALL, checkpoint_every=50, metrics_every=25).items() if k != "sac_common"] + \
        ["--set=sac_common={hidden: [32, 32], batch_size: 32}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if (out / "checkpoint.pt").exists() and torch.load(out / "checkpoint.pt", weights_only=True)["step"] >= 100:
                break
            time.sleep(0.2)
        else:
            pytest.fail("no checkpoint at step 100: " + proc.stderr.read().decode()[-2000:])
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed_at = torch.load(out / "checkpoint.pt", weights_only=True)  # never a torn file
    t = make_trainer("sac_lag", "env1", seed=0, steps=killed_at["step"] + 50, out_dir=str(out),
                     **dict(SMALL, checkpoint_every=50, metrics_every=25))
    t.load_checkpoint(str(out / "checkpoint.pt"))
    assert t.step == killed_at["step"] and t.totals == killed_at["totals"]
    t2 = make_trainer("sac_lag", "env1", seed=0, steps=killed_at["step"] + 50, out_dir=str(out),
                      **dict(SMALL, checkpoint_every=50, metrics_every=25))
    row = t2.run(resume=True)
    t.close()
    t2.close()
    assert row["step"] == killed_at["step"] + 50
    steps = [int(r["step"]) for r in _rows(out / "metrics.csv")]
    assert steps == sorted(set(steps)) and steps[-1] == row["step"]
    assert row["collisions"] >= killed_at["totals"]["collision"]
    sessions = json.loads((out / "config.json").read_text())["sessions"]  # which code trained which steps
    assert [x["from_step"] for x in sessions] == [0, killed_at["step"]]
    assert all(x["code_version"] for x in sessions)


def test_resume_from_checkpoint_matches_uninterrupted(tmp_path):
    a = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "a"), **SMALL)
    ra = a.run()
    a.close()
    c = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "c"), **SMALL)
    c.run(stop_at=100)
    c.close()
    c2 = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "c"), **SMALL)
    rc = c2.run(resume=True)
    c2.close()
    assert rc["step"] == ra["step"] == 220
    for key in ("episodes", "goals", "collisions", "stuck"):
        assert rc[key] == ra[key], key
    ra_rows, rc_rows = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "c" / "metrics.csv")
    assert [r["step"] for r in rc_rows] == [r["step"] for r in ra_rows]
    for x, y in zip(ra_rows, rc_rows):
        for key in ("goals", "collisions", "task_return", "supervisor_return", "task_alpha"):
            assert x[key] == y[key], (x["step"], key)


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="ours_goal"):
        make_trainer("oops", "env1")
    with pytest.raises(ValueError, match="env3"):
        make_trainer("sac", "env7")


def test_training_refuses_smoothed_supervisor_weights(tmp_path):
    (tmp_path / "smooth.yaml").write_text("shield:\n  weight_smoothing: 0.5\n")
    files = [core_config.config_path(n) for n in ("sim.yaml", "shield.yaml", "train.yaml")] + [str(tmp_path / "smooth.yaml")]
    with pytest.raises(ValueError, match="shield.weight_smoothing=0.5: expected 0 in training"):
        make_trainer("ours", "env1", config_files=files)


def test_atomic_writes_get_plain_file_permissions_and_leave_no_temp_file(tmp_path):
    from dynshield_ros.core.sac import atomic_write
    from dynshield_ros.core.train import atomic_torch_save, atomic_write_text

    umask = os.umask(0o022)
    os.umask(umask)
    atomic_write_text(str(tmp_path / "config.json"), "{}")
    atomic_torch_save({"step": 1}, str(tmp_path / "checkpoint.pt"))
    for name in ("config.json", "checkpoint.pt"):  # readable by whoever reads the run, not 0600
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~umask
    def torn(f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(str(tmp_path / "checkpoint.pt"), torn)  # fails mid-write
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "config.json"]
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True) == {"step": 1}


def test_code_version_is_dirty_for_code_edits_not_for_results_or_policies(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    for rel in ("pkg/core/a.py", "results/runs/m.csv", "policies/env1/ours/config.json"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("0\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    where = str(tmp_path / "pkg" / "core")  # asked from the package's folder, as the trainer does
    clean = core_config.code_version.__wrapped__(where)
    assert len(clean) == 12 and not clean.endswith("-dirty")
    (tmp_path / "results/runs/m.csv").write_text("1\n")  # a run exported, a policy shipped
    (tmp_path / "policies/env1/ours/config.json").write_text("1\n")
    assert core_config.code_version.__wrapped__(where) == clean
    (tmp_path / "pkg/core/a.py").write_text("1\n")
    assert core_config.code_version.__wrapped__(where) == clean + "-dirty"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_checkpoints_where_it_stopped_and_resume_continues(tmp_path, sig, capsys):
    """Issue 27 item 1: stopped by Ctrl-C (or SIGTERM) long before checkpoint_every, resumable."""
    from dynshield_ros.cli import train as train_cli

    out = tmp_path / "run"
    sets = [f"--set={k}={v}" for k, v in dict(SMALL, checkpoint_every=0, metrics_every=25).items()
            if k != "sac_common"] + ["--set=sac_common={hidden: [32, 32], batch_size: 32}"]
    cmd = [sys.executable, "-m", "dynshield_ros.cli", "train", "--method", "sac", "--env", "env1",
           "--steps", "100000", "--out", str(out), "--no-progress", *sets]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and \
                not ((out / "metrics.csv").exists() and _rows(out / "metrics.csv")):
            time.sleep(0.05)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    err = err.decode()
    assert proc.returncode == 128 + sig, err[-2000:]
    step = torch.load(out / "checkpoint.pt", weights_only=True)["step"]
    assert step >= 25 and f"{sig.name}: stopped at step {step} and checkpointed; resume with --resume" in err
    capsys.readouterr()
    assert train_cli.main(["--method", "sac", "--env", "env1", "--steps", str(step + 30), "--out", str(out),
                           "--resume", "--no-progress", *sets]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == step + 30
    steps = [int(r["step"]) for r in _rows(out / "metrics.csv")]
    assert steps == sorted(set(steps)) and steps[-1] == step + 30


def test_a_run_stopped_at_any_step_resumes_as_if_uninterrupted(tmp_path):
    """A fresh run checkpoints at step 0; request_stop() checkpoints between metrics rows; either
    resumes to the same run (the same rows) as one never stopped."""
    a = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "a"), **SMALL)
    a.run()
    a.close()
    c = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "c"), **SMALL)
    c.start()
    assert torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["step"] == 0
    c.close()  # killed in its first second: nothing trained, yet resumable
    c = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "c"), **SMALL)
    c.start(resume=True)
    c.train_to(on_step=lambda step: c.request_stop("SIGINT") if step == 137 else None)
    c.close()
    assert c.step == 137 and torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["step"] == 137
    assert [int(r["step"]) for r in _rows(tmp_path / "c" / "metrics.csv")] == [50, 100]
    c = make_trainer("ours", "env1", seed=4, steps=220, out_dir=str(tmp_path / "c"), **SMALL)
    c.run(resume=True)
    c.close()
    ra_rows, rc_rows = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "c" / "metrics.csv")
    assert [r["step"] for r in rc_rows] == [r["step"] for r in ra_rows]
    for x, y in zip(ra_rows, rc_rows):
        for key in ("episodes", "goals", "collisions", "task_return", "supervisor_return", "task_alpha",
                    "supervisor_alpha", "task_critic_loss"):
            assert x[key] == y[key], (x["step"], key)


def test_a_checkpoint_follows_when_the_wall_time_bound_passes(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from dynshield_ros.core import train as train_mod

    clock = iter(range(0, 10**6, 100))  # each reading of the clock 100 s after the one before
    monkeypatch.setattr(train_mod, "time", SimpleNamespace(monotonic=lambda: float(next(clock))))
    t = make_trainer("sac", "env1", seed=0, steps=1000, out_dir=str(tmp_path),
                     **dict(SMALL, checkpoint_every=0, checkpoint_every_s=250))
    t.start()
    t.advance(7)
    t.close()
    step = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["step"]
    assert 0 < step < 7  # by the time bound alone: checkpoint_every is 0, and the run is not over
    with pytest.raises(ValueError, match="train.checkpoint_every_s=-1: expected >= 0"):
        make_trainer("sac", "env1", checkpoint_every_s=-1)


def test_resume_without_a_checkpoint_names_the_problem_not_the_flag(tmp_path, capsys):
    from dynshield_ros.cli import train as train_cli

    (tmp_path / "metrics.csv").write_text("step\n1000\n")  # a run of older code, killed before its first checkpoint
    args = ["--method", "sac", "--env", "env1", "--steps", "10", "--out", str(tmp_path), "--no-progress"]
    assert train_cli.main([*args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "without checkpoint.pt" in err and "nothing to resume" in err and "pass" not in err
    assert len(err.strip().splitlines()) == 1
    assert train_cli.main(args) == 2
    assert "already holds a run; pass --resume to continue it" in capsys.readouterr().err


def test_the_training_bar_rates_warm_up_and_learning_apart(tmp_path, capsys):
    """Issue 27 item 14: one bar's rate over the quick warm-up promised the end far too early."""
    from dynshield_ros.cli import train as train_cli

    bar = train_cli.TrainingProgress(total=300, learning_from=100)
    for step in range(1, 151):
        bar.step(step)
    # the learning phase's rate (and so its ETA) counts only its own steps: tqdm excludes `initial`
    assert bar.bar.desc == "learning" and (bar.bar.initial, bar.bar.n, bar.bar.total) == (100, 150, 300)
    bar.close()
    resumed = train_cli.TrainingProgress(total=300, learning_from=100, step=120)
    assert resumed.bar.desc == "learning" and (resumed.bar.initial, resumed.bar.n) == (120, 120)
    resumed.close()
    early = train_cli.TrainingProgress(total=300, learning_from=100, step=40)
    assert early.bar.desc.startswith("warm-up") and (early.bar.n, early.bar.total) == (40, 100)
    early.close()
    capsys.readouterr()
    assert train_cli.main(["--method", "sac", "--env", "env1", "--steps", "80", "--out", str(tmp_path / "run"),
                           "--set=start_steps=40", "--set=update_after=40", "--set=buffer_size=500",
                           "--set=sac_common={hidden: [16, 16], batch_size: 16}"]) == 0
    captured = capsys.readouterr()
    err = captured.err.replace("\r", "\n")
    assert "warm-up (no learning): 100%" in err and " 40/40 " in err
    assert "learning: 100%" in err and " 80/80 " in err
    assert json.loads(captured.out.strip().splitlines()[-1])["step"] == 80  # stdout: the JSON line last


def test_the_device_is_chosen_by_name_and_cuda_without_a_gpu_is_one_clear_line(tmp_path, monkeypatch, capsys):
    """Issue 27 item 15: `dynshield train --device auto|cpu|cuda` (train.device, default cpu)."""
    from dynshield_ros.cli import train as train_cli
    from dynshield_ros.cli.bench import train as bench_train
    from dynshield_ros.core.sac import resolve_device

    t = make_trainer("ours", "env1", seed=0, steps=10, out_dir=str(tmp_path / "run"), **SMALL)
    assert t.tcfg.device == "cpu" and t.run_info()["device"] == "cpu"
    assert {str(x.device) for x in (t.task, t.task_buf, t.sup, t.sup_buf)} == {"cpu"}
    t.close()
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"train.device='tpu': expected one of \['auto', 'cpu', 'cuda'\]"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda") and resolve_device("cuda:1") == torch.device("cuda:1")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on this machine
    assert resolve_device("auto") == torch.device("cpu")
    line = (f"error: train.device='cuda': torch {torch.__version__} sees no CUDA GPU on this machine; "
            "expected cpu or auto")
    args = ["--method", "sac", "--env", "env1", "--out", str(tmp_path / "gpu"), "--no-progress", "--device", "cuda"]
    assert train_cli.main(args) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == line and not (tmp_path / "gpu").exists()
    assert bench_train.main(["--methods", "sac", "--device", "cuda"]) == 2
    assert capsys.readouterr().err.strip() == line
    assert bench_train.main(["--methods", "sac", "--warmup", "4", "--steps", "2", "--device", "auto"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out.strip().splitlines()[-1])["device"] == "cpu"
    assert "sac (warm-up, then timed): 100%" in captured.err  # item 14: its progress, on stderr
