"""`dynshield ship` and the sweep options of `dynshield experiment` (--items, --ship)."""
import json
import os

import pytest
from policy_files import make_policy_files

from dynshield_ros.cli import experiment, ship
from dynshield_ros.core import config as core_config
from dynshield_ros.core.manifest import verify


def _run(folder, steps: int, method: str = "ours", env: str = "env1"):
    """A finished run folder: fresh policy files, a metrics.csv ending at `steps`, its config.json."""
    make_policy_files(str(folder), core_config.default_config(), method=method, steps=steps)
    with open(folder / "metrics.csv", "w", encoding="utf-8") as f:
        f.write("step,goals,collisions\n1000,0,0\n" + f"{steps},1,0\n")
    (folder / "config.json").write_text(json.dumps({"env": env, "method": method, "seed": 0,
                                                    "config": core_config.default_config().to_dict()}))
    return str(folder)


def test_items_are_parsed_in_order_and_bad_ones_named():
    assert experiment.parse_items("env2:ours:0,env1:mpc_tuned:2") == [("env2", "ours", 0), ("env1", "mpc_tuned", 2)]
    for bad, word in [("env2:ours", "ENV:METHOD:SEED"), ("env9:ours:0", "env9"), ("env2:nope:0", "nope"),
                      ("env2:ours:x", "'x'"), ("", "at least one")]:
        with pytest.raises(ValueError, match=word):
            experiment.parse_items(bad)


def test_a_run_still_in_its_warm_up_says_so():
    r = {"env": "env1", "method": "sac", "seed": 0, "status": "trained", "step": 1000, "start_steps": 2000}
    assert "random warm-up" in experiment.describe_result(r)
    assert "warm-up" not in experiment.describe_result({**r, "step": 3000})


def test_experiment_refuses_variants_without_ship_and_bad_items(capsys):
    with pytest.raises(SystemExit) as e:
        experiment.main(["--items", "env2:ours:0", "--variants"])
    assert e.value.code == 2 and "--variants" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        experiment.main(["--items", "env2:ours"])
    assert e.value.code == 2 and "ENV:METHOD:SEED" in capsys.readouterr().err


def test_ship_copies_writes_a_manifest_and_evaluates(tmp_path, capsys):
    run = _run(tmp_path / "run", 5000, method="mpc_tuned")
    os.remove(os.path.join(run, "supervisor.pt"))
    pol, res = tmp_path / "policies", tmp_path / "results"
    assert ship.main([run, "--episodes", "1", "--policies", str(pol), "--results", str(res)]) == 0
    dst = pol / "env1" / "mpc_tuned"
    assert sorted(os.listdir(dst)) == ["config.json", "manifest.json", "metrics.csv", "task.pt"]
    verify(str(dst))  # raises on a mismatch
    evals = sorted(os.listdir(res / "eval"))
    assert evals == ["env1_mpc_tuned_noshield.json", "env1_mpc_tuned_own.json"]
    own = json.loads((res / "eval" / "env1_mpc_tuned_own.json").read_text().strip().splitlines()[-1])
    assert own["episodes"] == 1 and own["trained_steps"] == 5000


def test_ship_keeps_a_longer_trained_policy_and_the_evaluations_of_a_replaced_one(tmp_path, capsys):
    pol, res = str(tmp_path / "policies"), str(tmp_path / "results")
    long_run = _run(tmp_path / "long", 3000, method="sac")
    assert ship.ship(long_run, pol, res, episodes=1) is not None
    short = _run(tmp_path / "short", 2000, method="sac")
    notes = []
    assert ship.ship(short, pol, res, episodes=1, log=notes.append) is None
    assert "is kept" in notes[-1]
    longer = _run(tmp_path / "longer", 4000, method="sac")
    assert ship.ship(longer, pol, res, episodes=1, log=notes.append) is not None
    assert sorted(os.listdir(os.path.join(res, "eval"))) == ["env1_sac3k_own.json", "env1_sac_own.json"]


