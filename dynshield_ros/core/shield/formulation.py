"""The shields' optimal control problems, written once (paper §3.2: Eq. mpc_mod and Eq. mpc).

Both optimise the controls a_0..a_{T-1} of the unicycle model (paper §3.2, explicit Euler)

    x_{k+1} = x_k + dt · (v_k cos θ_k, v_k sin θ_k, ω_k),   x_0 = (0, 0, 0) in base_link,

subject to the action bounds v ∈ [v_min, v_max], ω ∈ [−ω_max, ω_max] (there are no state bounds:
X is the whole plane). States are eliminated (single shooting), so the decision vector is
u = (v_0, ω_0, …, v_{T−1}, ω_{T−1}) ∈ R^{2T}.

Gap and barrier. For robot position p_k = (x_k, y_k) and obstacle point o_j (base_link), the gap
between the footprint circle and the point is g_kj = ‖p_k − o_j‖ − radius (≤ 0: contact). The
dynamic shield's obstacle term is ω_j · b(g_kj) with the barrier (ε = shield.dist_eps_m)

    b(g) = 1/g                                   g ≥ ε   (the paper's ω/dist)
    b(g) = 1/ε − (g − ε)/ε² + (g − ε)²/ε³       g < ε   (its second-order Taylor continuation at ε)

C² at ε, strictly decreasing and convex in g: it keeps growing through contact and beyond (b(0) =
3/ε, b(−radius) ≈ radius²/ε³), so no plan through an obstacle point is as cheap as one beside it
(the first generation floored g at ε: a plateau of constant cost through every obstacle).
‖·‖ is computed as sqrt(d² + 1e-12) so that derivatives stay finite where p_k meets o_j.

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

Everything else is derived from these definitions: the numpy evaluations used in checks
(`dynamic_cost`, `tuned_elastic_cost`) evaluate the same CasADi expressions; the compiled solvers'
J/∇J/∇²J and Gauss–Newton matrices come from CasADi AD of the per-point obstacle terms (value,
gradient and Hessian with respect to the predicted position, and for the Gauss–Newton matrix the
outer function's second derivative times ∇h∇hᵀ of its inner function) chained through the
unicycle by `_sx_chain` (exact for any per-point term; checked against AD of the whole cost in the
tests); the IPOPT reference differentiates `_sx_dynamic_cost` / `_sx_tuned_nlp` itself. Changing
the obstacle term is one edit of `barrier` (or of `_dynamic_point_pieces`).

After the optimisation both shields end with the same check, `plan_hazard`: a plan that predicts
contact (or, with shield.min_clearance_m > 0, a gap below it) while standing still keeps every gap
positive, or a first action that shrinks the gap of an obstacle already touching, is replaced by
the stop (v = 0, ω = 0), with the reason.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..config import Config

# ---------------------------------------------------------------- the model

def rollout(plan_actions: np.ndarray, dt: float) -> np.ndarray:
    """(T, 2) controls → (T+1, 3) states of the Euler unicycle from (0, 0, 0)."""
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    rows = [(0.0, 0.0, 0.0)]
    x = y = th = 0.0
    for v, om in a.tolist():  # plain floats: ≈ 10× faster than numpy for T ≈ 10
        x, y, th = x + dt * (v * math.cos(th)), y + dt * (v * math.sin(th)), th + dt * om
        rows.append((x, y, th))
    return np.array(rows)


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


def _sx_chain(T: int, dt: float, cs, sn, px, py, gx, gy, grad: list):
    """Chain rule through the unicycle for a term Σ_k q_k(p_k) of the objective.

    gx, gy: ∂q_k/∂p_k (index k = 1..T of lists of length T+2). Adds Σ_k (∂p_k/∂u)ᵀ ∇q_k to `grad`
    (2T, in place) and returns hessian(phi, second_order, diag): the 2T×2T matrix
    Σ_k (∂p_k/∂u)ᵀ Φ_k (∂p_k/∂u) [+ Σ_k ∇q_k · ∂²p_k/∂u² when second_order] + diag(diag), for
    phi = (A, B, C) the per-point 2×2 matrices Φ_k = [[A_k, B_k], [B_k, C_k]].
    See _sx_dynamic_derivatives for the formulas.
    """
    zeros = lambda: [ca.SX(0)] * (T + 2)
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


# ---------------------------------------------------------------- costs and obstacle terms

def barrier_radius(cfg: Config) -> float:
    """The radius the dynamic shield's barrier measures gaps from: footprint + shield.barrier_margin_m."""
    return cfg.robot.radius_m + cfg.shield.barrier_margin_m


