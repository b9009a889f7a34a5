"""core.safety: the shield node's decisions, without ROS, on a fake clock and fake shields."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynshield_ros.core import safety
from dynshield_ros.core.config import default_config, from_dict
from dynshield_ros.core.shield.solver import _Bounds
from dynshield_ros.core.shield import ShieldResult

CFG = default_config("env1")
R = CFG.robot
M = CFG.lidar.n_sectors
OBST = np.array([[-2.0, 0.0], [0.0, -2.0], [2.0, 0.0], [0.0, 2.0]])
GOOD_W = np.array([1.0, 1.0, 0.3, 0.3, 0.3, 0.3])
DT = CFG.robot.dt_s


class FakeShield:
    """Returns a_RL scaled by `gain` (or fails as told); records what it was called with."""

    def __init__(self, gain=0.5, status="optimal", reason="", raises=False, action=None, delay_s=0.0, clock=None):
        self.gain, self.status, self.reason, self.raises, self.action = gain, status, reason, raises, action
        self.delay_s, self.clock = delay_s, clock
        self.calls, self.resets = [], 0

    def solve(self, a_rl, obstacles, weights=None, scan_points=None):
        self.calls.append((np.array(a_rl), None if weights is None else np.array(weights)))
        if self.clock is not None:
            self.clock.t += self.delay_s
        if self.raises:
            raise RuntimeError("solver blew up")
        a = np.array(a_rl) * self.gain if self.action is None else np.array(self.action, dtype=float)
        traj = np.zeros((11, 3))
        return ShieldResult(a, traj, np.zeros((10, 2)), 0.0, self.status, self.reason, 3, self.delay_s)

    def reset(self):
        self.resets += 1


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def layer(mode="dynamic", primary=None, tuned=None, clock=None, **params):
    primary = primary if primary is not None else (None if mode == "passthrough" else FakeShield())
    tuned = tuned if tuned is not None else FakeShield(gain=0.25)
    if mode == "tuned":
        tuned = primary
    return safety.SafetyLayer(CFG, safety.SafetyParams(mode=mode, **params), primary, tuned, perf_clock=clock)


def scan(stamp_ns=0, sectors=OBST):
    return safety.ScanInput(None if sectors is None else np.array(sectors), "" if sectors is not None else "bad",
                            stamp_ns)


def tick(lay, t, a=(0.4, 0.2), w=GOOD_W, stamp_ns=None, odom=True):
    """One healthy tick at time t: odom, scan, task, weights. Returns the command(s) produced."""
    if odom:
        lay.put_odom(t)
    out = [lay.put_scan(t, scan(int(t * 1e9) if stamp_ns is None else stamp_ns))]
    out.append(lay.put_task(t + 0.002, np.array(a)))
    if lay.mode == "dynamic" and w is not None:
        out.append(lay.put_weights(t + 0.004, np.array(w)))
    return [c for c in out if c is not None]


# ----------------------------------------------------------------------------- parameters

@pytest.mark.parametrize("kw, word", [({"mode": "fast"}, "mode"), ({"weights_fallback": "zero"}, "weights_fallback"),
                                      ({"solver_fallback": "pray"}, "solver_fallback"),
                                      ({"scan_timeout_s": 0.0}, "scan_timeout_s"),
                                      ({"decel_v_mps2": math.nan}, "decel_v_mps2"),
                                      ({"weights_wait_s": 0.5}, "weights_wait_s=0.5: expected below velocity_timeout_s"),
                                      ({"pair_window_s": 0.6, "velocity_timeout_s": 0.3}, "pair_window_s")])
def test_invalid_parameters_are_refused_by_name(kw, word):
    with pytest.raises(ValueError, match=word):
        safety.validate_params(safety.SafetyParams(**kw))


@settings(max_examples=200, deadline=None)
@given(v_min=st.floats(-2.0, 2.0), v_max=st.floats(-2.0, 2.0), omega=st.floats(0.01, 5.0))
def test_every_robot_config_that_validates_stops_at_exactly_zero(v_min, v_max, omega):
    """The stop of the fault cases and of a refused plan is zero clipped to the velocity bounds: a
    config whose bounds exclude zero (v_min > 0 would drive on at v_min) is refused by name."""
    corners = [(0.0, 0.5), (-0.5, 0.0), (0.2, 0.5), (1e-9, 0.5), (-2.0, -1.0), (-0.5, -1e-9), (2.0, 2.0)]
    for lo, hi in [(v_min, v_max), *corners]:
        try:
            cfg = from_dict({"robot": {"v_min_mps": lo, "v_max_mps": hi, "omega_max_radps": omega}}, CFG)
        except ValueError as exc:
            assert lo > 0.0 or hi < 0.0 or hi <= lo, exc
            assert "v_min_mps" in str(exc) or "v_max_mps" in str(exc)
            continue
        assert lo <= 0.0 <= hi
        assert np.array_equal(safety.FallbackPolicy(cfg, safety.SafetyParams()).stop(), [0.0, 0.0])
        assert np.array_equal(_Bounds(cfg, 10).stop(), [0.0, 0.0])


def test_a_positive_v_min_is_refused_by_name():
    with pytest.raises(ValueError, match=r"robot.v_min_mps=0.2: expected <= 0 \(the shield must be able to stop\)"):
        from_dict({"robot": {"v_min_mps": 0.2}}, CFG)


@pytest.mark.parametrize("r0", [0.0, -1.0, 1e6, CFG.shield.r0_min / 2, CFG.shield.r0_max * 2])
@pytest.mark.parametrize("index", [0, 1])
def test_default_weights_r0_out_of_the_supervisor_range_is_refused(r0, index):
    """The weights fallback's R0 (r_v, r_ω) lies in [r0_min, r0_max] like any supervisor's: R0 = 0
    would turn the task's stop into a spin, 1e6 would accept a_RL unchanged."""
    w = list(CFG.shield.default_weights)
    w[index] = r0
    with pytest.raises(ValueError, match=r"shield.default_weights=.*r_v and r_ω \(the first two\) expected in"):
        from_dict({"shield": {"default_weights": w}}, CFG)
    for corner in (CFG.shield.r0_min, CFG.shield.r0_max):  # the range's ends are usable
        w[index] = corner
        assert from_dict({"shield": {"default_weights": w}}, CFG).shield.default_weights[index] == corner


