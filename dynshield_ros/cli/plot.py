"""`dynshield plot RUNS --out fig.png`: the paper's figure from the runs' metrics.csv files.

RUNS holds <env>/<method>/<seed>/metrics.csv. Rows: goals-to-collisions ratio, accumulated
collisions, accumulated goals; columns: environments; one line per method (mean ± std over seeds)
in the paper's colours. `--ablation` writes the comparison of ours and ours_goal beside it (every
environment with an ours_goal run; the paper's is env1).
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
from glob import glob

import numpy as np

from . import json_line

COLORS = {"ours": "tab:purple", "sac": "tab:blue", "sac_lag": "tab:green", "sac_pid": "tab:orange",
          "mpc_tuned": "tab:red", "ours_goal": "tab:brown"}
LABELS = {"ours": "Ours", "sac": "SAC", "sac_lag": "SAC_LAG", "sac_pid": "SAC_PID", "mpc_tuned": "MPC_TUNED",
          "ours_goal": "Ours + goal info"}
ROWS = [("goals_to_collisions", "Acc. goals / max(acc. collisions, 1)\n(the paper's ratio: 1 goal, 0 collisions = 1)"),
        ("collisions", "Accumulated collisions"), ("goals", "Accumulated goals")]
"""(metrics.csv column, y-axis label) of each row. All three are >= 0: their axes start at 0, so a
run without collisions is a line on the floor, not in the middle of a −0.04 … 0.04 axis."""
MAIN_METHODS = ("ours", "sac", "sac_lag", "sac_pid", "mpc_tuned")


def read_metrics(path: str) -> dict[str, np.ndarray]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows]) for k in rows[0]}


def iter_runs(runs_dir: str):
    """(env, method, seed, metrics.csv path) of every run folder <runs>/<env>/<method>/<seed>;
    folders whose seed is not a number (a run moved aside as <seed>.stale-<time>) are skipped."""
    for path in sorted(glob(os.path.join(runs_dir, "*", "*", "*", "metrics.csv"))):
        seed_dir = os.path.dirname(path)
        method_dir = os.path.dirname(seed_dir)
        if os.path.basename(seed_dir).isdigit():
            yield os.path.basename(os.path.dirname(method_dir)), os.path.basename(method_dir), \
                os.path.basename(seed_dir), path


def collect(runs_dir: str) -> dict[tuple[str, str], list[dict]]:
    """{(env, method): [metrics of each seed]}"""
    out: dict[tuple[str, str], list[dict]] = {}
    for env, method, _seed, path in iter_runs(runs_dir):
        m = read_metrics(path)
        if m:
            out.setdefault((env, method), []).append(m)
    return out


FEW_POINTS = 20
"""A curve with at most this many points is drawn with markers."""


def mean_std(runs: list[dict], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and sample std (ddof = 1; zero for one seed) over seeds on the steps that all seeds reached."""
    n = min(len(r["step"]) for r in runs)
    steps = runs[0]["step"][:n]
    vals = np.stack([r[key][:n] for r in runs])
    sd = vals.std(axis=0, ddof=1) if len(runs) > 1 else np.zeros(n)
    return steps, vals.mean(axis=0), sd


def _panel(ax, runs_by_method: dict[str, list[dict]], key: str) -> None:
    for method, runs in runs_by_method.items():
        steps, mu, sd = mean_std(runs, key)
        c = COLORS.get(method, "gray")
        # a curve of a few metrics rows (a short run) is drawn with markers: one row alone is no line
        marker = "o" if len(steps) <= FEW_POINTS else None
        ax.plot(steps, mu, color=c, lw=2, marker=marker, label=f"{LABELS.get(method, method)} (n={len(runs)})")
        ax.fill_between(steps, mu - sd, mu + sd, color=c, alpha=0.2, lw=0)
    ax.grid(alpha=0.3)


def figure(data: dict, methods=MAIN_METHODS):
    """The paper-layout matplotlib Figure of `data` ({(env, method): [metrics of each seed]}):
    rows ROWS, one column per environment. ValueError when `data` holds no run."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    envs = sorted({e for e, _ in data})
    if not envs:
        raise ValueError("no runs found (expected <runs>/<env>/<method>/<seed>/metrics.csv)")
    fig, axes = plt.subplots(len(ROWS), len(envs), figsize=(4.6 * len(envs), 9), squeeze=False)
    for j, env in enumerate(envs):
        by_method = {m: data[(env, m)] for m in methods if (env, m) in data}
        for i, (key, title) in enumerate(ROWS):
            ax = axes[i][j]
            _panel(ax, by_method, key)
            ax.set_ylim(bottom=0, top=max(ax.get_ylim()[1], 1.0))
            if i == 0:
                ax.set_title(f"Environment {env[-1]}" if env.startswith("env") else env)
            if j == 0:
                ax.set_ylabel(title)
            if i == len(ROWS) - 1:
                ax.set_xlabel("training step")
    handles, labels = axes[0][0].get_legend_handles_labels()
    for ax in axes.flat:  # one legend with every method present anywhere
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab.split(" (")[0] not in [x.split(" (")[0] for x in labels]:
                handles.append(h)
                labels.append(lab)
    ncol = max(1, min(len(labels), 3 * len(axes[0])))  # wraps on a narrow (one-environment) figure
    legend_rows = -(-len(labels) // ncol)
    fig.legend(handles, [lab.split(" (")[0] for lab in labels], loc="upper center", ncol=ncol, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.035 * legend_rows))
    return fig


def plot_main(data: dict, out: str, methods=MAIN_METHODS) -> str:
    """Draw `figure(data, methods)` to `out` (PNG); returns `out`."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig = figure(data, methods)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def ablation_data(data: dict) -> dict:
    """ours and ours_goal of every environment that has an ours_goal run (the paper: env1);
    ValueError when there is none."""
    envs = {e for e, m in data if m == "ours_goal"}
    if not envs:
        raise ValueError("no ours_goal run: the ablation compares ours with ours_goal "
                         "(expected <runs>/<env>/ours_goal/<seed>/metrics.csv)")
    return {k: v for k, v in data.items() if k[0] in envs and k[1] in ("ours", "ours_goal")}


def plot_ablation(data: dict, path: str) -> str:
    """ours against ours_goal in every environment that has an ours_goal run (the paper: env1)."""
    return plot_main(ablation_data(data), path, methods=("ours", "ours_goal"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield plot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", help="folder with <env>/<method>/<seed>/metrics.csv")
    p.add_argument("--out", default="fig.png")
    p.add_argument("--ablation", default=None, help="also write the ours vs ours_goal figure here")
    args = p.parse_args(argv)
    data = collect(args.runs)
    try:  # both checked before anything is written
        if not data:
            raise ValueError(f"no runs in {args.runs!r}: expected <env>/<method>/<seed>/metrics.csv "
                             "with at least one row under it")
        if args.ablation:
            ablation_data(data)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    written = [plot_main(data, args.out)]
    if args.ablation:
        written.append(plot_ablation(data, args.ablation))
    print(json_line({"figures": written, "runs": {f"{e}/{m}": len(v) for (e, m), v in sorted(data.items())}}))
    return 0
