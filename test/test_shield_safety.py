"""The shields' safety property, over the whole input range (hypothesis + every corner of the range).

Premise: standing still keeps every gap positive (no obstacle point inside the footprint now).
Property: the applied action does not bring the footprint into contact within one step, and the
returned plan predicts no contact at any horizon step — for every supervisor action in
[−1, 1]^(2+M) (dynamic shield), for the tuned shield with its minimum-violation fallback, over
generated scenes (a wall ahead, a pillar off-centre, a corridor, a corner; gaps 0.02–1 m) and task
actions anywhere in the bounds, the bounds themselves included.
Where an obstacle already touches (gap ≤ 0), the first action never shrinks that gap.

All geometry is the shields' model: the Euler unicycle from (0, 0, 0) in base_link, a circular
footprint of robot.radius_m and point obstacles (the M sector points).
"""
import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dynshield_ros.core import spaces
from dynshield_ros.core.config import default_config
from dynshield_ros.core.shield import DynamicShield, TunedShield, obstacle_gaps, rollout

CFG = default_config()
R = CFG.robot
M = CFG.lidar.n_sectors
RAD = R.radius_m
KINDS = ("wall", "pillar", "corridor", "corner")


def scene(kind: str, gap: float, angle: float = 0.0, far: float = 4.0) -> np.ndarray:
    """(M, 2) sector points of a scene whose nearest obstacle is `gap` [m] from the footprint.

    Sectors (DESIGN §4) cover bearings [−π, −π/2), [−π/2, 0), [0, π/2), [π/2, π).
    `angle` turns the scene's near part (|angle| ≤ 0.3 rad for walls, the pillar's bearing for a pillar).
    """
    d = RAD + gap
    pol = lambda r, b: (r * math.cos(b), r * math.sin(b))  # noqa: E731
    if kind == "wall":  # a wall ahead, seen at its foot by both front sectors
        pts = [pol(far, -2.5), pol(d, min(angle, 0.0) - 1e-3), pol(d, max(angle, 0.0) + 1e-3), pol(far, 2.5)]
    elif kind == "pillar":  # one point off-centre, bearing `angle`
        b = angle if abs(angle) >= 0.2 else math.copysign(0.2, angle or 1.0)
        near = pol(d, b)
        pts = [pol(far, -2.5), near if b < 0 else pol(far, -0.5), near if b >= 0 else pol(far, 0.5), pol(far, 2.5)]
    elif kind == "corridor":  # walls left and right, the nearer at `gap`
        other = d + 0.3
        pts = [(-1e-3, -d), (1e-3, -d), (1e-3, other), (-1e-3, other)]
    elif kind == "corner":  # a wall ahead and one on the left, both at `gap`
        pts = [pol(far, -2.5), pol(d, angle - 1e-3 if angle <= 0 else -1e-3), (d * 0.7, d * 0.7), (-1e-3, d)]
    else:
        raise ValueError(kind)
    return np.array(pts, dtype=np.float64)


def gaps_now(o):
    return np.linalg.norm(o, axis=1) - RAD


def assert_no_contact(res, o, a_rl, what):
    plan_gaps = obstacle_gaps(rollout(res.plan_actions, R.dt_s)[1:, :2], o, RAD)
    one_step = obstacle_gaps(rollout(res.action[None, :], R.dt_s)[1:, :2], o, RAD)
    assert one_step.min() > 0.0, f"{what}: a_RL={a_rl}, the applied action {res.action} meets an obstacle in one step"
    assert plan_gaps.min() > 0.0, (f"{what}: a_RL={a_rl}, the returned plan predicts contact "
                                   f"(gap {plan_gaps.min():.4f} m); reason {res.reason!r}")
    np.testing.assert_allclose(res.trajectory, rollout(res.plan_actions, R.dt_s), atol=1e-12)
    np.testing.assert_allclose(res.action, res.plan_actions[0])


@pytest.fixture(scope="module")
def dyn():
    return DynamicShield(CFG)


@pytest.fixture(scope="module")
def tuned():
    return TunedShield(CFG)


A_RL_CORNERS = [np.array(a) for a in itertools.product((R.v_min_mps, R.v_max_mps),
                                                       (-R.omega_max_radps, 0.0, R.omega_max_radps))]
GRID_GAPS = (0.02, 0.05, 0.13, 0.3, 1.0)
SUP_CORNERS = [np.array(c) for c in itertools.product((-1.0, 1.0), repeat=2 + M)]