# ----------------------------------------------------------------------------- fallback policy pieces

def test_task_command_non_finite_is_zero_and_out_of_bounds_is_clipped():
    for bad in ([math.nan, 0.1], [0.1, math.inf], [-math.inf, 0.0], [1.0]):
        a, why = safety.check_task(np.array(bad), CFG)
        assert why == "task_nonfinite" and np.all(a == 0)
    a, why = safety.check_task(np.array([3.0, -7.0]), CFG)
    assert why == "task_out_of_bounds" and a.tolist() == [CFG.robot.v_max_mps, -CFG.robot.omega_max_radps]


@pytest.mark.parametrize("a, named", [((1e9, 0.0), "v=1e+09 m/s"), ((0.56, 0.0), "v=0.56 m/s"),
                                      ((-0.06, 0.0), "v=-0.06 m/s"), ((0.2, -1.2), "ω=-1.2 rad/s"),
                                      ((0.2, 1.11), "ω=1.11 rad/s"), ((0.54, 1.09), None), ((-0.04, -1.05), None),
                                      ((0.5, 1.0), None)])
def test_a_task_command_more_than_10_percent_beyond_a_bound_warns_naming_it(a, named):
    """Clipped either way; beyond a bound by more than 10 % (of the bound, of the range for v_min = 0)
    the command is WARN and /diagnostics names the value (the bounds: v in [0, 0.5], ω in ±1)."""
    assert (R.v_min_mps, R.v_max_mps, R.omega_max_radps) == (0.0, 0.5, 1.0)
    sh = FakeShield(gain=1.0)
    lay = layer(primary=sh)
    (cmd,) = tick(lay, 0.0, a=a)
    np.testing.assert_allclose(sh.calls[-1][0], np.clip(a, [0.0, -1.0], [0.5, 1.0]))  # the shield gets it clipped
    level, msg, values = lay.diagnostics(0.01)
    if named is None:
        assert cmd.reasons == [] and level == safety.OK and values["fallback_task_out_of_bounds"] == 0
    else:
        assert cmd.reasons == ["task_out_of_bounds"] and cmd.level == safety.WARN and level == safety.WARN
        assert named in msg and "clipped" in msg and values["fallback_task_out_of_bounds"] == 1


