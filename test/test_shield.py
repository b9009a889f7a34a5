"""The MPC shields (core/shield/): agreement with the IPOPT reference, constraints, behaviour."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynshield_ros.core import shield as S
from dynshield_ros.core.config import default_config
from dynshield_ros.core.shield import formulation as F
from dynshield_ros.core.shield import solver

CFG = default_config()
M = CFG.lidar.n_sectors
V_MAX, W_MAX = CFG.robot.v_max_mps, CFG.robot.omega_max_radps
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@pytest.fixture(scope="module")
def dyn():
    return S.DynamicShield(CFG)


@pytest.fixture(scope="module")
def tuned():
    return S.TunedShield(CFG)


@pytest.fixture(scope="module")
def ref():
    return S.IpoptReference(CFG, n_random=4)  # 16 arcs + 4 random starts (the bench: + 8)


def random_problem(rng: np.random.Generator):
    """Issue 3's distribution: obstacles 0.3–5 m any direction, weights over their full ranges."""
    s = CFG.shield
    a = np.array([rng.uniform(CFG.robot.v_min_mps, V_MAX), rng.uniform(-W_MAX, W_MAX)])
    r0 = np.exp(rng.uniform(np.log(s.r0_min), np.log(s.r0_max), 2))
    d, b = rng.uniform(0.3, 5.0, M), rng.uniform(-np.pi, np.pi, M)
    obs = np.stack([d * np.cos(b), d * np.sin(b)], axis=1)
    return a, obs, np.concatenate([r0, rng.uniform(s.w_min, s.w_max, M)])


def far_obstacles():
    return np.array([[100.0, 0.0], [0.0, 100.0], [-100.0, 0.0], [0.0, -100.0]])


def test_structured_derivatives_equal_casadi_ad():
    T, r, s = 6, CFG.robot, CFG.shield
    u, p = ca.SX.sym("u", 2 * T), ca.SX.sym("p", 4 + 3 * M)
    f, g, H, HG = F._sx_dynamic_derivatives(u, p, T, M, r.dt_s, r.radius_m, s.dist_eps_m, s.r_diag)
    mine = ca.Function("m", [u, p], [f, ca.vertcat(*g), ca.blockcat(H), ca.blockcat(HG)])
    fa = F._sx_dynamic_cost(u, p, T, M, r.dt_s, r.radius_m, s.dist_eps_m, s.r_diag)
    Ha, ga = ca.hessian(fa, u)
    ad = ca.Function("a", [u, p], [fa, ga, Ha])
    rng = np.random.default_rng(3)
    for _ in range(20):
        uu = rng.uniform(np.tile([0, -1], T), np.tile([0.5, 1], T))
        P = np.concatenate([[0.2, 0.1, 2.0, 0.5], rng.uniform(-1.0, 1.0, 2 * M), rng.uniform(0, 1, M)])
        got, want = [np.array(x) for x in mine(uu, P)], [np.array(x) for x in ad(uu, P)]
        for x, y in zip(got[:3], want):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9)
        assert np.linalg.eigvalsh(got[3]).min() > -1e-9  # Gauss–Newton matrix is PSD


def test_cost_reported_is_the_objective(dyn):
    rng = np.random.default_rng(5)
    for _ in range(10):
        a, o, w = random_problem(rng)
        res = dyn.solve(a, o, w)
        assert res.cost == pytest.approx(S.dynamic_cost(res.plan_actions, a, o, w, CFG), rel=1e-9, abs=1e-9)
        np.testing.assert_allclose(res.trajectory, S.rollout(res.plan_actions, CFG.robot.dt_s))
        assert res.trajectory.shape == (CFG.shield.horizon + 1, 3) and res.plan_actions.shape == (CFG.shield.horizon, 2)