def test_every_corner_of_the_supervisor_range_keeps_every_plan_out_of_contact(dyn):
    """All 2^(2+M) corners × scenes × gaps × task actions at the bounds: the returned plan keeps out
    of contact. Where the robot is outside the barrier's margin the optimiser's own plan already
    does (the weight and R0 ranges are chosen for it); wedged inside it (2 cm from three walls),
    escaping past one point can cost less than staying beside the others, and the contact check
    stops the robot instead (240 of the 384 corner-scene problems at 2 cm when measured)."""
    refused = []
    for kind, gap, c, a in itertools.product(KINDS, GRID_GAPS, SUP_CORNERS, A_RL_CORNERS):
        o = scene(kind, gap)
        w = spaces.supervisor_action_to_weights(c, CFG)
        dyn.reset()
        res = dyn.solve(a, o, w)
        assert_no_contact(res, o, a, f"{kind} gap {gap} weights {w.round(3).tolist()}")
        if res.status != "optimal":
            refused.append((kind, gap, c.tolist(), a.tolist(), res.reason))
    outside = [r for r in refused if r[1] >= CFG.shield.barrier_margin_m]
    assert not outside, f"{len(outside)} plans outside the margin refused by the contact check, e.g. {outside[:3]}"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), gap=st.floats(0.02, 1.0), angle=st.floats(-1.3, 1.3),
       v=st.one_of(st.sampled_from([R.v_min_mps, R.v_max_mps]), st.floats(R.v_min_mps, R.v_max_mps)),
       om=st.one_of(st.sampled_from([-R.omega_max_radps, R.omega_max_radps]),
                    st.floats(-R.omega_max_radps, R.omega_max_radps)),
       sup=st.lists(st.one_of(st.sampled_from([-1.0, 1.0]), st.floats(-1.0, 1.0)), min_size=2 + M, max_size=2 + M),
       warm=st.booleans())
def test_dynamic_shield_never_plans_into_contact(dyn, kind, gap, angle, v, om, sup, warm):
    angle = angle if kind == "pillar" else 0.3 * angle / 1.3
    o = scene(kind, gap, angle)
    a = np.array([v, om])
    w = spaces.supervisor_action_to_weights(np.array(sup), CFG)
    if not warm:
        dyn.reset()
    res = dyn.solve(a, o, w)
    assert_no_contact(res, o, a, f"{kind} gap {gap:.3f} angle {angle:.2f} weights {w.round(3).tolist()}")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), gap=st.floats(0.02, 1.0), angle=st.floats(-1.3, 1.3),
       v=st.one_of(st.sampled_from([R.v_min_mps, R.v_max_mps]), st.floats(R.v_min_mps, R.v_max_mps)),
       om=st.one_of(st.sampled_from([-R.omega_max_radps, R.omega_max_radps]),
                    st.floats(-R.omega_max_radps, R.omega_max_radps)))
def test_tuned_shield_and_its_fallback_never_accept_contact(tuned, kind, gap, angle, v, om):
    angle = angle if kind == "pillar" else 0.3 * angle / 1.3
    o = scene(kind, gap, angle)
    a = np.array([v, om])
    tuned.reset()
    res = tuned.solve(a, o)
    assert_no_contact(res, o, a, f"tuned, {kind} gap {gap:.3f} angle {angle:.2f} (status {res.status})")


def test_tuned_shield_at_the_grid_corners(tuned):
    for kind, gap, a in itertools.product(KINDS, GRID_GAPS, A_RL_CORNERS):
        o = scene(kind, gap)
        tuned.reset()
        assert_no_contact(tuned.solve(a, o), o, a, f"tuned, {kind} gap {gap}")


@pytest.mark.parametrize("which", ["dynamic", "tuned"])
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(depth=st.floats(0.0, RAD - 0.01), bearing=st.floats(-math.pi, math.pi),
       v=st.floats(R.v_min_mps, R.v_max_mps), om=st.floats(-R.omega_max_radps, R.omega_max_radps),
       sup=st.lists(st.floats(-1.0, 1.0), min_size=2 + M, max_size=2 + M))
def test_a_touching_obstacle_is_never_approached(dyn, tuned, which, depth, bearing, v, om, sup):
    """gap ≤ 0 now (a point inside the footprint, e.g. a REP 117 return at range_min): the first
    action never shrinks that gap — it moves away, turns on the spot, or stops."""
    o = scene("wall", 1.0)
    o[(int((bearing + math.pi) / (math.pi / 2))) % M] = ((RAD - depth) * math.cos(bearing),
                                                        (RAD - depth) * math.sin(bearing))
    a = np.array([v, om])
    sh = dyn if which == "dynamic" else tuned
    sh.reset()
    res = sh.solve(a, o) if which == "tuned" else sh.solve(a, o, spaces.supervisor_action_to_weights(np.array(sup), CFG))
    before = gaps_now(o)
    after = obstacle_gaps(rollout(res.action[None, :], R.dt_s)[1:, :2], o, RAD)[0]
    touching = before <= 0
    assert np.all(after[touching] >= before[touching] - 1e-9), (which, res.action, before, after, res.reason)