@pytest.mark.parametrize("w, reason", [
    (None, "weights_missing"), ([1, 1, 0.2], "weights_wrong_length"), ([1, 1, 0.2, 0.2, 0.2, 0.2, 0.2], "weights_wrong_length"),
    ([1, math.nan, 0.2, 0.2, 0.2, 0.2], "weights_nonfinite"), ([1, 1, math.inf, 0.2, 0.2, 0.2], "weights_nonfinite"),
    ([1, 1, -0.1, 0.2, 0.2, 0.2], "weights_negative"), ([1e6, 1, 0.2, 0.2, 0.2, 0.2], "weights_out_of_range"),
    ([1, 1, 0.2, 5.0, 0.2, 0.2], "weights_out_of_range"), ([0.0, 1, 0.2, 0.2, 0.2, 0.2], "weights_out_of_range"),
    ([1, 1, 0.0, 0.2, 0.2, 0.2], "weights_out_of_range")])  # ω_j = 0 would switch an obstacle off
def test_bad_weights_are_named(w, reason):
    assert safety.check_weights(w, CFG) == (None, reason)


def test_weights_at_the_range_ends_in_float32_are_accepted_and_old_ones_are_stale():
    s = CFG.shield
    w = np.array([s.r0_min, s.r0_max, s.w_min, s.w_max, 0.5, 0.5], dtype=np.float32).astype(np.float64)
    got, why = safety.check_weights(w, CFG)
    assert why == "" and np.array_equal(got, w)
    assert safety.check_weights(w, CFG, age_s=0.6, timeout_s=0.5) == (None, "weights_stale")


def test_deceleration_ramp_respects_the_limits():
    pol = safety.FallbackPolicy(CFG, safety.SafetyParams(decel_v_mps2=1.0, decel_omega_radps2=2.0))
    a, steps = np.array([0.5, -1.0]), 0
    while not np.allclose(a, 0):
        b = pol.decelerate(a, 0.05)
        assert np.all(np.abs(b - a) <= np.array([1.0, 2.0]) * 0.05 + 1e-12)
        assert np.all(np.abs(b) <= np.abs(a) + 1e-12)
        a, steps = b, steps + 1
    assert steps == 10  # 0.5 m/s at 1 m/s² in 0.05 s steps


# ----------------------------------------------------------------------------- control ticks

def test_one_command_per_scan_with_the_supervisor_weights():
    sh = FakeShield()
    lay = layer(primary=sh)
    for k in range(5):
        out = tick(lay, k * DT)
        assert len(out) == 1 and out[0].decision == "optimal" and out[0].reasons == []
        np.testing.assert_allclose(out[0].action, [0.2, 0.1])
        np.testing.assert_allclose(sh.calls[-1][1], GOOD_W)
        assert lay.watchdog(k * DT + 0.1) is None  # healthy: the watchdog is silent
    lay.put_odom(1.0)
    assert lay.put_scan(1.0, scan(int(1e9))) is None  # a scan alone does not tick
    assert lay.put_weights(1.01, GOOD_W) is None
    assert lay.counts["commands"] == 5
    level, msg, values = lay.diagnostics(1.05)
    assert level == safety.OK and msg.startswith("ok") and values["fallbacks_total"] == 0


@pytest.mark.parametrize("w, reason", [([1, 1, 0.2], "weights_wrong_length"), ([1, math.nan, 0, 0, 0, 0], "weights_nonfinite"),
                                       ([1, 1, -1, 0, 0, 0], "weights_negative")])
def test_garbage_weights_fall_back_in_the_same_tick(w, reason):
    sh, tu = FakeShield(), FakeShield(gain=0.25)
    lay = layer(primary=sh, tuned=tu)
    (cmd,) = tick(lay, 0.0, w=w)
    assert cmd.reasons == [reason] and cmd.level == safety.WARN and cmd.decision == "optimal"
    np.testing.assert_allclose(sh.calls[-1][1], CFG.shield.default_weights)
    lay2 = layer(primary=FakeShield(), tuned=tu, weights_fallback="tuned")
    (cmd,) = tick(lay2, 0.0, w=w)
    assert cmd.decision == "tuned" and cmd.reasons == [reason]
    np.testing.assert_allclose(cmd.action, [0.1, 0.05])
    level, msg, values = lay.diagnostics(0.1)
    assert level == safety.WARN and values[f"fallback_{reason}"] == 1 and values["fallbacks_total"] == 1
    assert "default weights" in msg


