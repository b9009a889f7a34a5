"""DynamicShield: the paper's dynamic MPC shield (Eq. mpc_mod, core/shield/formulation.py).

How DynamicShield is solved (chosen by measurement; the numbers are below).
The OCP is non-convex with several local minima (pass an obstacle left or right, stop or go, turn on
the spot for k steps and then drive, the 1/dist term is non-convex tangentially), so the shield runs
a *multi-start projected Newton method* (Bertsekas 1982) and returns the best local minimum:
- starts (`shield.n_starts`, `_SHIELD_ARCS`): the shifted previous plan (warm start), a_RL held,
  stop, stop-and-turn-then-go at ±ω_max, constant arcs (v, ω) at the bounds; cold (after `reset()`)
  the warm start's row takes the next arc;
- each start iterates until ‖u − P(u − ∇J)‖∞ ≤ tol, or stops as soon as it comes within
  `duplicate_tol` (∞-norm) of a minimum an earlier start found (same basin, nothing new);
- polish (`shield.n_polish` rounds): the best plan with its speed profile moved one step later and
  one step earlier, re-solved, repeated while it improves. Where v switches between its bounds
  (stop, then go) the neighbouring switch times are separate local minima that Newton steps cannot
  cross; this finds them (0.2–8 % lower J on ~1 % of random problems, ≈ 3 extra iterations).
One iteration of one start: the exact gradient and Hessian — CasADi AD of the per-point
obstacle term with respect to the predicted position, chained through the unicycle with suffix
sums over the horizon (`_sx_chain`, O(T²) instead of the O(T³) of AD on the single-shooting graph;
checked against AD of the whole cost in the tests); ε-active set of the box constraints
(Bertsekas), reduced Newton matrix and its Cholesky; only if a pivot shows it is not positive
definite, the Gauss–Newton matrix (the barrier's curvature along each gap only, positive
semi-definite) is computed and factorised instead; backtracking projected Armijo line search
(≤ 4 halvings), the step scale carried to the next iteration. The best plan then goes through
`plan_hazard` (formulation.py): a plan into contact is refused and the robot stopped.
J/∇J/∇²J, the Gauss–Newton matrix and J are CasADi SX functions generated as C; the whole
multi-start loop (active set, Cholesky, line search, basin test, polish) is hand-written C
(`solver._DRIVER_C`: the algorithm only, no cost term), compiled once with gcc -O2 and cached on disk (`$DYNSHIELD_CACHE` or
~/.cache/dynshield_ros, keyed by a hash of the source), called once per solve through ctypes.
Without a C compiler the same algorithm runs in Python (`_py_multistart`) on CasADi's SX virtual
machine (≈ 200× slower, same results to rounding; a test holds them together).

Measured on the 2-core development machine, shared with two training runs (load average 3.5–5),
T = 10, M = 4, random problems of issue 3 (median / p99 per solve):
- IPOPT (CasADi nlpsol, SX, one start, tol 1e-10):                 ≈ 5.3 / 10 ms (jit: no gain)
- sqpmethod + qrqp, 7 starts (nlpsol call path):                    7.7 / 34.7 ms, 7 % not at the reference
- Fatrop (multiple shooting, structure detection, jit), one start:  0.81 / 2.5 ms, misses minima
- previous version of this solver (12 starts, Python loop over the compiled iteration, no polish):
  1.98 / 6.9 ms closed loop, 99.0 % agreement, worst 1.7 % (16 % on a later sample)
- this solver, 10 starts + polish, closed loop warm started: ≈ 0.37–0.44 / 0.7–0.9 ms at T = 10
  (≈ 40 Newton iterations per solve, ≈ 7–10 µs each, ≈ 0.1 ms Python per call); agreement with the
  IPOPT multi-start reference (16 arcs + 8 random starts) on 2,000 random problems (seeds 1, 7, 13
  of the bench's generator, on which the start order was chosen): 99.95 %, worst gap 0.2 %.
  (Measured with the first shield generation's floored distance; results/bench/shield.json holds
  the current numbers.)
  `dynshield bench shield` reports the current numbers (speed-up over one IPOPT start and over the
  multi-start reference, both timed in the same run).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..config import Config
from .formulation import _build_dynamic_functions, barrier_radius, dynamic_cost, plan_hazard, rollout
from .solver import (
    _SHIELD_ARCS,
    ShieldResult,
    _Bounds,
    _check_inputs,
    _check_weights,
    _driver_source,
    _load_driver,
    _py_multistart,
    _StartGuesses,
)


class DynamicShield:
    """The paper's dynamic MPC shield (Eq. mpc_mod); R0 and ω_j come from the supervisor per call.

    >>> sh = DynamicShield(default_config())
    >>> res = sh.solve(np.array([0.4, 0.0]), obstacles, np.array([1, 1, .2, .2, .2, .2]))
    >>> res.action  # (v, ω) to apply
    """

    def __init__(self, cfg: Config, horizon: int | None = None, n_starts: int | None = None,
                 n_polish: int | None = None, max_iter: int = 60, tol: float = 1e-6,
                 duplicate_tol: float = 1e-2, backend: str = "auto"):
        s, r = cfg.shield, cfg.robot
        self.cfg = cfg
        self.T = int(horizon or s.horizon)
        self.M = cfg.lidar.n_sectors
        self.K = int(n_starts or s.n_starts)
        self.n_polish = int(s.n_polish if n_polish is None else n_polish)
        self.max_iter = max_iter
        self.tol = tol
        self.duplicate_tol = duplicate_tol
        self.bounds = _Bounds(cfg, self.T)
        self._fns = _build_dynamic_functions(self.T, self.M, r.dt_s, barrier_radius(cfg), s.dist_eps_m, s.r_diag)
        n = 2 * self.T
        rows = self.K + 2 * self.n_polish  # the starts, then two rows per polish round
        self._U = np.zeros((rows, n))
        self._F = np.zeros(rows)
        self._iters = np.zeros(rows, dtype=np.int32)
        self._status = np.zeros(rows, dtype=np.int32)
        self._gn = np.zeros(1, dtype=np.int32)
        self._P = np.zeros(4 + 3 * self.M)
        self._c_solve = None
        self.backend = "sx-vm"
        if backend not in ("auto", "sx-vm"):
            raise ValueError(f"backend={backend!r}: expected 'auto' or 'sx-vm'")
        if backend == "auto":
            self._bind_compiled()
        self._warm: np.ndarray | None = None
        self._guesses = _StartGuesses(self.bounds, self.T, self.K, arcs=_SHIELD_ARCS)
        self.refused = 0
        """Optimal plans refused by `plan_hazard` (contact, or below shield.min_clearance_m) since construction."""

    def _bind_compiled(self) -> None:
        import ctypes
        fns = self._fns
        name = f"dynshield_solve_T{self.T}_M{self.M}"
        P, I, D = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        bound = _load_driver(name, fns,
                             _driver_source(name, fns, self.bounds.lb, self.bounds.ub), [P, P, I, I, I, D, D, P, P, P, P, P, P])
        if bound is None:
            return
        self._lib, fn, self._w, self._iw = bound
        args = (self._P.ctypes.data, self._U.ctypes.data, self.K, self.n_polish, self.max_iter, self.tol, self.duplicate_tol,
                self._F.ctypes.data, self._iters.ctypes.data, self._status.ctypes.data, self._gn.ctypes.data,
                self._iw.ctypes.data, self._w.ctypes.data)
        self._c_fn = fn
        self._c_solve = lambda: fn(*args)
        self.backend = "compiled-c"

    def reset(self) -> None:
        """Forget the warm start (new episode)."""
        self._warm = None

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray,
              scan_points: np.ndarray | None = None) -> ShieldResult:
        """a_RL (2,) physical (v, ω); obstacles (M, 2) in base_link [m]; weights (2+M,) = (r_v, r_ω, ω_1..ω_M);
        scan_points (K, 2): every return of the scan, for the first action's contact check (`plan_hazard`)."""
        t0 = time.perf_counter()
        a, o = _check_inputs(a_rl, obstacles, self.M)
        w = _check_weights(weights, self.M)
        P = self._P
        P[0:2], P[2:4], P[4:4 + 2 * self.M], P[4 + 2 * self.M:] = a, w[:2], o.reshape(-1), w[2:]
        self._guesses.fill(self._U[:self.K], a, self._warm)
        if self._c_solve is not None:
            best = self._c_solve()
            gn = int(self._gn[0])
        else:
            best, gn = _py_multistart(self._fns, P, self._U, self.K, self.n_polish, self.bounds.lb, self.bounds.ub,
                                      self.max_iter, self.tol, self.duplicate_tol, self._F, self._iters, self._status)
        st, iters = self._status, self._iters
        counts = np.bincount(st, minlength=4).tolist()
        info = {"total_iterations": int(iters.sum()), "starts": self.K, "starts_converged": counts[1] + counts[3],
                "starts_in_known_basin": counts[2], "gauss_newton_steps": gn, "backend": self.backend}
        if best < 0 or not math.isfinite(self._F[best]):
            return self._fallback(a, o, w, t0, info, "not converged: no start reached a stationary point")
        u = np.minimum(np.maximum(self._U[best], self.bounds.lb), self.bounds.ub)  # projected already; cheap guard
        plan = u.reshape(self.T, 2)
        info["best_start"] = int(best)  # ≥ starts: found by the polish
        hazard = plan_hazard(plan, o, self.cfg, self.cfg.shield.min_clearance_m, scan_points)
        if hazard:
            self.refused += 1
            info["refused_plan_cost"] = float(self._F[best])
            return self._fallback(a, o, w, t0, info, f"{hazard}; stopping")
        self._warm = np.concatenate([plan[1:], plan[-1:]]).reshape(-1)
        return ShieldResult(action=plan[0].copy(), trajectory=rollout(plan, self.cfg.robot.dt_s), plan_actions=plan,
                            cost=float(self._F[best]), status="optimal", reason="", iterations=int(iters[best]),
                            solve_time_s=time.perf_counter() - t0, info=info)

    def _fallback(self, a, o, w, t0, info: dict, reason: str) -> ShieldResult:
        self._warm = None
        plan = np.tile(self.bounds.stop(), (self.T, 1))
        return ShieldResult(action=plan[0].copy(), trajectory=rollout(plan, self.cfg.robot.dt_s),
                            plan_actions=plan, cost=dynamic_cost(plan, a, o, w, self.cfg), status="fallback",
                            reason=reason, iterations=int(self._iters.max(initial=0)),
                            solve_time_s=time.perf_counter() - t0, info=info)