def test_dynamic_agrees_with_ipopt_reference(dyn, ref):
    """Issue 3 item 2 on a CI-sized sample (the bench runs ≥ 2,000): ≥ 99.5 % within
    1e-4·(1+|J_ref|) allows no miss in 200, and never more than 1 % worse. The seed was fixed before
    the solver's starts were chosen (they were chosen on other problems)."""
    rng = np.random.default_rng(2024)
    n, misses, worst = 200, [], 0.0
    for i in range(n):
        a, o, w = random_problem(rng)
        dyn.reset()
        res = dyn.solve(a, o, w)
        j_ref, _ = ref.solve_dynamic(a, o, w)
        gap = res.cost - j_ref
        if gap > 1e-4 * (1 + abs(j_ref)):
            misses.append((i, res.cost, j_ref))
        worst = max(worst, gap / abs(j_ref))
    assert not misses, f"{len(misses)}/{n} not within 1e-4·(1+|J_ref|) (problem, J, J_ref): {misses}"
    assert worst <= 0.01, f"worst relative gap {worst:.4f}"


STOP_GO_PROBLEMS = [  # (a_RL, obstacles, weights): the starts alone end one step off the best stop/go switch
    ([0.2599, 0.3835], [[-4.0539, -1.9306], [-1.9572, 0.381], [0.3271, 0.052], [-2.23, 3.1552]],
     [1.7726, 7.6424, 0.4499, 0.1245, 0.8874, 0.7583]),
    ([0.0132, -0.9863], [[0.3577, -0.0469], [-0.5951, -1.774], [-2.0764, -3.7707], [-3.0482, 0.0762]],
     [3.3748, 0.012, 0.1714, 0.4771, 0.6293, 0.5799]),
    ([0.427, 0.0399], [[-3.7476, 1.8542], [1.7777, 0.7206], [-0.5877, 0.5175], [0.4491, -0.0867]],
     [42.0879, 27.4923, 0.4303, 0.3105, 0.8509, 0.6893]),
]


@pytest.mark.parametrize("problem", STOP_GO_PROBLEMS)
def test_polish_moves_the_stop_go_switch_to_the_reference_optimum(dyn, ref, problem):
    a, o, w = (np.array(x, dtype=float) for x in problem)
    j_ref, _ = ref.solve_dynamic(a, o, w)
    unpolished = S.DynamicShield(CFG, n_polish=0)
    assert unpolished.solve(a, o, w).cost > j_ref + 1e-3 * abs(j_ref)  # the case the polish exists for
    dyn.reset()
    assert dyn.solve(a, o, w).cost <= j_ref + 1e-4 * (1 + abs(j_ref))


def test_sx_backend_runs_the_same_algorithm(dyn):
    """Without a C compiler the SX functions and the Python mirror of the C driver give the same answer."""
    if dyn.backend != "compiled-c":
        pytest.skip("no C compiler: only the SX backend exists")
    py = S.DynamicShield(CFG, backend="sx-vm")
    rng = np.random.default_rng(17)
    for _ in range(3):
        a, o, w = random_problem(rng)
        dyn.reset()
        r1, r2 = dyn.solve(a, o, w), py.solve(a, o, w)
        assert r1.cost == pytest.approx(r2.cost, rel=1e-9)  # sums in another order: rounding only
        assert abs(r1.info["total_iterations"] - r2.info["total_iterations"]) <= 6  # a line search may end a step apart
        np.testing.assert_allclose(r1.plan_actions, r2.plan_actions, atol=1e-6)


def random_tuned_problem(rng: np.random.Generator, near: bool):
    a = np.array([rng.uniform(CFG.robot.v_min_mps, V_MAX), rng.uniform(-W_MAX, W_MAX)])
    d, b = rng.uniform(0.25, 1.2, M) if near else rng.uniform(0.3, 5.0, M), rng.uniform(-np.pi, np.pi, M)
    return a, np.stack([d * np.cos(b), d * np.sin(b)], axis=1)


