"""Deterministic evaluation of trained policies on fresh episodes (no learning)."""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import numpy as np

from .config import Config
from .pipeline import METHOD_SPEC, WeightSmoother, control_tick, make_shield, observe
from .scan import scan_points
from .spaces import weights_to_supervisor_action
from .world import World

EVAL_SEED_BASE = 1_000_000
"""Evaluation episodes use seeds EVAL_SEED_BASE + i: never a training episode's seed."""


def _count_within_episodes(change: np.ndarray, ends: np.ndarray | None) -> int:
    """How many of the step-to-step changes (entry i: from step i to i + 1) are true, not counting
    those across an episode end (`ends[i]` true: step i ended its episode)."""
    if ends is not None:
        change = change & ~np.asarray(ends, dtype=bool)[:-1]
    return int(np.sum(change))


def turn_reversals(omega: np.ndarray, omega_max: float, ends: np.ndarray | None = None) -> int:
    """Steps whose commanded ω reverses a strong turn of the step before: both |ω| ≥ ω_max / 2,
    opposite signs. A closed loop that alternates left and right in front of an obstacle shows up
    here; `ends` marks episode ends, where the next step does not count."""
    w = np.asarray(omega, dtype=np.float64)
    if len(w) < 2:
        return 0
    strong = np.abs(w) >= 0.5 * omega_max
    return _count_within_episodes(strong[1:] & strong[:-1] & (np.sign(w[1:]) != np.sign(w[:-1])), ends)


def r0_jumps(r0: np.ndarray, ends: np.ndarray | None = None, factor: float = 10.0) -> int:
    """Steps at which an entry of the supervisor's R0 = diag(r_v, r_ω) changes by more than
    `factor` (up or down) from the step before; `ends` marks episode ends, as in turn_reversals."""
    r = np.log10(np.asarray(r0, dtype=np.float64).reshape(-1, 2))
    if len(r) < 2:
        return 0
    return _count_within_episodes(np.any(np.abs(r[1:] - r[:-1]) > np.log10(factor), axis=1), ends)


def interventions(applied: np.ndarray, a_rl: np.ndarray, cfg: Config, fraction: float = 0.1) -> int:
    """Steps at which the applied (v, ω) differs from the task agent's a_RL by more than `fraction`
    of the range of v or of ω: where the shield stepped in, not just rounded or clipped."""
    r = cfg.robot
    span = np.array([r.v_max_mps - r.v_min_mps, 2.0 * r.omega_max_radps])
    d = np.abs(np.asarray(applied, dtype=np.float64).reshape(-1, 2) - np.asarray(a_rl, dtype=np.float64).reshape(-1, 2))
    return int(np.sum(np.any(d > fraction * span, axis=1)))


def at_bounds(actions: np.ndarray, tol: float = 0.01) -> float:
    """Share of the components of scaled actions (in [-1, 1]) within `tol` of ±1: a policy whose
    squashed Gaussian sits at the ends of its range (bang-bang), NaN for no actions."""
    a = np.asarray(actions, dtype=np.float64)
    return float(np.mean(np.abs(a) >= 1.0 - tol)) if a.size else math.nan


def fallback_kind(reason: str) -> str:
    """The kind of a shield fallback, from its reason: the words before the first ':' ("contact",
    "infeasible", "not converged", ...), or the whole reason up to its first number."""
    head = reason.split(":", 1)[0] if ":" in reason else reason
    words = []
    for w in head.split():
        if any(c.isdigit() for c in w):
            break
        words.append(w)
    return " ".join(words) or "unspecified"


COLLISION_KINDS = ("fallback", "sector point", "lidar return", "unseen")


def collision_kind(cfg: Config, applied, sectors: np.ndarray, scan01: np.ndarray, shield_status: str | None) -> str:
    """What the tick that ended in a collision knew of the contact, one of COLLISION_KINDS:
    "fallback" (the shield had fallen back), "sector point" (the footprint after the step overlaps
    one of the sector points the shield kept clear of: it planned into what it modelled),
    "lidar return" (clear of those points, not of every return of the scan: a part of an obstacle
    the sectors' nearest points do not carry), "unseen" (clear of every return: between beams).
    The step is the unicycle's, so the robot ends at (v·dt, 0) in the tick's base_link."""
    if shield_status == "fallback":
        return "fallback"
    at = np.array([float(applied[0]) * cfg.robot.dt_s, 0.0])
    r = cfg.robot.radius_m
    for kind, pts in (("sector point", np.asarray(sectors, dtype=np.float64).reshape(-1, 2)),
                      ("lidar return", scan_points(scan01, cfg))):
        if len(pts) and float(np.min(np.linalg.norm(pts - at, axis=1))) <= r:
            return kind
    return "unseen"