def test_weights_that_stop_arriving_fall_back_after_the_wait_within_one_period():
    lay = layer(weights_wait_s=0.1, watchdog_rate_hz=20.0)
    tick(lay, 0.0)
    t = DT
    lay.put_odom(t)
    assert lay.put_scan(t, scan(1)) is None
    assert lay.put_task(t + 0.002, np.array([0.4, 0.0])) is None  # waits for the weights
    cmds = []
    for k in range(1, 10):  # the watchdog at 20 Hz
        c = lay.watchdog(t + 0.05 * k)
        if c is not None:
            cmds.append((0.05 * k, c))
    assert len(cmds) == 1
    after, cmd = cmds[0]
    assert 0.1 <= after < DT and cmd.reasons == ["weights_missing"] and cmd.decision == "optimal"


def test_task_command_nan_is_treated_as_zero():
    sh = FakeShield()
    lay = layer(primary=sh)
    (cmd,) = tick(lay, 0.0, a=(math.nan, 0.3))
    assert cmd.reasons == ["task_nonfinite"] and np.all(sh.calls[-1][0] == 0)


# ----------------------------------------------------------------------------- optimisation failures

def test_solver_failures_fall_back_to_tuned_then_stop():
    # exception → tuned
    lay = layer(primary=FakeShield(raises=True), tuned=FakeShield(gain=0.25))
    (cmd,) = tick(lay, 0.0)
    assert cmd.decision == "tuned" and cmd.reasons == ["solver_exception"]
    np.testing.assert_allclose(cmd.action, [0.1, 0.05])
    # not converged → tuned; tuned fails too → stop
    lay = layer(primary=FakeShield(status="fallback", reason="not converged"), tuned=FakeShield(raises=True))
    (cmd,) = tick(lay, 0.0)
    assert cmd.decision == "stop" and cmd.reasons == ["solver_not_converged", "solver_exception"]
    assert np.all(cmd.action == 0)
    # solver_fallback=stop
    lay = layer(primary=FakeShield(raises=True), solver_fallback="stop")
    (cmd,) = tick(lay, 0.0)
    assert cmd.decision == "stop" and cmd.reasons == ["solver_exception"]
    # a non-finite action is never published
    lay = layer(primary=FakeShield(action=[math.nan, 0.0]), solver_fallback="stop")
    (cmd,) = tick(lay, 0.0)
    assert cmd.reasons == ["solver_nonfinite"] and np.all(np.isfinite(cmd.action))


def test_a_solve_over_the_time_budget_is_not_used():
    clock = Clock()
    budget = CFG.shield.time_budget_s
    slow = FakeShield(delay_s=budget * 1.5, clock=clock)
    lay = layer(primary=slow, tuned=FakeShield(gain=0.25, delay_s=budget / 10, clock=clock), clock=clock)
    (cmd,) = tick(lay, 0.0)
    assert cmd.decision == "tuned" and cmd.reasons == ["solver_over_budget"]
    assert cmd.solve_s == pytest.approx(budget * 1.6)
    lay = layer("tuned", primary=FakeShield(delay_s=budget * 1.5, clock=clock), clock=clock)
    (cmd,) = tick(lay, 0.0)
    assert cmd.decision == "stop" and cmd.reasons == ["solver_over_budget"]


def test_tuned_infeasible_plan_is_published_with_its_reason():
    tu = FakeShield(gain=0.5, status="fallback", reason="infeasible: clearance cannot be kept")
    lay = layer("tuned", primary=tu)
    (cmd,) = tick(lay, 0.0)
    assert cmd.decision == "optimal" and cmd.reasons == ["tuned_infeasible"]
    np.testing.assert_allclose(cmd.action, [0.2, 0.1])


def test_passthrough_clips_and_ignores_weights():
    lay = layer("passthrough")
    (cmd,) = tick(lay, 0.0, a=(2.0, -5.0))
    assert cmd.decision == "passthrough" and cmd.action.tolist() == [CFG.robot.v_max_mps, -CFG.robot.omega_max_radps]


# ----------------------------------------------------------------------------- sources and the watchdog

def test_malformed_scan_and_stale_odom_stop_at_the_tick_with_error():
    lay = layer()
    lay.put_odom(0.0)
    assert lay.put_scan(0.0, scan(sectors=None)) is None
    lay.put_task(0.001, np.array([0.4, 0.0]))
    (cmd,) = [c for c in [lay.put_weights(0.002, GOOD_W)] if c]
    assert cmd.decision == "stop" and cmd.reasons == ["scan_invalid"] and cmd.level == safety.ERROR
    (cmd,) = tick(lay, 1.0, odom=False)  # last odom 1 s old
    assert cmd.decision == "stop" and cmd.reasons == ["odom_stale"] and np.all(cmd.action == 0)
    level, msg, values = lay.diagnostics(1.01)
    assert level == safety.ERROR and "odom" in msg and values["source_odom"] == "odom_stale"