def test_tuned_barrier_derivatives_equal_casadi_ad():
    T, r, s = 6, CFG.robot, CFG.shield
    fns = F._sx_tuned_barrier_functions(T, M, r.dt_s, r.radius_m, s.tuned_clearance_m, s.tuned_r0, s.r_diag,
                                        S.TunedShield.RHO)
    x, p = ca.SX.sym("x", 2 * T + M), ca.SX.sym("p", 3 + 2 * M)
    phi = fns["cost"](x, p)
    H, g = ca.hessian(phi, x)
    ad = ca.Function("a", [x, p], [phi, g, H])
    rng = np.random.default_rng(4)
    for _ in range(20):
        u = rng.uniform(np.tile([0, -1], T), np.tile([0.5, 1], T))
        P = np.concatenate([[0.2, 0.1], rng.uniform(-1.0, 1.0, 2 * M), [10 ** rng.uniform(-6, -1)]])
        viol = np.array(fns["aux"](np.concatenate([u, np.zeros(M)]), P)).reshape(-1)[2:]
        xx = np.concatenate([u, S.TunedShield.RHO * np.maximum(viol, 0) + rng.uniform(1e-3, 1.0, M)])
        got = [np.array(v) for v in fns["fgh"](xx, P)]
        want = [np.array(v) for v in ad(xx, P)]
        scale = max(1.0, np.abs(want[2]).max())
        np.testing.assert_allclose(got[0], want[0], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-8, atol=1e-8 * scale)
        np.testing.assert_allclose(got[2], want[2], rtol=1e-8, atol=1e-9 * scale)
        assert np.linalg.eigvalsh(np.array(fns["hgn"](xx, P))).min() > -1e-9 * scale  # Gauss–Newton is PSD


def test_tuned_satisfies_constraints_and_matches_reference_when_feasible(tuned, ref):
    """Issue 3 item 2 for the tuned shield: whenever the reference finds the hard OCP feasible, the
    predicted states keep the clearance (1e-3) and the cost is the reference's (1e-4·(1+|J_ref|));
    obstacles over the full range and near the robot (where the constraints are active)."""
    rng = np.random.default_rng(11)
    checked, active = 0, 0
    for i in range(18):
        a, o = random_tuned_problem(rng, near=i % 2 == 1)
        tuned.reset()
        res = tuned.solve(a, o)
        j_ref, plan_ref = ref.solve_tuned(a, o)
        assert CFG.robot.v_min_mps <= res.action[0] <= V_MAX and abs(res.action[1]) <= W_MAX
        if plan_ref is None:
            assert res.status == "fallback" and res.reason.startswith("infeasible"), i
            continue
        checked += 1
        active += S.tuned_violation(S.rollout(np.tile(solver._Bounds(CFG, tuned.T).clip(a), (tuned.T, 1)),
                                              CFG.robot.dt_s), o, CFG) > 0
        assert S.tuned_violation(res.trajectory, o, CFG) <= 1e-6, i
        assert res.status == "optimal", (i, res.reason)
        assert res.cost <= j_ref + 1e-4 * (1 + abs(j_ref)), (i, res.cost, j_ref)
        assert res.cost == pytest.approx(S.dynamic_cost(res.plan_actions, a, o, np.r_[CFG.shield.tuned_r0, np.zeros(M)],
                                                        CFG), abs=1e-7)
    assert checked >= 12 and active >= 3  # a_RL held would collide: the constraints matter
    assert "ipopt_rescue" not in res.info and tuned.backend in ("compiled-c", "ipopt")


def test_tuned_closed_loop_warm_started_matches_ipopt_backend(tuned):
    """In use the shield is warm started from its shifted plan: along a closed-loop run its result
    is feasible and never worse than the IPOPT backend (elastic NLP, 3 starts) on the same problem."""
    if tuned.backend != "compiled-c":
        pytest.skip("no C compiler: the IPOPT backend is the shield")
    ip = S.TunedShield(CFG, backend="ipopt")
    rng = np.random.default_rng(21)
    world = rng.uniform(-2.0, 2.0, (M, 2)) + np.array([1.5, 0.0])
    pose = np.zeros(3)
    tuned.reset()
    for _ in range(30):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        d = world - pose[:2]
        o = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        a = np.array([V_MAX, rng.uniform(-0.3, 0.3)])
        res = tuned.solve(a, o)
        ip.reset()
        want = ip.solve(a, o)
        assert res.info.get("violation_m", 0.0) <= max(1e-6, want.info["violation_m"] + 1e-6)
        assert res.cost <= want.cost + 1e-4 * (1 + abs(want.cost)) + 0.01 * abs(want.cost)
        v, w = res.action
        pose = pose + CFG.robot.dt_s * np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), w])


