"""`dynshield experiment`: a sweep of independent, resumable training runs, then figure and summary.

    dynshield experiment --envs env1,env2,env3 --methods ours,sac,sac_lag,sac_pid,mpc_tuned,ours_goal \\
        --seeds 0,1,2 --steps 100000 --runs runs --workers 2
    dynshield experiment ... --ray-address auto      # the same runs as Ray tasks on a cluster
    dynshield experiment --items env2:ours:0,env2:mpc_tuned:0,env3:ours:0 --workers 2 \
        --export results/runs --ship                # these runs in this order; ship each seed 0

Each run lives in <runs>/<env>/<method>/<seed>: finished runs are skipped, interrupted ones resume
from their last checkpoint, so an interrupted sweep continues where it stopped (run the same
command again). --workers runs that many at once (one torch thread each by default); a free
worker takes the next run in order. --export copies each finished run's metrics.csv and
config.json to DIR/<env>/<method>/<seed>; --ship puts each finished seed-0 run's policy in
policies/ and evaluates it (`dynshield ship`; --variants adds the ours evaluation variants). At the
end the paper-layout figure goes to <results>/figure.png (and the ablation to ablation.png) and the
table of final goals, collisions and ratio (mean ± std over seeds) to <results>/summary.md
(<results> defaults to <runs>/results). `dynshield report` then regenerates docs/results.md.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed


from ..core.config import ENVIRONMENTS
from ..core.pipeline import METHODS
from . import json_line, parse_sets, positive_int
from .summary import write_summary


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
    return {**spec, "status": "trained", "step": row["step"], "goals": row["goals"], "collisions": row["collisions"],
            "start_steps": t.tcfg.start_steps}


def parse_items(text: str) -> list[tuple[str, str, int]]:
    """`env2:ours:0,env2:mpc_tuned:0` -> [(env, method, seed), ...]; ValueError names a bad item."""
    items = []
    for item in filter(None, (i.strip() for i in text.replace(" ", ",").split(","))):
        parts = item.split(":")
        if len(parts) != 3:
            raise ValueError(f"--items: {item!r} is not ENV:METHOD:SEED (e.g. env2:ours:0)")
        env, method, seed = parts
        if env not in ENVIRONMENTS:
            raise ValueError(f"--items {item!r}: unknown environment {env!r}; valid: {', '.join(ENVIRONMENTS)}")
        if method not in METHODS:
            raise ValueError(f"--items {item!r}: unknown method {method!r}; valid: {', '.join(METHODS)}")
        try:
            items.append((env, method, int(seed)))
        except ValueError:
            raise ValueError(f"--items {item!r}: seed {seed!r} is not a whole number") from None
    if not items:
        raise ValueError("--items: expected at least one ENV:METHOD:SEED")
    return items


def describe_result(r: dict) -> str:
    """One line for a finished (or skipped) run; a run that never left its random warm-up says so."""
    line = f"{r['env']}/{r['method']}/{r['seed']}: {r['status']} at step {r['step']}"
    if r["status"] == "trained" and r["step"] <= r.get("start_steps", 0):
        line += (f" (still in its random warm-up: start_steps {r['start_steps']}; its policy has not acted "
                 "yet, train longer)")
    return line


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
    p.add_argument("--results", default=None, help="figure and summary folder (default <runs>/results)")
    p.add_argument("--items", default=None, metavar="ENV:METHOD:SEED,...",
                   help="these runs in this order (instead of --envs x --methods x --seeds)")
    p.add_argument("--workers", type=positive_int, default=max(1, (os.cpu_count() or 2)), help="local parallel runs")
    p.add_argument("--ray-address", default=None, help="run on Ray: 'auto', 'ray://host:10001' or 'local'")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="train.* override for every run")
    p.add_argument("--export", default=None, metavar="DIR",
                   help="copy each run's metrics.csv and config.json to DIR/<env>/<method>/<seed> (e.g. results/runs)")
    p.add_argument("--ship", action="store_true",
                   help="ship each finished seed-0 run to policies/ and evaluate it (dynshield ship)")
    p.add_argument("--variants", action="store_true", help="with --ship: the ours evaluation variants too")
    p.add_argument("--episodes", type=positive_int, default=100, help="with --ship: evaluation episodes")
    args = p.parse_args(argv)
    args.results = args.results or os.path.join(args.runs, "results")
    if args.variants and not args.ship:
        p.error("--variants: expected with --ship")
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
    runs = [(e, m, s) for e in envs for m in methods for s in seeds]
    if args.items:
        try:
            runs = parse_items(args.items)
        except ValueError as e:
            p.error(str(e))
    specs = [{"env": e, "method": m, "seed": s, "steps": args.steps, "runs": args.runs, "overrides": overrides}
             for e, m, s in runs]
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

    def ship_run(s: dict) -> None:
        from .ship import ShipError, ship  # noqa: PLC0415

        try:
            ship(run_dir(args.runs, s["env"], s["method"], s["seed"]), episodes=args.episodes,
                 variants=args.variants, log=lambda m: print(m, file=sys.stderr))
        except ShipError as exc:
            print(f"error: {exc}", file=sys.stderr)

    results = []
    if args.ray_address:
        results = _ray_map(specs, args.ray_address)
        for s in specs:
            export(s)
            if args.ship and s["seed"] == 0:
                ship_run(s)
    else:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            futures = {pool.submit(run_one, s): s for s in specs}
            for fut in as_completed(futures):
                r = fut.result()
                results.append(r)
                export(futures[fut])
                print(describe_result(r), file=sys.stderr)
                if args.ship and r["seed"] == 0 and r["step"] >= r["steps"]:
                    ship_run(futures[fut])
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
