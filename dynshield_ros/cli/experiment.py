"""`dynshield experiment`: a sweep of independent, resumable training runs, then figure and summary.

    dynshield experiment --envs env1,env2,env3 --methods ours,sac,sac_lag,sac_pid,mpc_tuned,ours_goal \\
        --seeds 0,1,2 --steps 100000 --runs runs --workers 2
    dynshield experiment ... --ray-address auto      # the same runs as Ray tasks on a cluster

Each run lives in <runs>/<env>/<method>/<seed>: finished runs are skipped, interrupted ones resume
from their last checkpoint, so an interrupted sweep continues where it stopped. At the end the
paper-layout figure goes to <results>/figure.png (and the ablation to ablation.png) and the table
of final goals, collisions and ratio (mean ± std over seeds) to <results>/summary.md.
"""
from __future__ import annotations

import argparse
import csv
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from ..core.config import ENVIRONMENTS
from ..core.pipeline import METHODS
from . import json_line, parse_sets, positive_int


def run_dir(runs: str, env: str, method: str, seed: int) -> str:
    return os.path.join(runs, env, method, str(seed))


def run_one(spec: dict) -> dict:
    """Train (or resume, or skip) one run; returns its final metrics. Used locally and by Ray."""
    import torch  # noqa: PLC0415

    from ..core.train import make_trainer  # noqa: PLC0415

    out = run_dir(spec["runs"], spec["env"], spec["method"], spec["seed"])
    ck = os.path.join(out, "checkpoint.pt")
    if os.path.exists(ck):
        step = int(torch.load(ck, weights_only=True)["step"])
        if step >= spec["steps"]:
            return {**spec, "status": "done", "step": step}
    elif os.path.exists(os.path.join(out, "metrics.csv")):
        # died before its first checkpoint (or metrics copied without one): nothing to resume;
        # move it aside rather than delete anything, and start afresh
        os.replace(out, f"{out}.stale-{int(time.time())}")
    t = make_trainer(spec["method"], spec["env"], spec["seed"], spec["steps"], out, **spec.get("overrides", {}))
    try:
        row = t.run(resume=True)
    finally:
        t.close()
    return {**spec, "status": "trained", "step": row["step"], "goals": row["goals"], "collisions": row["collisions"]}


def _run_rows(runs: str) -> dict[tuple[str, str], list[tuple[str, list[dict]]]]:
    from .plot import iter_runs  # noqa: PLC0415

    out: dict[tuple[str, str], list[tuple[str, list[dict]]]] = {}
    for env, method, seed, path in iter_runs(runs):
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        if rows:
            out.setdefault((env, method), []).append((seed, rows))
    return out


def common_steps(runs: str) -> dict[str, int | None]:
    """Per environment, the largest step at which every run of it logged metrics (None: none)."""
    return _common_steps(_run_rows(runs))


def _common_steps(run_rows: dict) -> dict[str, int | None]:
    shared: dict[str, set[int]] = {}
    for (env, _m), seeds in run_rows.items():
        for _seed, rows in seeds:
            steps = {int(float(r["step"])) for r in rows}
            shared[env] = shared[env] & steps if env in shared else steps
    return {env: max(steps) if steps else None for env, steps in shared.items()}


def final_rows(runs: str, common_step: bool = True) -> dict[tuple[str, str], list[dict]]:
    """{(env, method): [one metrics row per seed]}.

    common_step: each run's row at common_steps(runs)[env], the last step at which every run of
    the environment logged, so that methods are compared after the same number of env steps while
    some runs are still going (an environment whose runs share no step is left out); otherwise
    each run's last row.
    """
    run_rows = _run_rows(runs)  # every metrics.csv read once
    limit = _common_steps(run_rows) if common_step else {}
    out: dict[tuple[str, str], list[dict]] = {}
    for (env, method), seeds in run_rows.items():
        for seed, rows in seeds:
            if common_step:
                rows = [r for r in rows if limit[env] is not None and int(float(r["step"])) == limit[env]]
                if not rows:
                    continue
            out.setdefault((env, method), []).append({"seed": seed, **rows[-1]})
    return out


def mean_std(a: np.ndarray, digits: int) -> str:
    """'mean ± std' over seeds (sample std, ddof = 1); one seed has no spread: 'mean' alone."""
    if len(a) < 2:
        return f"{a.mean():.{digits}f}"
    return f"{a.mean():.{digits}f} ± {a.std(ddof=1):.{digits}f}"


