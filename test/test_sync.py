"""core.sync.TickSync: per-tick and latest inputs, max ages, defaults."""
import pytest

from dynshield_ros.core.sync import TickSync


def test_per_tick_inputs_must_arrive_anew_and_latest_ones_only_exist():
    s = TickSync(["scan", "odom"], ["goal"], {"odom": 0.5})
    s.put("scan", 1, 0.0)
    s.put("odom", 2, 0.0)
    assert not s.ready(0.0)  # no goal yet
    s.put("goal", 3, 0.0)
    assert s.ready(0.0) and s.take(0.0) == {"scan": 1, "odom": 2, "goal": 3}
    s.put("scan", 4, 0.1)
    assert not s.ready(0.1)  # odom has not come anew
    s.put("odom", 5, 0.1)
    assert s.ready(1.0) and s.stale(1.0) == ["odom"]


def test_an_input_with_a_default_reads_as_it_while_missing_or_too_old():
    s = TickSync(["scan", "cmd"], [], {"cmd": 1.0}, defaults={"cmd": 0})
    s.put("scan", "s0", 0.0)
    assert s.ready(0.0) and s.defaulted(0.0) == ["cmd"]  # the loop's own output cannot hold back its start
    assert s.take(0.0) == {"scan": "s0", "cmd": 0} and s.stale(0.0) == []
    s.put("cmd", "c0", 0.1)
    s.put("scan", "s1", 0.2)
    assert s.take(0.2) == {"scan": "s1", "cmd": "c0"}
    s.put("scan", "s2", 0.4)
    assert not s.ready(0.4)  # a fresh answer is waited for while the last one is within its max age
    assert s.ready(1.2) and s.take(1.2) == {"scan": "s2", "cmd": 0}  # none for > 1 s: the default
    with pytest.raises(ValueError, match="defaults for \\['odom'\\]"):
        TickSync(["scan"], [], {}, defaults={"odom": 0})


def test_scan_decimator_keeps_the_period_and_uses_repeats_and_restarts():
    from dynshield_ros.core.sync import ScanDecimator, tick_min_interval_ns

    d = ScanDecimator(tick_min_interval_ns(0.2))
    ms = 1_000_000
    used = [t for t in (0, 100 * ms, 199 * ms, 300 * ms, 300 * ms, 401 * ms) if not d.skip(t)]
    assert used == [0, 199 * ms, 401 * ms]  # 199 ms: within the jitter allowance of 0.2 s
    d = ScanDecimator(tick_min_interval_ns(0.2))
    assert [d.skip(t) for t in (0, 100 * ms, 200 * ms, 200 * ms, 250 * ms, 50 * ms)] == \
        [False, True, False, False, True, False]  # the same stamp again, and a restarted clock, are used
    assert not any(ScanDecimator(0).skip(t) for t in (0, 1, 2))


def test_an_answer_that_overtook_its_scan_waits_for_it_while_a_skipped_scan_is_unused():
    """10 Hz lidar, 5 Hz loop: the task node skipped the scan at 0.1 s; its command from the 0.2 s
    scan reaches this node before that scan does."""
    s = TickSync(["scan", "task"], lead="scan", answers=["task"], pair_window_s=0.05, lead_min_interval_s=0.18)
    s.put("scan", "s0", 0.0, 0.0)
    s.put("task", "a0", 0.004)
    assert s.ready(0.004) and s.take(0.004) == {"scan": "s0", "task": "a0"}
    s.put("scan", "s1", 0.1, 0.1)  # skipped upstream
    s.put("task", "a2", 0.203)  # overtook s2
    assert not s.ready(0.203) and s.hold_until(0.203) == pytest.approx(0.253)
    s.put("scan", "s2", 0.205, 0.2)
    assert s.ready(0.205) and s.take(0.205) == {"scan": "s2", "task": "a2"}
    # the scan never comes: after the window the tick pairs with what it has
    s.put("scan", "s3", 0.3, 0.3)
    s.put("task", "a4", 0.403)
    assert not s.ready(0.43) and s.ready(0.454) and s.take(0.454)["scan"] == "s3"


def test_no_hold_for_the_answers_own_scan_or_when_no_newer_scan_is_due():
    s = TickSync(["scan", "task"], lead="scan", answers=["task"], pair_window_s=0.05, lead_min_interval_s=0.18)
    s.put("scan", "s0", 0.0, 0.0)
    s.put("task", "a0", 0.004)
    assert s.take(0.004)
    s.put("scan", "s1", 0.1, 0.1)  # skipped upstream
    s.put("scan", "s2", 0.2, 0.2)
    s.put("task", "a2", 0.26)  # a slow task node answering s2 before s3 comes
    assert s.hold_until(0.26) is None and s.ready(0.26) and s.take(0.26)["scan"] == "s2"
    s.put("scan", "s3", 0.3, 0.3)  # the task node ticks on every scan (tick_at_dt off)
    s.put("task", "a3", 0.305)
    assert s.hold_until(0.305) is None and s.take(0.305)["scan"] == "s3"
    s.put("scan", "s3", 0.5, 0.3)  # the same stamp again (a repeated observation) is no skipped scan
    s.put("task", "a3'", 0.6)
    assert s.ready(0.6)
    # without a lead nothing is held, and the lead and answers must be per-tick inputs
    t = TickSync(["scan", "task"])
    t.put("scan", "s0", 0.0), t.put("scan", "s1", 0.1), t.put("task", "a", 0.2)
    assert t.ready(0.2)
    with pytest.raises(ValueError, match="expected per-tick inputs"):
        TickSync(["scan"], ["task"], lead="scan", answers=["task"])
