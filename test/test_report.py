"""docs/results.md is what `dynshield report` makes of the committed runs: nothing in it is typed by hand."""
import os

import pytest

from dynshield_ros.cli import report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_results_page_regenerates_from_the_committed_runs(monkeypatch):
    monkeypatch.chdir(ROOT)
    with open("docs/results_discussion.md", encoding="utf-8") as f:
        expected = report.build("results/runs", "results", os.path.abspath("docs")) + "\n" + f.read()
    with open("docs/results.md", encoding="utf-8") as f:
        committed = f.read()
    assert committed == expected, "docs/results.md is stale: run `dynshield report` and commit it"


def test_coverage_names_every_planned_run_that_is_missing(tmp_path):
    from dynshield_ros.core.pipeline import METHODS

    for method, seed in (("ours", "0"), ("sac", "0"), ("sac", "1"), ("sac", "2")):
        d = tmp_path / "env2" / method / seed
        d.mkdir(parents=True)
        (d / "metrics.csv").write_text("step,goals\n1000,1\n")
    (tmp_path / "env2" / "ours" / "1.stale-1").mkdir()  # a run moved aside does not count
    lines = report.coverage(str(tmp_path))
    env2 = next(line for line in lines if line.startswith("| env2 "))
    others = ", ".join(m for m in METHODS if m not in ("ours", "sac"))
    assert env2 == f"| env2 | 4 of 18 | seeds 1, 2 of ours; seeds 0, 1, 2 of {others} |"
    assert next(line for line in lines if line.startswith("| env1 ")) == \
        "| env1 | 0 of 18 | seeds 0, 1, 2 of every method |"


def test_a_variant_run_is_shown_beside_its_comparison_run_at_the_common_step(tmp_path):
    import json as _json

    def run(root, name, steps, n_starts):
        d = root / "env2" / name / "0"
        d.mkdir(parents=True)
        (d / "config.json").write_text(_json.dumps({"method": "ours", "config": {"shield": {"n_starts": n_starts},
                                                                                 "extra": {"train": {"checkpoint_every": n_starts}}}}))
        lines = ["step,episodes,goals,collisions,stuck,goals_to_collisions"]
        lines += [f"{s},{s // 100},{s // 10},{s // 1000 + n_starts},1,{(s // 10) / (s // 1000 + n_starts):.4f}"
                  for s in steps]
        (d / "metrics.csv").write_text("\n".join(lines) + "\n")

    run(tmp_path / "runs", "ours", [1000, 2000, 3000], 10)
    run(tmp_path / "variants", "ours_two_starts", [1000, 2000], 2)
    run(tmp_path / "variants", "ours_orphan", [1000], 2)  # its comparison run is the same one: also shown
    rows = report.variants(str(tmp_path / "runs"), str(tmp_path / "variants"))
    assert "| env2 | ours | 0 | default | 2000 | 200 | 12 | 1 | 20 | 16.67 |  |" in rows
    assert "| env2 | ours | 0 | ours_two_starts | 2000 | 200 | 4 | 1 | 20 | 50.00 | shield.n_starts 10 → 2 |" in rows
    assert "| env2 | ours | 0 | ours_orphan | 1000 | 100 | 3 | 1 | 10 | 33.33 | shield.n_starts 10 → 2 |" in rows
    assert report.variants(str(tmp_path / "none"), str(tmp_path / "variants")) == []
    # a training setting is a change (how the run was kept, e.g. checkpoint_every above, is not)
    cfg_path = tmp_path / "variants" / "env2" / "ours_two_starts" / "0" / "config.json"
    cfg = _json.loads(cfg_path.read_text())
    cfg["config"]["extra"]["train"]["r_collision"] = 1000.0
    cfg_path.write_text(_json.dumps(cfg))
    rows = report.variants(str(tmp_path / "runs"), str(tmp_path / "variants"))
    assert any(r.endswith("| train.r_collision None → 1000.0, shield.n_starts 10 → 2 |") for r in rows), rows


def test_claims_say_whether_the_deciding_difference_is_beyond_the_seeds_spread():
    def rows(goals, collisions):
        return [{"step": 100000, "goals": g, "collisions": c, "goals_to_collisions": g / c}
                for g, c in zip(goals, collisions)]

    data = {("env1", "ours"): rows([1000, 1010], [50, 52]), ("env1", "sac"): rows([920, 1120], [80, 82]),
            ("env1", "sac_lag"): rows([800], [90])}
    got = {c: (ok, sp) for e, c, ok, n, sp in report.claims(data)}
    assert got["ours collides less than sac"] == (True, "beyond the seeds' spread")  # 51 vs 81, std ≈ 1.4 each
    assert got["sac reaches the most goals"] == (True, "within the seeds' spread")  # 1020 vs 1005, std 141
    assert got["ours collides less than sac_lag"] == (True, "one seed")
    assert got["ours has the highest goals-to-collisions ratio"] == (True, "one seed")  # sac_lag: one seed
    # the highest: beyond only if beyond every other method; not the highest: if any above is beyond
    data[("env1", "sac_lag")] = rows([700, 1700], [90, 80])  # ratio 7.8, 21.3: overlaps ours' 20.0, 19.4
    got = {c: (ok, sp) for e, c, ok, n, sp in report.claims(data)}
    assert got["ours has the highest goals-to-collisions ratio"] == (True, "within the seeds' spread")
    data[("env1", "sac_lag")] = rows([2100, 2200], [50, 51])  # ratio ≈ 42.6, far above
    got = {c: (ok, sp) for e, c, ok, n, sp in report.claims(data)}
    assert got["ours has the highest goals-to-collisions ratio"] == (False, "beyond the seeds' spread")
    assert got["sac reaches the most goals"] == (False, "beyond the seeds' spread")


