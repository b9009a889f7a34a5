"""The MPC safety shields of paper §3.2: the dynamic shield (Eq. mpc_mod) and the tuned one (Eq. mpc).

Both optimise the controls a_0..a_{T-1} of the unicycle model (paper §3.2, explicit Euler)

    x_{k+1} = x_k + dt · (v_k cos θ_k, v_k sin θ_k, ω_k),   x_0 = (0, 0, 0) in base_link,

subject to the action bounds v ∈ [v_min, v_max], ω ∈ [−ω_max, ω_max] (there are no state bounds:
X is the whole plane). States are eliminated (single shooting), so the decision vector is
u = (v_0, ω_0, …, v_{T−1}, ω_{T−1}) ∈ R^{2T}.

Distance (both shields). For robot position p_k = (x_k, y_k) and obstacle point o_j (base_link):

    dist_j(x_k) = max(‖p_k − o_j‖ − radius, dist_eps_m)

i.e. the gap between the robot's footprint circle and the obstacle point, floored at ε so that the
cost stays finite when a predicted state touches or passes through the point.

DynamicShield (Eq. mpc_mod, weights from the supervisor at every call):

    J = ‖a_RL − a_0‖²_R0 + Σ_{k=1}^{T−1} ‖a_k‖²_R + Σ_{k=1}^{T} Σ_{j=1}^{M} ω_j / dist_j(x_k)

The obstacle sum runs over the predicted states x_1..x_T. x_0 is fixed, so its term is a constant
and is left out; x_T is included so that the last action a_{T−1} matters (with k ≤ T−1 only, as the
paper's index could be read, a_{T−1} would be optimally zero and the horizon one step shorter).
No hard obstacle constraint.

TunedShield (Eq. mpc, fixed weights from config):

    J = ‖a_RL − a_0‖²_R0 + Σ_{k=1}^{T−1} ‖a_k‖²_R   s.t.  ‖p_k − o_j‖ ≥ radius + δ,  k = 1..T, ∀j

with R0 = shield.tuned_r0 and δ = shield.tuned_clearance_m (imposed on squared distances, which is
smooth). x_0 is not constrained (it cannot be changed). The lidar point may already be inside the
clearance, and since v ≥ 0 and the first step is straight ahead the robot often cannot get out in
time: the OCP is then infeasible. The *fallback* is the minimum-violation plan: the same cost plus
ρ·Σ_j s_j with one slack s_j ≥ 0 per obstacle (‖p_k − o_j‖² ≥ (radius+δ)² − s_j), ρ = 1e4; its
action moves the robot out of the clearance as fast as the bounds allow while following a_RL as far
as possible. It is returned with status "fallback" and reason "infeasible: …". When the hard OCP is
feasible the same elastic problem returns the hard optimum (ρ exceeds the multipliers; verified
against the IPOPT reference in test_shield.py), status "optimal". Feasibility is decided on the
returned plan: worst violation ≤ 1e-6 m → "optimal", else "fallback" (if every ‖o_j‖ ≥ radius + δ
the stop plan is feasible, so a violating plan there is the solver's failure and goes to IPOPT).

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
One iteration of one start: the exact gradient and Hessian written with the structure of the
unicycle (suffix sums over the horizon, O(T²) instead of the O(T³) of AD on the single-shooting
graph; checked against CasADi AD in the tests); ε-active set of the box constraints (Bertsekas),
reduced Newton matrix and its Cholesky; only if a pivot shows it is not positive definite, the
Gauss–Newton matrix (radial curvature of 1/dist only, positive semi-definite) is computed and
factorised instead; backtracking projected Armijo line search (≤ 4 halvings), the step scale
carried to the next iteration.
J/∇J/∇²J, the Gauss–Newton matrix and J are CasADi SX functions generated as C; the whole
multi-start loop (active set, Cholesky, line search, basin test, polish) is hand-written C in the
same file (`_DRIVER_C`), compiled once with gcc -O2 and cached on disk (`$DYNSHIELD_CACHE` or
~/.cache/dynshield_ros, keyed by a hash of the source), called once per solve through ctypes.
Without a C compiler the same algorithm runs in Python (`_py_multistart`) on CasADi's SX virtual
machine (≈ 200× slower, same results to rounding; a test holds them together).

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
  `dynshield bench shield` reports the current numbers (speed-up over one IPOPT start and over the
  multi-start reference, both timed in the same run).
"""
from __future__ import annotations