def summary_markdown(runs: str) -> str:
    """Per environment: final accumulated goals, collisions and ratio, mean ± std over seeds
    (sample std; a single seed is shown without one)."""
    data = final_rows(runs)
    lines = []
    for env in sorted({e for e, _ in data}):
        lines += [f"### {env}", "", "| method | seeds | steps | goals | collisions | goals / collisions |",
                  "|---|---|---|---|---|---|"]
        order = [m for m in METHODS if (env, m) in data]
        for m in order:
            rows = data[(env, m)]
            stat = lambda k: np.array([float(r[k]) for r in rows])  # noqa: E731
            steps = sorted({int(r["step"]) for r in rows})
            lines.append(f"| {m} | {len(rows)} | {'/'.join(map(str, steps))} | {mean_std(stat('goals'), 1)} | "
                         f"{mean_std(stat('collisions'), 1)} | {mean_std(stat('goals_to_collisions'), 2)} |")
        lines.append("")
    return "\n".join(lines)


def write_summary(path: str, runs: str) -> None:
    """<results>/summary.md: the final-rows table of every environment in `runs`."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(f"# Sweep summary\n\nGenerated by `dynshield experiment` from `{runs}`.\n\n")
        f.write(summary_markdown(runs))


def _ray_map(specs: list[dict], address: str) -> list[dict]:
    import ray  # noqa: PLC0415

    ray.init(address=None if address == "local" else address, ignore_reinit_error=True,
             include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(run_one)
        return ray.get([task.remote(s) for s in specs])
    finally:
        ray.shutdown()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield experiment", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=",".join(ENVIRONMENTS))
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=positive_int, default=100_000)
    p.add_argument("--runs", default="runs")
    p.add_argument("--results", default="results")
    p.add_argument("--workers", type=positive_int, default=max(1, (os.cpu_count() or 2)), help="local parallel runs")
    p.add_argument("--ray-address", default=None, help="run on Ray: 'auto', 'ray://host:10001' or 'local'")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="train.* override for every run")
    p.add_argument("--export", default=None, metavar="DIR",
                   help="copy each run's metrics.csv and config.json to DIR/<env>/<method>/<seed> (e.g. results/runs)")
    args = p.parse_args(argv)
    envs, methods = args.envs.split(","), args.methods.split(",")
    for e in envs:
        if e not in ENVIRONMENTS:
            p.error(f"unknown environment {e!r}; valid: {', '.join(ENVIRONMENTS)}")
    for m in methods:
        if m not in METHODS:
            p.error(f"unknown method {m!r}; valid: {', '.join(METHODS)}")
    try:
        overrides = parse_sets(args.set)
    except ValueError as e:
        p.error(str(e))
    seeds = []
    for s in args.seeds.split(","):
        try:
            seeds.append(int(s))
        except ValueError:
            p.error(f"--seeds {args.seeds!r}: {s!r} is not a whole number (expected e.g. 0,1,2)")
    specs = [{"env": e, "method": m, "seed": s, "steps": args.steps, "runs": args.runs, "overrides": overrides}
             for e in envs for m in methods for s in seeds]
    def export(s: dict) -> None:
        """Copy a finished run's metrics and config to --export (locally as soon as it finishes;
        on Ray once all have)."""
        if not args.export:
            return
        src, dst = run_dir(args.runs, s["env"], s["method"], s["seed"]), run_dir(args.export, s["env"], s["method"], s["seed"])
        os.makedirs(dst, exist_ok=True)
        for name in ("metrics.csv", "config.json"):
            if os.path.exists(os.path.join(src, name)):
                shutil.copy2(os.path.join(src, name), os.path.join(dst, name))

    results = []
    if args.ray_address:
        results = _ray_map(specs, args.ray_address)
        for s in specs:
            export(s)
    else:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            futures = {pool.submit(run_one, s): s for s in specs}
            for fut in as_completed(futures):
                r = fut.result()
                results.append(r)
                export(futures[fut])
                print(f"{r['env']}/{r['method']}/{r['seed']}: {r['status']} at step {r['step']}", file=sys.stderr)
    os.makedirs(args.results, exist_ok=True)
    from .plot import collect, plot_ablation, plot_main  # noqa: PLC0415

    data = collect(args.export or args.runs)
    figs = [plot_main(data, os.path.join(args.results, "figure.png"))]
    if any(m == "ours_goal" for _, m in data):
        figs.append(plot_ablation(data, os.path.join(args.results, "ablation.png")))
    write_summary(os.path.join(args.results, "summary.md"), args.export or args.runs)
    print(json_line({"runs": len(results), "trained": sum(r["status"] == "trained" for r in results),
                      "figures": figs, "summary": os.path.join(args.results, "summary.md")}))
    return 0
