"""docs/results.md is what `dynshield report` makes of the committed runs: nothing in it is typed by hand."""
import os

from dynshield_ros import report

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
