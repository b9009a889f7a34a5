"""`dynshield evaluate`: deterministic episodes on new seeds, for any method's policy folder."""
import json
import math
import os

import numpy as np
import pytest

from dynshield_ros.cli import evaluate as evaluate_cli
from dynshield_ros.core import config as core_config
from dynshield_ros.core import spaces
from dynshield_ros.core.evaluate import (
    at_bounds,
    collision_kind,
    evaluate,
    fallback_kind,
    interventions,
    r0_jumps,
    turn_reversals,
)
from dynshield_ros.core.pipeline import WeightSmoother
from dynshield_ros.core.sac import load_policy
from dynshield_ros.core.scan import beam_angles, sector_points

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OURS = os.path.join(ROOT, "policies", "env1", "ours")


def test_turn_reversals_counts_strong_opposite_turns_within_an_episode():
    w = np.array([1.0, -1.0, 0.9, 0.2, -1.0, 0.6, -0.6])
    assert turn_reversals(w, 1.0) == 4            # 1→-1, -1→0.9, -1→0.6, 0.6→-0.6
    ends = np.array([False, True, False, False, False, False, False])
    assert turn_reversals(w, 1.0, ends) == 3      # -1→0.9 crosses an episode end
    assert turn_reversals(w, 2.5) == 0            # none is half of ω_max
    assert turn_reversals(w[:1], 1.0) == 0


def test_r0_jumps_counts_tenfold_changes_of_either_entry_within_an_episode():
    r0 = np.array([[1.0, 1.0], [1.0, 9.0], [1.0, 0.5], [20.0, 0.5], [1.9, 0.5], [2.0, 0.5]])
    assert r0_jumps(r0) == 3                      # r_ω 9→0.5 (18× down), r_v 1→20, r_v 20→1.9
    assert r0_jumps(r0, np.array([False, False, True, False, False, False])) == 2  # the jump r_v 1→20 crosses an end
    assert r0_jumps(r0[:2]) == 0 and r0_jumps(r0[:1]) == 0


def test_weight_smoother_is_a_first_order_low_pass_that_resets():
    sm = WeightSmoother(0.75)
    np.testing.assert_allclose(sm(np.array([1.0, -1.0])), [1.0, -1.0])  # the first action as it is
    np.testing.assert_allclose(sm(np.array([-1.0, 1.0])), [0.5, -0.5])
    np.testing.assert_allclose(sm(np.array([-1.0, 1.0])), [0.125, -0.125])
    sm.reset()
    np.testing.assert_allclose(sm(np.array([-1.0, 1.0])), [-1.0, 1.0])
    a = np.array([0.3, 0.9])
    assert WeightSmoother(0.0)(a) is not None and np.array_equal(WeightSmoother(0.0)(a), a)
    for bad in (0.995, -0.1):
        with pytest.raises(ValueError, match=f"shield.weight_smoothing={bad}: expected in \\[0, 0.99\\]"):
            WeightSmoother(bad)
    with pytest.raises(ValueError, match="supervisor action \\[nan, 0.0\\]: expected finite"):
        sm(np.array([np.nan, 0.0]))
    np.testing.assert_allclose(sm(np.array([1.0, 1.0])), [-0.5, 1.0])  # the refused action left no trace


def test_interventions_count_steps_where_the_applied_action_left_the_proposed_one():
    cfg = core_config.default_config()  # v in [0, 0.5], ω in [-1, 1]: 10% is 0.05 m/s and 0.2 rad/s
    a_rl = np.array([[0.3, 0.5], [0.3, 0.5], [0.3, 0.5], [0.3, 0.5]])
    applied = np.array([[0.3, 0.5], [0.26, 0.35], [0.24, 0.5], [0.3, 0.25]])
    assert interventions(applied, a_rl, cfg) == 2  # v off by 0.06, ω off by 0.25; not 0.04 / 0.15