def test_scan_that_stops_arriving_stops_the_robot_for_a_bounded_time():
    lay = layer(scan_timeout_s=0.5, stop_publish_duration_s=1.0, watchdog_rate_hz=20.0)
    t = 0.0
    for k in range(3):
        tick(lay, k * DT)
        t = k * DT
    last_scan = t
    published = []
    now = t
    while now < t + 3.0:
        now += 0.05
        lay.put_odom(now)
        c = lay.watchdog(now)
        if c is not None:
            published.append((now, c))
    first = published[0][0]
    assert last_scan + 0.5 < first <= last_scan + 0.5 + 0.05 + 1e-9  # within a watchdog period of the timeout
    assert all(c.decision == "stop" and c.reasons == ["scan_stale"] and np.all(c.action == 0) for _, c in published)
    assert published[-1][0] - first == pytest.approx(1.0, abs=0.051)  # then silent
    level, msg, _ = lay.diagnostics(now)
    assert level == safety.ERROR and "scan" in msg


def test_task_timeout_decelerates_within_limits_then_stops_then_silence():
    p = {"velocity_timeout_s": 0.5, "decel_v_mps2": 1.0, "decel_omega_radps2": 1.0, "stop_publish_duration_s": 0.5,
         "watchdog_rate_hz": 20.0}
    lay = layer("passthrough", **p)
    for k in range(3):
        tick(lay, k * DT, a=(0.5, 0.8))
    t_last_task = 2 * DT + 0.002
    out = []
    now = 2 * DT
    while now < 3.0:
        now = round(now + 0.05, 6)
        lay.put_odom(now)
        lay.put_scan(now, scan(int(now * 1e9)))  # the sensors keep going
        c = lay.watchdog(now)
        if c is not None:
            out.append((now, c.action.copy(), c.decision))
    assert t_last_task + 0.5 < out[0][0] <= t_last_task + 0.5 + 0.05 + 1e-9
    acts = np.array([a for _, a, _ in out])
    prev = np.array([0.5, 0.8])
    for a in acts:
        assert np.all(np.abs(prev - a) <= 0.05 * 1.0 + 1e-9) and np.all(np.abs(a) <= np.abs(prev) + 1e-12)
        prev = a
    assert all(d == "decelerate" for _, _, d in out)
    zero_at = next(t for t, a, _ in out if np.allclose(a, 0))
    assert zero_at - out[0][0] == pytest.approx(0.75, abs=0.051)  # 0.8 rad/s at 1 rad/s²
    assert out[-1][0] - zero_at == pytest.approx(0.5, abs=0.051)
    # silent now, but the diagnostics keep saying that the task command is missing
    assert "decelerate to zero" in lay.diagnostics(now)[1]  # this window: what was published
    lay.put_odom(now + 0.05)
    lay.put_scan(now + 0.05, scan(int((now + 0.05) * 1e9)))
    level, msg, values = lay.diagnostics(now + 0.1)  # the next window: nothing was published
    assert level == safety.WARN and "task:" in msg and "not commanding" in msg
    assert values["source_task"] == "task_stale"


def test_a_task_command_never_received_is_a_warning_not_ok():
    lay = layer("passthrough")
    for k in range(5):
        lay.put_odom(k * DT)
        assert lay.put_scan(k * DT, scan(int(k * DT * 1e9))) is None
    level, msg, _ = lay.diagnostics(1.0)
    assert level == safety.WARN and "task: no message received" in msg


def test_a_tick_whose_scan_grew_stale_waiting_for_the_task_command_stops():
    lay = layer("passthrough", scan_timeout_s=0.3)
    lay.put_odom(0.0)
    assert lay.put_scan(0.0, scan(0)) is None
    lay.put_odom(0.45)
    cmd = lay.put_task(0.45, np.array([0.5, 0.0]))  # e.g. slow inference: the scan is 0.45 s old
    assert cmd.decision == "stop" and cmd.reasons == ["scan_stale"] and np.all(cmd.action == 0)
    assert cmd.level == safety.ERROR and "0.45 s old" in cmd.detail


