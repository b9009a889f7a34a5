"""What the two shields share besides their formulation: the result type, input checks, the action
box, the initial guesses, the projected Newton driver (C, with a line-for-line Python fallback)
and the compile-once cache of the generated code.

The driver is the optimisation algorithm only: every value, gradient and Hessian it uses is a
CasADi function generated from core/shield/formulation.py.
"""
from __future__ import annotations

import hashlib
import math
import os
import string
import subprocess
import tempfile
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..config import Config


@dataclass
class ShieldResult:
    """One shield solve. Units: m, rad, s; frame base_link."""

    action: np.ndarray
    """(2,) the action to apply, a_MPC = (v, ω), always finite and inside the bounds."""
    trajectory: np.ndarray
    """(T+1, 3) predicted states x_0..x_T = (x, y, θ) under `plan_actions`."""
    plan_actions: np.ndarray
    """(T, 2) the optimised controls a_0..a_{T−1}."""
    cost: float
    """Value of the shield's objective at `plan_actions` (the elastic objective for a tuned fallback)."""
    status: str
    """"optimal" (a local optimum, best of the starts) or "fallback" (see `reason`)."""
    reason: str
    """Why a fallback was taken; "" when optimal."""
    iterations: int
    """Newton (dynamic) / IPOPT (tuned) iterations of the returned solution's start."""
    solve_time_s: float
    """Wall time of this call."""
    info: dict = field(default_factory=dict)
    """Extras: total iterations over all starts, starts converged, min clearance, …"""




def _check_inputs(a_rl, obstacles, m: int):
    a = np.asarray(a_rl, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.isfinite(a).all():
        raise ValueError(f"a_rl={a_rl!r}: expected 2 finite numbers (v [m/s], ω [rad/s])")
    o = np.asarray(obstacles, dtype=np.float64)
    if o.shape != (m, 2) or not np.isfinite(o).all():
        raise ValueError(f"obstacles has shape {o.shape}: expected ({m}, 2) finite x, y [m] in base_link")
    return a, o


def _check_weights(weights, m: int) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (2 + m,) or not np.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"weights={weights!r}: expected {2 + m} finite values >= 0 (r_v, r_ω, ω_1..ω_{m})")
    return w


class _Bounds:
    def __init__(self, cfg: Config, T: int):
        r = cfg.robot
        self.lo = np.array([r.v_min_mps, -r.omega_max_radps])
        self.hi = np.array([r.v_max_mps, r.omega_max_radps])
        self.lb = np.tile(self.lo, T)
        self.ub = np.tile(self.hi, T)

    def clip(self, a: np.ndarray) -> np.ndarray:
        return np.clip(a, self.lo, self.hi)

    def stop(self) -> np.ndarray:
        return self.clip(np.zeros(2))


_ARCS = (  # (v, ω) held over the horizon; "a" = take that component of a_RL; "mid" = middle of the range
    ("a", "a"), ("lo", 0.0), ("a", "hi"), ("a", "-hi"), ("lo", "hi"), ("lo", "-hi"), ("hi", 0.0),
    ("mid", "a"), ("a", "hi/2"), ("a", "-hi/2"), ("hi", "hi"), ("hi", "-hi"), ("mid", "hi"),
    ("mid", "-hi"), ("hi", "hi/2"), ("hi", "-hi/2"))

# DynamicShield's starts, in order of use (chosen on 2,000 random problems against the reference):
# "stopgo" = turn on the spot at ω for half the horizon, then straight on at v_max.


# DynamicShield's starts, in order of use (chosen on 2,000 random problems against the reference):
# "stopgo" = turn on the spot at ω for half the horizon, then straight on at v_max.
_SHIELD_ARCS = (
    ("a", "a"), ("lo", 0.0), ("stopgo", "hi"), ("stopgo", "-hi"), ("a", "hi"), ("a", "-hi"), ("lo", "hi"),
    ("lo", "-hi"), ("hi", 0.0), ("mid", "a"), ("a", "hi/2"), ("a", "-hi/2"), ("hi", "hi"), ("hi", "-hi"),
    ("mid", "hi"), ("mid", "-hi"), ("hi", "hi/2"), ("hi", "-hi/2"))