def test_at_bounds_is_the_share_of_action_components_at_the_ends_of_their_range():
    a = np.array([[1.0, -0.995, 0.3], [-1.0, 0.98, 0.0]])
    assert at_bounds(a) == pytest.approx(3 / 6)
    assert at_bounds(a, tol=0.05) == pytest.approx(4 / 6)
    assert math.isnan(at_bounds(np.zeros((0, 6))))


def _cfg(max_steps=60):
    return core_config.from_dict({"world": {"env": "env1", "max_steps": max_steps}}, core_config.default_config())


def test_a_fallback_is_counted_by_the_kind_its_reason_names():
    assert fallback_kind("contact: the plan meets at step 3 obstacle 1 (predicted gap -0.010 m); stopping") == "contact"
    assert fallback_kind("infeasible: clearance 0.320 m cannot be kept") == "infeasible"
    assert fallback_kind("not converged: no start reached a stationary point") == "not converged"
    assert fallback_kind("over budget 12.3 ms") == "over budget"
    assert fallback_kind("") == "unspecified"


def test_collision_kind_says_what_the_tick_knew_of_the_contact():
    cfg = _cfg()
    n, rmax = cfg.lidar.n_beams, cfg.lidar.range_max_m
    ahead = int(np.argmin(np.abs(beam_angles(n))))  # the beam straight ahead

    def scan(*returns):  # (beam, range [m]) pairs, no return elsewhere
        s = np.ones(n)
        for i, d in returns:
            s[i] = d / rmax
        return s

    step = [0.5, 0.0]  # 0.1 m ahead after one step
    wall = scan((ahead, 0.3))  # 0.2 m from the footprint's centre after the step: contact
    assert collision_kind(cfg, step, sector_points(wall, cfg), wall, "optimal") == "sector point"
    assert collision_kind(cfg, step, sector_points(wall, cfg), wall, "fallback") == "fallback"
    # standing still, the return 0.3 m ahead is clear of the footprint: the contact was elsewhere
    assert collision_kind(cfg, [0.0, 0.0], sector_points(wall, cfg), wall, "optimal") == "unseen"
    # a nearer return in the same sector, off the path, is the sector's point: the contact ahead is
    # a lidar return the shield's picture did not carry
    side = next(i for i in range(ahead + 1, n) if i // (n // cfg.lidar.n_sectors) == ahead // (n // cfg.lidar.n_sectors)
                and np.hypot(0.25 * np.cos(beam_angles(n)[i]) - 0.1, 0.25 * np.sin(beam_angles(n)[i])) > cfg.robot.radius_m)
    both = scan((ahead, 0.3), (side, 0.25))
    assert collision_kind(cfg, step, sector_points(both, cfg), both, "optimal") == "lidar return"
    assert collision_kind(cfg, step, sector_points(both, cfg), both, None) == "lidar return"  # no shield
    empty = scan()
    assert collision_kind(cfg, step, sector_points(empty, cfg), empty, "optimal") == "unseen"


