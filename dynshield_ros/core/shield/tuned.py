"""TunedShield: the classic hard-constraint MPC shield (Eq. mpc, core/shield/formulation.py).

How TunedShield is solved (backend "compiled-c"). A multi-start *primal log-barrier method* on the
elastic problem: with scaled slacks σ_j = ρ·s_j, x = (u, σ) minimises

    φ_μ(x) = J(u) + Σ_j σ_j − μ Σ_j log σ_j − μ Σ_{k,j} log c_kj,  c_kj = ‖p_k − o_j‖² − (radius+δ)² + σ_j/ρ,

over the action box, for μ = μ_0, …, 1e-9 (μ ← min(0.2 μ, μ^1.5)). Every start is strictly inside
the barrier's domain from the outset (σ_j is set from the start's violation), so every iterate, and
the returned plan, satisfies the elastic constraints; at the end s_j ≈ μ/ρ, i.e. the hard
constraints hold to ≈ 1e-13 m² when the problem is feasible. Each barrier problem is solved by
DynamicShield's projected Newton step (ε-active set on the action box, reduced Newton matrix, the
Gauss–Newton matrix μ/c²∇c∇cᵀ + μ/σ² + 2R where it is not positive definite, backtracking Armijo
search), plus a fraction-to-the-boundary rule on σ and a Newton-decrement stop (−½ gᵀd ≤ μ per
barrier problem, ≤ 1e-13·(1+|φ|) for the last). ∇φ_μ, ∇²φ_μ use the same structured chain rule
through the unicycle as DynamicShield's (`_sx_chain`; the (u, σ) cross terms are Jᵀv products);
checked against CasADi AD in the tests. Starts (`shield.tuned_n_starts`): the shifted previous plan
(begins at μ = `tuned_mu0_warm`), a_RL held, stop, arcs (begin at `tuned_mu0`); a start stops when it
reaches the basin of an earlier start's minimum (once μ ≤ 1e-3) or after 50 Newton iterations; the
lowest elastic objective wins. With an obstacle inside the clearance (the OCP may be infeasible; the
multipliers of the elastic problem are then ≈ ρ and the primal barrier converges slowly)
`tuned_n_starts_inside` starts and 200 iterations each: ≈ 6 / 12 ms median / p99 at T = 10, against
IPOPT's elastic solve from 3 starts on 200 such problems: lower objective on 43, > 1 % higher on 3. The whole loop is C next to the CasADi-generated functions
(`_TUNED_C`, compiled and cached like DynamicShield's). If no start gives a finite plan, or the
plan violates the clearance although the stop plan keeps it, IPOPT re-solves (`info["ipopt_rescue"]`,
`TunedShield.rescues`; 0 in the bench's samples). Without a C compiler TunedShield is IPOPT
(elastic NLP, 3 starts). Measured (closed loop as in `dynshield bench shield`, load ≈ 3–5):
T = 10 ≈ 0.5 / 1.3 ms median / p99 (IPOPT backend 35 / 63 ms), T = 20 ≈ 1.6 / 5 ms (IPOPT 98 /
268 ms); against the hard-constraint IPOPT reference (16 arcs + 8 random starts) on 600 cold random
problems (obstacles 0.3–5 m and 0.25–1.2 m): no violation, no wrong status, worst cost gap
1.4e-7·(1+|J_ref|).
"""
from __future__ import annotations

import string
import time

import casadi as ca
import numpy as np

from ..config import Config
from .formulation import (
    _sx_tuned_barrier_functions,
    _sx_tuned_nlp,
    plan_hazard,
    rollout,
    tuned_elastic_cost,
    tuned_violation,
)
from .solver import (
    _DRIVER_C,
    _IPOPT_QUIET,
    ShieldResult,
    _Bounds,
    _check_inputs,
    _load_driver,
    _StartGuesses,
)