def test_ship_variants_are_the_ours_evaluations():
    stems = ship.evaluations("env2", "ours", variants=True)
    assert set(stems) == {"env2_ours_own", "env2_ours_noshield", "env2_ours_tuned"} | {f"env2_ours_own_{v}" for v in ship.VARIANTS}
    assert set(ship.evaluations("env2", "sac", variants=True)) == {"env2_sac_own"}


@pytest.mark.parametrize("what", ["no_task", "no_config", "no_metrics"])
def test_ship_refuses_an_unfinished_run_with_one_line(tmp_path, capsys, what):
    run = _run(tmp_path / "run", 3000)
    os.remove(os.path.join(run, {"no_task": "task.pt", "no_config": "config.json", "no_metrics": "metrics.csv"}[what]))
    assert ship.main([run, "--policies", str(tmp_path / "p"), "--results", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and run in err[0]
    assert not (tmp_path / "p").exists()


def test_a_toy_sweep_writes_its_figure_and_summary_in_its_own_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # a committed results/ here would be overwritten by the old default
    runs = tmp_path / "sweep"
    assert experiment.main(["--items", "env1:sac:0", "--steps", "60", "--runs", str(runs), "--workers", "1"]) == 0
    assert (runs / "results" / "figure.png").exists() and (runs / "results" / "summary.md").exists()
    assert not (tmp_path / "results").exists()
    assert "random warm-up" in capsys.readouterr().err


def test_a_policy_of_another_shield_generation_is_replaced_and_its_evaluations_kept(tmp_path):
    pol, res = str(tmp_path / "policies"), str(tmp_path / "results")
    old = _run(tmp_path / "gen1", 3000, method="sac")
    cfg = json.loads((tmp_path / "gen1" / "config.json").read_text())
    del cfg["config"]["shield"]["w_min"]  # a first-generation run: no weight floor
    (tmp_path / "gen1" / "config.json").write_text(json.dumps(cfg))
    assert ship.ship(old, pol, res, episodes=1) is not None
    new = _run(tmp_path / "gen2", 2000, method="sac")  # shorter, but of the second generation
    notes = []
    assert ship.ship(new, pol, res, episodes=1, log=notes.append) is not None
    assert sorted(os.listdir(os.path.join(res, "eval"))) == ["env1_sac3k_gen1_own.json", "env1_sac_own.json"]
    assert any("kept the replaced policy's evaluation" in n for n in notes)


def test_ship_refuses_by_name_to_overwrite_a_kept_evaluation_or_to_read_a_broken_one(tmp_path, capsys):
    from dynshield_ros.cli.report import policy_steps

    pol, res = str(tmp_path / "policies"), str(tmp_path / "results")
    assert ship.ship(_run(tmp_path / "a", 2000, method="sac"), pol, res, episodes=1) is not None
    for name in ("env1_sac2k_own.json", "env1_sac2k_gen2_own.json"):  # kept from other 2,000-step policies
        (tmp_path / "results" / "eval" / name).write_text(json.dumps({"policy": "elsewhere", "trained_steps": 2000}))
    before = sorted(os.listdir(os.path.join(res, "eval")))
    capsys.readouterr()  # the first ship's evaluation
    assert ship.main([_run(tmp_path / "b", 3000, method="sac"), "--policies", pol, "--results", res,
                      "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "env1_sac2k_gen2_own.json exists already" in err[0], err
    assert sorted(os.listdir(os.path.join(res, "eval"))) == before  # nothing moved, nothing shipped
    assert policy_steps(os.path.join(pol, "env1", "sac")) == 2000
    (tmp_path / "results" / "eval" / "env1_sac_own.json").write_text('{"policy": "elsewh')  # cut short
    assert ship.main([str(tmp_path / "b"), "--policies", pol, "--results", res, "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "env1_sac_own.json: not an evaluation" in err[0], err
