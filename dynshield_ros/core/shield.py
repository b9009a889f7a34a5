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
against the IPOPT reference in test_shield.py), status "optimal".

How DynamicShield is solved (chosen by measurement; the numbers are below).
The OCP is non-convex with several local minima (pass an obstacle left or right, stop or go, the
1/dist term is non-convex tangentially), so the shield runs a *multi-start projected Newton method*
(Bertsekas 1982) from `shield.n_starts` deterministic initial guesses — the shifted previous plan
(warm start), a_RL held, stop, and constant arcs (v, ω) at the bounds — and returns the best local
minimum. One iteration, for one start, is a single compiled CasADi function:
- exact gradient and Hessian, written with the structure of the unicycle (suffix sums over the
  horizon, O(T²) instead of the O(T³) of AD on the single-shooting graph; checked against CasADi
  AD in the tests),
- ε-active set of the box constraints (Bertsekas), reduced Newton matrix; if its Cholesky pivots show
  it is not positive definite, the Gauss–Newton matrix (radial curvature of 1/dist only, always
  positive definite) is used instead,
- projected Armijo line search with 4 trial steps, the step scale carried to the next iteration.
The function is generated as C, compiled once with gcc and cached on disk
(`$DYNSHIELD_CACHE` or ~/.cache/dynshield_ros, keyed by a hash of the source), and called through
CasADi's buffer interface (≈1 µs per call instead of ≈80 µs for a call with numpy arguments). Without a
C compiler the same function runs in CasADi's SX virtual machine (slower, same results).

