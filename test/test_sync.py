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
