"""IpoptReference: CasADi + IPOPT on the same OCPs, differentiated by CasADi AD from their one
definition in core/shield/formulation.py; for the tests and `dynshield bench shield`."""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..config import Config
from .formulation import _sx_dynamic_cost, barrier_radius, _sx_tuned_nlp, rollout, tuned_violation
from .solver import (
    _ARCS,
    _IPOPT_QUIET,
    _Bounds,
    _check_inputs,
    _check_weights,
    _StartGuesses,
)


class IpoptReference:
    """CasADi + IPOPT on the same OCPs (plain formulation, CasADi AD), tight tolerance, multi-start.

    Starts: the 16 deterministic arcs of the shields plus `n_random` uniform random plans; the
    best objective wins. Used by the tests and `dynshield bench shield`.
    """

    def __init__(self, cfg: Config, horizon: int | None = None, n_random: int = 8, tol: float = 1e-10, seed: int = 0):
        s, r = cfg.shield, cfg.robot
        self.cfg = cfg
        self.T = int(horizon or s.horizon)
        self.M = cfg.lidar.n_sectors
        self.bounds = _Bounds(cfg, self.T)
        u = ca.SX.sym("u", 2 * self.T)
        p = ca.SX.sym("p", 4 + 3 * self.M)
        nlp = {"x": u, "p": p, "f": _sx_dynamic_cost(u, p, self.T, self.M, r.dt_s, barrier_radius(cfg), s.dist_eps_m, s.r_diag)}
        opts = {**_IPOPT_QUIET, "ipopt.tol": tol, "ipopt.max_iter": 500}
        self.dynamic_solver = ca.nlpsol("ref_dynamic", "ipopt", nlp, opts)
        self.tuned_hard = ca.nlpsol("ref_tuned", "ipopt", _sx_tuned_nlp(
            self.T, self.M, r.dt_s, r.radius_m, s.tuned_clearance_m, s.tuned_r0, s.r_diag, None), opts)
        self._guesses = _StartGuesses(self.bounds, self.T, len(_ARCS))
        rng = np.random.default_rng(seed)
        self._random = [rng.uniform(self.bounds.lb, self.bounds.ub) for _ in range(n_random)]

    def starts(self, a_rl: np.ndarray) -> list[np.ndarray]:
        return [g.copy() for g in self._guesses(a_rl, None)] + list(self._random)

    def solve_dynamic(self, a_rl, obstacles, weights, starts: list | None = None) -> tuple[float, np.ndarray]:
        """Best (J, plan (T, 2)) over the starts."""
        a, o = _check_inputs(a_rl, obstacles, self.M)
        w = _check_weights(weights, self.M)
        p = np.concatenate([a, w[:2], o.reshape(-1), w[2:]])
        best = (np.inf, None)
        for x0 in starts if starts is not None else self.starts(a):
            sol = self.dynamic_solver(x0=x0, p=p, lbx=self.bounds.lb, ubx=self.bounds.ub)
            f = float(sol["f"])
            if f < best[0]:
                best = (f, np.asarray(sol["x"]).reshape(self.T, 2))
        return best

    def solve_dynamic_once(self, a_rl, obstacles, weights) -> float:
        """One IPOPT solve from a_RL held (the speed baseline)."""
        return self.solve_dynamic(a_rl, obstacles, weights, starts=[np.tile(np.asarray(a_rl, float), self.T)])[0]

    def solve_tuned(self, a_rl, obstacles) -> tuple[float, np.ndarray | None]:
        """Best feasible (J, plan) of the hard-constrained OCP; (inf, None) when no start is feasible."""
        a, o = _check_inputs(a_rl, obstacles, self.M)
        p = np.concatenate([a, o.reshape(-1)])
        best = (np.inf, None)
        for x0 in self.starts(a):
            sol = self.tuned_hard(x0=x0, p=p, lbx=self.bounds.lb, ubx=self.bounds.ub, lbg=0.0, ubg=np.inf)
            plan = np.clip(np.asarray(sol["x"]).reshape(self.T, 2), self.bounds.lo, self.bounds.hi)
            if tuned_violation(rollout(plan, self.cfg.robot.dt_s), o, self.cfg) > 1e-6:
                continue
            f = float(sol["f"])
            if f < best[0]:
                best = (f, plan)
        return best