import hashlib
import math
import os
import string
import subprocess
import tempfile
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .config import Config

__all__ = ["ShieldResult", "DynamicShield", "TunedShield", "IpoptReference", "rollout",
           "obstacle_gaps", "dynamic_cost", "tuned_violation", "barrier", "plan_hazard"]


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


# ---------------------------------------------------------------- model and plain definitions

def rollout(plan_actions: np.ndarray, dt: float) -> np.ndarray:
    """(T, 2) controls → (T+1, 3) states of the Euler unicycle from (0, 0, 0)."""
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    rows = [(0.0, 0.0, 0.0)]
    x = y = th = 0.0
    for v, om in a.tolist():  # plain floats: ≈ 10× faster than numpy for T ≈ 10
        x, y, th = x + dt * (v * math.cos(th)), y + dt * (v * math.sin(th)), th + dt * om
        rows.append((x, y, th))
    return np.array(rows)


def obstacle_gaps(points_xy: np.ndarray, obstacles: np.ndarray, radius: float) -> np.ndarray:
    """gap_j(x_k) = ‖p_k − o_j‖ − radius [m] for points (K, 2) and obstacles (M, 2) → (K, M); ≤ 0 is contact."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 1, 2)
    o = np.asarray(obstacles, dtype=np.float64).reshape(1, -1, 2)
    return np.linalg.norm(p - o, axis=-1) - radius


_COST_FUNCTIONS: dict = {}


def dynamic_cost(plan_actions: np.ndarray, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray,
                 cfg: Config) -> float:
    """The DynamicShield objective J (module docstring), evaluated from its one symbolic definition."""
    s, r = cfg.shield, cfg.robot
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    o = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    T, M = a.shape[0], o.shape[0]
    key = (T, M, r.dt_s, r.radius_m, s.dist_eps_m, tuple(s.r_diag))
    fn = _COST_FUNCTIONS.get(key)
    if fn is None:
        u, p = ca.SX.sym("u", 2 * T), ca.SX.sym("p", 4 + 3 * M)
        fn = _COST_FUNCTIONS[key] = ca.Function("dynamic_cost", [u, p], [_sx_dynamic_cost(u, p, *key[:5], key[5])])
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    p = np.concatenate([np.asarray(a_rl, dtype=np.float64).reshape(2), w[:2], o.reshape(-1), w[2:]])
    return float(fn(a.reshape(-1), p))


def tuned_violation(trajectory: np.ndarray, obstacles: np.ndarray, cfg: Config) -> float:
    """Largest violation [m] of ‖p_k − o_j‖ ≥ radius + δ over k = 1..T (0 when satisfied)."""
    p = np.asarray(trajectory, dtype=np.float64)[1:, None, :2]
    o = np.asarray(obstacles, dtype=np.float64)[None, :, :]
    need = cfg.robot.radius_m + cfg.shield.tuned_clearance_m
    return float(max(0.0, np.max(need - np.linalg.norm(p - o, axis=-1))))


def plan_hazard(plan_actions: np.ndarray, obstacles: np.ndarray, cfg: Config, floor_m: float = 0.0) -> str:
    """Why a plan must not be applied ("" when it may): the check both shields end with.

    - No obstacle touches the footprint now (every gap > 0): every predicted gap over the horizon
      must stay above max(floor_m, 0) — or, for an obstacle already nearer than floor_m, not shrink.
    - An obstacle touches now (gap ≤ 0): the first action must not shrink its gap.
    A plan that fails is replaced by the stop (v = 0, ω = 0), which keeps every gap as it is.
    """
    r = cfg.robot
    o = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    gaps0 = np.linalg.norm(o, axis=1) - r.radius_m
    g = obstacle_gaps(rollout(plan_actions, r.dt_s)[1:, :2], o, r.radius_m)
    touching = np.flatnonzero(gaps0 <= 0.0)
    if touching.size:
        closer = touching[g[0, touching] < gaps0[touching] - 1e-9]
        if closer.size:
            j = int(closer[0])
            return (f"contact: obstacle {j} already touches the footprint (gap {gaps0[j]:.3f} m) and the first "
                    f"action would shrink the gap to {g[0, j]:.3f} m")
        return ""
    floor = np.where(gaps0 > floor_m, max(floor_m, 0.0), gaps0 - 1e-9)
    bad = g <= floor[None, :] if floor_m <= 0.0 else g < floor[None, :]
    if not bad.any():
        return ""
    k, j = np.unravel_index(int(np.argmin(np.where(bad, g, np.inf))), g.shape)
    if g[k, j] <= 0.0:
        return f"contact: the plan meets obstacle {j} at step {k + 1} (predicted gap {g[k, j]:.3f} m)"
    return (f"clearance: predicted gap {g[k, j]:.3f} m to obstacle {j} at step {k + 1} is below "
            f"shield.min_clearance_m={floor_m}")


def _tuned_elastic_cost(plan_actions: np.ndarray, a_rl: np.ndarray, obstacles: np.ndarray, cfg: Config,
                        rho: float) -> float:
    """J + ρ Σ_j max(0, max_k ((radius+δ)² − ‖p_k − o_j‖²)) (the tuned shield's elastic objective)."""
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    r0, r = cfg.shield.tuned_r0, cfg.shield.r_diag
    j = r0[0] * (a_rl[0] - a[0, 0]) ** 2 + r0[1] * (a_rl[1] - a[0, 1]) ** 2 + float(np.sum(np.asarray(r) * a[1:] ** 2))
    p = rollout(a, cfg.robot.dt_s)[1:, None, :2]
    d2 = np.sum((p - np.asarray(obstacles, dtype=np.float64)[None]) ** 2, axis=-1)
    need2 = (cfg.robot.radius_m + cfg.shield.tuned_clearance_m) ** 2
    return float(j + rho * np.sum(np.maximum(np.max(need2 - d2, axis=0), 0.0)))


# ---------------------------------------------------------------- symbolic OCP pieces (CasADi SX)

def barrier(gap, eps: float):
    """The obstacle barrier b(gap) of the dynamic shield, per unit weight — its one definition.

    b(g) = 1/g                                      for g ≥ ε   (the paper's ω/dist)
    b(g) = 1/ε − (g − ε)/ε² + (g − ε)²/ε³          for g < ε   (its second-order Taylor continuation)

    C² at ε, strictly decreasing and convex in g everywhere, so it keeps growing through contact
    (g ≤ 0) and past the obstacle point (g down to −radius): there is no plateau that would make a
    plan through an obstacle as cheap as one beside it. Works on CasADi SX/MX and on floats.
    """
    below = 1.0 / eps - (gap - eps) / eps ** 2 + (gap - eps) ** 2 / eps ** 3
    if isinstance(gap, (ca.SX, ca.MX, ca.DM)):
        return ca.if_else(gap >= eps, 1.0 / ca.fmax(gap, eps), below)
    return np.where(np.asarray(gap) >= eps, 1.0 / np.maximum(gap, eps), below)


_NORM_SMOOTHING_M2 = 1e-12
"""‖p − o‖ = sqrt(d² + 1e-12): finite derivatives where a predicted position meets the point."""


def _sx_gap(dx, dy, rad: float):
    """Gap [m] between the footprint circle and an obstacle point, and the (smoothed) centre distance."""
    rr = ca.sqrt(dx * dx + dy * dy + _NORM_SMOOTHING_M2)
    return rr - rad, rr


def _sx_dynamic_cost(u: ca.SX, p: ca.SX, T: int, M: int, dt: float, rad: float, eps: float, r_diag) -> ca.SX:
    """J(u, p) written plainly (the reference's formulation, differentiated by CasADi AD).

    p = (a_RL (2), R0 diag (2), obstacles x_1, y_1, …, x_M, y_M (2M), ω_1..ω_M (M)).
    """
    arl, r0, w = p[0:2], p[2:4], p[4 + 2 * M:4 + 3 * M]
    j = r0[0] * (arl[0] - u[0]) ** 2 + r0[1] * (arl[1] - u[1]) ** 2
    x = y = th = 0
    for k in range(T):
        v, om = u[2 * k], u[2 * k + 1]
        if k >= 1:
            j += r_diag[0] * v ** 2 + r_diag[1] * om ** 2
        x, y, th = x + dt * v * ca.cos(th), y + dt * v * ca.sin(th), th + dt * om
        for m in range(M):
            gap, _ = _sx_gap(x - p[4 + 2 * m], y - p[5 + 2 * m], rad)
            j += w[m] * barrier(gap, eps)
    return j


def _barrier_derivatives(eps: float) -> ca.Function:
    """g ↦ (b(g), b'(g), b''(g)), by CasADi AD of `barrier`."""
    g = ca.SX.sym("g")
    b = barrier(g, eps)
    d1 = ca.jacobian(b, g)
    return ca.Function("barrier_d", [g], [b, d1, ca.jacobian(d1, g)])


def _sx_tracking_cost(u: ca.SX, T: int, dt: float, arl, r0, r_diag):
    """J's control part: R0-weighted distance of the first control to a_RL plus Σ_{i≥1} uᵢᵀ R uᵢ,
    its gradient (2T,) and constant Hessian diagonal (2T,), and the unicycle's _sx_positions."""
    traj = _sx_positions(u, T, dt)
    v, om = traj[0], traj[1]
    J = r0[0] * (arl[0] - v[0]) ** 2 + r0[1] * (arl[1] - om[0]) ** 2
    grad = [-2 * r0[0] * (arl[0] - v[0]), -2 * r0[1] * (arl[1] - om[0])]
    for i in range(1, T):
        J += r_diag[0] * v[i] ** 2 + r_diag[1] * om[i] ** 2
        grad += [2 * r_diag[0] * v[i], 2 * r_diag[1] * om[i]]
    diag = [2 * r0[0], 2 * r0[1]] + [2 * r_diag[i % 2] for i in range(2, 2 * T)]
    return J, grad, diag, traj


def _sx_positions(u: ca.SX, T: int, dt: float):
    """Headings θ_0..θ_{T−1} (cos, sin) and positions p_0..p_T of the Euler unicycle."""
    v = [u[2 * i] for i in range(T)]
    om = [u[2 * i + 1] for i in range(T)]
    th = [ca.SX(0)]
    for i in range(1, T):
        th.append(th[-1] + dt * om[i - 1])
    cs = [ca.cos(t) for t in th]
    sn = [ca.sin(t) for t in th]
    px, py = [ca.SX(0)], [ca.SX(0)]
    for k in range(1, T + 1):
        px.append(px[-1] + dt * v[k - 1] * cs[k - 1])
        py.append(py[-1] + dt * v[k - 1] * sn[k - 1])
    return v, om, cs, sn, px, py


def _sx_dynamic_derivatives(u: ca.SX, p: ca.SX, T: int, M: int, dt: float, rad: float, eps: float, r_diag):
    """J, ∇J, ∇²J and a positive semi-definite Gauss–Newton matrix, exploiting the unicycle.

    With g_k, Φ_k the gradient and Hessian of Σ_j ω_j/dist_j w.r.t. p_k, and R the 90° rotation:
    ∂p_k/∂v_i = dt·c_i (i < k), c_i = (cos θ_i, sin θ_i); ∂p_k/∂ω_l = dt·R(p_k − p_{l+1}) (l < k);
    ∂²p_k/∂v_i∂ω_l = dt²·R c_i (l < i < k); ∂²p_k/∂ω_l∂ω_m = −dt²(p_k − p_q), q = max(l, m)+1 ≤ k.
    Every Hessian entry is then a contraction of suffix sums Σ_{k≥q}(…), O(T²) in all.
    The Gauss–Newton matrix keeps only the radial curvature of each 1/dist term (PSD) and drops
    the curvature of the dynamics.
    """
    arl, r0, w = p[0:2], p[2:4], p[4 + 2 * M:4 + 3 * M]
    bd = _barrier_derivatives(eps)
    f, grad_J, diag_J, (v, om, cs, sn, px, py) = _sx_tracking_cost(u, T, dt, arl, r0, r_diag)
    zeros = lambda: [ca.SX(0)] * (T + 2)  # noqa: E731
    gx, gy = zeros(), zeros()
    ex = [zeros(), zeros(), zeros()]   # exact Φ_k = [[a, b], [b, c]]
    gn = [zeros(), zeros(), zeros()]   # Gauss–Newton Φ_k
    for k in range(1, T + 1):
        for m in range(M):
            dx, dy = px[k] - p[4 + 2 * m], py[k] - p[5 + 2 * m]
            e, rr = _sx_gap(dx, dy, rad)
            b0, b1, b2 = bd(e)
            f += w[m] * b0
            f1 = w[m] * b1   # ∂/∂‖p − o‖ of the term
            f2 = w[m] * b2   # ∂²/∂‖p − o‖²
            nx, ny = dx / rr, dy / rr
            t = f1 / rr
            gx[k] += f1 * nx
            gy[k] += f1 * ny
            rad_a, rad_b, rad_c = f2 * nx * nx, f2 * nx * ny, f2 * ny * ny
            gn[0][k] += rad_a
            gn[1][k] += rad_b
            gn[2][k] += rad_c
            ex[0][k] += rad_a + t * (1 - nx * nx)
            ex[1][k] += rad_b - t * nx * ny
            ex[2][k] += rad_c + t * (1 - ny * ny)

    grad = list(grad_J)
    hessian = _sx_chain(T, dt, cs, sn, px, py, gx, gy, grad)
    return f, grad, hessian(ex, True, diag_J), hessian(gn, False, diag_J)


def _sx_chain(T: int, dt: float, cs, sn, px, py, gx, gy, grad: list):
    """Chain rule through the unicycle for a term Σ_k q_k(p_k) of the objective.

    gx, gy: ∂q_k/∂p_k (index k = 1..T of lists of length T+2). Adds Σ_k (∂p_k/∂u)ᵀ ∇q_k to `grad`
    (2T, in place) and returns hessian(phi, second_order, diag): the 2T×2T matrix
    Σ_k (∂p_k/∂u)ᵀ Φ_k (∂p_k/∂u) [+ Σ_k ∇q_k · ∂²p_k/∂u² when second_order] + diag(diag), for
    phi = (A, B, C) the per-point 2×2 matrices Φ_k = [[A_k, B_k], [B_k, C_k]].
    See _sx_dynamic_derivatives for the formulas.
    """
    zeros = lambda: [ca.SX(0)] * (T + 2)  # noqa: E731
    n = 2 * T
    # suffix sums Σ_{k ≥ q}, q = 1..T (index T+1 holds 0)
    SGx, SGy, gp, gRp = zeros(), zeros(), zeros(), zeros()
    for k in range(T, 0, -1):
        SGx[k] = SGx[k + 1] + gx[k]
        SGy[k] = SGy[k + 1] + gy[k]
        gp[k] = gp[k + 1] + gx[k] * px[k] + gy[k] * py[k]
        gRp[k] = gRp[k + 1] - gx[k] * py[k] + gy[k] * px[k]

    for i in range(T):
        grad[2 * i] += dt * (cs[i] * SGx[i + 1] + sn[i] * SGy[i + 1])
        grad[2 * i + 1] += dt * (gRp[i + 1] - (-SGx[i + 1] * py[i + 1] + SGy[i + 1] * px[i + 1]))

    def hessian(phi, second_order: bool, diag):
        A, B, C = phi
        SA, SB, SC = zeros(), zeros(), zeros()
        s0, s1x, s1y, Qa, Qb, Qc = zeros(), zeros(), zeros(), zeros(), zeros(), zeros()
        s3x, s3y, S4 = zeros(), zeros(), [zeros(), zeros(), zeros(), zeros()]
        for k in range(T, 0, -1):
            a, b, c, x, y = A[k], B[k], C[k], px[k], py[k]
            SA[k], SB[k], SC[k] = SA[k + 1] + a, SB[k + 1] + b, SC[k + 1] + c
            qx, qy = c * x - b * y, -b * x + a * y            # Q p, Q = Rᵀ Φ R = [[c, −b], [−b, a]]
            s0[k] = s0[k + 1] + x * qx + y * qy
            s1x[k], s1y[k] = s1x[k + 1] + qx, s1y[k + 1] + qy
            Qa[k], Qb[k], Qc[k] = Qa[k + 1] + c, Qb[k + 1] - b, Qc[k + 1] + a
            s3x[k] = s3x[k + 1] - a * y + b * x                # Φ R p, R p = (−y, x)
            s3y[k] = s3y[k + 1] - b * y + c * x
            S4[0][k], S4[1][k] = S4[0][k + 1] + b, S4[1][k + 1] - a   # Φ R = [[b, −a], [c, −b]]
            S4[2][k], S4[3][k] = S4[2][k + 1] + c, S4[3][k + 1] - b
        H = [[None] * n for _ in range(n)]
        dt2 = dt * dt
        for i in range(T):
            for j in range(i, T):
                q = j + 1
                val = dt2 * (cs[i] * (SA[q] * cs[j] + SB[q] * sn[j]) + sn[i] * (SB[q] * cs[j] + SC[q] * sn[j]))
                H[2 * i][2 * j] = H[2 * j][2 * i] = val
        for l in range(T):
            for m in range(l, T):
                q = m + 1
                ax, ay, bx, by = px[l + 1], py[l + 1], px[m + 1], py[m + 1]
                val = dt2 * (s0[q] - (ax * s1x[q] + ay * s1y[q]) - (s1x[q] * bx + s1y[q] * by)
                             + ax * (Qa[q] * bx + Qb[q] * by) + ay * (Qb[q] * bx + Qc[q] * by))
                if second_order:
                    val -= dt2 * (gp[q] - (SGx[q] * px[q] + SGy[q] * py[q]))
                H[2 * l + 1][2 * m + 1] = H[2 * m + 1][2 * l + 1] = val
        for i in range(T):
            for l in range(T):
                q = max(i, l) + 1
                ax, ay = px[l + 1], py[l + 1]
                tx = s3x[q] - (S4[0][q] * ax + S4[1][q] * ay)
                ty = s3y[q] - (S4[2][q] * ax + S4[3][q] * ay)
                val = dt2 * (cs[i] * tx + sn[i] * ty)
                if second_order and l < i:
                    val += dt2 * (-sn[i] * SGx[i + 1] + cs[i] * SGy[i + 1])
                H[2 * i][2 * l + 1] = H[2 * l + 1][2 * i] = val
        for i in range(n):
            H[i][i] += diag[i]
        return H

    return hessian


def _build_dynamic_functions(T: int, M: int, dt: float, rad: float, eps: float, r_diag) -> dict:
    """The three compiled pieces of one Newton iteration (u = controls, p = parameters):
    fgh (u, p) → (J, ∇J, exact ∇²J), hgn (u, p) → Gauss–Newton matrix, cost (u, p) → J."""
    n = 2 * T
    u = ca.SX.sym("u", n)
    p = ca.SX.sym("p", 4 + 3 * M)
    f, grad, H, HG = _sx_dynamic_derivatives(u, p, T, M, dt, rad, eps, r_diag)
    tag = f"T{T}_M{M}"
    return {
        "fgh": ca.Function(f"dynshield_fgh_{tag}", [u, p], [f, ca.vertcat(*grad), ca.densify(ca.blockcat(H))]),
        "hgn": ca.Function(f"dynshield_hgn_{tag}", [u, p], [ca.densify(ca.blockcat(HG))]),
        "cost": ca.Function(f"dynshield_cost_{tag}", [u, p],
                            [_sx_dynamic_cost(u, p, T, M, dt, rad, eps, r_diag)]),
    }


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
    import ctypes  # noqa: PLC0415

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
    arr = lambda a: ", ".join(repr(float(x)) for x in a)  # noqa: E731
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



# ---------------------------------------------------------------- input checks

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


# ---------------------------------------------------------------- the dynamic shield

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
        self._fns = _build_dynamic_functions(self.T, self.M, r.dt_s, r.radius_m, s.dist_eps_m, s.r_diag)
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
        import ctypes  # noqa: PLC0415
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

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray) -> ShieldResult:
        """a_RL (2,) physical (v, ω); obstacles (M, 2) in base_link [m]; weights (2+M,) = (r_v, r_ω, ω_1..ω_M)."""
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
        hazard = plan_hazard(plan, o, self.cfg, self.cfg.shield.min_clearance_m)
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