@pytest.mark.parametrize("text, why", [
    ("", "Expecting value"),
    ('{"episodes": 100, "goals_per', "Unterminated string"),
    ("[1, 2]", "expected one JSON object"),
    ("goals_per_episode: 7.2\n{\"episodes\": 100}\n", "Expecting value"),  # a table before the object
])
def test_an_evaluation_file_is_one_json_object_or_an_error_naming_it(tmp_path, text, why):
    path = tmp_path / "env1_ours_own.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"env1_ours_own\.json: not an evaluation") as exc:
        report.read_evaluation(str(path))
    assert why in str(exc.value)


def test_every_committed_evaluation_is_strict_json():
    import glob

    paths = sorted(glob.glob(os.path.join(ROOT, "results", "eval", "*.json")))
    assert paths
    for path in paths:
        report.read_evaluation(path)  # raises ValueError naming a file that is not one JSON object


def test_an_evaluation_of_a_since_replaced_policy_is_marked(tmp_path):
    d = tmp_path / "ours"
    d.mkdir()
    (d / "metrics.csv").write_text("step,goals\n1000,1\n300000,9\n")
    assert report.policy_label({"policy": str(d), "trained_steps": 300000}) == str(d)
    assert report.policy_label({"policy": str(d), "trained_steps": 100000}) == f"{d} (replaced since)"
    assert report.policy_label({"policy": str(tmp_path / "gone"), "trained_steps": 100000}) == str(tmp_path / "gone")
    assert report.policy_label({"policy": str(d)}) == str(d)


def test_evaluations_of_a_policy_about_to_be_replaced_are_kept_under_its_length(tmp_path):
    import json

    ev = tmp_path / "eval"
    ev.mkdir()
    pol = str(tmp_path / "policies" / "env2" / "ours")
    for name, policy, steps in (("env2_ours_own.json", pol, 100000), ("env2_ours_noshield.json", pol + "/", 100000),
                                ("env2_ours_smooth05.json", pol, 100000), ("env2_ours_other.json", "elsewhere", 100000),
                                ("env2_ours_nosteps.json", pol, None), ("env2_sac_own.json", pol, 100000)):
        (ev / name).write_text(json.dumps({"policy": policy, "trained_steps": steps}) + "\n")
    moved = report.keep_replaced_evaluations(str(tmp_path), "env2", "ours", pol)
    assert sorted(os.path.basename(b) for _, b in moved) == [
        "env2_ours100k_noshield.json", "env2_ours100k_own.json", "env2_ours100k_smooth05.json"]
    assert sorted(os.listdir(ev)) == ["env2_ours100k_noshield.json", "env2_ours100k_own.json",
                                      "env2_ours100k_smooth05.json", "env2_ours_nosteps.json",
                                      "env2_ours_other.json", "env2_sac_own.json"]
    assert report.read_evaluation(str(ev / "env2_ours100k_own.json")) == {"policy": pol, "trained_steps": 100000}


def test_a_kept_evaluation_is_never_overwritten_by_a_later_one_of_as_many_steps(tmp_path):
    import json

    ev = tmp_path / "eval"
    ev.mkdir()
    pol = str(tmp_path / "policies" / "env2" / "ours")
    for name, steps in (("env2_ours_own.json", 100000), ("env2_ours_noshield.json", 100000),
                        ("env2_ours100k_own.json", 100000)):  # the last: kept from an earlier 100k policy
        (ev / name).write_text(json.dumps({"policy": pol if "100k" not in name else "old", "trained_steps": steps}))
    with pytest.raises(FileExistsError, match="env2_ours100k_own.json exists already"):  # no generation to tell them by
        report.keep_replaced_evaluations(str(tmp_path), "env2", "ours", pol)
    assert sorted(os.listdir(ev)) == ["env2_ours100k_own.json", "env2_ours_noshield.json", "env2_ours_own.json"]
    moved = report.keep_replaced_evaluations(str(tmp_path), "env2", "ours", pol, generation=2)
    assert sorted(os.path.basename(b) for _, b in moved) == ["env2_ours100k_gen2_noshield.json", "env2_ours100k_gen2_own.json"]
    assert report.read_evaluation(str(ev / "env2_ours100k_own.json"))["policy"] == "old"  # untouched
    for name in ("env2_ours_own.json", "env2_ours100k_gen2_own.json"):
        (ev / name).write_text(json.dumps({"policy": pol, "trained_steps": 100000}))
    with pytest.raises(FileExistsError, match="env2_ours100k_gen2_own.json exists already"):
        report.keep_replaced_evaluations(str(tmp_path), "env2", "ours", pol, generation=2, tag_generation=True)
    assert (ev / "env2_ours_own.json").exists()