def test_a_scan_stamped_before_the_previous_one_stops_and_says_why():
    lay = layer("passthrough")
    (cmd,) = tick(lay, 0.0, stamp_ns=5_000_000_000)
    assert cmd.decision == "passthrough"
    (cmd,) = tick(lay, DT, stamp_ns=1_000_000_000)  # a second publisher on /scan, or a replay
    assert cmd.decision == "stop" and cmd.reasons == ["scan_invalid"]
    assert "before the 5.000 s of a recent scan" in cmd.detail
    (cmd,) = tick(lay, 2 * DT, stamp_ns=1_200_000_000)  # its next one: still before the live scans
    assert cmd.decision == "stop" and cmd.reasons == ["scan_invalid"]
    (cmd,) = tick(lay, 3 * DT, stamp_ns=5_200_000_000)  # the live lidar again
    assert cmd.decision == "passthrough"
    (cmd,) = tick(lay, 4 * DT, stamp_ns=5_200_000_000)  # the same stamp again (a repeated scan): usable
    assert cmd.decision == "passthrough"
    t = 4 * DT + lay.p.scan_timeout_s + 0.1  # the live source quiet for longer than scan_timeout_s:
    (cmd,) = tick(lay, t, stamp_ns=1_000_000)  # a restarted clock is taken
    assert cmd.decision == "passthrough"


def test_a_scan_stamped_far_from_the_clock_stops_when_the_check_is_on():
    """A frozen driver republishing its last scan (same stamp, fresh arrival) is caught by the
    stamp's age; off (0), as in simulation, the same scans drive."""
    def run(**params):
        lay = layer("passthrough", **params)
        out = []
        for k, age in enumerate((0.05, 0.25, 0.45, 0.65, -0.6, 0.1)):  # the driver froze at 0.05 s
            t = k * DT
            lay.put_odom(t)
            lay.put_scan(t, safety.ScanInput(np.array(OBST), "", 1_000_000_000, age))
            out.append(lay.put_task(t + 0.002, np.array([0.4, 0.2])))
        return out
    on = run(scan_stamp_max_age_s=0.5)
    assert [c.decision for c in on] == ["passthrough", "passthrough", "passthrough", "stop", "stop", "passthrough"]
    assert on[3].reasons == ["scan_invalid"] and "stamp 0.650 s behind the node's clock" in on[3].detail
    assert "0.600 s ahead of the node's clock" in on[4].detail  # unsynchronised clocks
    assert [c.decision for c in run()] == ["passthrough"] * 6
    lay = layer("passthrough", scan_stamp_max_age_s=0.5)  # sim time before any /clock: no check possible
    lay.put_odom(0.0)
    lay.put_scan(0.0, safety.ScanInput(np.array(OBST), "", 1_000_000_000, -1.0, clock_unset=True))
    cmd = lay.put_task(0.002, np.array([0.4, 0.2]))
    assert cmd.decision == "stop" and "clock is unset" in cmd.detail
    with pytest.raises(ValueError, match="scan_stamp_max_age_s"):
        safety.validate_params(safety.SafetyParams(scan_stamp_max_age_s=-1.0))


def test_refused_scans_do_not_keep_the_old_source_alive():
    """The window in which an earlier stamp is refused runs from the last *accepted* scan: a run
    of refused scans does not extend it, so a restarted clock is taken after scan_timeout_s."""
    lay = layer("passthrough", scan_timeout_s=0.3)
    (cmd,) = tick(lay, 0.0, stamp_ns=5_000_000_000)
    decisions = [tick(lay, t, stamp_ns=int(t * 1e9))[0].decision for t in (0.1, 0.2, 0.3, 0.4)]
    assert decisions == ["stop", "stop", "stop", "passthrough"]  # 0.4 s after the last accepted one


def test_a_scan_without_sectors_stops_even_without_a_problem_text():
    lay = layer("passthrough")
    lay.put_odom(0.0)
    lay.put_scan(0.0, safety.ScanInput(None, "", 0))
    cmd = lay.put_task(0.001, np.array([0.4, 0.0]))
    assert cmd.decision == "stop" and cmd.reasons == ["scan_invalid"] and "malformed scan" in cmd.detail


def test_nothing_is_published_before_the_loop_was_ever_active():
    lay = layer()
    for k in range(100):
        assert lay.watchdog(k * 0.05) is None
    level, msg, _ = lay.diagnostics(5.0)
    assert level == safety.ERROR and "scan: no message" in msg