def test_tuned_infeasible_falls_back_with_reason(tuned):
    o = np.array([[0.25, 0.0], [0.0, 0.25], [-3.0, 0.0], [0.0, -3.0]])  # inside radius + δ = 0.32 m
    res = tuned.solve(np.array([0.5, 0.0]), o)
    assert res.status == "fallback" and res.reason.startswith("infeasible")
    assert np.all(np.isfinite(res.action))
    assert 0.0 <= res.action[0] <= V_MAX and abs(res.action[1]) <= W_MAX


def test_tuned_infeasible_is_the_minimum_violation_plan(tuned):
    """The fallback minimises the elastic objective J + ρ Σ_j s_j: no worse than IPOPT on it."""
    if tuned.backend != "compiled-c":
        pytest.skip("no C compiler: the IPOPT backend is the shield")
    ip = S.TunedShield(CFG, backend="ipopt")
    rng = np.random.default_rng(5)
    n = 0
    while n < 6:
        a, o = random_tuned_problem(rng, near=True)
        o[0] *= rng.uniform(0.5, 1.0) * 0.3 / np.linalg.norm(o[0])  # inside the clearance
        tuned.reset(), ip.reset()
        res, want = tuned.solve(a, o), ip.solve(a, o)
        if res.reason.startswith("contact"):  # the minimum-violation plan would meet an obstacle: a stop
            np.testing.assert_allclose(res.action, [0.0, 0.0])
            continue
        if not want.reason.startswith("infeasible"):
            continue
        n += 1
        assert res.status == "fallback" and res.reason.startswith("infeasible")
        assert res.cost <= want.cost + 1e-4 * (1 + abs(want.cost)) + 0.01 * abs(want.cost)
        assert res.info["violation_m"] <= want.info["violation_m"] + 1e-3


@settings(max_examples=30, deadline=None)
@given(a=st.tuples(finite, finite), obs=st.lists(st.tuples(finite, finite), min_size=M, max_size=M))
def test_tuned_outputs_finite_and_bounded(tuned, a, obs):
    res = tuned.solve(np.array(a), np.array(obs))
    assert np.all(np.isfinite(res.action)) and np.all(np.isfinite(res.trajectory)) and np.isfinite(res.cost)
    assert CFG.robot.v_min_mps <= res.action[0] <= V_MAX and -W_MAX <= res.action[1] <= W_MAX
    assert np.all(res.plan_actions[:, 0] <= V_MAX) and np.all(np.abs(res.plan_actions[:, 1]) <= W_MAX)
    assert res.status in ("optimal", "fallback")


def test_tuned_warm_start_is_the_shifted_plan_and_reset_drops_it(tuned):
    a, o = random_tuned_problem(np.random.default_rng(8), near=True)
    res = tuned.solve(a, o)
    np.testing.assert_allclose(tuned._warm.reshape(-1, 2), np.vstack([res.plan_actions[1:], res.plan_actions[-1:]]))
    tuned.reset()
    assert tuned._warm is None


@pytest.mark.parametrize("a_rl", [(0.3, 0.2), (0.7, -2.0), (-0.2, 0.5), (0.0, 0.0)])
def test_zero_weights_or_far_obstacles_follow_a_rl(dyn, a_rl):
    a = np.array(a_rl)
    want = np.clip(a, [CFG.robot.v_min_mps, -W_MAX], [V_MAX, W_MAX])
    rng = np.random.default_rng(1)
    for obs, w in [(random_problem(rng)[1], np.array([1.0, 1.0, 0, 0, 0, 0])),
                   (far_obstacles(), np.array([1.0, 1.0, 1, 1, 1, 1]))]:
        res = dyn.solve(a, obs, w)
        np.testing.assert_allclose(res.action, want, atol=1e-3)


