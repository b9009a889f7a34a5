"""Once-per-tick input gate for the nodes of the control loop.

A node computes once per tick from several topics. Inputs are of two kinds:
- *per-tick* inputs (e.g. /scan and /odom for the task node): the node waits until each has
  delivered a message since its last output, so each output pairs the messages of one tick
  whatever order the topics arrive in. In lockstep one message per input and tick exists (the
  simulator repeats only a first observation that went unanswered), which makes the node graph
  deterministic (the parity test relies on it).
- *latest* inputs (e.g. /goal_pose): the newest message is used; it only has to exist.
Every input has a maximum age; `stale()` names the inputs that are missing or too old.
An input with a *default* is never stale: while it is missing or older than its max age it reads
as the default and does not hold the tick back (e.g. the last /cmd_vel as a_prev: none within its
timeout means the robot is not being driven, a_prev = 0); within its max age a per-tick one is
waited for as usual. Without it, a node whose per-tick input is the loop's own output could never
start the loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass
class _Slot:
    value: Any = None
    t: float = -math.inf
    fresh: bool = False


class TickSync:
    def __init__(self, per_tick: list[str], latest: list[str] | None = None,
                 max_age_s: dict[str, float] | None = None, defaults: dict[str, Any] | None = None):
        self.per_tick = list(per_tick)
        self.latest = list(latest or [])
        self.max_age_s = dict(max_age_s or {})
        self.slots = {name: _Slot() for name in self.per_tick + self.latest}
        self.defaults = dict(defaults or {})
        unknown = sorted(set(self.defaults) - set(self.slots))
        if unknown:
            raise ValueError(f"defaults for {unknown}: expected names of inputs {sorted(self.slots)}")

    def put(self, name: str, value: Any, now_s: float) -> None:
        s = self.slots[name]
        s.value, s.t, s.fresh = value, now_s, True

    def _too_old(self, name: str, now_s: float | None) -> bool:
        s = self.slots[name]
        return s.value is None or (now_s is not None and now_s - s.t > self.max_age_s.get(name, math.inf))

    def defaulted(self, now_s: float | None = None) -> list[str]:
        """Inputs with a default that read as it: missing, or older than their max age at `now_s`."""
        return [n for n in self.defaults if self._too_old(n, now_s)]

    def ready(self, now_s: float | None = None) -> bool:
        """All per-tick inputs delivered since the last take, and every latest input exists
        (inputs reading as their default count as delivered)."""
        dflt = self.defaulted(now_s)
        return all(self.slots[n].fresh or n in dflt for n in self.per_tick) and \
            all(self.slots[n].value is not None or n in dflt for n in self.latest)

    def take(self, now_s: float | None = None) -> dict[str, Any]:
        """The values of this tick; per-tick inputs must arrive anew before the next."""
        dflt = self.defaulted(now_s)
        for n in self.per_tick:
            self.slots[n].fresh = False
        return {n: self.defaults[n] if n in dflt else s.value for n, s in self.slots.items()}

    def age(self, name: str, now_s: float) -> float:
        return now_s - self.slots[name].t

    def stale(self, now_s: float) -> list[str]:
        """Inputs without a default that are missing or older than their max age."""
        return [n for n in self.slots if n not in self.defaults and self._too_old(n, now_s)]


class ScanDecimator:
    """Keeps a loop at its period with a faster lidar: a scan stamped less than
    `min_interval_ns` after the last one used is skipped. The same stamp again (a repeated scan)
    and an earlier one (a restarted clock) are used. 0 disables it."""

    def __init__(self, min_interval_ns: int):
        self.min_interval_ns = int(min_interval_ns)
        self.last_ns: int | None = None

    def skip(self, t_ns: int) -> bool:
        if self.min_interval_ns and self.last_ns is not None and 0 < t_ns - self.last_ns < self.min_interval_ns:
            return True
        self.last_ns = int(t_ns)
        return False


def tick_min_interval_ns(dt_s: float) -> int:
    """The decimation interval of a loop of period dt: 0.9·dt. Every lidar whose period divides dt
    gives exactly 1/dt (at dt = 0.2 s: 5, 10, 15, 20, 40 Hz), with 10% of dt for stamp jitter."""
    return int(round(0.9 * dt_s * 1e9))
