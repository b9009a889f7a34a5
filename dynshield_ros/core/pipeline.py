"""One control tick of DESIGN §1, as the functions that both the trainer and the nodes call.

    scan, odom, goal ──► task_step        ──► a_RL
    scan, a_RL, a_prev, sectors ──► supervisor_step ──► weights
    a_RL, sectors, weights ──► shield_step ──► a_MPC

All velocities here are physical (v [m/s], ω [rad/s]); agent actions are in [-1, 1].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import spaces
from .config import Config
from .scan import scan_points

METHODS = ("ours", "ours_goal", "sac", "sac_lag", "sac_pid", "mpc_tuned")
# method -> (shield mode, has supervisor, supervisor sees the goal, task variant)
METHOD_SPEC = {
    "ours": ("dynamic", True, False, "sac"),
    "ours_goal": ("dynamic", True, True, "sac"),
    "sac": ("passthrough", False, False, "sac"),
    "sac_lag": ("passthrough", False, False, "sac_lag"),
    "sac_pid": ("passthrough", False, False, "sac_pid"),
    "mpc_tuned": ("tuned", False, False, "sac"),
}


def check_method(method: str) -> str:
    if method not in METHOD_SPEC:
        raise ValueError(f"method={method!r}: expected one of {list(METHODS)}")
    return method


@dataclass
class PassthroughResult:
    """What a shield returns, for the methods without one: a_RL clipped to the bounds."""
    action: np.ndarray
    status: str = "passthrough"
    reason: str = ""
    cost: float = 0.0
    iterations: int = 0
    solve_time_s: float = 0.0
    trajectory: np.ndarray | None = None


def make_shield(mode: str, cfg: Config):
    """'dynamic' → DynamicShield, 'tuned' → TunedShield, 'passthrough' → None."""
    if mode == "passthrough":
        return None
    from .shield import DynamicShield, TunedShield  # noqa: PLC0415 (casadi only when needed)

    if mode == "dynamic":
        return DynamicShield(cfg)
    if mode == "tuned":
        return TunedShield(cfg)
    raise ValueError(f"shield mode={mode!r}: expected 'dynamic', 'tuned' or 'passthrough'")


def task_step(policy, scan01: np.ndarray, a_prev_vel: np.ndarray, pose: np.ndarray, goal: np.ndarray,
              cfg: Config, deterministic: bool = True, action: np.ndarray | None = None):
    """Task agent: obs (104,) → (obs, action in [-1, 1]^2, a_RL (v, ω)). `action` overrides the
    policy (random warm-up during training)."""
    obs = spaces.task_obs(scan01, a_prev_vel, pose, goal, cfg)
    a = policy.act(obs, deterministic=deterministic) if action is None else np.asarray(action)
    return obs, a, spaces.action_to_velocity(a, cfg)


class WeightSmoother:
    """Low-pass on the supervisor's action a ∈ [-1, 1]^(2+M) before it becomes the shield's
    weights: a_f ← α·a_f + (1 − α)·a, so R0 is smoothed on its log scale and ω_j linearly.
    α = 0 (shield.weight_smoothing, the default and the paper) passes a through.

    A trained supervisor may switch R0 by orders of magnitude from one tick to the next
    (`dynshield evaluate` counts these as R0 jumps); the filter keeps its weights and lets them
    move only gradually. It has state: reset() at an episode start or after a gap in the ticks.
    """

    def __init__(self, alpha: float):
        if not 0.0 <= alpha <= 0.99:
            raise ValueError(f"shield.weight_smoothing={alpha}: expected in [0, 0.99]")
        self.alpha = float(alpha)
        self._a: np.ndarray | None = None

    def reset(self) -> None:
        self._a = None

    def __call__(self, a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        if self.alpha == 0.0:
            return a
        if not np.all(np.isfinite(a)):  # would stay in the state until the next reset
            raise ValueError(f"supervisor action {a.tolist()}: expected finite values")
        self._a = a.copy() if self._a is None else self.alpha * self._a + (1.0 - self.alpha) * a
        return self._a.copy()


def supervisor_step(policy, scan01: np.ndarray, a_rl_vel: np.ndarray, a_prev_vel: np.ndarray,
                    sectors: np.ndarray, cfg: Config, goal_feat: np.ndarray | None = None,
                    deterministic: bool = True, action: np.ndarray | None = None,
                    smoother: WeightSmoother | None = None):
    """Supervisor: obs (112, or 114 with the goal) → (obs, action in [-1, 1]^(2+M), weights).
    The weights come from the action through `smoother` if one is given; the action returned is
    the policy's own."""
    obs = spaces.supervisor_obs(scan01, a_rl_vel, a_prev_vel, sectors, cfg, goal_feat)
    a = policy.act(obs, deterministic=deterministic) if action is None else np.asarray(action)
    a_w = a if smoother is None else smoother(a)
    # float32, as /shield/weights (Float32MultiArray) carries them: trainer and graph agree exactly
    first_map = spaces.is_first_weight_map(getattr(policy, "layout", None))
    weights = spaces.supervisor_action_to_weights(a_w, cfg, first_map).astype(np.float32).astype(np.float64)
    return obs, a, weights