Measured on the 2-core development machine (shared, loaded), T = 10, M = 4, random problems of
issue 3 (median / p99 per solve):
- IPOPT (CasADi nlpsol, SX, one start, tol 1e-10):                 4.7 / 14.6 ms
- IPOPT with CasADi jit:                                            3.6 / 11.4 ms
- sqpmethod + qrqp, 7 starts (nlpsol call path):                    7.7 / 34.7 ms, 7 % not at the reference
- Fatrop (multiple shooting, structure detection, jit), one start:  0.81 / 2.5 ms, misses minima
- this solver, 12 starts, closed loop warm started (`dynshield bench shield --n 300`, load ≈ 3 on
  2 cores): 1.98 / 6.9 ms at T = 10 (IPOPT one start 6.5 ms → 3.3×; multi-start reference 138 ms
  → 70×), 7.2 / 14.3 ms at T = 20. One Newton iteration costs ≈ 20 µs (20.6 k SX instructions);
  a solve takes ≈ 5–6 iterations per start. Agreement with the multi-start reference on 300 random
  problems: 99.0 % within 1e-4·(1+|J_ref|), worst gap 1.7 % (a basin only IPOPT's path found).
  Targets not yet met: median ≤ 1 ms, p99 ≤ 3 ms, ≥ 99.5 %, never > 1 % worse.
"""
from __future__ import annotations

import hashlib
import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .config import Config

__all__ = ["ShieldResult", "DynamicShield", "TunedShield", "IpoptReference", "rollout",
           "obstacle_distance", "dynamic_cost", "tuned_violation"]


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
    x = np.zeros((a.shape[0] + 1, 3))
    for k in range(a.shape[0]):
        th = x[k, 2]
        x[k + 1] = x[k] + dt * np.array([a[k, 0] * math.cos(th), a[k, 0] * math.sin(th), a[k, 1]])
    return x


def obstacle_distance(points_xy: np.ndarray, obstacles: np.ndarray, radius: float, eps: float) -> np.ndarray:
    """dist_j(x_k) = max(‖p_k − o_j‖ − radius, eps) for points (K, 2) and obstacles (M, 2) → (K, M)."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 1, 2)
    o = np.asarray(obstacles, dtype=np.float64).reshape(1, -1, 2)
    return np.maximum(np.linalg.norm(p - o, axis=-1) - radius, eps)


def dynamic_cost(plan_actions: np.ndarray, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray,
                 cfg: Config) -> float:
    """The DynamicShield objective J (module docstring) evaluated in numpy, for checks."""
    s, r = cfg.shield, cfg.robot
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    w = np.asarray(weights, dtype=np.float64)
    traj = rollout(a, r.dt_s)
    j = float(w[0] * (a_rl[0] - a[0, 0]) ** 2 + w[1] * (a_rl[1] - a[0, 1]) ** 2)
    j += float(np.sum(np.asarray(s.r_diag) * a[1:] ** 2))
    d = obstacle_distance(traj[1:, :2], obstacles, r.radius_m, s.dist_eps_m)
    return j + float(np.sum(w[2:] / d))


def tuned_violation(trajectory: np.ndarray, obstacles: np.ndarray, cfg: Config) -> float:
    """Largest violation [m] of ‖p_k − o_j‖ ≥ radius + δ over k = 1..T (0 when satisfied)."""
    p = np.asarray(trajectory, dtype=np.float64)[1:, None, :2]
    o = np.asarray(obstacles, dtype=np.float64)[None, :, :]
    need = cfg.robot.radius_m + cfg.shield.tuned_clearance_m
    return float(max(0.0, np.max(need - np.linalg.norm(p - o, axis=-1))))


# ---------------------------------------------------------------- symbolic OCP pieces (CasADi SX)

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
            d2 = (x - p[4 + 2 * m]) ** 2 + (y - p[5 + 2 * m]) ** 2
            # sqrt(max(d², (r+ε)²)) − r = max(‖·‖ − r, ε), and its derivative is finite everywhere
            j += w[m] / (ca.sqrt(ca.fmax(d2, (rad + eps) ** 2)) - rad)
    return j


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
    c2 = (rad + eps) ** 2
    v, om, cs, sn, px, py = _sx_positions(u, T, dt)
    f = r0[0] * (arl[0] - v[0]) ** 2 + r0[1] * (arl[1] - om[0]) ** 2
    for i in range(1, T):
        f += r_diag[0] * v[i] ** 2 + r_diag[1] * om[i] ** 2
    zeros = lambda: [ca.SX(0)] * (T + 2)  # noqa: E731
    gx, gy = zeros(), zeros()
    ex = [zeros(), zeros(), zeros()]   # exact Φ_k = [[a, b], [b, c]]
    gn = [zeros(), zeros(), zeros()]   # Gauss–Newton Φ_k
    for k in range(1, T + 1):
        for m in range(M):
            dx, dy = px[k] - p[4 + 2 * m], py[k] - p[5 + 2 * m]
            d2 = dx * dx + dy * dy
            rr = ca.sqrt(ca.fmax(d2, c2))
            e = rr - rad
            f += w[m] / e
            outside = d2 > c2  # inside the ε floor the term is constant
            f1 = -w[m] / (e * e) * outside
            f2 = 2 * w[m] / (e * e * e) * outside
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

    # suffix sums Σ_{k ≥ q}, q = 1..T (index T+1 holds 0)
    SGx, SGy, gp, gRp = zeros(), zeros(), zeros(), zeros()
    for k in range(T, 0, -1):
        SGx[k] = SGx[k + 1] + gx[k]
        SGy[k] = SGy[k + 1] + gy[k]
        gp[k] = gp[k + 1] + gx[k] * px[k] + gy[k] * py[k]
        gRp[k] = gRp[k + 1] - gx[k] * py[k] + gy[k] * px[k]

    n = 2 * T
    grad = [ca.SX(0)] * n
    grad[0] = -2 * r0[0] * (arl[0] - v[0])
    grad[1] = -2 * r0[1] * (arl[1] - om[0])
    for i in range(1, T):
        grad[2 * i] = 2 * r_diag[0] * v[i]
        grad[2 * i + 1] = 2 * r_diag[1] * om[i]
    for i in range(T):
        grad[2 * i] += dt * (cs[i] * SGx[i + 1] + sn[i] * SGy[i + 1])
        grad[2 * i + 1] += dt * (gRp[i + 1] - (-SGx[i + 1] * py[i + 1] + SGy[i + 1] * px[i + 1]))

    def hessian(phi, second_order: bool):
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
        H[0][0] += 2 * r0[0]
        H[1][1] += 2 * r0[1]
        for i in range(1, T):
            H[2 * i][2 * i] += 2 * r_diag[0]
            H[2 * i + 1][2 * i + 1] += 2 * r_diag[1]
        return H

    return f, grad, hessian(ex, True), hessian(gn, False)


def _sx_cholesky_solve(A, b, n: int):
    """Solve A x = b by Cholesky; also return 1 if every pivot was clearly positive, else 0.

    Non-positive pivots are floored, so x is always defined (used only when the flag is 1, or for
    a matrix that is positive definite by construction).
    """
    L = [[None] * n for _ in range(n)]
    pd = ca.SX(1)
    for j in range(n):
        s = A[j][j]
        for k in range(j):
            s -= L[j][k] * L[j][k]
        floor = 1e-9 * (1 + ca.fabs(A[j][j]))
        pd = pd * (s > floor)
        L[j][j] = ca.sqrt(ca.fmax(s, floor))
        for i in range(j + 1, n):
            t = A[i][j]
            for k in range(j):
                t -= L[i][k] * L[j][k]
            L[i][j] = t / L[j][j]
    z = [None] * n
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= L[i][k] * z[k]
        z[i] = t / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        t = z[i]
        for k in range(i + 1, n):
            t -= L[k][i] * x[k]
        x[i] = t / L[i][i]
    return ca.vertcat(*x), pd


def _build_newton_step(T: int, M: int, dt: float, rad: float, eps: float, r_diag, lb: np.ndarray,
                       ub: np.ndarray, n_trials: int = 4, eps_active: float = 0.05,
                       armijo: float = 1e-4) -> ca.Function:
    """One projected Newton iteration (u, p, step scale) → (u⁺, scale⁺, J(u), ‖u − P(u − ∇J)‖∞)."""
    n = 2 * T
    u = ca.SX.sym("u", n)
    p = ca.SX.sym("p", 4 + 3 * M)
    scale = ca.SX.sym("scale")
    f, grad, H, HG = _sx_dynamic_derivatives(u, p, T, M, dt, rad, eps, r_diag)
    g = ca.vertcat(*grad)
    lbs, ubs = ca.DM(lb), ca.DM(ub)
    pg = ca.mmax(ca.fabs(u - ca.fmin(ca.fmax(u - g, lbs), ubs)))
    e = ca.fmin(ca.DM(eps_active * (ub - lb)), pg)
    act = ca.logic_or(ca.logic_and(u <= lbs + e, g > 0), ca.logic_and(u >= ubs - e, g < 0))
    free = 1 - act

    def reduced(Hm):
        out = [[None] * n for _ in range(n)]
        for i in range(n):
            for j in range(n):
                if i == j:
                    out[i][i] = free[i] * Hm[i][i] + act[i] * ca.fmax(ca.fabs(Hm[i][i]), 1e-6)
                else:
                    out[i][j] = free[i] * free[j] * Hm[i][j]
        return out

    neg_g = [-g[i] for i in range(n)]
    d_exact, pd = _sx_cholesky_solve(reduced(H), neg_g, n)
    d_gn, _ = _sx_cholesky_solve(reduced(HG), neg_g, n)
    d = ca.if_else(pd, d_exact, d_gn)
    slope = ca.dot(free * g, d)  # < 0: descent on the free variables
    cost = ca.Function("J", [u, p], [_sx_dynamic_cost(u, p, T, M, dt, rad, eps, r_diag)])
    u_next, s_next = u, scale * 0.5 ** n_trials
    for m in reversed(range(n_trials)):
        alpha = scale * 0.5 ** m
        um = ca.fmin(ca.fmax(u + alpha * d, lbs), ubs)
        ok = (f - cost(um, p)) >= armijo * (-alpha * slope + ca.dot(act * g, u - um))
        u_next = ca.if_else(ok, um, u_next)
        s_next = ca.if_else(ok, ca.fmin(1.0, 2.0 * alpha), s_next)
    return ca.Function(f"dynshield_newton_T{T}_M{M}", [u, p, scale], [u_next, s_next, f, pg],
                       ["u", "p", "scale"], ["u_next", "scale_next", "f", "pg"])


# ---------------------------------------------------------------- compiled-function cache

def cache_dir() -> str:
    """Where compiled shield functions are kept: $DYNSHIELD_CACHE or ~/.cache/dynshield_ros."""
    return os.environ.get("DYNSHIELD_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "dynshield_ros")


def compile_function(fn: ca.Function, flags: tuple = ("-O1",)) -> tuple[ca.Function, str]:
    """C code for `fn`, compiled with gcc once per source hash; → (function, backend name).

    Parallel processes may compile the same file: each writes its own temporary and renames it
    into place atomically. Without a working compiler the SX function itself is returned.
    """
    cg = ca.CodeGenerator(fn.name() + ".c", {"with_header": False})
    cg.add(fn)
    src = cg.dump()
    key = hashlib.sha256((src + " ".join(flags) + ca.__version__).encode()).hexdigest()[:16]
    d = cache_dir()
    so = os.path.join(d, f"{fn.name()}_{key}.so")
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
        return ca.external(fn.name(), so), "compiled-c"
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return fn, "sx-vm"


# ---------------------------------------------------------------- input checks

def _check_inputs(a_rl, obstacles, m: int):
    a = np.asarray(a_rl, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ValueError(f"a_rl={a_rl!r}: expected 2 finite numbers (v [m/s], ω [rad/s])")
    o = np.asarray(obstacles, dtype=np.float64)
    if o.shape != (m, 2) or not np.all(np.isfinite(o)):
        raise ValueError(f"obstacles has shape {o.shape}: expected ({m}, 2) finite x, y [m] in base_link")
    return a, o


def _check_weights(weights, m: int) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (2 + m,) or not np.all(np.isfinite(w)) or np.any(w < 0):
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


class _StartGuesses:
    """(k, 2T) initial guesses, most useful first: warm start, a_RL held, stop, arcs at the bounds.

    Beyond the listed arcs: reproducible pseudo-random controls in the box.
    """

    def __init__(self, b: _Bounds, T: int, k: int, with_warm: bool = True):
        self.T, self.k = T, k
        v_lo, v_hi, w_hi = b.lo[0], b.hi[0], b.hi[1]
        vals_v = {"lo": v_lo, "hi": v_hi, "mid": 0.5 * (v_lo + v_hi)}
        vals_w = {"hi": w_hi, "-hi": -w_hi, "hi/2": 0.5 * w_hi, "-hi/2": -0.5 * w_hi}
        self.base = np.zeros((k, T, 2))
        self.use_av = np.zeros(k, dtype=bool)
        self.use_aw = np.zeros(k, dtype=bool)
        first = 1 if with_warm else 0  # row 0 is replaced by the warm start when there is one
        for i in range(k):
            j = i - first if i >= first else 0
            if j < len(_ARCS):
                cv, cw = _ARCS[j]
                self.use_av[i], self.use_aw[i] = cv == "a", cw == "a"
                self.base[i, :, 0] = 0.0 if cv == "a" else vals_v[cv]
                self.base[i, :, 1] = 0.0 if cw == "a" else (vals_w[cw] if isinstance(cw, str) else cw)
            else:
                self.base[i] = np.random.default_rng(i).uniform(b.lb, b.ub).reshape(T, 2)
        self.base = b.clip(self.base)
        self.bounds = b
        self.out = np.zeros((k, 2 * T))

    def __call__(self, a_rl: np.ndarray, warm: np.ndarray | None) -> np.ndarray:
        a = self.bounds.clip(a_rl)
        g = self.base.copy()
        g[self.use_av, :, 0] = a[0]
        g[self.use_aw, :, 1] = a[1]
        self.out[:] = g.reshape(self.k, -1)
        if warm is not None:
            self.out[0] = warm
        return self.out


# ---------------------------------------------------------------- the dynamic shield

class DynamicShield:
    """The paper's dynamic MPC shield (Eq. mpc_mod); R0 and ω_j come from the supervisor per call.

    >>> sh = DynamicShield(default_config())
    >>> res = sh.solve(np.array([0.4, 0.0]), obstacles, np.array([1, 1, .2, .2, .2, .2]))
    >>> res.action  # (v, ω) to apply
    """

    def __init__(self, cfg: Config, horizon: int | None = None, n_starts: int | None = None,
                 max_iter: int = 60, tol: float = 1e-6, duplicate_tol: float = 1e-2):
        s, r = cfg.shield, cfg.robot
        self.cfg = cfg
        self.T = int(horizon or s.horizon)
        self.M = cfg.lidar.n_sectors
        self.K = int(n_starts or s.n_starts)
        self.max_iter = max_iter
        self.tol = tol
        self.duplicate_tol = duplicate_tol
        self.bounds = _Bounds(cfg, self.T)
        step = _build_newton_step(self.T, self.M, r.dt_s, r.radius_m, s.dist_eps_m, s.r_diag,
                                  self.bounds.lb, self.bounds.ub)
        self._fn, self.backend = compile_function(step)
        n = 2 * self.T
        self._U = np.zeros((self.K, n))
        self._Unew = np.zeros((self.K, n))
        self._S = np.ones((self.K, 1))
        self._Snew = np.ones((self.K, 1))
        self._F = np.zeros((self.K, 1))
        self._PG = np.zeros((self.K, 1))
        self._P = np.zeros(4 + 3 * self.M)
        self._calls = []
        for i in range(self.K):  # one buffer per start, bound to its rows: ≈1 µs per call
            buf, ev = self._fn.buffer()
            buf.set_arg(0, memoryview(self._U[i]))
            buf.set_arg(1, memoryview(self._P))
            buf.set_arg(2, memoryview(self._S[i]))
            buf.set_res(0, memoryview(self._Unew[i]))
            buf.set_res(1, memoryview(self._Snew[i]))
            buf.set_res(2, memoryview(self._F[i]))
            buf.set_res(3, memoryview(self._PG[i]))
            self._calls.append((buf, ev))
        self._warm: np.ndarray | None = None
        self._guesses = _StartGuesses(self.bounds, self.T, self.K)

    def reset(self) -> None:
        """Forget the warm start (new episode)."""
        self._warm = None

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray) -> ShieldResult:
        """a_RL (2,) physical (v, ω); obstacles (M, 2) in base_link [m]; weights (2+M,) = (r_v, r_ω, ω_1..ω_M)."""
        t0 = time.perf_counter()
        a, o = _check_inputs(a_rl, obstacles, self.M)
        w = _check_weights(weights, self.M)
        self._P[:] = np.concatenate([a, w[:2], o.reshape(-1), w[2:]])
        self._U[:] = self._guesses(a, self._warm)
        self._S[:] = 1.0
        done = np.zeros(self.K, dtype=bool)
        converged = np.zeros(self.K, dtype=bool)
        iters = np.zeros(self.K, dtype=int)
        active = list(range(self.K))
        U, Unew, S, Snew, PG, calls, tol = self._U, self._Unew, self._S, self._Snew, self._PG, self._calls, self.tol
        minima: list[int] = []  # starts that converged to distinct local minima
        dup = self.duplicate_tol
        for _ in range(self.max_iter):
            still = []
            for i in active:
                if minima and np.min(np.max(np.abs(U[minima] - U[i]), axis=1)) < dup:
                    done[i] = True  # in the basin of a minimum already found: the same answer
                    continue
                calls[i][1]()
                pg = PG[i, 0]
                if pg <= tol or not math.isfinite(pg):
                    done[i] = True
                    converged[i] = math.isfinite(pg)
                    if converged[i]:
                        minima.append(i)
                elif Snew[i, 0] < 1e-12:  # no further decrease measurable: stationary to rounding
                    done[i] = True
                    converged[i] = pg <= 1e3 * tol
                    if converged[i]:
                        minima.append(i)
                else:
                    U[i] = Unew[i]
                    S[i] = Snew[i]
                    iters[i] += 1
                    still.append(i)
            active = still
            if not active:
                break
        f = np.where(converged & np.isfinite(self._F[:, 0]), self._F[:, 0], np.inf)
        if not np.isfinite(f).any():
            return self._fallback(a, o, w, t0, iters, "not converged: no start reached a stationary point")
        best = int(np.argmin(f))
        plan = self.bounds.clip(self._U[best].reshape(self.T, 2).copy())
        self._warm = np.concatenate([plan[1:], plan[-1:]]).reshape(-1)
        traj = rollout(plan, self.cfg.robot.dt_s)
        return ShieldResult(action=plan[0].copy(), trajectory=traj, plan_actions=plan, cost=float(f[best]),
                            status="optimal", reason="", iterations=int(iters[best]),
                            solve_time_s=time.perf_counter() - t0,
                            info={"total_iterations": int(iters.sum()), "starts": self.K,
                                  "starts_converged": int(converged.sum()), "best_start": best,
                                  "backend": self.backend})

    def _fallback(self, a, o, w, t0, iters, reason: str) -> ShieldResult:
        self._warm = None
        plan = np.tile(self.bounds.stop(), (self.T, 1))
        return ShieldResult(action=plan[0].copy(), trajectory=rollout(plan, self.cfg.robot.dt_s),
                            plan_actions=plan, cost=dynamic_cost(plan, a, o, w, self.cfg), status="fallback",
                            reason=reason, iterations=int(iters.max(initial=0)),
                            solve_time_s=time.perf_counter() - t0,
                            info={"total_iterations": int(iters.sum()), "starts": self.K, "backend": self.backend})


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


class TunedShield:
    """The classic MPC shield (Eq. mpc): hard clearance constraints, fixed R0 = shield.tuned_r0.

    Solved with IPOPT (CasADi nlpsol, SX expanded) on the elastic formulation of the module
    docstring, from a few starts (warm start, a_RL held, turning left/right at a_RL's speed).
    """

    RHO = 1e4
    """L1 penalty on the per-obstacle slacks (elastic / minimum-violation fallback)."""

    def __init__(self, cfg: Config, horizon: int | None = None, n_starts: int = 3, tol: float = 1e-8):
        s, r = cfg.shield, cfg.robot
        self.cfg = cfg
        self.T = int(horizon or s.horizon)
        self.M = cfg.lidar.n_sectors
        self.K = n_starts
        self.bounds = _Bounds(cfg, self.T)
        self.r0 = tuple(s.tuned_r0)
        nlp = _sx_tuned_nlp(self.T, self.M, r.dt_s, r.radius_m, s.tuned_clearance_m, self.r0, s.r_diag, self.RHO)
        self._solver = ca.nlpsol("tuned_shield", "ipopt", nlp,
                                 {**_IPOPT_QUIET, "ipopt.tol": tol, "ipopt.max_iter": 300})
        self._lbx = np.concatenate([self.bounds.lb, np.zeros(self.M)])
        self._ubx = np.concatenate([self.bounds.ub, np.full(self.M, np.inf)])
        self._guesses = _StartGuesses(self.bounds, self.T, self.K)
        self._warm: np.ndarray | None = None
        self.backend = "ipopt"

    def reset(self) -> None:
        """Forget the warm start (new episode)."""
        self._warm = None

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray | None = None) -> ShieldResult:
        """a_RL (2,) physical (v, ω); obstacles (M, 2) in base_link [m]; `weights` is ignored."""
        t0 = time.perf_counter()
        a, o = _check_inputs(a_rl, obstacles, self.M)
        p = np.concatenate([a, o.reshape(-1)])
        need = self.cfg.robot.radius_m + self.cfg.shield.tuned_clearance_m
        best = None
        total_iter = 0
        for u0 in self._guesses(a, self._warm):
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
        if best is None:
            self._warm = None
            plan = np.tile(self.bounds.stop(), (self.T, 1))
            return ShieldResult(plan[0].copy(), rollout(plan, self.cfg.robot.dt_s), plan, float("nan"), "fallback",
                                "solver failure: no finite IPOPT solution; stopping", 0,
                                time.perf_counter() - t0, {"total_iterations": total_iter, "backend": self.backend})
        f, x, it = best
        plan = self.bounds.clip(x[:2 * self.T].reshape(self.T, 2))
        traj = rollout(plan, self.cfg.robot.dt_s)
        viol = tuned_violation(traj, o, self.cfg)
        self._warm = np.concatenate([plan[1:], plan[-1:]]).reshape(-1)
        status, reason = "optimal", ""
        if viol > 1e-6:
            d0 = np.linalg.norm(o, axis=1)
            j = int(np.argmin(d0 - need))
            status = "fallback"
            reason = (f"infeasible: clearance {need:.3f} m cannot be kept (obstacle {j} at {d0[j]:.3f} m); "
                      f"minimum-violation plan, worst violation {viol:.3f} m")
        return ShieldResult(plan[0].copy(), traj, plan, f, status, reason, it, time.perf_counter() - t0,
                            {"total_iterations": total_iter, "violation_m": viol, "backend": self.backend})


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
        self._guesses = _StartGuesses(self.bounds, self.T, len(_ARCS), with_warm=False)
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