def test_evaluation_is_deterministic_and_reports_every_metric():
    cfg = _cfg()
    task = load_policy(os.path.join(OURS, "task.pt"), spaces.layout(cfg, "task"))
    sup = load_policy(os.path.join(OURS, "supervisor.pt"), spaces.layout(cfg, "supervisor"))
    a = evaluate(cfg, task, sup, "dynamic", episodes=2)
    b = evaluate(cfg, task, sup, "dynamic", episodes=2)
    a.pop("shield_solve_ms_median"), b.pop("shield_solve_ms_median")
    assert a == b
    assert a["actions"] == "mean" and a["episodes"] == 2 and 2 <= a["steps"] <= 120
    for k in ("goals_per_episode", "collisions_per_episode", "success_rate", "stuck_rate", "fallback_rate",
              "turn_reversal_rate", "task_turn_reversal_rate", "r0_jump_rate", "intervention_rate",
              "supervisor_bound_rate"):
        assert 0.0 <= a[k] <= (1.0 if k != "goals_per_episode" else 60), k
    assert 0.0 <= a["mean_speed_mps"] <= cfg.robot.v_max_mps
    # no shield, and the dynamic shield with its default weights, for the same task policy
    none = evaluate(cfg, task, None, "passthrough", episodes=2)
    assert math.isnan(none["shield_solve_ms_median"]) and none["shield_fallbacks"] == 0
    assert none["shield_fallback_kinds"] == {}
    assert sum(a["shield_fallback_kinds"].values()) == a["shield_fallbacks"]
    for r in (a, none):
        assert sum(r["collision_kinds"].values()) == round(r["collisions_per_episode"] * r["episodes"])
    assert math.isnan(none["r0_jump_rate"]) and math.isnan(none["supervisor_bound_rate"])  # no supervisor to judge
    assert none["intervention_rate"] == 0.0  # a_RL is already inside the bounds
    fixed = evaluate(cfg, task, None, "dynamic", episodes=1)
    assert fixed["shield_solve_ms_median"] > 0 and math.isnan(fixed["supervisor_bound_rate"])
    sampled = evaluate(cfg, task, sup, "dynamic", episodes=1, deterministic=False)
    assert sampled["actions"] == "sampled"
    # smoothed supervisor weights change the closed loop: fewer R0 jumps
    smooth = evaluate(core_config.from_dict({"shield": {"weight_smoothing": 0.9}}, cfg), task, sup, "dynamic", episodes=2)
    assert smooth["r0_jump_rate"] < a["r0_jump_rate"]


def test_zero_episodes_is_a_clear_error():
    cfg = _cfg()
    task = load_policy(os.path.join(OURS, "task.pt"), spaces.layout(cfg, "task"))
    with pytest.raises(ValueError, match="episodes=0"):
        evaluate(cfg, task, None, "passthrough", episodes=0)


def test_cli_prints_one_json_object_last_and_refuses_a_folder_without_policy(tmp_path, capsys):
    assert evaluate_cli.main(["--policy", str(tmp_path), "--episodes", "1"]) == 2
    assert "task.pt" in capsys.readouterr().err
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path}: cannot write a file there" in capsys.readouterr().err
    out = tmp_path / "eval.json"
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--shield", "none", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["eval.json"]
    r = json.loads(printed.strip().splitlines()[-1])
    assert json.loads(out.read_text(encoding="utf-8")) == r  # the file is the JSON object alone
    assert r["method"] == "ours" and r["env"] == "env1" and r["shield"] == "passthrough"
    with open(os.path.join(OURS, "metrics.csv"), encoding="utf-8") as f:
        last_step = int(f.read().strip().splitlines()[-1].split(",")[0])
    assert r["supervisor"] == "none" and r["trained_steps"] == last_step and r["episodes"] == 1
    assert r["r0_jump_rate"] is None  # NaN in strict JSON
    # the dynamic shield with the fixed default weights in place of the supervisor
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--supervisor", "default"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["shield"] == "dynamic" and r["supervisor"] == "default weights" and r["r0_jump_rate"] == 0.0
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--supervisor", "default", "--shield", "tuned"]) == 2
    assert "--supervisor default: only with the dynamic shield, not 'tuned'" in capsys.readouterr().err