# TunedShield's driver, in C, after the helpers of _DRIVER_C (bounds, clip, reduce, Cholesky, ds_iter).
_TUNED_C = r"""
#define TS_NU $nu
#define TS_M $m
#define TS_MU $mu_idx
static const double ts_rho = $rho;

/* Projected Newton (ds_iter) on φ_μ from x (box on u, σ > 0 by the fraction to the boundary) for
   at most max_iter − *it iterations: 1 = ‖x − P(x − ∇φ)‖∞ ≤ tol or Newton decrement ≤ dec_tol,
   3 = no measurable decrease (near tol), 4 = no decrease (far from it), 0 = iterations used up,
   −1 = non-finite values. */
static int ts_inner(const double* p, double* x, int* it, int max_iter, double tol, double dec_tol, int* gn,
                    casadi_int* iw, casadi_real* w) {
  double scale = 1.0, f;
  while (*it < max_iter) {
    const int r = ds_iter(p, x, &scale, tol, dec_tol, TS_NU, $tau, &f, gn, iw, w);
    if (r != 0) return r;
    ++*it;
  }
  return 0;
}

/* One start from the controls in row i of X: σ_j set so that every c_kj ≥ μ_0/ρ, then barrier
   problems for μ = μ_0, …, μ_final (μ ← max(μ_final, min(κ μ, μ^θ))), each solved to
   ‖·‖∞ ≤ max(tol, 10 μ), the last to tol. Status 1/3 as ts_inner at μ_final, 2 = reached the
   basin of a minimum found before (checked once μ ≤ dup_mu), 0 = iterations used up or failed.
   F[i] = elastic objective E and J[i] = J at the last point (inf if not finite). */
static void ts_start(double* p, double* X, int i, int* minima, int* n_min, int max_iter, double tol,
                     double dup, double mu0, double mu_final, double dup_mu, double* F, double* J,
                     int* iters, int* status, int* gn, casadi_int* iw, casadi_real* w) {
  double* x = X + (long)i * DS_N;
  double aux[2 + TS_M];
  const casadi_real* arg[2];
  casadi_real* res[1];
  F[i] = INFINITY; J[i] = INFINITY; iters[i] = 0; status[i] = 0;
  for (int k = 0; k < TS_NU; ++k) x[k] = ds_clip(x[k], k);
  arg[0] = x; arg[1] = p; res[0] = aux;
  $aux(arg, res, iw, w, 0);
  for (int j = 0; j < TS_M; ++j) x[TS_NU + j] = ts_rho * fmax(aux[2 + j], 0.0) + mu0;
  double mu = mu0;
  for (;;) {
    p[TS_MU] = mu;
    const int last = mu <= mu_final * (1.0 + 1e-9);
    const int r = ts_inner(p, x, &iters[i], max_iter, last ? tol : fmax(tol, 10.0 * mu),
                           last ? $dec_final : $dec_stage * mu, gn, iw, w);
    if (r < 0) return;
    if (r == 0) break;
    if (last) { status[i] = (r == 1 || r == 3) ? r : 0; break; }
    if (mu <= dup_mu) {
      for (int m = 0; m < *n_min; ++m) {
        const double* xm = X + (long)minima[m] * DS_N;
        double dist = 0.0;
        for (int k = 0; k < TS_NU; ++k) dist = fmax(dist, fabs(xm[k] - x[k]));
        if (dist < dup) { status[i] = 2; return; }
      }
    }
    mu = fmax(mu_final, fmin($mu_linear * mu, pow(mu, $mu_power)));
  }
  arg[0] = x; arg[1] = p; res[0] = aux;
  $aux(arg, res, iw, w, 0);
  if (isfinite(aux[0]) && isfinite(aux[1])) { F[i] = aux[0]; J[i] = aux[1]; }
  if (status[i] == 1 || status[i] == 3) minima[(*n_min)++] = i;
}

/* K starts in the rows of X (K × (2T+M); the controls set, σ overwritten). Returns the row with the
   lowest elastic objective among the converged starts, else among all finite ones, else −1.
   p[2+2M] (μ) is used as scratch. warm: row 0 is a warm start and begins at mu0_warm. */
CASADI_SYMBOL_EXPORT int $name(double* p, double* X, int K, int warm, int max_iter, double tol, double dup,
                               double mu0, double mu0_warm, double mu_final, double dup_mu, double* F,
                               double* J, int* iters, int* status, int* gn_count, casadi_int* iw, casadi_real* w) {
  int n_min = 0, best = -1, any = -1, gn = 0;
  int minima[K + 1];
  for (int i = 0; i < K; ++i) {
    ts_start(p, X, i, minima, &n_min, max_iter, tol, dup, (warm && i == 0) ? mu0_warm : mu0, mu_final,
             dup_mu, F, J, iters, status, &gn, iw, w);
    if (!isfinite(F[i])) continue;
    const int conv = status[i] == 1 || status[i] == 3;
    if (conv && (best < 0 || F[i] < F[best] - 1e-12 * (1.0 + fabs(F[best])))) best = i;
    if (any < 0 || F[i] < F[any]) any = i;
  }
  *gn_count = gn;
  return best >= 0 ? best : any;
}
"""