def shield_step(shield, a_rl_vel: np.ndarray, sectors: np.ndarray, weights: np.ndarray | None, cfg: Config,
                scan_points: np.ndarray | None = None):
    """The shield's safe action; without a shield, a_RL clipped to the bounds. `scan_points`
    (every return of the scan, core.scan.scan_points) feed the shields' first-action contact check."""
    if shield is None:
        r = cfg.robot
        a = np.array([np.clip(a_rl_vel[0], r.v_min_mps, r.v_max_mps),
                      np.clip(a_rl_vel[1], -r.omega_max_radps, r.omega_max_radps)])
        return PassthroughResult(action=a)
    return shield.solve(a_rl_vel, sectors, weights, scan_points=scan_points)


def task_reward(goal_reached: bool, dist_before: float, dist_after: float, r_goal: float) -> float:
    """Paper §3.4: r_goal when the goal is reached, else the progress d_{t−1} − d_t."""
    return float(r_goal) if goal_reached else float(dist_before - dist_after)


def supervisor_reward(collided_or_stuck: bool, min_dist_m: float, a_rl: np.ndarray, a_mpc: np.ndarray,
                      r_collision: float) -> float:
    """Paper §3.3: −r_collision on collision or stuck, else −min_dist · ‖a_RL − a_MPC‖².

    The actions are the scaled [-1, 1] ones so that v and ω weigh alike; min_dist is the nearest
    lidar return [m].
    """
    if collided_or_stuck:
        return -float(r_collision)
    d = np.asarray(a_rl, dtype=np.float64) - np.asarray(a_mpc, dtype=np.float64)
    return -float(min_dist_m) * float(d @ d)


@dataclass
class Tick:
    """Everything one control tick computed."""
    task_obs: np.ndarray
    a_rl: np.ndarray
    a_rl_vel: np.ndarray
    sup_obs: np.ndarray | None
    sup_action: np.ndarray | None
    weights: np.ndarray | None
    shield: object
    applied: np.ndarray


def control_tick(cfg: Config, shield, task_policy, sup_policy, scan01: np.ndarray, sectors: np.ndarray,
                 a_prev_vel: np.ndarray, pose: np.ndarray, goal: np.ndarray, sup_sees_goal: bool = False,
                 deterministic: bool = True, task_action: np.ndarray | None = None,
                 sup_action: np.ndarray | None = None, smoother: WeightSmoother | None = None) -> Tick:
    """task_step → supervisor_step (if any) → shield_step: the tick of the trainer, the evaluator
    and (split over three nodes) the ROS graph."""
    task_obs, a_rl, a_rl_vel = task_step(task_policy, scan01, a_prev_vel, pose, goal, cfg,
                                         deterministic=deterministic, action=task_action)
    sup_obs = sup_a = weights = None
    if sup_policy is not None or sup_action is not None:
        goal_feat = spaces.goal_features(pose, goal, cfg) if sup_sees_goal else None
        sup_obs, sup_a, weights = supervisor_step(sup_policy, scan01, a_rl_vel, a_prev_vel, sectors, cfg, goal_feat,
                                                  deterministic=deterministic, action=sup_action,
                                                  smoother=smoother)
    points = scan_points(scan01, cfg) if cfg.shield.check_scan_returns else None
    out = shield_step(shield, a_rl_vel, sectors, weights, cfg, points)
    return Tick(task_obs, a_rl, a_rl_vel, sup_obs, sup_a, weights, out, np.asarray(out.action, dtype=np.float64))


def observe(ranges: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's raw ranges (beam i at −π + i·2π/N) → (scan01, sector points)."""
    import math  # noqa: PLC0415

    from .scan import adapt_scan, sector_points  # noqa: PLC0415

    l = cfg.lidar
    scan01 = adapt_scan(ranges, -math.pi, 2.0 * math.pi / l.n_beams, l.range_min_m, l.range_max_m, cfg)
    return scan01, sector_points(scan01, cfg)