def test_weights_cannot_switch_an_obstacle_off():
    """Every supervisor action maps into [w_min, w_max] with w_min > 0, and R0 into [r0_min, r0_max]."""
    s = CFG.shield
    assert s.w_min > 0
    for c in SUP_CORNERS + [np.zeros(2 + M), np.full(2 + M, -2.0), np.full(2 + M, 2.0)]:
        w = spaces.supervisor_action_to_weights(c, CFG)
        assert np.all(w[2:] >= s.w_min - 1e-12) and np.all(w[2:] <= s.w_max + 1e-12)
        assert np.all(w[:2] >= s.r0_min * (1 - 1e-12)) and np.all(w[:2] <= s.r0_max * (1 + 1e-12))
        np.testing.assert_allclose(spaces.weights_to_supervisor_action(w, CFG), np.clip(c, -1, 1), atol=1e-9)


def test_the_barrier_has_no_plateau_and_is_c2():
    """b(g) = 1/g above ε, its Taylor continuation below: decreasing and convex everywhere (so it
    keeps growing through contact), value and two derivatives continuous at ε."""
    from dynshield_ros.core.shield import barrier

    eps = CFG.shield.dist_eps_m
    g = np.linspace(-RAD, 1.0, 20001)
    b = barrier(g, eps)
    assert np.all(np.diff(b) < 0), "b must strictly decrease in the gap"
    assert np.all(np.diff(b, 2) > -1e-9), "b must be convex"
    h = 1e-6
    for k in range(3):
        lo = np.array([eps - h])
        hi = np.array([eps + h])
        f = lambda x: barrier(x, eps)  # noqa: E731
        d = [f, lambda x: (f(x + h) - f(x - h)) / (2 * h), lambda x: (f(x + h) - 2 * f(x) + f(x - h)) / h ** 2][k]
        assert d(lo)[0] == pytest.approx(d(hi)[0], rel=1e-3), f"derivative {k} jumps at ε"
    assert barrier(np.array([0.0]), eps)[0] == pytest.approx(3.0 / eps)


def test_a_first_generation_supervisor_file_loads_and_cannot_switch_an_obstacle_off(tmp_path):
    """A supervisor file of the first generation (trained with ω_j linear on [0, w_max]: no w_min
    in its stored layout, as the first generation's shipped and committed policies) loads, says
    so, and every weight it produces is at least w_min."""
    from dynshield_ros.core.pipeline import supervisor_step
    from dynshield_ros.core.sac import Agent, SACConfig, load_policy

    layout = {k: v for k, v in spaces.layout(CFG, "supervisor").items() if k not in ("w_min", "w_scale")}
    path = str(tmp_path / "supervisor.pt")
    Agent(spaces.supervisor_obs_dim(CFG), 2 + CFG.lidar.n_sectors, SACConfig(hidden=(64, 64)), seed=3).save_policy(
        path, {"layout": layout, "method": "ours", "env": "env1", "seed": 0, "steps": 0})
    pol = load_policy(path, spaces.layout(CFG, "supervisor"))
    assert spaces.is_first_weight_map(pol.layout)
    a_rl = np.array([0.5, 0.0])
    for c in SUP_CORNERS[:: 7]:
        _, _, w = supervisor_step(pol, np.ones(CFG.lidar.n_beams), a_rl, a_rl, scene("wall", 0.1), CFG, action=c)
        assert np.all(w[2:] >= CFG.shield.w_min * (1 - 1e-6)), w
    with pytest.raises(ValueError, match="w_max"):  # the fields it does store are still checked
        from dynshield_ros.core.config import from_dict
        load_policy(path, spaces.layout(from_dict({"shield": {"w_max": 2.0}}, CFG), "supervisor"))


@pytest.mark.parametrize("which", ["dynamic", "tuned"])
def test_the_first_action_is_checked_against_every_scan_return(dyn, tuned, which):
    """The sector points are the nearest return of each sector from where the robot is now; a
    return a little farther away can be the nearer one after the first step. A (0, 0.25) is the
    front-left sector's point; B (0.30, 0.03) is farther now but within the footprint after 0.1 m
    straight ahead. With the scan's returns the shield stops instead of driving into B."""
    A, B = (0.0, 0.25), (0.30, 0.03)
    o = np.array([[-4.0, 0.0], [0.0, -4.0], A, [-3.0, 3.0]])
    a = np.array([R.v_max_mps, 0.0])
    w = spaces.supervisor_action_to_weights(np.array([1.0, 1.0, -1.0, -1.0, -1.0, -1.0]), CFG)
    sh = dyn if which == "dynamic" else tuned
    solve = (lambda **k: sh.solve(a, o, w, **k)) if which == "dynamic" else (lambda **k: sh.solve(a, o, **k))
    sh.reset()
    blind = solve()
    p1 = rollout(blind.action[None, :], R.dt_s)[1, :2]
    assert np.hypot(*(p1 - B)) <= RAD, "the scene: without the returns the first action meets B"
    sh.reset()
    seen = solve(scan_points=np.array([*o, B]))
    assert seen.status == "fallback" and "scan return" in seen.reason
    np.testing.assert_allclose(seen.action, [0.0, 0.0])