class _StartGuesses:
    """(k, 2T) initial guesses, most useful first: [warm start,] a_RL held, stop, arcs at the bounds.

    Without a warm start the first k arcs, with one the warm start and the first k−1. Beyond the
    listed arcs: reproducible pseudo-random controls in the box.
    """

    def __init__(self, b: _Bounds, T: int, k: int, arcs: tuple = _ARCS):
        self.T, self.k = T, k
        v_lo, v_hi, w_hi = b.lo[0], b.hi[0], b.hi[1]
        vals_v = {"lo": v_lo, "hi": v_hi, "mid": 0.5 * (v_lo + v_hi)}
        vals_w = {"hi": w_hi, "-hi": -w_hi, "hi/2": 0.5 * w_hi, "-hi/2": -0.5 * w_hi}
        self.base = np.zeros((k, T, 2))
        self.use_av = np.zeros(k, dtype=bool)
        self.use_aw = np.zeros(k, dtype=bool)
        for i in range(k):  # with a warm start: warm start, arcs 0..k-2; without: arcs 0..k-1
            j = i
            if j < len(arcs):
                cv, cw = arcs[j]
                self.use_av[i], self.use_aw[i] = cv == "a", cw == "a"
                if cv == "stopgo":  # turn on the spot for half the horizon, then drive straight at v_max
                    self.base[i, :, 0] = np.where(np.arange(T) < T // 2, v_lo, v_hi)
                    self.base[i, :, 1] = np.where(np.arange(T) < T // 2, vals_w[cw], 0.0)
                    continue
                self.base[i, :, 0] = 0.0 if cv == "a" else vals_v[cv]
                self.base[i, :, 1] = 0.0 if cw == "a" else (vals_w[cw] if isinstance(cw, str) else cw)
            else:
                self.base[i] = np.random.default_rng(i).uniform(b.lb, b.ub).reshape(T, 2)
        self.base = b.clip(self.base).reshape(k, 2 * T)
        self.bounds = b
        self.out = np.zeros((k, 2 * T))
        # rows that take a_RL's v / ω, without and with a warm start in row 0
        self._rows = {False: (np.flatnonzero(self.use_av), np.flatnonzero(self.use_aw)),
                      True: (np.flatnonzero(self.use_av[:-1]) + 1, np.flatnonzero(self.use_aw[:-1]) + 1)}

    def fill(self, out: np.ndarray, a_rl: np.ndarray, warm: np.ndarray | None) -> np.ndarray:
        """Write the guesses into out (k, 2T)."""
        lo, hi = self.bounds.lo, self.bounds.hi
        av, aw = min(max(a_rl[0], lo[0]), hi[0]), min(max(a_rl[1], lo[1]), hi[1])
        if warm is None:
            out[:] = self.base
        else:
            out[0] = warm
            out[1:] = self.base[:-1]
        rv, rw = self._rows[warm is not None]
        out[rv, 0::2] = av
        out[rw, 1::2] = aw
        return out

    def __call__(self, a_rl: np.ndarray, warm: np.ndarray | None) -> np.ndarray:
        return self.fill(self.out, a_rl, warm)


# ---------------------------------------------------------------- the projected Newton driver

# The multi-start projected Newton driver, in C (appended to the CasADi-generated pieces). It is the
# algorithm of `_py_multistart` below line for line; that one runs when no C compiler is available.
_DRIVER_C = r"""
#include <string.h>

#define DS_N $n
static const double ds_lb[DS_N] = {$lb};
static const double ds_ub[DS_N] = {$ub};
static const double ds_eact[DS_N] = {$eact};

static double ds_clip(double x, int i) { return x < ds_lb[i] ? ds_lb[i] : (x > ds_ub[i] ? ds_ub[i] : x); }

/* Reduced Newton matrix: free rows/columns of H, active variables on a positive diagonal. */
static void ds_reduce(const double* H, const int* act, double* R) {
  for (int i = 0; i < DS_N; ++i)
    for (int j = 0; j < DS_N; ++j)
      R[i * DS_N + j] = (act[i] || act[j]) ? 0.0 : H[i * DS_N + j];
  for (int i = 0; i < DS_N; ++i)
    if (act[i]) R[i * DS_N + i] = fmax(fabs(H[i * DS_N + i]), 1e-6);
}

/* In-place Cholesky (lower triangle) with floored pivots; 1 if every pivot was clearly positive.
   With stop_early it returns 0 at the first pivot that is not. */
static int ds_chol(double* A, int stop_early) {
  int pd = 1;
  for (int j = 0; j < DS_N; ++j) {
    double s = A[j * DS_N + j];
    const double floor_ = 1e-9 * (1.0 + fabs(s));
    for (int k = 0; k < j; ++k) s -= A[j * DS_N + k] * A[j * DS_N + k];
    if (!(s > floor_)) { pd = 0; if (stop_early) return 0; }
    const double l = sqrt(fmax(s, floor_));
    A[j * DS_N + j] = l;
    for (int i = j + 1; i < DS_N; ++i) {
      double t = A[i * DS_N + j];
      for (int k = 0; k < j; ++k) t -= A[i * DS_N + k] * A[j * DS_N + k];
      A[i * DS_N + j] = t / l;
    }
  }
  return pd;
}

static void ds_chol_solve(const double* L, const double* b, double* x) {
  double z[DS_N];
  for (int i = 0; i < DS_N; ++i) {
    double t = b[i];
    for (int k = 0; k < i; ++k) t -= L[i * DS_N + k] * z[k];
    z[i] = t / L[i * DS_N + i];
  }
  for (int i = DS_N - 1; i >= 0; --i) {
    double t = z[i];
    for (int k = i + 1; k < DS_N; ++k) t -= L[k * DS_N + i] * x[k];
    x[i] = t / L[i * DS_N + i];
  }
}

/* One projected-Newton iteration from x with step scale *scale (carried over between iterations):
   the ε-active set, the reduced Newton matrix (the Gauss-Newton one where that is not positive
   definite), and a backtracking Armijo search along the direction, clipped to the box. Variables
   from first_sigma on are kept positive by a fraction-to-the-boundary rule (τ = tau); φ may be
   NaN/inf outside its domain, which rejects a trial point like one without decrease.
   Returns −1: φ or ∇φ not finite at x; 1: ‖x − P(x − ∇φ)‖∞ ≤ tol, or (dec_tol ≥ 0) the Newton
   decrement −slope/2 ≤ dec_tol·(1 + |φ|); 3 / 4: no measurable decrease with that norm ≤ 1e3·tol /
   above it; 0: x moved (or the scale shrank) and the iteration may go on. *f_out = φ(x). */
static int ds_iter(const double* p, double* x, double* scale, double tol, double dec_tol, int first_sigma,
                   double tau, double* f_out, int* gn, casadi_int* iw, casadi_real* w) {
  double f, fc, g[DS_N], H[DS_N * DS_N], R[DS_N * DS_N], d[DS_N], xm[DS_N], mg[DS_N];
  int act[DS_N];
  const casadi_real* arg[2];
  casadi_real* res[3];
  arg[0] = x; arg[1] = p; res[0] = &f; res[1] = g; res[2] = H;
  $fgh(arg, res, iw, w, 0);
  *f_out = f;
  if (!isfinite(f)) return -1;
  double pg = 0.0;
  for (int k = 0; k < DS_N; ++k) {
    if (!isfinite(g[k])) return -1;
    pg = fmax(pg, fabs(x[k] - ds_clip(x[k] - g[k], k)));
  }
  if (pg <= tol) return 1;
  for (int k = 0; k < DS_N; ++k) {
    const double e = fmin(ds_eact[k], pg);
    act[k] = (x[k] <= ds_lb[k] + e && g[k] > 0) || (x[k] >= ds_ub[k] - e && g[k] < 0);
    mg[k] = -g[k];
  }
  ds_reduce(H, act, R);
  if (!ds_chol(R, 1)) {
    ++*gn;
    arg[0] = x; arg[1] = p; res[0] = H;
    $hgn(arg, res, iw, w, 0);
    ds_reduce(H, act, R);
    ds_chol(R, 0);
  }
  ds_chol_solve(R, mg, d);
  double slope = 0.0;
  for (int k = 0; k < DS_N; ++k) if (!act[k]) slope += g[k] * d[k];
  if (dec_tol >= 0.0 && -0.5 * slope <= dec_tol * (1.0 + fabs(f))) return 1;
  double amax = *scale;
  for (int j = first_sigma; j < DS_N; ++j) if (d[j] < 0.0) amax = fmin(amax, -tau * x[j] / d[j]);
  double s_next = amax * $shrink;
  int ok = 0;
  for (int m = 0; m < $n_trials && !ok; ++m) {
    const double alpha = amax * pow(0.5, m);
    double lin = 0.0;
    for (int k = 0; k < DS_N; ++k) {
      xm[k] = ds_clip(x[k] + alpha * d[k], k);
      if (act[k]) lin += g[k] * (x[k] - xm[k]);
    }
    arg[0] = xm; arg[1] = p; res[0] = &fc;
    $cost(arg, res, iw, w, 0);
    if (f - fc >= $armijo * (-alpha * slope + lin)) { ok = 1; s_next = fmin(1.0, 2.0 * alpha); }
  }
  if (s_next < 1e-12) return pg <= 1e3 * tol ? 3 : 4;  /* stationary to rounding, or stuck */
  if (ok) memcpy(x, xm, sizeof(xm));
  *scale = s_next;
  return 0;
}

/* One start: projected Newton (ds_iter) from row i of U (overwritten by its last point) until a
   stationary point (status 1; 3 when it stopped on rounding), the basin of a minimum already in
   `minima` (status 2) or max_iter (status 0). F[i] = J at the stationary point, else inf. */
static void ds_start(const double* p, double* U, int i, int* minima, int* n_min, int max_iter, double tol,
                     double dup, double* F, int* iters, int* status, int* gn, casadi_int* iw, casadi_real* w) {
  double* u = U + (long)i * DS_N;
  double scale = 1.0, f;
  F[i] = INFINITY; iters[i] = 0; status[i] = 0;
  for (int it = 0; it < max_iter; ++it) {
    for (int m = 0; m < *n_min; ++m) {
      const double* um_ = U + (long)minima[m] * DS_N;
      double dist = 0.0;
      for (int k = 0; k < DS_N; ++k) dist = fmax(dist, fabs(um_[k] - u[k]));
      if (dist < dup) { status[i] = 2; return; }
    }
    const int r = ds_iter(p, u, &scale, tol, -1.0, DS_N, 0.0, &f, gn, iw, w);
    if (r == 1 || r == 3) { status[i] = r; F[i] = f; minima[(*n_min)++] = i; return; }
    if (r != 0) return;
    ++iters[i];
  }
}

static int ds_better(const double* F, const int* status, int i, int best) {
  return (status[i] == 1 || status[i] == 3) && (best < 0 || F[i] < F[best] - 1e-12 * (1.0 + fabs(F[best])));
}

/* K starts in rows 0..K-1 of U ((K + 2·n_polish)×N). Then up to n_polish rounds of polish: the best
   plan with its speed profile moved one step later and one step earlier (rows K+2r, K+2r+1; this
   moves a stop/go switch, whose neighbours are separate local minima), repeated while it improves.
   Per row: F, iters, status (see ds_start). Returns the best row, or -1.
   gn_count (out): Newton matrices replaced by the Gauss-Newton one. */
CASADI_SYMBOL_EXPORT int $name(const double* p, double* U, int K, int n_polish, int max_iter, double tol,
                               double dup, double* F, int* iters, int* status, int* gn_count,
                               casadi_int* iw, casadi_real* w) {
  int n_min = 0, best = -1, gn = 0;
  int minima[K + 2 * n_polish + 1];
  for (int i = 0; i < K + 2 * n_polish; ++i) { F[i] = INFINITY; iters[i] = 0; status[i] = 0; }
  for (int i = 0; i < K; ++i) {
    ds_start(p, U, i, minima, &n_min, max_iter, tol, dup, F, iters, status, &gn, iw, w);
    if (ds_better(F, status, i, best)) best = i;
  }
  for (int r = 0; r < n_polish && best >= 0; ++r) {
    const double* ub = U + (long)best * DS_N;
    double* later = U + (long)(K + 2 * r) * DS_N;
    double* earlier = later + DS_N;
    for (int k = 0; k < DS_N / 2; ++k) {
      later[2 * k] = ub[2 * (k > 0 ? k - 1 : 0)];
      earlier[2 * k] = ub[2 * (k < DS_N / 2 - 1 ? k + 1 : k)];
      later[2 * k + 1] = earlier[2 * k + 1] = ub[2 * k + 1];
    }
    int improved = -1;
    for (int i = K + 2 * r; i < K + 2 * r + 2; ++i) {
      ds_start(p, U, i, minima, &n_min, max_iter, tol, dup, F, iters, status, &gn, iw, w);
      if (ds_better(F, status, i, improved < 0 ? best : improved)) improved = i;
    }
    if (improved < 0) break;
    best = improved;
  }
  *gn_count = gn;
  return best;
}
"""


def _load_driver(name: str, fns: dict, source: str, argtypes: list):
    """compile_library + ctypes binding of a driver: (library, function, work vector w, int work iw),
    or None without a C compiler."""
    import ctypes

    so = compile_library(name, list(fns.values()), source)
    if so is None:
        return None
    assert all(f.sz_arg() <= 2 and f.sz_res() <= 3 for f in fns.values())
    lib = ctypes.CDLL(so)
    fn = lib[name]
    fn.restype = ctypes.c_int
    fn.argtypes = argtypes
    w = np.zeros(max(f.sz_w() for f in fns.values()) + 1)
    iw = np.zeros(max(f.sz_iw() for f in fns.values()) + 1, dtype=np.int64)
    return lib, fn, w, iw


def _driver_source(name: str, fns: dict, lb: np.ndarray, ub: np.ndarray, n_trials: int = 4,
                   eps_active: float = 0.05, armijo: float = 1e-4) -> str:
    arr = lambda a: ", ".join(repr(float(x)) for x in a)
    return string.Template(_DRIVER_C).substitute(
        n=len(lb), lb=arr(lb), ub=arr(ub), eact=arr(eps_active * (ub - lb)), name=name,
        fgh=fns["fgh"].name(), hgn=fns["hgn"].name(), cost=fns["cost"].name(),
        shrink=repr(0.5 ** n_trials), n_trials=n_trials, armijo=repr(armijo))


def _py_floored_cholesky(A: np.ndarray, stop_early: bool) -> tuple[np.ndarray | None, bool]:
    """ds_chol of the C driver in numpy: (L, all pivots clearly positive)."""
    n = A.shape[0]
    L = np.zeros_like(A)
    pd = True
    for j in range(n):
        floor = 1e-9 * (1.0 + abs(A[j, j]))
        s = A[j, j] - L[j, :j] @ L[j, :j]
        if not s > floor:
            pd = False
            if stop_early:
                return None, False
        L[j, j] = math.sqrt(max(s, floor)) if math.isfinite(s) else math.sqrt(floor)
        L[j + 1:, j] = (A[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
    return L, pd


def _py_start(fns: dict, p: np.ndarray, U: np.ndarray, i: int, minima: list, lb: np.ndarray, ub: np.ndarray,
              max_iter: int, tol: float, dup: float, F: np.ndarray, iters: np.ndarray, status: np.ndarray,
              n_trials: int = 4, eps_active: float = 0.05, armijo: float = 1e-4) -> int:
    """ds_start of the C driver in Python with the SX functions → Gauss–Newton steps taken."""
    eact = eps_active * (ub - lb)
    u = U[i]
    scale, gn = 1.0, 0
    F[i], iters[i], status[i] = np.inf, 0, 0
    for _ in range(max_iter):
        if minima and np.min(np.max(np.abs(U[minima] - u), axis=1)) < dup:
            status[i] = 2
            return gn
        f, g, H = (np.asarray(x, dtype=float) for x in fns["fgh"](u, p))
        f, g = float(f.reshape(-1)[0]), g.reshape(-1)
        pg = float(np.max(np.abs(u - np.clip(u - g, lb, ub))))
        if not (math.isfinite(f) and np.all(np.isfinite(g))):
            pg = math.nan
        if pg <= tol or not math.isfinite(pg):
            if math.isfinite(pg):
                status[i], F[i] = 1, f
                minima.append(i)
            return gn
        e = np.minimum(eact, pg)
        act = ((u <= lb + e) & (g > 0)) | ((u >= ub - e) & (g < 0))

        def reduce(Hm):
            R = np.where(act[:, None] | act[None, :], 0.0, Hm)
            R[act, act] = np.maximum(np.abs(np.diag(Hm)[act]), 1e-6)
            return R

        L, pd = _py_floored_cholesky(reduce(H), True)
        if not pd:
            gn += 1
            L, _ = _py_floored_cholesky(reduce(np.asarray(fns["hgn"](u, p), dtype=float)), False)
        z = np.zeros_like(g)
        for k in range(len(g)):
            z[k] = (-g[k] - L[k, :k] @ z[:k]) / L[k, k]
        d = np.zeros_like(g)
        for k in reversed(range(len(g))):
            d[k] = (z[k] - L[k + 1:, k] @ d[k + 1:]) / L[k, k]
        slope = float(np.sum(np.where(act, 0.0, g * d)))
        s_next, ok, um = scale * 0.5 ** n_trials, False, u
        for m in range(n_trials):
            alpha = scale * 0.5 ** m
            um = np.clip(u + alpha * d, lb, ub)
            lin = float(np.sum(np.where(act, g * (u - um), 0.0)))
            if f - float(fns["cost"](um, p)) >= armijo * (-alpha * slope + lin):
                ok, s_next = True, min(1.0, 2.0 * alpha)
                break
        if s_next < 1e-12:
            if pg <= 1e3 * tol:
                status[i], F[i] = 3, f
                minima.append(i)
            return gn
        if ok:
            u[:] = um
        scale = s_next
        iters[i] += 1
    return gn


def _py_multistart(fns: dict, p: np.ndarray, U: np.ndarray, K: int, n_polish: int, lb: np.ndarray, ub: np.ndarray,
                   max_iter: int, tol: float, dup: float, F: np.ndarray, iters: np.ndarray,
                   status: np.ndarray) -> tuple[int, int]:
    """The C driver's algorithm in Python with the SX functions (no compiler): → (best row, gn_count)."""
    def better(i, best):
        return status[i] in (1, 3) and (best < 0 or F[i] < F[best] - 1e-12 * (1.0 + abs(F[best])))

    F[:], iters[:], status[:] = np.inf, 0, 0
    minima: list[int] = []
    best, gn = -1, 0
    for i in range(K):
        gn += _py_start(fns, p, U, i, minima, lb, ub, max_iter, tol, dup, F, iters, status)
        if better(i, best):
            best = i
    for r in range(n_polish):
        if best < 0:
            break
        v = U[best, 0::2]
        i0 = K + 2 * r
        U[i0, 0::2] = np.concatenate([v[:1], v[:-1]])   # speed profile one step later
        U[i0 + 1, 0::2] = np.concatenate([v[1:], v[-1:]])  # one step earlier
        U[i0:i0 + 2, 1::2] = U[best, 1::2]
        improved = -1
        for i in (i0, i0 + 1):
            gn += _py_start(fns, p, U, i, minima, lb, ub, max_iter, tol, dup, F, iters, status)
            if better(i, best if improved < 0 else improved):
                improved = i
        if improved < 0:
            break
        best = improved
    return best, gn


# ---------------------------------------------------------------- compiled-function cache

def cache_dir() -> str:
    """Where compiled shield functions are kept: $DYNSHIELD_CACHE or ~/.cache/dynshield_ros."""
    return os.environ.get("DYNSHIELD_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "dynshield_ros")


def compile_library(name: str, fns: list, extra_c: str = "", flags: tuple = ("-O2",)) -> str | None:
    """C code for `fns` (+ `extra_c`), compiled with gcc once per source hash → path of the .so,
    or None without a working compiler.

    Parallel processes may compile the same file: each writes its own temporary and renames it
    into place atomically.
    """
    cg = ca.CodeGenerator(name + ".c", {"with_header": False})
    for fn in fns:
        cg.add(fn)
    src = cg.dump() + extra_c
    key = hashlib.sha256((src + " ".join(flags) + ca.__version__).encode()).hexdigest()[:16]
    d = cache_dir()
    so = os.path.join(d, f"{name}_{key}.so")
    try:
        if not os.path.exists(so):
            os.makedirs(d, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=d) as tmp:
                c_file = os.path.join(tmp, "f.c")
                with open(c_file, "w", encoding="utf-8") as f:
                    f.write(src)
                tmp_so = os.path.join(tmp, "f.so")
                subprocess.run([os.environ.get("CC", "gcc"), *flags, "-shared", "-fPIC", "-o", tmp_so, c_file, "-lm"],
                               check=True, capture_output=True, timeout=600)
                os.replace(tmp_so, so)
        return so
    except (OSError, subprocess.SubprocessError):
        return None


_IPOPT_QUIET = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
