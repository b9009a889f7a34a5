"""The sweep: local workers and a local Ray instance; an interrupted sweep continues."""
import json
import os

import numpy as np
import pytest

from dynshield_ros.cli import experiment, parse_sets, summary
from dynshield_ros.cli import train as train_cli

TINY = ["--set", "start_steps=40", "--set", "update_after=40", "--set", "metrics_every=40",
        "--set", "checkpoint_every=40", "--set", "buffer_size=500",
        "--set", "sac_common={hidden: [16, 16], batch_size: 16}"]


def _run(tmp_path, capsys, *extra):
    rc = experiment.main(["--envs", "env1", "--methods", "sac,sac_pid", "--seeds", "0", "--steps", "80",
                          "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results"), *TINY, *extra])
    assert rc == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_local_sweep_then_rerun_skips_finished(tmp_path, capsys):
    first = _run(tmp_path, capsys, "--workers", "2")
    assert first["runs"] == 2 and first["trained"] == 2
    assert os.path.exists(tmp_path / "results" / "figure.png")
    summary = (tmp_path / "results" / "summary.md").read_text()
    assert "| sac |" in summary and "| sac_pid |" in summary
    again = _run(tmp_path, capsys, "--workers", "2", "--export", str(tmp_path / "export"))
    assert again["trained"] == 0  # everything finished: nothing retrained
    assert (tmp_path / "export" / "env1" / "sac_pid" / "0" / "metrics.csv").exists()
    assert not (tmp_path / "export" / "env1" / "sac_pid" / "0" / "checkpoint.pt").exists()


def test_a_run_without_checkpoint_is_moved_aside_not_deleted(tmp_path, capsys):
    out = tmp_path / "runs" / "env1" / "sac" / "0"
    out.mkdir(parents=True)
    (out / "metrics.csv").write_text("step\n1\n")
    _run(tmp_path, capsys, "--workers", "1")
    stale = list((tmp_path / "runs" / "env1" / "sac").glob("0.stale-*"))
    assert len(stale) == 1 and (stale[0] / "metrics.csv").read_text() == "step\n1\n"


def test_interrupted_sweep_resumes_unfinished_run(tmp_path, capsys):
    from dynshield_ros.core.train import make_trainer

    out = experiment.run_dir(str(tmp_path / "runs"), "env1", "sac", 0)
    t = make_trainer("sac", "env1", 0, 80, out, start_steps=40, update_after=40, metrics_every=40,
                     checkpoint_every=40, buffer_size=500, sac_common={"hidden": [16, 16], "batch_size": 16})
    t.run(stop_at=40)  # as if the sweep was killed half-way through this run
    t.close()
    r = _run(tmp_path, capsys, "--workers", "1")
    assert r["trained"] == 2
    rows = (tmp_path / "runs" / "env1" / "sac" / "0" / "metrics.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in rows[1:]] == ["40", "80"]


def test_sweep_on_local_ray(tmp_path, capsys):
    pytest.importorskip("ray")
    r = _run(tmp_path, capsys, "--ray-address", "local")
    assert r["runs"] == 2 and r["trained"] == 2


def test_methods_are_compared_at_the_step_every_run_reached(tmp_path):
    def write(method, seed, last, every=1000, env="env1"):
        folder = tmp_path / env / method / str(seed)
        folder.mkdir(parents=True)
        steps = [*range(every, last + 1, every)] + ([last] if last % every else [])
        rows = ["step,goals,collisions,goals_to_collisions,wall_s"]
        rows += [f"{s},{s // 100},{s // 1000},{(s // 100) / max(s // 1000, 1)},{s / 10}" for s in steps]
        (folder / "metrics.csv").write_text("\n".join(rows) + "\n")

    write("ours", 0, 5000)
    write("ours", 1, 4500, every=1500)  # logs at 1500, 3000, 4500: the last step all share is 3000
    write("sac", 0, 9000)
    write("sac", 0, 700, env="env2")
    write("ours", 0, 500, env="env2")
    assert summary.common_steps(str(tmp_path)) == {"env1": 3000, "env2": None}
    rows = summary.final_rows(str(tmp_path))
    assert {r["step"] for v in rows.values() for r in v} == {"3000"} and ("env2", "sac") not in rows
    assert [r["goals"] for r in rows[("env1", "sac")]] == ["30"]
    last = summary.final_rows(str(tmp_path), common_step=False)
    assert sorted(r["step"] for v in last.values() for r in v) == ["4500", "500", "5000", "700", "9000"]
    assert "| sac | 1 | 3000 | 30.0 | 3.0 | 10.00 |" in summary.summary_markdown(str(tmp_path))  # one seed: no spread


def test_mean_std_is_the_sample_std_and_absent_for_one_seed():
    assert summary.mean_std(np.array([4.0]), 1) == "4.0"
    assert summary.mean_std(np.array([1.0, 2.0, 3.0]), 2) == "2.00 ± 1.00"


@pytest.mark.parametrize("flag", ["--steps", "--workers"])
def test_sweep_sizes_below_one_are_usage_errors(flag, capsys):
    with pytest.raises(SystemExit) as e:
        experiment.main(["--envs", "env1", "--methods", "sac", flag, "0"])
    assert e.value.code == 2 and "0: expected 1 or more" in capsys.readouterr().err


@pytest.mark.parametrize("module", [experiment, train_cli])
def test_malformed_set_is_a_usage_error_naming_it(module, tmp_path, capsys):
    argv = ["--envs", "env1", "--methods", "sac"] if module is experiment else ["--method", "sac", "--env", "env1", "--out", str(tmp_path / "r")]
    with pytest.raises(SystemExit) as e:
        module.main([*argv, "--set", "start_steps"])
    assert e.value.code == 2 and "--set 'start_steps': expected KEY=VALUE" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_parse_sets_flat_and_sectioned():
    assert parse_sets(["start_steps=500", "sac_common={hidden: [32]}"]) == {"start_steps": 500, "sac_common": {"hidden": [32]}}
    assert parse_sets(["shield.n_starts=2", "world.env=env2"], ("shield", "world")) == \
        {"shield": {"n_starts": 2}, "world": {"env": "env2"}}
    with pytest.raises(ValueError, match=r"expected SECTION.KEY=VALUE with SECTION one of \['shield'\]"):
        parse_sets(["train.lr=1"], ("shield",))


def test_seeds_that_are_not_numbers_are_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        experiment.main(["--envs", "env1", "--methods", "sac", "--seeds", "0,a"])
    assert e.value.code == 2 and "--seeds '0,a': 'a' is not a whole number" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--set", "no_such_key=1"], "no_such_key"),
    (["--config", "missing.yaml"], "missing.yaml"),
])
def test_train_setting_errors_name_the_value_and_leave_no_run(extra, message, tmp_path, capsys):
    out = tmp_path / "r"
    assert train_cli.main(["--method", "sac", "--env", "env1", "--out", str(out), "--no-progress", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (out / "metrics.csv").exists()


def test_the_last_json_line_is_strict_json():
    from dynshield_ros.cli import json_line

    line = json_line({"lambda": float("nan"), "p99": [float("inf"), 1.5], "n": 3})
    assert line == '{"lambda": null, "p99": [null, 1.5], "n": 3}'
    assert json.loads(line, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