# ---------------------------------------------------------------- the tuned shield

def _sx_tuned_nlp(T: int, M: int, dt: float, rad: float, clearance: float, r0, r_diag, elastic_rho: float | None):
    """Single-shooting NLP of Eq. mpc: x = u (2T) [+ slacks s (M)], p = (a_RL, obstacles); g ≥ 0."""
    u = ca.SX.sym("u", 2 * T)
    p = ca.SX.sym("p", 2 + 2 * M)
    j = r0[0] * (p[0] - u[0]) ** 2 + r0[1] * (p[1] - u[1]) ** 2
    for k in range(1, T):
        j += r_diag[0] * u[2 * k] ** 2 + r_diag[1] * u[2 * k + 1] ** 2
    _, _, _, _, px, py = _sx_positions(u, T, dt)
    need2 = (rad + clearance) ** 2
    s = ca.SX.sym("s", M) if elastic_rho is not None else None
    g = []
    for k in range(1, T + 1):
        for m in range(M):
            d2 = (px[k] - p[2 + 2 * m]) ** 2 + (py[k] - p[3 + 2 * m]) ** 2
            g.append(d2 - need2 + (s[m] if s is not None else 0))
    x = ca.vertcat(u, s) if s is not None else u
    if s is not None:
        j += elastic_rho * ca.sum1(s)
    return {"x": x, "p": p, "f": j, "g": ca.vertcat(*g)}


