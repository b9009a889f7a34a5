"""`dynshield bench sim`: world steps per second (kinematics + 100-beam scan + collision check)."""
from __future__ import annotations

import argparse
import time

import numpy as np

from ...core.config import ENVIRONMENTS, default_config
from ...core.world import World
from .. import json_line
from . import run_record


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench sim", description=__doc__)
    p.add_argument("--steps", type=int, default=5000, help="timed steps per environment")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    out: dict = {"bench": "sim", **run_record(), "steps": args.steps}
    for env in ENVIRONMENTS:
        world = World(default_config(env))
        world.reset(args.seed)
        rng = np.random.default_rng(args.seed)
        times, resets = [], 0
        for i in range(args.steps):
            v, w = rng.uniform(0.0, 0.5), rng.uniform(-1.0, 1.0)
            t0 = time.perf_counter()
            res = world.step(v, w)
            times.append(time.perf_counter() - t0)
            if res.terminated or res.truncated:
                world.reset()
                resets += 1
        world.close()
        med = float(np.median(times))
        out[env] = {"median_step_ms": round(med * 1e3, 4), "p99_step_ms": round(float(np.percentile(times, 99)) * 1e3, 4),
                    "steps_per_s_median": round(1.0 / med, 1), "steps_per_s_mean": round(len(times) / sum(times), 1),
                    "episodes": resets}
        print(f"{env}: median {med * 1e3:.3f} ms/step ({1 / med:.0f} steps/s), {resets} resets")
    print(json_line(out))
    return 0
