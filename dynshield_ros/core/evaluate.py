"""Deterministic evaluation of trained policies on fresh episodes (no learning)."""
from __future__ import annotations

import math

import numpy as np

from .config import Config
from .pipeline import METHOD_SPEC, control_tick, make_shield, observe
from .world import World

EVAL_SEED_BASE = 1_000_000
"""Evaluation episodes use seeds EVAL_SEED_BASE + i: never a training episode's seed."""


def evaluate(cfg: Config, task_policy, sup_policy=None, shield_mode: str = "dynamic", episodes: int = 100,
             seed: int = 0, sup_sees_goal: bool = False, deterministic: bool = True) -> dict:
    """Run `episodes` episodes; returns per-episode means and rates.

    success rate: episodes that reached ≥ 1 goal and did not collide; stuck rate: episodes ended
    as stuck. With shield_mode 'dynamic' a supervisor policy is required (or default weights).
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: expected >= 1")
    world = World(cfg)
    shield = make_shield(shield_mode, cfg)
    default_w = np.asarray(cfg.shield.default_weights, dtype=np.float64)
    goals, cols, stuck, success, fallbacks, steps, speeds, solve = [], [], [], [], 0, 0, [], []
    try:
        for ep in range(episodes):
            res = world.reset(EVAL_SEED_BASE + seed * 10_000 + ep)
            a_prev = np.zeros(2)
            g = 0
            while True:
                scan01, sectors = observe(res.ranges, cfg)
                sup = sup_policy if shield_mode == "dynamic" else None
                fixed = None
                if shield_mode == "dynamic" and sup_policy is None:
                    from .spaces import weights_to_supervisor_action  # noqa: PLC0415

                    fixed = weights_to_supervisor_action(default_w, cfg)
                tick = control_tick(cfg, shield, task_policy, sup, scan01, sectors, a_prev, res.pose, res.goal,
                                    sup_sees_goal, deterministic=deterministic, sup_action=fixed)
                fallbacks += tick.shield.status == "fallback"
                solve.append(tick.shield.solve_time_s)
                res = world.step(float(tick.applied[0]), float(tick.applied[1]))
                a_prev = res.velocity
                steps += 1
                speeds.append(res.velocity[0])
                g += "goal_reached" in res.events
                if res.terminated or res.truncated:
                    break
            collided = "collision" in res.events
            goals.append(g)
            cols.append(int(collided))
            stuck.append(int("stuck" in res.events))
            success.append(int(g > 0 and not collided))
    finally:
        world.close()
    return {"episodes": episodes, "shield": shield_mode, "goals_per_episode": float(np.mean(goals)),
            "collisions_per_episode": float(np.mean(cols)), "success_rate": float(np.mean(success)),
            "stuck_rate": float(np.mean(stuck)), "shield_fallbacks": int(fallbacks),
            "fallback_rate": fallbacks / max(steps, 1), "mean_speed_mps": float(np.mean(speeds)),
            "steps": steps, "goals_to_collisions": float(np.sum(goals) / max(np.sum(cols), 1)),
            "shield_solve_ms_median": float(np.median(solve) * 1e3) if shield is not None else math.nan}


def method_shield(method: str) -> str:
    return METHOD_SPEC[method][0]
