"""`dynshield bench train`: env steps per second of the training loop, per method, after warm-up.

Defaults as in training ([256, 256], batch 256, T = 10 shield; supervisor 2 and task 1 gradient
steps per env step). Reports where each step's time goes: gradient updates, shield, world,
acting (policies + observation building) and the rest of the loop. `--device cuda` puts the
networks and replay buffers on the GPU (as `dynshield train --device cuda`); on a GPU the update
times include their kernels: each update waits for its metrics to come back to the host.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict

from ...core.pipeline import METHODS
from .. import json_line, progress_bar
from . import run_record


def _timed(obj, name: str, acc: dict, key: str) -> None:
    fn = getattr(obj, name)

    def wrapper(*a, **kw):
        t0 = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            acc[key] += time.perf_counter() - t0

    setattr(obj, name, wrapper)


def bench_method(method: str, env: str, warmup: int, steps: int, threads: int, device: str = "cpu") -> dict:
    from ...core import train as train_mod  # noqa: PLC0415

    t = train_mod.make_trainer(method, env, seed=0, steps=10**9, out_dir=None, start_steps=warmup // 2,
                               update_after=warmup // 2, torch_threads=threads, device=device)
    bar = progress_bar(warmup + steps, f"{method} (warm-up, then timed)", "step", mininterval_s=1.0)
    for _ in range(warmup):  # fills the buffers, compiles/warms solvers and kernels
        t.train_step()
        bar.update()
    acc: dict = defaultdict(float)
    _timed(t.task, "update", acc, "update_task")
    if t.sup is not None:
        _timed(t.sup, "update", acc, "update_supervisor")
    if t.shield is not None:
        _timed(t.shield, "solve", acc, "shield")
    _timed(t.world, "step", acc, "world")
    for agent in (a for a in (t.task, t.sup) if a is not None):
        _timed(agent, "act", acc, "act")
    t0 = time.perf_counter()
    for _ in range(steps):
        t.train_step()
        bar.update()
    wall = time.perf_counter() - t0
    bar.close()
    t.close()
    parts = {k: round(v / steps * 1e3, 3) for k, v in acc.items()}
    parts["rest"] = round(wall / steps * 1e3 - sum(parts.values()), 3)
    return {"steps_per_s": round(steps / wall, 2), "ms_per_step": round(wall / steps * 1e3, 3), "breakdown_ms": parts}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench train", description=__doc__)
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--env", default="env1")
    p.add_argument("--warmup", type=int, default=600, help="env steps before timing (half random, then learning)")
    p.add_argument("--steps", type=int, default=300, help="timed env steps per method")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda: where the networks and buffers live")
    args = p.parse_args(argv)
    from ...core.sac import resolve_device  # noqa: PLC0415

    try:
        device = str(resolve_device(args.device))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = {"bench": "train", **run_record(), "env": args.env, "steps": args.steps, "threads": args.threads, "device": device}
    if device.startswith("cuda"):
        import torch  # noqa: PLC0415

        out["gpu"] = torch.cuda.get_device_name(torch.device(device))
    for m in args.methods.split(","):
        r = bench_method(m, args.env, args.warmup, args.steps, args.threads, device)
        out[m] = r
        print(f"{m:10s} {r['steps_per_s']:8.1f} env steps/s  {r['breakdown_ms']}", flush=True)
    print(json_line(out))
    return 0