def _tuned_driver_source(name: str, fns: dict, lb: np.ndarray, ub: np.ndarray, M: int, rho: float,
                         n_trials: int = 4, eps_active: float = 0.05, armijo: float = 1e-4,
                         mu_linear: float = 0.2, mu_power: float = 1.5, tau: float = 0.995,
                         dec_stage: float = 1.0, dec_final: float = 1e-13) -> str:
    """_DRIVER_C's helpers (up to its driver) for x = (u, σ) with σ unbounded, then _TUNED_C."""
    big = 1e300
    lbx = np.concatenate([lb, np.full(M, -big)])
    ubx = np.concatenate([ub, np.full(M, big)])
    eact = np.concatenate([eps_active * (ub - lb), np.zeros(M)])
    arr = lambda a: ", ".join(repr(float(x)) for x in a)
    helpers = _DRIVER_C[:_DRIVER_C.index("/* One start:")]
    helpers = string.Template(helpers).substitute(
        n=len(lbx), lb=arr(lbx), ub=arr(ubx), eact=arr(eact), fgh=fns["fgh"].name(), hgn=fns["hgn"].name(),
        cost=fns["cost"].name(), shrink=repr(0.5 ** n_trials), n_trials=n_trials, armijo=repr(armijo))
    return helpers + string.Template(_TUNED_C).substitute(
        nu=len(lb), m=M, mu_idx=2 + 2 * M, rho=repr(float(rho)), name=name, aux=fns["aux"].name(),
        mu_linear=repr(mu_linear), mu_power=repr(mu_power), tau=repr(tau),
        dec_stage=repr(dec_stage), dec_final=repr(dec_final))