def test_pilot_rows_show_each_variant_beside_its_comparison_run_at_10k_20k_30k(tmp_path):
    import json as _json

    header = "step,episodes,goals,collisions,stuck,supervisor_alpha,supervisor_log_pi,task_alpha\n"

    def run(root, method, seed, rows, with_log_pi=True):
        d = root / "env2" / method / seed
        d.mkdir(parents=True)
        (d / "config.json").write_text(_json.dumps({"method": "ours", "config": {}}))
        (d / "metrics.csv").write_text(header + "".join(
            f"{s},{s // 1000},{g},{c},1,0.5,{'6.0' if with_log_pi else 'nan'},0.1\n" for s, g, c in rows))

    runs, variants = tmp_path / "runs", tmp_path / "variants"
    run(runs, "ours", "0", [(10000, 3, 28), (20000, 12, 45), (30000, 31, 68)], with_log_pi=False)
    run(variants, "gen2", "0", [(10000, 4, 1), (20000, 9, 2), (25000, 11, 2)])
    rows = report.pilot_rows(str(runs), str(variants))
    assert rows == [
        "| env2 | ours | 0 | comparison | 10000 | 3 | 28 | 1 | 10 | 0.5 | – | 0.1 |",
        "| env2 | ours | 0 | gen2 | 10000 | 4 | 1 | 1 | 10 | 0.5 | 6 | 0.1 |",
        "| env2 | ours | 0 | comparison | 20000 | 12 | 45 | 1 | 20 | 0.5 | – | 0.1 |",
        "| env2 | ours | 0 | gen2 | 20000 | 9 | 2 | 1 | 20 | 0.5 | 6 | 0.1 |",
    ]  # 30,000 steps: the variant has not reached it


def _fake_run(root, env, method, seed, gen, steps=1000):
    import json as _json
    d = root / env / method / str(seed)
    d.mkdir(parents=True)
    (d / "metrics.csv").write_text("step,episodes,goals,collisions,stuck,goals_to_collisions,wall_s\n"
                                   f"{steps},3,5,1,0,5.0,10\n")
    shield = {"horizon": 10, **({"w_min": 0.1} if gen == 2 else {})}
    (d / "config.json").write_text(_json.dumps({"env": env, "method": method, "seed": seed,
                                                "code_version": f"v{gen}", "config": {"shield": shield}}))


def test_a_method_mixing_shield_generations_is_refused_and_generations_are_shown_apart(tmp_path):
    runs, gen1 = tmp_path / "runs", tmp_path / "runs_gen1"
    _fake_run(runs, "env1", "ours", 0, 2)
    _fake_run(runs, "env1", "sac", 0, 1)  # no shield: no generation
    _fake_run(gen1, "env1", "ours", 0, 1)
    page = report.build(str(runs), str(tmp_path), str(tmp_path), str(gen1))
    assert "| env1 | ours | 2 | 0 | v2 |" in page and "| env1 | sac |" not in page.split("### Shield generation")[1]
    first = page.split("## First shield generation")[1]
    assert "| ours | 1 | 1000 |" in first
    _fake_run(runs, "env1", "ours", 1, 1)
    with pytest.raises(ValueError, match=r"env1/ours mixes shield generations \(generation 1: seeds 1; "
                                         r"generation 2: seeds 0\)"):
        report.build(str(runs), str(tmp_path), str(tmp_path), str(gen1))
    assert report.main(["--runs", str(runs), "--results", str(tmp_path), "--out", str(tmp_path / "r.md"),
                        "--no-figures"]) == 2


def test_shield_generation_is_read_from_the_resolved_config():
    assert report.shield_generation({"shield": {"w_min": 0.1}}) == 2
    assert report.shield_generation({"shield": {"horizon": 10}}) == 1 and report.shield_generation({}) == 1


def test_an_evaluation_by_first_generation_code_of_a_folder_now_holding_a_second_generation_policy_is_replaced(tmp_path):
    import json as _json
    (tmp_path / "metrics.csv").write_text("step,goals\n100000,5\n")
    (tmp_path / "config.json").write_text(_json.dumps({"config": {"shield": {"w_min": 0.1}}}))
    e = {"policy": str(tmp_path), "trained_steps": 100000, "config": {"shield": {"horizon": 10}}}
    assert report.replaced(e) and report.policy_label(e).endswith("(replaced since)")
    assert not report.replaced({**e, "config": {"shield": {"w_min": 0.1}}})


def test_collision_kinds_are_listed_and_an_evaluation_before_the_count_is_blank():
    assert report._kinds({"collision_kinds": {"lidar return": 10, "fallback": 1}}) == "lidar return 10, fallback 1"
    assert report._kinds({"collision_kinds": {}}) == "none"
    assert report._kinds({}) == ""
