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
