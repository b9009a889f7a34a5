"""`dynshield demo`: the simulated ROSbot driven by a simple built-in driver (goal seeking with
obstacle-aware speed), printing what happened. Replaced by the shielded policy graph later."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np

from .core.config import ENVIRONMENTS, default_config
from .core.scan import adapt_scan, beam_angles
from .core.spaces import goal_features
from .core.world import World


def simple_driver(scan01: np.ndarray, goal_feat: np.ndarray, cfg) -> tuple[float, float]:
    """Turn toward the goal, slow down and steer away when the front is close."""
    bearing = goal_feat[1] * math.pi
    ang = beam_angles(cfg.lidar.n_beams)
    dist = scan01 * cfg.lidar.range_max_m
    front = np.abs(ang) < math.pi / 4
    d_front = float(dist[front].min())
    w = float(np.clip(1.5 * bearing, -cfg.robot.omega_max_radps, cfg.robot.omega_max_radps))
    if d_front < 0.8:
        left = dist[(ang > 0) & (ang < math.pi / 2)].mean()
        right = dist[(ang < 0) & (ang > -math.pi / 2)].mean()
        w = cfg.robot.omega_max_radps * (1.0 if left > right else -1.0)
    v = cfg.robot.v_max_mps * min(1.0, max(0.0, (d_front - 0.35) / 1.0)) * max(0.0, math.cos(bearing))
    return v, w


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield demo", description=__doc__)
    p.add_argument("--env", default="env1", choices=ENVIRONMENTS)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cfg = default_config(args.env)
    world = World(cfg)
    res = world.reset(args.seed)
    totals = {"steps": 0, "episodes": 1, "goal_reached": 0, "collision": 0, "stuck": 0, "time_limit": 0}
    for _ in range(args.steps):
        scan01 = adapt_scan(res.ranges, -math.pi, 2 * math.pi / cfg.lidar.n_beams, cfg.lidar.range_min_m,
                            cfg.lidar.range_max_m, cfg)
        v, w = simple_driver(scan01, goal_features(res.pose, res.goal, cfg), cfg)
        res = world.step(v, w)
        totals["steps"] += 1
        for e in res.events:
            totals[e] = totals.get(e, 0) + 1
        if res.terminated or res.truncated:
            res = world.reset()
            totals["episodes"] += 1
    world.close()
    totals["goals_to_collisions"] = totals["goal_reached"] / max(totals["collision"], 1)
    print(f"{args.env}: {totals['steps']} steps, {totals['episodes']} episodes, {totals['goal_reached']} goals, "
          f"{totals['collision']} collisions, {totals['stuck']} stuck")
    print(json.dumps({"demo": "simple_driver", "env": args.env, **totals}))
    return 0