def test_a_starved_watchdog_does_not_judge_at_once():
    lay = layer()
    tick(lay, 0.0)
    assert lay.watchdog(0.05) is None
    assert lay.watchdog(0.9) is None and lay.counts["watchdog_late"] == 1  # 0.85 s late
    cmd = lay.watchdog(0.95)
    assert cmd is not None and set(cmd.reasons) == {"scan_stale", "odom_stale"}


def test_a_watchdog_that_is_always_late_still_judges():
    """Sustained starvation: every call more than 3 periods after the last. One late call in a row
    is skipped (queued messages may be unseen), the next judges."""
    lay = layer()
    tick(lay, 0.0)
    cmds = [lay.watchdog(1.0 + k * 3.5 * lay.period_s) for k in range(6)]
    stops = [c for c in cmds if c is not None]
    assert stops and all(c.decision == "stop" and np.all(c.action == 0) for c in stops)
    assert lay.counts["watchdog_late"] == 3


@pytest.mark.parametrize("mode", ["dynamic", "tuned", "passthrough"])
def test_a_tick_never_drives_a_task_command_older_than_velocity_timeout(mode):
    """The process stalls 1.5 s with a tick pending (dynamic: waiting for its weights): the queued
    scan and odometry come first, so scan and odometry are fresh, but the task command the tick
    would pair with them is 1.5 s old. It is not driven: the tick ramps down (task_timeout, WARN)."""
    lay = layer(mode)
    cmds = tick(lay, 0.0, w=None) if mode == "dynamic" else []  # the tick waits for its weights
    assert not cmds
    if mode != "dynamic":  # the task command comes before the scan it answers, then the stall
        lay.put_odom(0.0)
        assert lay.put_task(0.0, np.array([0.4, 0.2])) is None
    lay.put_odom(1.5)
    out = [lay.put_scan(1.5, scan(int(1.5e9))), lay.watchdog(1.5), lay.watchdog(1.52)]
    cmds = [c for c in out if c is not None]
    assert cmds, "the stale pending tick must answer with a command"
    for c in cmds:
        assert "task_timeout" in c.reasons and c.decision in ("decelerate", "stop"), (c.decision, c.reasons)
        assert np.all(np.abs(c.action) <= np.abs(lay.policy.stop()) + 1e-12)  # last_action was zero: stays zero


# ----------------------------------------------------------------------------- episode boundaries, pairing

def test_reset_event_drops_the_warm_start():
    sh = FakeShield()
    lay = layer("tuned", primary=sh)
    tick(lay, 0.0, stamp_ns=100)
    lay.event(0.1, "collision", 2e-7)
    assert sh.resets == 0
    lay.event(0.1, "reset", 2e-7)
    assert sh.resets == 1 and lay.diagnostics(0.2)[2]["resets_total"] == 1


def test_a_task_command_older_than_the_scan_is_not_paired_with_it():
    lay = layer("passthrough")
    lay.put_odom(0.0)
    assert lay.put_task(0.0, np.array([0.3, 0.0])) is None
    assert lay.put_scan(0.1, scan(1)) is None  # the leftover command is older than this scan
    assert lay.counts["unpaired"] == 1
    assert lay.put_task(0.12, np.array([0.1, 0.0])).action[0] == pytest.approx(0.1)


def test_a_task_command_that_overtook_its_scan_is_paired_with_it():
    lay = layer("passthrough")
    lay.put_odom(0.0)
    assert lay.put_task(0.100, np.array([0.3, 0.0])) is None  # computed from the scan below, arrived first
    cmd = lay.put_scan(0.101, scan(1))
    assert cmd is not None and cmd.action[0] == pytest.approx(0.3) and lay.counts["unpaired"] == 0


def test_a_lidar_faster_than_the_weights_wait_does_not_keep_a_dead_supervisor_from_the_fallback():
    """20 Hz lidar, supervisor down: a scan every 50 ms (= weights_wait_s), the watchdog every 20 ms
    off their phase. The wait counts from when scan and task command were first in, and newer scans
    do not drop the command (before, each scan restarted the wait and the command was then dropped)."""
    lay = layer("dynamic")
    lay.put_odom(0.0)
    lay.put_scan(0.0, scan(0))
    assert lay.put_task(0.005, np.array([0.3, 0.0])) is None
    cmds = []
    for ms in range(1, 151):
        t = ms / 1000
        if ms % 50 == 0:
            lay.put_odom(t)
            cmds.append((ms, lay.put_scan(t, scan(ms * 1_000_000))))
        if ms % 20 == 10:
            cmds.append((ms, lay.watchdog(t)))
    cmds = [(ms, c) for ms, c in cmds if c is not None]
    assert [ms for ms, _ in cmds] == [70] and cmds[0][1].reasons == ["weights_missing"]
    np.testing.assert_allclose(cmds[0][1].action, [0.15, 0.0])  # the task command, behind the default weights
    assert lay.counts["unpaired"] == 0