def obstacle_gaps(points_xy: np.ndarray, obstacles: np.ndarray, radius: float) -> np.ndarray:
    """gap_j(x_k) = ‖p_k − o_j‖ − radius [m] for points (K, 2) and obstacles (M, 2) → (K, M); ≤ 0 is contact."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 1, 2)
    o = np.asarray(obstacles, dtype=np.float64).reshape(1, -1, 2)
    return np.linalg.norm(p - o, axis=-1) - radius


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


def _composite_point_derivatives(z: ca.SX, pieces: list, extra=None) -> ca.Function:
    """q(z) = Σ_i ψ_i(h_i(z)) [+ extra(z)] → Function z ↦ (q, ∇q, ∇²q, Gauss–Newton matrix), by AD.

    pieces: (ψ, h) with ψ a callable of one SX scalar (the outer function) and h an SX expression of
    z (the inner one). The Gauss–Newton matrix Σ_i ψ_i''(h_i) ∇h_i ∇h_iᵀ [+ ∇²extra] keeps each
    piece's curvature along its own h only: positive semi-definite where every ψ_i is convex.
    Symbolic parameters may appear in ψ and h; they are the Function's further inputs.
    """
    q = ca.SX(0) if extra is None else extra
    gn = ca.SX.zeros(z.numel(), z.numel()) if extra is None else ca.hessian(extra, z)[0]
    hs = ca.SX.sym("h")
    for psi, h in pieces:
        outer = psi(hs)
        d2 = ca.substitute(ca.hessian(outer, hs)[0], hs, h)
        q += ca.substitute(outer, hs, h)
        gh = ca.gradient(h, z)
        gn += d2 * ca.mtimes(gh, gh.T)
    return q, ca.gradient(q, z), ca.hessian(q, z)[0], gn


def _dynamic_point_pieces(P: ca.SX, obst: ca.SX, w: ca.SX, M: int, rad: float, eps: float) -> list:
    """The dynamic shield's obstacle term at one predicted position P as (outer, inner) pieces:
    Σ_j ω_j b(g_j(P)) with inner g_j = gap to o_j, outer ω_j·b."""
    pieces = []
    for m in range(M):
        gap, _ = _sx_gap(P[0] - obst[2 * m], P[1] - obst[2 * m + 1], rad)
        pieces.append((lambda h, wm=w[m]: wm * barrier(h, eps), gap))
    return pieces


def _sx_dynamic_cost(u: ca.SX, p: ca.SX, T: int, M: int, dt: float, rad: float, eps: float, r_diag) -> ca.SX:
    """J(u, p) written plainly (the reference's formulation, differentiated by CasADi AD).

    p = (a_RL (2), R0 diag (2), obstacles x_1, y_1, …, x_M, y_M (2M), ω_1..ω_M (M)).
    """
    arl, r0, obst, w = p[0:2], p[2:4], p[4:4 + 2 * M], p[4 + 2 * M:4 + 3 * M]
    j, _, _, (_, _, _, _, px, py) = _sx_tracking_cost(u, T, dt, arl, r0, r_diag)
    for k in range(1, T + 1):
        for psi, h in _dynamic_point_pieces(ca.vertcat(px[k], py[k]), obst, w, M, rad, eps):
            j += psi(h)
    return j


def _sx_dynamic_derivatives(u: ca.SX, p: ca.SX, T: int, M: int, dt: float, rad: float, eps: float, r_diag):
    """J, ∇J, ∇²J and a positive semi-definite Gauss–Newton matrix, exploiting the unicycle.

    The obstacle term at each predicted position p_k, its gradient g_k and Hessian Φ_k with respect
    to p_k, and its Gauss–Newton Φ_k (the barrier's curvature along each gap only, PSD as b is
    convex) come from CasADi AD of `_dynamic_point_pieces`; `_sx_chain` takes them through the
    unicycle (the Gauss–Newton matrix drops the curvature of the dynamics).
    """
    arl, r0, obst, w = p[0:2], p[2:4], p[4:4 + 2 * M], p[4 + 2 * M:4 + 3 * M]
    P = ca.SX.sym("P", 2)
    o_s, w_s = ca.SX.sym("o", 2 * M), ca.SX.sym("w", M)
    q, g, H, G = _composite_point_derivatives(P, _dynamic_point_pieces(P, o_s, w_s, M, rad, eps))
    point = ca.Function("dynamic_point", [P, o_s, w_s], [q, g, H, G])
    f, grad_J, diag_J, (_, _, cs, sn, px, py) = _sx_tracking_cost(u, T, dt, arl, r0, r_diag)
    zeros = lambda: [ca.SX(0)] * (T + 2)
    gx, gy = zeros(), zeros()
    ex = [zeros(), zeros(), zeros()]   # exact Φ_k = [[a, b], [b, c]]
    gn = [zeros(), zeros(), zeros()]   # Gauss–Newton Φ_k
    for k in range(1, T + 1):
        qk, gk, Hk, Gk = point(ca.vertcat(px[k], py[k]), obst, w)
        f += qk
        gx[k], gy[k] = gk[0], gk[1]
        ex[0][k], ex[1][k], ex[2][k] = Hk[0, 0], Hk[0, 1], Hk[1, 1]
        gn[0][k], gn[1][k], gn[2][k] = Gk[0, 0], Gk[0, 1], Gk[1, 1]
    grad = list(grad_J)
    hessian = _sx_chain(T, dt, cs, sn, px, py, gx, gy, grad)
    return f, grad, hessian(ex, True, diag_J), hessian(gn, False, diag_J)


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


def _tuned_point_constraints(P: ca.SX, obst: ca.SX, M: int, need2: float) -> list:
    """The tuned shield's constraints at one predicted position: c_j = ‖P − o_j‖² − (radius+δ)² ≥ 0."""
    return [(P[0] - obst[2 * m]) ** 2 + (P[1] - obst[2 * m + 1]) ** 2 - need2 for m in range(M)]


def _sx_tuned_nlp(T: int, M: int, dt: float, rad: float, clearance: float, r0, r_diag, elastic_rho: float | None):
    """Single-shooting NLP of Eq. mpc: x = u (2T) [+ slacks s (M)], p = (a_RL, obstacles); g ≥ 0."""
    u = ca.SX.sym("u", 2 * T)
    p = ca.SX.sym("p", 2 + 2 * M)
    j, _, _, (_, _, _, _, px, py) = _sx_tracking_cost(u, T, dt, p[0:2], r0, r_diag)
    s = ca.SX.sym("s", M) if elastic_rho is not None else None
    g = []
    for k in range(1, T + 1):
        for m, c in enumerate(_tuned_point_constraints(ca.vertcat(px[k], py[k]), p[2:], M, (rad + clearance) ** 2)):
            g.append(c + (s[m] if s is not None else 0))
    x = ca.vertcat(u, s) if s is not None else u
    if s is not None:
        j += elastic_rho * ca.sum1(s)
    return {"x": x, "p": p, "f": j, "g": ca.vertcat(*g)}


def _sx_tuned_elastic(u: ca.SX, arl, obst, T: int, M: int, dt: float, rad: float, clearance: float, r0, r_diag,
                      rho: float):
    """(E, J, v_1..v_M): v_j = max_k (−c_kj) the worst violation of obstacle j [m²], and the elastic
    objective E = J + ρ Σ_j max(v_j, 0) (the minimum-violation plan minimises it)."""
    J, _, _, (_, _, _, _, px, py) = _sx_tracking_cost(u, T, dt, arl, r0, r_diag)
    viol = [None] * M
    for k in range(1, T + 1):
        for m, c in enumerate(_tuned_point_constraints(ca.vertcat(px[k], py[k]), obst, M, (rad + clearance) ** 2)):
            viol[m] = -c if viol[m] is None else ca.fmax(viol[m], -c)
    return J + rho * sum(ca.fmax(vj, 0) for vj in viol), J, viol


def _sx_tuned_barrier_functions(T: int, M: int, dt: float, rad: float, clearance: float, r0, r_diag,
                                rho: float) -> dict:
    """The compiled pieces of TunedShield's barrier method on the elastic OCP (core/shield/tuned.py).

    x = (u (2T), σ (M)), σ_j = ρ·s_j the scaled slacks; p = (a_RL (2), obstacles (2M), μ).
    c_kj = ‖p_k − o_j‖² − (radius+δ)² + σ_j/ρ > 0 and σ_j > 0 (the barrier's domain), and

        φ_μ(x) = J(u) + Σ_j σ_j − μ Σ_j log σ_j − μ Σ_{k,j} log c_kj.

    fgh (x, p) → (φ_μ, ∇φ_μ, ∇²φ_μ); hgn (x, p) → the positive semi-definite Gauss–Newton matrix
    (μ/c² ∇c∇cᵀ + μ/σ² + 2R); cost (x, p) → φ_μ (NaN or +inf outside the domain); aux (x, p) →
    (E, J, v_1..v_M) of `_sx_tuned_elastic`. The per-point terms −μ Σ_j log c_kj and their
    derivatives with respect to (p_k, σ) come from CasADi AD (`_composite_point_derivatives`);
    the u-block goes through the unicycle by `_sx_chain`, the (u, σ) cross terms as Jᵀv products.
    """
    n = 2 * T
    x = ca.SX.sym("x", n + M)
    p = ca.SX.sym("p", 3 + 2 * M)
    u, sg, arl, mu = x[:n], x[n:], p[0:2], p[2 + 2 * M]
    need2 = (rad + clearance) ** 2
    # one predicted position: z = (P, σ), pieces −μ log(c_j + σ_j/ρ)
    z = ca.SX.sym("z", 2 + M)
    o_s, mu_s = ca.SX.sym("o", 2 * M), ca.SX.sym("mu")
    cons = _tuned_point_constraints(z[:2], o_s, M, need2)
    pieces = [(lambda h: -mu_s * ca.log(h), cons[m] + z[2 + m] / rho) for m in range(M)]
    point = ca.Function("tuned_point", [z, o_s, mu_s], list(_composite_point_derivatives(z, pieces)))
    J, grad_J, diag_J, (_, _, cs, sn, px, py) = _sx_tracking_cost(u, T, dt, arl, r0, r_diag)
    zeros = lambda: [ca.SX(0)] * (T + 2)
    gx, gy = zeros(), zeros()
    ex = [zeros(), zeros(), zeros()]
    gn = [zeros(), zeros(), zeros()]
    hx = [zeros() for _ in range(M)]  # ∂²φ/∂σ_j∂p_k
    hy = [zeros() for _ in range(M)]
    phi = J + ca.sum1(sg) - mu * ca.sum1(ca.log(sg))
    g_s = [1 - mu / sg[j] for j in range(M)]
    Hss = ca.diag(mu / sg ** 2)
    for k in range(1, T + 1):
        qk, gk, Hk, Gk = point(ca.vertcat(px[k], py[k], sg), p[2:2 + 2 * M], mu)
        phi += qk
        gx[k], gy[k] = gk[0], gk[1]
        ex[0][k], ex[1][k], ex[2][k] = Hk[0, 0], Hk[0, 1], Hk[1, 1]
        gn[0][k], gn[1][k], gn[2][k] = Gk[0, 0], Gk[0, 1], Gk[1, 1]
        for j in range(M):
            g_s[j] += gk[2 + j]
            hx[j][k], hy[j][k] = Hk[0, 2 + j], Hk[1, 2 + j]
        Hss += Hk[2:, 2:]  # c is linear in σ: exact = Gauss–Newton here
    grad = list(grad_J)
    hessian = _sx_chain(T, dt, cs, sn, px, py, gx, gy, grad)
    cross = []
    for j in range(M):
        col = [ca.SX(0)] * n
        _sx_chain(T, dt, cs, sn, px, py, hx[j], hy[j], col)
        cross.append(ca.vertcat(*col))
    cross = ca.horzcat(*cross)                    # n × M

    def full(Huu):
        return ca.densify(ca.blockcat([[ca.blockcat(Huu), cross], [cross.T, Hss]]))

    E, Jt, viol = _sx_tuned_elastic(u, arl, p[2:2 + 2 * M], T, M, dt, rad, clearance, r0, r_diag, rho)
    tag = f"T{T}_M{M}"
    return {
        "fgh": ca.Function(f"tshield_fgh_{tag}", [x, p], [phi, ca.vertcat(*grad, *g_s), full(hessian(ex, True, diag_J))]),
        "hgn": ca.Function(f"tshield_hgn_{tag}", [x, p], [full(hessian(gn, False, diag_J))]),
        "cost": ca.Function(f"tshield_cost_{tag}", [x, p], [phi]),
        "aux": ca.Function(f"tshield_aux_{tag}", [x, p], [ca.vertcat(E, Jt, *viol)]),
    }


def tuned_elastic_cost(plan_actions: np.ndarray, a_rl: np.ndarray, obstacles: np.ndarray, cfg: Config,
                       rho: float) -> float:
    """J + ρ Σ_j max(0, max_k ((radius+δ)² − ‖p_k − o_j‖²)): the tuned shield's elastic objective,
    evaluated from `_sx_tuned_elastic`."""
    s, r = cfg.shield, cfg.robot
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    o = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    T, M = a.shape[0], o.shape[0]
    key = ("tuned", T, M, r.dt_s, r.radius_m, s.tuned_clearance_m, tuple(s.tuned_r0), tuple(s.r_diag), rho)
    fn = _COST_FUNCTIONS.get(key)
    if fn is None:
        u, arl, obst = ca.SX.sym("u", 2 * T), ca.SX.sym("a", 2), ca.SX.sym("o", 2 * M)
        E, _, _ = _sx_tuned_elastic(u, arl, obst, T, M, r.dt_s, r.radius_m, s.tuned_clearance_m, s.tuned_r0,
                                    s.r_diag, rho)
        fn = _COST_FUNCTIONS[key] = ca.Function("tuned_elastic_cost", [u, arl, obst], [E])
    return float(fn(a.reshape(-1), np.asarray(a_rl, dtype=np.float64).reshape(2), o.reshape(-1)))


# ---------------------------------------------------------------- numpy evaluations and checks

_COST_FUNCTIONS: dict = {}


def dynamic_cost(plan_actions: np.ndarray, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray,
                 cfg: Config) -> float:
    """The DynamicShield objective J (module docstring), evaluated from `_sx_dynamic_cost`."""
    s, r = cfg.shield, cfg.robot
    a = np.asarray(plan_actions, dtype=np.float64).reshape(-1, 2)
    o = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    T, M = a.shape[0], o.shape[0]
    key = (T, M, r.dt_s, barrier_radius(cfg), s.dist_eps_m, tuple(s.r_diag))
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


def plan_hazard(plan_actions: np.ndarray, obstacles: np.ndarray, cfg: Config, floor_m: float = 0.0,
                scan_points: np.ndarray | None = None) -> str:
    """Why a plan must not be applied ("" when it may): the check both shields end with.

    Against the M obstacle points the plan was made for:
    - an obstacle that touches the footprint now (gap ≤ 0): the first action must not shrink its gap;
    - every other obstacle: its predicted gap must stay above max(floor_m, 0) over the whole
      horizon — or, for one already nearer than floor_m, not shrink below where it is.
    Against `scan_points` (K, 2), every return of the scan in base_link (beyond the paper: the M
    sector points are a coarse picture of walls and pillars), the first action only, with the same
    rules at floor 0: it must not bring the footprint into contact with a return, nor shrink the
    gap of one that already touches.
    A plan that fails is replaced by the stop (v = 0, ω = 0), which keeps every gap as it is.
    """
    r = cfg.robot
    traj = rollout(plan_actions, r.dt_s)
    o = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    why = _gap_rules(o, obstacle_gaps(traj[1:, :2], o, r.radius_m), r.radius_m, floor_m, "obstacle")
    if why or scan_points is None or not len(scan_points):
        return why
    pts = np.asarray(scan_points, dtype=np.float64).reshape(-1, 2)
    return _gap_rules(pts, obstacle_gaps(traj[1:2, :2], pts, r.radius_m), r.radius_m, 0.0, "scan return")


def _gap_rules(points: np.ndarray, g: np.ndarray, radius: float, floor_m: float, what: str) -> str:
    """plan_hazard's two rules for points (P, 2) with predicted gaps g (K, P) over K steps."""
    gaps0 = np.linalg.norm(points, axis=1) - radius
    touching = gaps0 <= 0.0
    closer = np.flatnonzero(touching & (g[0] < gaps0 - 1e-9))
    if closer.size:
        j = int(closer[0])
        return (f"contact: {what} {j} already touches the footprint (gap {gaps0[j]:.3f} m) and the first "
                f"action would shrink the gap to {g[0, j]:.3f} m")
    floor = np.where(gaps0 > floor_m, max(floor_m, 0.0), gaps0 - 1e-9)
    bad = (g <= floor[None, :] if floor_m <= 0.0 else g < floor[None, :]) & ~touching[None, :]
    if not bad.any():
        return ""
    k, j = np.unravel_index(int(np.argmin(np.where(bad, g, np.inf))), g.shape)
    if g[k, j] <= 0.0:
        step = "the first action meets" if g.shape[0] == 1 else f"the plan meets at step {k + 1}"
        return f"contact: {step} {what} {j} (predicted gap {g[k, j]:.3f} m)"
    return (f"clearance: predicted gap {g[k, j]:.3f} m to {what} {j} at step {k + 1} is below "
            f"shield.min_clearance_m={floor_m}")
