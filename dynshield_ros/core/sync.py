"""Once-per-tick input gate for the nodes of the control loop.

A node computes once per tick from several topics. Inputs are of two kinds:
- *per-tick* inputs (e.g. /scan and /odom for the task node): the node waits until each has
  delivered a message since its last output, so each output pairs the messages of one tick
  whatever order the topics arrive in. In lockstep one message per input and tick exists (the
  simulator repeats only a first observation that went unanswered), which makes the node graph
  deterministic (the parity test relies on it).
- *latest* inputs (e.g. /goal_pose): the newest message is used; it only has to exist.
Every input has a maximum age; `stale()` names the inputs that are missing or too old.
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
                 max_age_s: dict[str, float] | None = None):
        self.per_tick = list(per_tick)
        self.latest = list(latest or [])
        self.max_age_s = dict(max_age_s or {})
        self.slots = {name: _Slot() for name in self.per_tick + self.latest}

    def put(self, name: str, value: Any, now_s: float) -> None:
        s = self.slots[name]
        s.value, s.t, s.fresh = value, now_s, True

    def ready(self) -> bool:
        """All per-tick inputs delivered since the last take, and every latest input exists."""
        return all(self.slots[n].fresh for n in self.per_tick) and \
            all(self.slots[n].value is not None for n in self.latest)

    def take(self) -> dict[str, Any]:
        """The values of this tick; per-tick inputs must arrive anew before the next."""
        for n in self.per_tick:
            self.slots[n].fresh = False
        return {n: s.value for n, s in self.slots.items()}

    def age(self, name: str, now_s: float) -> float:
        return now_s - self.slots[name].t

    def stale(self, now_s: float) -> list[str]:
        """Inputs that are missing or older than their max age."""
        return [n for n, s in self.slots.items()
                if s.value is None or now_s - s.t > self.max_age_s.get(n, math.inf)]