class TunedShield:
    """The classic MPC shield (Eq. mpc): hard clearance constraints, fixed R0 = shield.tuned_r0.

    Solves the elastic formulation of the module docstring (the hard OCP where it is feasible, the
    minimum-violation plan where it is not). backend "compiled-c": a multi-start primal log-barrier
    method whose barrier problems are solved by DynamicShield's projected Newton step, all in C
    (see the module docstring); a start that fails, or a result that violates the clearance although
    the stop plan keeps it, is re-solved by IPOPT (info["ipopt_rescue"]). backend "ipopt" (and
    "auto" without a C compiler): IPOPT on the elastic NLP from min(n_starts, 3) starts.
    `cost` is the elastic objective J + ρ Σ_j s_j of the plan (= J when status is "optimal").

    >>> sh = TunedShield(default_config())
    >>> res = sh.solve(np.array([0.4, 0.0]), obstacles)   # obstacles (M, 2) in base_link
    >>> res.action, res.status                             # "fallback" + reason when infeasible
    """

    RHO = 1e4
    """L1 penalty on the per-obstacle slacks (elastic / minimum-violation fallback)."""

    def __init__(self, cfg: Config, horizon: int | None = None, n_starts: int | None = None, tol: float = 1e-8,
                 backend: str = "auto", max_iter: int = 50, mu0: float | None = None,
                 mu0_warm: float | None = None, mu_final: float = 1e-9, duplicate_tol: float = 1e-2,
                 duplicate_mu: float = 1e-3, n_starts_inside: int | None = None):
        s, r = cfg.shield, cfg.robot
        if backend not in ("auto", "ipopt"):
            raise ValueError(f"backend={backend!r}: expected 'auto' or 'ipopt'")
        self.cfg = cfg
        self.T = int(horizon or s.horizon)
        self.M = cfg.lidar.n_sectors
        self.K = int(n_starts or s.tuned_n_starts)
        self.K_hard = max(self.K, int(n_starts_inside or s.tuned_n_starts_inside))
        self.max_iter_hard = max(max_iter, 4 * max_iter)
        self.bounds = _Bounds(cfg, self.T)
        self.r0 = tuple(s.tuned_r0)
        self.max_iter, self.tol, self.mu_final = max_iter, tol, mu_final
        self.mu0 = float(s.tuned_mu0 if mu0 is None else mu0)
        self.mu0_warm = float(s.tuned_mu0_warm if mu0_warm is None else mu0_warm)
        self.duplicate_tol, self.duplicate_mu = duplicate_tol, duplicate_mu
        self._need = r.radius_m + s.tuned_clearance_m
        self._warm: np.ndarray | None = None
        self._solver = None  # IPOPT, built when first needed
        self._c_solve = None
        self.backend = "ipopt"
        if backend == "auto":
            self._bind_compiled()
        if self._c_solve is not None:
            self._guesses = {False: _StartGuesses(self.bounds, self.T, self.K),
                             True: _StartGuesses(self.bounds, self.T, self.K_hard)}
        self.rescues = 0
        """Solves handed to IPOPT by the compiled backend since construction."""
        self.refused = 0
        """Plans refused by `plan_hazard` since construction (a minimum-violation plan that would accept
        contact, or with scan returns a first action into one)."""

    # -- compiled barrier method
    def _bind_compiled(self) -> None:
        import ctypes
        s, r = self.cfg.shield, self.cfg.robot
        fns = _sx_tuned_barrier_functions(self.T, self.M, r.dt_s, r.radius_m, s.tuned_clearance_m, self.r0,
                                          s.r_diag, self.RHO)
        name = f"tshield_solve_T{self.T}_M{self.M}"
        P, I, D = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        bound = _load_driver(name, fns, _tuned_driver_source(name, fns, self.bounds.lb, self.bounds.ub, self.M, self.RHO),
                             [P, P, I, I, I, D, D, D, D, D, D, P, P, P, P, P, P, P])
        if bound is None:
            return
        self._lib, fn, self._w, self._iw = bound
        n = 2 * self.T
        k = self.K_hard
        self._X = np.zeros((k, n + self.M))
        self._U = {False: np.zeros((self.K, n)), True: np.zeros((k, n))}
        self._F = np.zeros(k)
        self._J = np.zeros(k)
        self._iters = np.zeros(k, dtype=np.int32)
        self._status = np.zeros(k, dtype=np.int32)
        self._gn = np.zeros(1, dtype=np.int32)
        self._P = np.zeros(3 + 2 * self.M)
        tail = (self.tol, self.duplicate_tol, self.mu0, self.mu0_warm, self.mu_final,
                self.duplicate_mu, self._F.ctypes.data, self._J.ctypes.data, self._iters.ctypes.data,
                self._status.ctypes.data, self._gn.ctypes.data, self._iw.ctypes.data, self._w.ctypes.data)
        head = (self._P.ctypes.data, self._X.ctypes.data)
        self._c_solve = lambda k, warm, max_iter: fn(*head, k, int(warm), max_iter, *tail)
        self.backend = "compiled-c"

    def reset(self) -> None:
        """Forget the warm start (new episode)."""
        self._warm = None

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray | None = None,
              scan_points: np.ndarray | None = None) -> ShieldResult:
        """a_RL (2,) physical (v, ω); obstacles (M, 2) in base_link [m]; `weights` is ignored;
        scan_points (K, 2): every return of the scan, for the first action's contact check (`plan_hazard`)."""
        t0 = time.perf_counter()
        a, o = _check_inputs(a_rl, obstacles, self.M)
        res = self._solve_ipopt(a, o, t0, {}) if self._c_solve is None else self._solve_compiled(a, o, t0)
        hazard = plan_hazard(res.plan_actions, o, self.cfg, scan_points=scan_points)
        if not hazard:
            return res
        self.refused += 1  # e.g. a minimum-violation plan that would accept contact: stop instead
        self._warm = None
        plan = np.tile(self.bounds.stop(), (self.T, 1))
        return ShieldResult(plan[0].copy(), rollout(plan, self.cfg.robot.dt_s), plan, res.cost, "fallback",
                            f"{hazard}; stopping", res.iterations, time.perf_counter() - t0, res.info)

    def _solve_compiled(self, a: np.ndarray, o: np.ndarray, t0: float) -> ShieldResult:
        n = 2 * self.T
        warm = self._warm is not None
        self._P[:2], self._P[2:2 + 2 * self.M] = a, o.reshape(-1)
        # an obstacle inside the clearance: the stop plan is infeasible and the OCP may be too; the
        # elastic problem's landscape is then steep (ρ) and rugged: more starts, more iterations
        hard = bool(np.min(np.einsum("ij,ij->i", o, o)) < self._need ** 2)
        k = self.K_hard if hard else self.K
        self._X[:k, :n] = self._guesses[hard].fill(self._U[hard], a, self._warm)
        best = self._c_solve(k, warm, self.max_iter_hard if hard else self.max_iter)
        st = self._status[:k]
        counts = np.bincount(st, minlength=4).tolist()
        info = {"total_iterations": int(self._iters[:k].sum()), "starts": k, "inside_clearance": hard,
                "starts_converged": counts[1] + counts[3],
                "starts_in_known_basin": counts[2], "gauss_newton_steps": int(self._gn[0]), "backend": self.backend}
        if best < 0:
            return self._rescue(a, o, t0, info, "no start gave a finite plan")
        plan = np.minimum(np.maximum(self._X[best, :n], self.bounds.lb), self.bounds.ub).reshape(self.T, 2)
        traj = rollout(plan, self.cfg.robot.dt_s)
        viol = tuned_violation(traj, o, self.cfg)
        if viol > 1e-6 and float(np.min(np.linalg.norm(o, axis=1))) >= self._need:
            # the stop plan keeps the clearance: the OCP is feasible, this local solution is not
            return self._rescue(a, o, t0, info, f"violation {viol:.2e} m on a feasible problem")
        info["best_start"] = int(best)
        return self._result(plan, traj, float(self._F[best]), viol, o, int(self._iters[best]), t0, info)

    def _result(self, plan, traj, cost, viol, o, iters, t0, info) -> ShieldResult:
        info["violation_m"] = viol
        self._warm = np.concatenate([plan[1:], plan[-1:]]).reshape(-1)
        status, reason = "optimal", ""
        if viol > 1e-6:
            d0 = np.linalg.norm(o, axis=1)
            j = int(np.argmin(d0 - self._need))
            status = "fallback"
            reason = (f"infeasible: clearance {self._need:.3f} m cannot be kept (obstacle {j} at {d0[j]:.3f} m); "
                      f"minimum-violation plan, worst violation {viol:.3f} m")
        return ShieldResult(plan[0].copy(), traj, plan, cost, status, reason, iters, time.perf_counter() - t0, info)

    def _rescue(self, a, o, t0, info, why: str) -> ShieldResult:
        self.rescues += 1
        info["ipopt_rescue"] = why
        return self._solve_ipopt(a, o, t0, info)

    # -- IPOPT on the elastic NLP (backend "ipopt", and the compiled backend's rescue)
    def _solve_ipopt(self, a, o, t0, info: dict) -> ShieldResult:
        s, r = self.cfg.shield, self.cfg.robot
        if self._solver is None:
            nlp = _sx_tuned_nlp(self.T, self.M, r.dt_s, r.radius_m, s.tuned_clearance_m, self.r0, s.r_diag, self.RHO)
            self._solver = ca.nlpsol("tuned_shield", "ipopt", nlp,
                                     {**_IPOPT_QUIET, "ipopt.tol": self.tol, "ipopt.max_iter": 300})
            self._lbx = np.concatenate([self.bounds.lb, np.zeros(self.M)])
            self._ubx = np.concatenate([self.bounds.ub, np.full(self.M, np.inf)])
            self._ipopt_guesses = _StartGuesses(self.bounds, self.T, min(self.K, 3))
        p = np.concatenate([a, o.reshape(-1)])
        best = None
        total_iter = 0
        for u0 in self._ipopt_guesses(a, self._warm):
            x0 = np.concatenate([u0, np.full(self.M, 0.1)])
            sol = self._solver(x0=x0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=0.0, ubg=np.inf)
            st = self._solver.stats()
            total_iter += int(st.get("iter_count", 0))
            x = np.asarray(sol["x"]).reshape(-1)
            if not np.all(np.isfinite(x)):
                continue
            f = float(sol["f"])
            if best is None or f < best[0]:
                best = (f, x, int(st.get("iter_count", 0)))
        info = {**info, "total_iterations": info.get("total_iterations", 0) + total_iter,
                "backend": info.get("backend", "ipopt")}
        if best is None:
            self._warm = None
            plan = np.tile(self.bounds.stop(), (self.T, 1))
            return ShieldResult(plan[0].copy(), rollout(plan, r.dt_s), plan, float("nan"), "fallback",
                                "solver failure: no finite IPOPT solution; stopping", 0,
                                time.perf_counter() - t0, info)
        _, x, it = best
        plan = self.bounds.clip(x[:2 * self.T].reshape(self.T, 2))
        traj = rollout(plan, r.dt_s)
        cost = tuned_elastic_cost(plan, a, o, self.cfg, self.RHO)  # IPOPT's slacks may be −1e-8 (bound relaxation)
        return self._result(plan, traj, cost, tuned_violation(traj, o, self.cfg), o, it, t0, info)