def test_cli_uses_the_trained_config_then_set_overrides(tmp_path, capsys):
    with open(os.path.join(OURS, "config.json"), encoding="utf-8") as f:
        trained = json.load(f)
    trained["config"]["world"]["max_steps"] = 40  # as if the policy had been trained with 40-step episodes
    for name in ("task.pt", "supervisor.pt"):
        os.symlink(os.path.join(OURS, name), tmp_path / name)
    (tmp_path / "config.json").write_text(json.dumps(trained))
    assert evaluate_cli.trained_config(str(tmp_path)).world.max_steps == 40
    assert evaluate_cli.main(["--policy", str(tmp_path), "--episodes", "2", "--set", "shield.n_starts=2",
                              "--set", "world.max_steps=30"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["overrides"] == ["shield.n_starts=2", "world.max_steps=30"] and r["steps"] <= 60
    assert r["supervisor"] == "policy" and r["shield"] == "dynamic"
    # the evaluation records what it ran: the resolved config, the seed and the code version
    assert r["config"]["world"]["max_steps"] == 30 and r["config"]["shield"]["n_starts"] == 2
    assert r["seed"] == 0 and r["code_version"]


@pytest.mark.parametrize("bad, expected", [
    (["--set", "n_starts=2"], "expected SECTION.KEY=VALUE"),
    (["--set", "train.lr=1"], "expected SECTION.KEY=VALUE"),
    (["--set", "shield.n_starts"], "expected SECTION.KEY=VALUE"),
    (["--set", "shield.n_starts=0"], "shield.n_starts=0: expected >= 1"),
    (["--set", "shield.nstarts=2"], "config shield.nstarts: unknown key"),
    (["--env", "env9"], "world.env='env9'"),
    (["--set", "robot.v_max_mps=0.8"], "v_max_mps"),  # would rescale the policy's actions
    (["--set", "shield.w_max=2.0"], "w_max"),  # would rescale the supervisor's weights
    (["--set", "shield.weight_smoothing=1.0"], "shield.weight_smoothing=1.0: expected in [0, 0.99]"),
    (["--set", "shield.weight_smoothing=0.5", "--shield", "none"], "smooths a supervisor's weights; this evaluation has none"),
    (["--set", "shield.weight_smoothing=0.5", "--supervisor", "default"], "supervisor 'default'"),
])
def test_cli_bad_settings_are_clear_errors(bad, expected, capsys):
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", *bad]) == 2
    assert expected in capsys.readouterr().err


def test_cli_refuses_zero_episodes(capsys):
    with pytest.raises(SystemExit) as e:
        evaluate_cli.main(["--policy", OURS, "--episodes", "0"])
    assert e.value.code == 2 and "0: expected 1 or more" in capsys.readouterr().err


def test_out_json_is_strict_json_and_out_md_the_table_and_the_report_reads_old_and_new(tmp_path, capsys):
    """Issue 27 item 5: a .json --out held the table and the JSON line, so it was not JSON."""
    from dynshield_ros.cli import report

    out = tmp_path / "x.json"
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--shield", "none", "--out", str(out)]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    r = json.loads(out.read_text(encoding="utf-8"), parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert r == json.loads(printed[-1]) and r["r0_jump_rate"] is None and len(printed) > 1  # the table on stdout
    assert report.read_evaluation(str(out)) == r
    committed = sorted(os.listdir(os.path.join(ROOT, "results", "eval")))  # the files of the old format
    assert committed and report.read_evaluation(os.path.join(ROOT, "results", "eval", committed[0]))["episodes"] > 0
    md = tmp_path / "x.md"
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--shield", "none", "--out", str(md)]) == 0
    table = md.read_text(encoding="utf-8")
    assert "| metric | value |" in table and "| goals_per_episode |" in table and "{" not in table
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--out", str(tmp_path / "x.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"error: --out {tmp_path / 'x.txt'}: expected a path ending in .json (the JSON object) or .md (the table)"


def test_cli_shows_its_progress_on_stderr(capsys):
    """Issue 27 item 14: a 100-episode evaluation ran for minutes without a sign of life."""
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "2", "--shield", "none"]) == 0
    captured = capsys.readouterr()
    assert "evaluate: 100%" in captured.err and "2/2" in captured.err
    json.loads(captured.out.strip().splitlines()[-1])  # stdout: the table, then the JSON line
    assert evaluate_cli.main(["--policy", OURS, "--episodes", "1", "--shield", "none", "--no-progress"]) == 0
    assert "evaluate:" not in capsys.readouterr().err
