"""`dynshield plot`: the paper-layout figure and the ablation figure from metrics.csv files."""
import json
import os
import shutil
import struct

import pytest

from dynshield_ros.cli import plot

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CSV = os.path.join(ROOT, "results", "runs", "env1", "sac", "0", "metrics.csv")  # a committed run


def _png_width(path) -> int:
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">I", head[16:20])[0]


def test_the_ablation_covers_every_environment_with_an_ours_goal_run(tmp_path, capsys):
    for env, method in [("env1", "ours"), ("env1", "ours_goal"), ("env2", "ours"), ("env2", "ours_goal"),
                        ("env3", "ours"), ("env3", "sac")]:
        d = tmp_path / "runs" / env / method / "0"
        d.mkdir(parents=True)
        shutil.copy(CSV, d / "metrics.csv")
    out, abl = tmp_path / "fig.png", tmp_path / "abl.png"
    assert plot.main([str(tmp_path / "runs"), "--out", str(out), "--ablation", str(abl)]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["figures"] == [str(out), str(abl)]
    assert _png_width(abl) / _png_width(out) == pytest.approx(2 / 3, rel=0.05)  # env1 and env2 of three
    shutil.rmtree(tmp_path / "runs" / "env1" / "ours_goal")
    shutil.rmtree(tmp_path / "runs" / "env2" / "ours_goal")
    out.unlink()
    abl.unlink()
    assert plot.main([str(tmp_path / "runs"), "--out", str(out), "--ablation", str(abl)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: no ours_goal run") and "Traceback" not in err
    assert not out.exists() and not abl.exists()  # refused before anything is written


def test_no_runs_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    empty_csv = tmp_path / "header_only" / "env1" / "ours" / "0"
    empty_csv.mkdir(parents=True)
    (empty_csv / "metrics.csv").write_text("step,goals,collisions,goals_to_collisions\n")
    for runs in (tmp_path / "empty", tmp_path / "missing", tmp_path / "header_only"):
        assert plot.main([str(runs), "--out", str(tmp_path / "fig.png")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"error: no runs in '{runs}'"), err
    assert not (tmp_path / "fig.png").exists()


def test_a_short_run_is_drawn_on_axes_from_zero_with_the_ratio_convention_named(tmp_path, monkeypatch):
    """One goal and no collision: the ratio is goals / max(collisions, 1) = 1 (the paper's, from
    Recovery RL), the label says so, and the count axes start at 0 (not -0.04 ... 0.04)."""
    from matplotlib.figure import Figure  # noqa: PLC0415

    run = tmp_path / "runs" / "env1" / "ours" / "0"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text("step,episodes,goals,collisions,goals_to_collisions\n"
                                     "1000,2,0,0,0\n2000,3,1,0,1\n")
    drawn = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig), save(fig, *a, **k))[1])
    assert plot.main([str(tmp_path / "runs"), "--out", str(tmp_path / "fig.png")]) == 0
    (fig,) = drawn
    axes = {key: ax for (key, _label), ax in zip(plot.ROWS, fig.axes)}
    ratio = axes["goals_to_collisions"]
    assert "max(acc. collisions, 1)" in ratio.get_ylabel() and "1 goal, 0 collisions = 1" in ratio.get_ylabel()
    assert list(ratio.lines[0].get_ydata()) == [0.0, 1.0]
    assert list(axes["collisions"].lines[0].get_ydata()) == [0.0, 0.0]
    for key, ax in axes.items():
        lo, hi = ax.get_ylim()
        assert lo == 0.0 and hi >= 1.0, (key, lo, hi)


def test_a_curve_of_few_rows_has_markers_and_a_long_one_none(tmp_path):
    """One metrics row per run drew an empty-looking figure: few points are drawn as markers."""
    for method, rows in (("sac", 1), ("ours", 30)):
        run = tmp_path / "runs" / "env1" / method / "0"
        run.mkdir(parents=True)
        (run / "metrics.csv").write_text("step,episodes,goals,collisions,goals_to_collisions\n" + "".join(
            f"{1000 * (i + 1)},{i},{i},0,{i}\n" for i in range(rows)))
    fig = plot.figure(plot.collect(str(tmp_path / "runs")), methods=("sac", "ours"))
    lines = {ln.get_label().split(" ")[0]: ln for ln in fig.axes[0].lines}
    assert lines["SAC"].get_marker() == "o" and len(lines["SAC"].get_xdata()) == 1
    assert lines["Ours"].get_marker() in ("None", None, "")