def evaluate(cfg: Config, task_policy, sup_policy=None, shield_mode: str = "dynamic", episodes: int = 100,
             seed: int = 0, sup_sees_goal: bool = False, deterministic: bool = True,
             on_episode: Callable[[int], None] | None = None) -> dict:
    """Run `episodes` episodes; returns per-episode means and rates.

    success rate: episodes that reached ≥ 1 goal and did not collide; stuck rate: episodes ended
    as stuck; turn reversal rate: turn_reversals per step of the applied ω, task turn reversal
    rate: the same of the task agent's ω (a_RL), R0 jump rate: r0_jumps per step of the
    supervisor's weights (NaN without weights), intervention rate: interventions per step,
    supervisor bound rate: at_bounds of the learned supervisor's actions (NaN without one); collision
    kinds: collision_kind of each collision, counted. With shield_mode 'dynamic' and no
    supervisor policy the shield uses the default weights; with a supervisor, shield.weight_smoothing
    filters its weights (WeightSmoother). `deterministic` takes the policies' mean actions, else
    it samples them. `on_episode(n)` is called after each episode with the number done.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: expected >= 1")
    world = World(cfg)
    shield = make_shield(shield_mode, cfg)
    sup = sup_policy if shield_mode == "dynamic" else None
    fixed = None  # the dynamic shield without a supervisor: the default weights
    if shield_mode == "dynamic" and sup_policy is None:
        fixed = weights_to_supervisor_action(np.asarray(cfg.shield.default_weights, dtype=np.float64), cfg)
    smoother = WeightSmoother(cfg.shield.weight_smoothing) if sup is not None else None
    goals, cols, stuck, success, steps, speeds, solve = [], [], [], [], 0, [], []
    fallback_kinds: Counter[str] = Counter()
    collision_kinds: Counter[str] = Counter()
    omegas, r0s, ends, applied, proposed, sup_actions = [], [], [], [], [], []
    try:
        for ep in range(episodes):
            res = world.reset(EVAL_SEED_BASE + seed * 10_000 + ep)
            if shield is not None:
                shield.reset()  # no warm start across episodes, as in training
            if smoother is not None:
                smoother.reset()
            a_prev = np.zeros(2)
            g = 0
            while True:
                scan01, sectors = observe(res.ranges, cfg)
                tick = control_tick(cfg, shield, task_policy, sup, scan01, sectors, a_prev, res.pose, res.goal,
                                    sup_sees_goal, deterministic=deterministic, sup_action=fixed,
                                    smoother=smoother)
                if tick.shield.status == "fallback":
                    fallback_kinds[fallback_kind(tick.shield.reason)] += 1
                solve.append(tick.shield.solve_time_s)
                res = world.step(float(tick.applied[0]), float(tick.applied[1]))
                a_prev = res.velocity
                steps += 1
                speeds.append(res.velocity[0])
                omegas.append(res.velocity[1])
                applied.append(tick.applied)
                proposed.append(tick.a_rl_vel)
                if tick.weights is not None:
                    r0s.append(tick.weights[:2])
                if sup is not None:
                    sup_actions.append(tick.sup_action)
                ends.append(res.terminated or res.truncated)
                g += "goal_reached" in res.events
                if res.terminated or res.truncated:
                    break
            collided = "collision" in res.events
            if collided:
                collision_kinds[collision_kind(cfg, tick.applied, sectors, scan01,
                                               tick.shield.status if shield is not None else None)] += 1
            goals.append(g)
            cols.append(int(collided))
            stuck.append(int("stuck" in res.events))
            success.append(int(g > 0 and not collided))
            if on_episode:
                on_episode(ep + 1)
    finally:
        world.close()
    proposed = np.array(proposed).reshape(-1, 2)  # a_RL (v, ω) of every step
    fallbacks = fallback_kinds.total()
    return {"episodes": episodes, "shield": shield_mode, "actions": "mean" if deterministic else "sampled",
            "goals_per_episode": float(np.mean(goals)),
            "goals_per_episode_sem": float(np.std(goals, ddof=1) / math.sqrt(episodes)) if episodes > 1 else math.nan,
            "collisions_per_episode": float(np.mean(cols)),
            "collision_kinds": {k: collision_kinds[k] for k in COLLISION_KINDS if k in collision_kinds},
            "success_rate": float(np.mean(success)),
            "stuck_rate": float(np.mean(stuck)), "shield_fallbacks": int(fallbacks),
            "shield_fallback_kinds": dict(sorted(fallback_kinds.items())),
            "fallback_rate": fallbacks / max(steps, 1), "mean_speed_mps": float(np.mean(speeds)),
            "turn_reversal_rate": turn_reversals(np.array(omegas), cfg.robot.omega_max_radps, np.array(ends)) / max(steps, 1),
            "task_turn_reversal_rate": turn_reversals(proposed[:, 1], cfg.robot.omega_max_radps,
                                                      np.array(ends)) / max(steps, 1),
            "r0_jump_rate": r0_jumps(np.array(r0s), np.array(ends)) / max(steps, 1) if r0s else math.nan,
            "intervention_rate": interventions(np.array(applied), proposed, cfg) / max(steps, 1),
            "supervisor_bound_rate": at_bounds(np.array(sup_actions)),
            "steps": steps, "goals_to_collisions": float(np.sum(goals) / max(np.sum(cols), 1)),
            "shield_solve_ms_median": float(np.median(solve) * 1e3) if shield is not None else math.nan}


def method_shield(method: str) -> str:
    return METHOD_SPEC[method][0]