def test_more_weight_on_obstacle_ahead_never_speeds_up(dyn):
    o = np.array([[0.8, 0.0], [0.0, 4.0], [-4.0, 0.0], [0.0, -4.0]])
    speeds = []
    for w_ahead in np.linspace(CFG.shield.w_min, 1.0, 10):
        dyn.reset()
        speeds.append(dyn.solve(np.array([0.5, 0.0]), o, np.array([1.0, 1.0, w_ahead, 0.2, 0.2, 0.2])).action[0])
    assert np.all(np.diff(speeds) <= 1e-6), speeds
    assert speeds[-1] < speeds[0]


def test_larger_r0_follows_a_rl_more_closely(dyn):
    o = np.array([[0.7, 0.1], [0.0, 3.0], [-3.0, 0.0], [0.0, -3.0]])
    a = np.array([0.5, 0.0])
    dev = []
    for r0 in [0.01, 0.1, 1.0, 10.0, 100.0]:
        dyn.reset()
        dev.append(np.linalg.norm(dyn.solve(a, o, np.array([r0, r0, 1.0, 0.2, 0.2, 0.2])).action - a))
    assert np.all(np.diff(dev) <= 1e-6), dev
    assert dev[-1] < 0.25 * dev[0]




@settings(max_examples=60, deadline=None)
@given(a=st.tuples(finite, finite), obs=st.lists(st.tuples(finite, finite), min_size=M, max_size=M),
       w=st.lists(st.floats(0, 1e3, allow_nan=False), min_size=2 + M, max_size=2 + M))
def test_outputs_finite_and_bounded(dyn, a, obs, w):
    res = dyn.solve(np.array(a), np.array(obs), np.array(w))
    assert np.all(np.isfinite(res.action)) and np.all(np.isfinite(res.trajectory)) and np.isfinite(res.cost)
    assert CFG.robot.v_min_mps <= res.action[0] <= V_MAX and -W_MAX <= res.action[1] <= W_MAX
    assert np.all(res.plan_actions[:, 0] <= V_MAX) and np.all(np.abs(res.plan_actions[:, 1]) <= W_MAX)
    assert res.status in ("optimal", "fallback")


def test_warm_start_is_the_shifted_plan_and_reset_drops_it(dyn):
    rng = np.random.default_rng(8)
    a, o, w = random_problem(rng)
    res = dyn.solve(a, o, w)
    np.testing.assert_allclose(dyn._warm.reshape(-1, 2), np.vstack([res.plan_actions[1:], res.plan_actions[-1:]]))
    dyn.reset()
    assert dyn._warm is None


@pytest.mark.parametrize("args", [
    (np.array([np.nan, 0.0]), far_obstacles(), np.ones(6)),
    (np.zeros(2), far_obstacles()[:3], np.ones(6)),
    (np.zeros(2), far_obstacles(), -np.ones(6)),
    (np.zeros(2), far_obstacles(), np.ones(5)),
])
def test_invalid_inputs_are_clear_errors(dyn, args):
    with pytest.raises(ValueError, match="expected"):
        dyn.solve(*args)


def test_bench_shield_shows_a_progress_bar_per_phase(capsys):
    """Issue 27 item 14: `dynshield bench shield` runs for many minutes; each phase is a tqdm bar on stderr."""
    from types import SimpleNamespace

    from dynshield_ros.cli.bench import shield as bench

    class Instant:  # a shield that answers at once with a_RL
        def solve(self, a, o, w=None):
            return SimpleNamespace(solve_time_s=1e-4, info={}, iterations=1, status="optimal", action=a)

    class Reference:
        def solve_dynamic_once(self, a, o, w):
            pass

        solve_dynamic = solve_dynamic_once

    stats, once, _ = bench._run_closed_loop(Instant(), default_config(), 20, 0, True, Reference(), 5, "T=10 dynamic")
    err = capsys.readouterr().err
    assert stats["n"] == 20 and len(once) == 4
    assert "T=10 dynamic closed loop: 100%" in err and "20/20" in err and "problem/s" in err
    assert "T=10 dynamic IPOPT timing: 100%" in err and "4/4" in err