_IPOPT_QUIET = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}


def _sx_tuned_barrier_functions(T: int, M: int, dt: float, rad: float, clearance: float, r0, r_diag,
                                rho: float) -> dict:
    """The compiled pieces of TunedShield's barrier method on the elastic OCP (module docstring).

    x = (u (2T), σ (M)), σ_j = ρ·s_j the scaled slacks; p = (a_RL (2), obstacles (2M), μ).
    c_kj = ‖p_k − o_j‖² − (radius+δ)² + σ_j/ρ > 0 and σ_j > 0 (the barrier's domain), and

        φ_μ(x) = J(u) + Σ_j σ_j − μ Σ_j log σ_j − μ Σ_{k,j} log c_kj.

    fgh (x, p) → (φ_μ, ∇φ_μ, ∇²φ_μ) with the u-block by the structured chain rule (_sx_chain);
    hgn (x, p) → the positive semi-definite Gauss–Newton matrix (μ/c² ∇c∇cᵀ + μ/σ² + 2R);
    cost (x, p) → φ_μ (NaN or +inf outside the domain); aux (x, p) → (E, J, v_1..v_M) with
    v_j = max_k ((radius+δ)² − ‖p_k − o_j‖²) and E = J + ρ Σ_j max(v_j, 0) the elastic objective.
    """
    n = 2 * T
    x = ca.SX.sym("x", n + M)
    p = ca.SX.sym("p", 3 + 2 * M)
    u, sg, arl, mu = x[:n], x[n:], p[0:2], p[2 + 2 * M]
    need2 = (rad + clearance) ** 2
    J, grad_J, diag_J, (v, om, cs, sn, px, py) = _sx_tracking_cost(u, T, dt, arl, r0, r_diag)
    zeros = lambda: [ca.SX(0)] * (T + 2)  # noqa: E731
    gx, gy = zeros(), zeros()
    ex = [zeros(), zeros(), zeros()]
    gn = [zeros(), zeros(), zeros()]
    hx = [zeros() for _ in range(M)]  # ∂²φ/∂σ_j∂p_k
    hy = [zeros() for _ in range(M)]
    g_s = [1 - mu / sg[j] for j in range(M)]
    h_ss = [mu / sg[j] ** 2 for j in range(M)]
    phi = J + ca.sum1(sg)
    viol = [None] * M
    for j in range(M):
        phi -= mu * ca.log(sg[j])
    for k in range(1, T + 1):
        for j in range(M):
            dx, dy = px[k] - p[2 + 2 * j], py[k] - p[3 + 2 * j]
            d2 = dx * dx + dy * dy
            viol[j] = need2 - d2 if viol[j] is None else ca.fmax(viol[j], need2 - d2)
            c = d2 - need2 + sg[j] / rho
            phi -= mu * ca.log(c)
            lam = mu / c                 # multiplier estimate of c_kj ≥ 0
            l2 = lam / c
            gx[k] += -2 * lam * dx
            gy[k] += -2 * lam * dy
            a, b, cc = 4 * l2 * dx * dx, 4 * l2 * dx * dy, 4 * l2 * dy * dy
            gn[0][k] += a
            gn[1][k] += b
            gn[2][k] += cc
            ex[0][k] += a - 2 * lam
            ex[1][k] += b
            ex[2][k] += cc - 2 * lam
            hx[j][k] += 2 * l2 * dx / rho
            hy[j][k] += 2 * l2 * dy / rho
            g_s[j] -= lam / rho
            h_ss[j] += l2 / (rho * rho)
    grad = list(grad_J)
    hessian = _sx_chain(T, dt, cs, sn, px, py, gx, gy, grad)
    cross = []
    for j in range(M):
        col = [ca.SX(0)] * n
        _sx_chain(T, dt, cs, sn, px, py, hx[j], hy[j], col)
        cross.append(ca.vertcat(*col))
    cross = ca.horzcat(*cross)                    # n × M
    Hss = ca.diag(ca.vertcat(*h_ss))

    def full(Huu):
        return ca.densify(ca.blockcat([[ca.blockcat(Huu), cross], [cross.T, Hss]]))

    E = J + rho * sum(ca.fmax(vj, 0) for vj in viol)
    tag = f"T{T}_M{M}"
    return {
        "fgh": ca.Function(f"tshield_fgh_{tag}", [x, p], [phi, ca.vertcat(*grad, *g_s), full(hessian(ex, True, diag_J))]),
        "hgn": ca.Function(f"tshield_hgn_{tag}", [x, p], [full(hessian(gn, False, diag_J))]),
        "cost": ca.Function(f"tshield_cost_{tag}", [x, p], [phi]),
        "aux": ca.Function(f"tshield_aux_{tag}", [x, p], [ca.vertcat(E, J, *viol)]),
    }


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
    arr = lambda a: ", ".join(repr(float(x)) for x in a)  # noqa: E731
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
        """Minimum-violation plans refused by `plan_hazard` (they would accept contact) since construction."""

    # -- compiled barrier method
    def _bind_compiled(self) -> None:
        import ctypes  # noqa: PLC0415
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

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray | None = None) -> ShieldResult:
        """a_RL (2,) physical (v, ω); obstacles (M, 2) in base_link [m]; `weights` is ignored."""
        t0 = time.perf_counter()
        a, o = _check_inputs(a_rl, obstacles, self.M)
        if self._c_solve is None:
            return self._solve_ipopt(a, o, t0, {})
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
        hazard = plan_hazard(plan, o, self.cfg) if viol > 1e-6 else ""  # a feasible plan keeps radius + δ
        if hazard:  # the minimum-violation plan would accept contact: stop instead
            self.refused += 1
            self._warm = None
            plan = np.tile(self.bounds.stop(), (self.T, 1))
            return ShieldResult(plan[0].copy(), rollout(plan, self.cfg.robot.dt_s), plan, cost, "fallback",
                                f"{hazard}; stopping", iters, time.perf_counter() - t0, info)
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
        cost = _tuned_elastic_cost(plan, a, o, self.cfg, self.RHO)  # IPOPT's slacks may be −1e-8 (bound relaxation)
        return self._result(plan, traj, cost, tuned_violation(traj, o, self.cfg), o, it, t0, info)


# ---------------------------------------------------------------- the IPOPT reference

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
        nlp = {"x": u, "p": p, "f": _sx_dynamic_cost(u, p, self.T, self.M, r.dt_s, r.radius_m, s.dist_eps_m, s.r_diag)}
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