def test_weights_later_than_the_wait_are_not_used_by_the_next_tick():
    """Lockstep: the supervisor answers one tick too late; its weights come after the fallback tick
    and before the next scan. The next tick uses its own weights, not those."""
    sh = FakeShield()
    lay = layer("dynamic", primary=sh)
    lay.put_odom(0.0)
    lay.put_scan(0.0, scan(0))
    lay.put_task(0.002, np.array([0.3, 0.0]))
    assert lay.watchdog(0.06).reasons == ["weights_missing"]
    late, own = [1, 1, 0.9, 0.9, 0.9, 0.9], [1, 1, 0.1, 0.1, 0.1, 0.1]
    assert lay.put_weights(0.08, np.array(late)) is None and lay.counts["unpaired"] == 1
    (cmd,) = tick(lay, 0.2, w=own, stamp_ns=200_000_000)
    assert cmd.reasons == [] and np.allclose(sh.calls[-1][1], own)


# ----------------------------------------------------------------------------- with the real shields

def test_real_shields_behind_the_layer_solve_and_stay_in_bounds():
    from dynshield_ros.core.shield import DynamicShield, TunedShield

    lay = safety.SafetyLayer(CFG, safety.SafetyParams(), DynamicShield(CFG), TunedShield(CFG))
    w_lo = CFG.shield.w_min
    (cmd,) = tick(lay, 0.0, a=(0.5, 0.0), w=[100, 100, w_lo, w_lo, w_lo, w_lo])
    assert cmd.decision == "optimal" and cmd.reasons == [] and cmd.result.status == "optimal"
    assert cmd.action[0] > 0.3 and abs(cmd.action[1]) < 0.1  # light obstacle weights, a heavy R0: close to a_RL
    _, _, values = lay.diagnostics(0.1)
    assert values["solve_ms_median"] > 0 and math.isfinite(values["solve_ms_p99"])


def test_the_optional_clearance_floor_hands_a_close_plan_to_the_tuned_shield_and_says_so():
    """shield.min_clearance_m (beyond the paper): a dynamic plan whose predicted gap falls below it is
    replaced by the tuned shield's plan, counted and named on /diagnostics; with the floor off the
    same inputs keep the dynamic plan."""
    from dynshield_ros.core.config import from_dict
    from dynshield_ros.core.shield import DynamicShield, TunedShield, obstacle_gaps

    ahead = np.array([[-4.0, 0.0], [0.0, -4.0], [0.34, 0.05], [0.0, 4.0]])  # gap 0.124 m now
    s = CFG.shield
    w = [s.r0_max, s.r0_max, s.w_min, s.w_min, s.w_min, s.w_min]
    free = DynamicShield(CFG).solve(np.array([0.5, 0.0]), ahead, np.array(w, dtype=float))
    closest = float(obstacle_gaps(free.trajectory[1:, :2], ahead, CFG.robot.radius_m).min())
    gap_now = float(np.linalg.norm(ahead[2])) - CFG.robot.radius_m
    floor = round(closest + 0.01, 3)  # a floor the free plan falls below, while standing still keeps it
    assert free.status == "optimal" and 0 < closest < floor < gap_now
    cfg = from_dict({"shield": {"min_clearance_m": floor, "time_budget_s": 1.0}}, CFG)  # a loaded machine: no budget fallback
    lay = safety.SafetyLayer(cfg, safety.SafetyParams(), DynamicShield(cfg), TunedShield(cfg))
    lay.put_odom(0.0)
    lay.put_scan(0.0, scan(0, ahead))
    lay.put_task(0.002, np.array([0.5, 0.0]))
    cmd = lay.put_weights(0.004, np.array(w))
    assert cmd.decision == "tuned" and cmd.reasons == ["plan_below_clearance"]
    gaps = obstacle_gaps(cmd.result.trajectory[1:, :2], ahead, CFG.robot.radius_m)
    assert gaps.min() >= cfg.shield.tuned_clearance_m - 1e-6
    level, msg, values = lay.diagnostics(0.1)
    assert level == safety.WARN and values["fallback_plan_below_clearance"] == 1 and "min_clearance_m" in msg
