"""The fail-safe layer around the MPC shield (issue 3 item 5), in pure Python: no ROS.

`shield_node` converts messages to arrays and hands them to a `SafetyLayer`; what to publish, and
why, is decided here so that every rule can be tested without ROS. Organised like Nav2's
collision_monitor, in three named pieces that the layer only combines:

- **sources** (`Source`): each input owns its timeout and validity. /scan and /odom missing,
  stale or malformed → stop (ERROR), also at a tick whose scan grew stale waiting for the task
  command; a scan stamped before one received in the last `scan_timeout_s` (a second publisher
  on /scan, a replay) is malformed, and so is one stamped more than `scan_stamp_max_age_s` from
  the node's clock where that is set (a frozen driver that repeats its last scan); /task/cmd_vel
  older than `velocity_timeout_s` (also the one a tick would pair with its scan) → decelerate to
  zero within the deceleration limits (WARN), like Nav2's velocity_smoother, and WARN on
  /diagnostics for as long as it stays missing.
- **optimisation** (`GuardedShield`): one shield solve with its failure modes — an exception, a
  non-finite action, the dynamic shield's own fallback (no start converged), the tuned shield's
  solver failure, or a solve slower than `shield.time_budget_s` — turned into the fallback chain
  tuned shield → stop. An unsolved action is never returned.
- **fallback policy** (`check_task`, `check_weights`, `FallbackPolicy`): a non-finite task
  command is treated as zero; one beyond a velocity bound is clipped to it, and WARNed about,
  naming the value, when it is beyond by more than `TASK_BOUND_TOL`; weights missing, stale, of the wrong length, non-finite, negative
  or outside the supervisor's ranges → `weights_fallback` (the config's default weights or the
  tuned shield); the stop and the deceleration ramp; how long the watchdog keeps publishing.

Timing. A control tick runs when the tick's per-tick inputs have arrived (core.sync.TickSync):
scan and task command, plus the supervisor's weights in `dynamic` mode. So in lockstep exactly one
command goes out per scan message. If scan and task are in but the weights are not within
`weights_wait_s` (counted from when both were first in, whatever newer scans a faster lidar brings
meanwhile), the watchdog runs the tick with the weights fallback; weights that come after it and
before the next scan answer that tick and are dropped (counted as `unpaired`). The watchdog
(`watchdog()`, called at `watchdog_rate_hz`) publishes only while something is wrong — never
while the loop is healthy — and only for a bounded time (`stop_publish_duration_s`, as Nav2's
stop_pub_timeout), and only once the loop has been active (a command published or a task
command received): a node that never drove the robot has nothing to stop.

Pairing. The task command and the weights carry no stamp; they are computed from a scan, so they
belong to the newest scan. Topics race, so one may reach this node a little before that scan does;
one that arrived more than `pair_window_s` before the newest scan is a leftover of an earlier tick
(a scan was lost) and is not paired with it (counted as `unpaired`), unless it waits for its
weights. Known limitation: with a lidar faster than the loop, a task command that overtakes its
own scan while a scan the task node skipped waits here is paired with that skipped scan, one lidar
period older; timing alone cannot tell it from a slow task node, only a stamped command could.

Episode boundaries (simulation). The simulator publishes no scan for the state that ends an
episode (nothing acts on it, as in the in-process loop); the next scan is the reset observation.
On "reset" (/episode/events) the shield's warm start is dropped, as the trainer does.

All times are seconds of a monotonic clock passed in by the caller; velocities are (v [m/s],
ω [rad/s]) in base_link.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import Config
from .pipeline import PassthroughResult, shield_step
from .sync import TickSync

OK, WARN, ERROR = 0, 1, 2
"""Levels, numerically those of diagnostic_msgs/DiagnosticStatus."""
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}

MODES = ("dynamic", "tuned", "passthrough")
WEIGHTS_FALLBACKS = ("default_weights", "tuned")
SOLVER_FALLBACKS = ("tuned", "stop")

# Every reason a published command can carry, with its level (diagnostics count each one).
REASONS = {
    "scan_missing": ERROR, "scan_stale": ERROR, "scan_invalid": ERROR,
    "odom_missing": ERROR, "odom_stale": ERROR, "odom_invalid": ERROR,
    "task_timeout": WARN, "task_nonfinite": WARN, "task_out_of_bounds": WARN,
    "weights_missing": WARN, "weights_stale": WARN, "weights_wrong_length": WARN,
    "weights_nonfinite": WARN, "weights_negative": WARN, "weights_out_of_range": WARN,
    "solver_exception": WARN, "solver_not_converged": WARN, "solver_failure": WARN,
    "solver_over_budget": WARN, "solver_nonfinite": WARN, "tuned_infeasible": WARN,
    "plan_contact": WARN, "plan_below_clearance": WARN,
}


@dataclass(frozen=True)
class SafetyParams:
    """The node's own parameters (the shield's are in Config.shield)."""

    mode: str = "dynamic"
    """dynamic (supervisor weights, paper Eq. mpc_mod), tuned (hard constraints, Eq. mpc) or passthrough (a_RL clipped)."""
    scan_timeout_s: float = 0.5
    """/scan older than this (or missing, or malformed) → stop, ERROR."""
    odom_timeout_s: float = 0.5
    """/odom older than this (or missing, or non-finite) → stop, ERROR."""
    velocity_timeout_s: float = 0.5
    """/task/cmd_vel older than this → decelerate to zero within the limits, WARN."""
    weights_timeout_s: float = 0.5
    """/shield/weights older than this at a tick → weights_fallback, WARN."""
    weights_wait_s: float = 0.05
    """How long a tick waits for the supervisor's weights once scan and task command are in."""
    weights_fallback: str = "default_weights"
    """Weights missing or invalid: default_weights (shield.default_weights) or tuned (the tuned shield)."""
    solver_fallback: str = "tuned"
    """Solver failure or over budget: tuned (the tuned shield, then stop) or stop."""
    decel_v_mps2: float = 2.5
    """Deceleration limit of v when the task command times out (Nav2 velocity_smoother default)."""
    decel_omega_radps2: float = 3.2
    """Deceleration limit of ω when the task command times out."""
    pair_window_s: float = 0.05
    """A task command or weights may arrive up to this long before the scan they answer."""
    scan_stamp_max_age_s: float = 0.0
    """A scan stamped more than this before (or after) the node's clock is malformed: a frozen lidar driver repeating its last scan, a replay, unsynchronised clocks. 0: off (the simulator's stamps are sim time)."""
    stop_publish_duration_s: float = 2.0
    """After a fault, the watchdog publishes zero velocity this long, then stays silent."""
    watchdog_rate_hz: float = 50.0
    """Rate of the watchdog that detects stale inputs and late weights between ticks."""


RANGES: dict[str, tuple[float, float]] = {
    "scan_timeout_s": (0.01, 60.0), "odom_timeout_s": (0.01, 60.0), "velocity_timeout_s": (0.01, 60.0),
    "weights_timeout_s": (0.01, 60.0), "weights_wait_s": (0.0, 10.0), "decel_v_mps2": (0.01, 100.0),
    "decel_omega_radps2": (0.01, 100.0), "stop_publish_duration_s": (0.0, 3600.0),
    "watchdog_rate_hz": (1.0, 1000.0), "pair_window_s": (0.0, 1.0), "scan_stamp_max_age_s": (0.0, 60.0),
}
CHOICES: dict[str, tuple[str, ...]] = {"mode": MODES, "weights_fallback": WEIGHTS_FALLBACKS,
                                       "solver_fallback": SOLVER_FALLBACKS}


def validate_params(p: SafetyParams) -> SafetyParams:
    """Raises ValueError naming the parameter, the bad value and what is expected."""
    for name, choices in CHOICES.items():
        if getattr(p, name) not in choices:
            raise ValueError(f"parameter {name}={getattr(p, name)!r}: expected one of {list(choices)}")
    for name, (lo, hi) in RANGES.items():
        v = getattr(p, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"parameter {name}={v!r}: expected a number in [{lo}, {hi}]")
    for name in ("weights_wait_s", "pair_window_s"):  # a tick would wait until its task command is stale
        if getattr(p, name) >= p.velocity_timeout_s:
            raise ValueError(f"parameter {name}={getattr(p, name)!r}: expected below velocity_timeout_s="
                             f"{p.velocity_timeout_s!r} (a tick that waits that long drives a stale task command)")
    return p


# ----------------------------------------------------------------------------- sources

class Source:
    """One input's freshness and validity: missing, invalid (last message bad) or stale."""

    def __init__(self, name: str, timeout_s: float):
        self.name, self.timeout_s = name, float(timeout_s)
        self.t = -math.inf
        self.problem = ""

    def put(self, now: float, problem: str = "") -> None:
        """A message arrived at `now`; `problem` says why it is unusable ("" when valid)."""
        self.t, self.problem = now, problem

    def age(self, now: float) -> float:
        return now - self.t

    def fault(self, now: float) -> tuple[str, str] | None:
        """(reason code, text) of what is wrong, or None."""
        if self.t == -math.inf:
            return f"{self.name}_missing", f"{self.name}: no message received"
        if self.problem:
            return f"{self.name}_invalid", f"{self.name}: {self.problem}"
        if now - self.t > self.timeout_s:
            return f"{self.name}_stale", f"{self.name}: {now - self.t:.2f} s old > {self.timeout_s:.2f} s"
        return None


@dataclass
class ScanInput:
    """What the node extracted from one LaserScan."""

    sectors: np.ndarray | None
    """(M, 2) sector obstacle points [m] in base_link, or None for a malformed scan."""
    problem: str = ""
    """Why the scan is malformed ("" when valid)."""
    stamp_ns: int | None = None
    """header.stamp of the scan (stamps the published command, plan and markers)."""
    stamp_age_s: float | None = None
    """The node's clock minus header.stamp when the scan came (None: not known)."""
    clock_unset: bool = False
    """The node's clock read zero (use_sim_time without /clock yet): the age means nothing."""
    points: np.ndarray | None = None
    """(K, 2) every return of the scan in base_link (core.scan.scan_points), for the shields'
    first-action contact check; None: the sector points only."""


def stamp_age_problem(age_s: float | None, max_age_s: float, clock_unset: bool = False) -> str:
    """Why a scan of this stamp age is refused under `scan_stamp_max_age_s` = max_age_s ("": it is
    not; 0 or an unknown age: no check)."""
    if not max_age_s or age_s is None:
        return ""
    if clock_unset:
        return "the node's clock is unset (use_sim_time without /clock?): the scan's stamp cannot be checked"
    if abs(age_s) <= max_age_s:
        return ""
    where = f"{age_s:.3f} s behind" if age_s > 0 else f"{-age_s:.3f} s ahead of" if age_s < 0 else "not comparable to"
    return (f"stamp {where} the node's clock (expected within ±{max_age_s:g} s, scan_stamp_max_age_s): "
            "a frozen driver, a replay or unsynchronised clocks")


# ----------------------------------------------------------------------------- fallback policy

TASK_BOUND_TOL = 0.1
"""A task command beyond a velocity bound by more than this fraction of the bound (of the range
where the bound is 0) is reported ('task_out_of_bounds', WARN), not only clipped: the agents map
into the bounds, so a command far outside them is a wrong unit or a broken publisher."""


def task_bound_excess(vel: np.ndarray, cfg: Config) -> str:
    """The finite (v [m/s], ω [rad/s]) task command's components beyond their bounds by more than
    TASK_BOUND_TOL, in words naming the value and the bounds; "" when there is none."""
    r = cfg.robot
    out = []
    for name, unit, x, lo, hi in (("v", "m/s", vel[0], r.v_min_mps, r.v_max_mps),
                                  ("ω", "rad/s", vel[1], -r.omega_max_radps, r.omega_max_radps)):
        span = hi - lo
        if x > hi + TASK_BOUND_TOL * (abs(hi) or span) or x < lo - TASK_BOUND_TOL * (abs(lo) or span):
            out.append(f"{name}={float(x):.6g} {unit} outside [{lo:g}, {hi:g}]")
    return f"task command {', '.join(out)} (more than {TASK_BOUND_TOL:.0%} beyond, clipped)" if out else ""


def check_task(vel: Any, cfg: Config) -> tuple[np.ndarray, str]:
    """a_RL cleaned for the shield: non-finite or mis-shaped → zero ('task_nonfinite'), then clipped
    to the action bounds (the agents map into them; a command outside is clipped, not refused;
    'task_out_of_bounds' when it is beyond a bound by more than TASK_BOUND_TOL)."""
    r = cfg.robot
    a = np.asarray(vel, dtype=np.float64).reshape(-1)
    reason = ""
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        a, reason = np.zeros(2), "task_nonfinite"
    elif task_bound_excess(a, cfg):
        reason = "task_out_of_bounds"
    return np.array([min(max(a[0], r.v_min_mps), r.v_max_mps),
                     min(max(a[1], -r.omega_max_radps), r.omega_max_radps)]), reason


def check_weights(values: Any, cfg: Config, age_s: float = 0.0, timeout_s: float = math.inf,
                  rel_tol: float = 1e-5) -> tuple[np.ndarray | None, str]:
    """The supervisor's weights (r_v, r_ω, ω_1..ω_M) if usable, else (None, reason code).

    Usable: 2 + M finite values, R0 in [r0_min, r0_max] and ω_j in [w_min, w_max] (the ranges of the
    supervisor's action map, with a relative tolerance for the float32 of the message), not older
    than `timeout_s`.
    """
    if values is None:
        return None, "weights_missing"
    if age_s > timeout_s:
        return None, "weights_stale"
    s, m = cfg.shield, cfg.lidar.n_sectors
    w = np.asarray(values, dtype=np.float64).reshape(-1)
    if w.shape != (2 + m,):
        return None, "weights_wrong_length"
    if not np.all(np.isfinite(w)):
        return None, "weights_nonfinite"
    if np.any(w < 0):
        return None, "weights_negative"
    r0, om = w[:2], w[2:]
    if np.any(r0 < s.r0_min * (1 - rel_tol)) or np.any(r0 > s.r0_max * (1 + rel_tol)) \
            or np.any(om > s.w_max * (1 + rel_tol) + 1e-12) or np.any(om < s.w_min * (1 - rel_tol) - 1e-12):
        return None, "weights_out_of_range"
    return w, ""


class FallbackPolicy:
    """The commands of the fault cases: stop (zero clipped to the bounds) and the deceleration ramp."""

    def __init__(self, cfg: Config, p: SafetyParams):
        r = cfg.robot
        self.lo = np.array([r.v_min_mps, -r.omega_max_radps])
        self.hi = np.array([r.v_max_mps, r.omega_max_radps])
        self.decel = np.array([p.decel_v_mps2, p.decel_omega_radps2])

    def clip(self, a: np.ndarray) -> np.ndarray:
        return np.clip(a, self.lo, self.hi)

    def stop(self) -> np.ndarray:
        return self.clip(np.zeros(2))

    def decelerate(self, last: np.ndarray, dt_s: float) -> np.ndarray:
        """One step of the ramp from `last` toward stop, each component by at most decel·dt."""
        target = self.stop()
        step = self.decel * max(dt_s, 0.0)
        return self.clip(last + np.clip(target - last, -step, step))


# ----------------------------------------------------------------------------- optimisation

@dataclass
class Solve:
    """What the guarded shield returns: always a finite action inside the bounds."""

    action: np.ndarray
    result: Any
    """The ShieldResult (or PassthroughResult) whose action is used; None for a stop."""
    status: str
    """"optimal", "passthrough", "tuned" (fallback shield used) or "stop"."""
    reasons: list[str]
    solve_s: float
    """Wall time of all solver calls of this tick."""
    detail: str = ""
    """The shield's own words for a refused plan (plan_contact, plan_below_clearance)."""


class GuardedShield:
    """The optimisation piece: the configured shield, and the chain tuned shield → stop when it fails.

    `primary` is DynamicShield, TunedShield or None (passthrough); `tuned` is a TunedShield or None.
    """

    def __init__(self, cfg: Config, mode: str, primary, tuned, solver_fallback: str, policy: FallbackPolicy,
                 clock=None):
        import time

        self.cfg, self.mode, self.primary, self.tuned = cfg, mode, primary, tuned
        self.solver_fallback = solver_fallback
        self.policy = policy
        self.budget_s = cfg.shield.time_budget_s
        self.clock = clock or time.perf_counter

    def reset(self) -> None:
        """Forget the warm starts (new episode)."""
        for s in {id(s): s for s in (self.primary, self.tuned) if s is not None}.values():
            s.reset()

    def _try(self, shield, is_tuned: bool, a_rl, obstacles, weights, points=None) -> tuple[Any, str, float, str]:
        """One solver call → (result or None, failure reason or 'tuned_infeasible' or '', seconds,
        the shield's own words for a refused plan or '')."""
        t0 = self.clock()
        try:
            res = shield_step(shield, a_rl, obstacles, None if is_tuned else weights, self.cfg, points)
        except Exception:  # noqa: BLE001 — any solver error is a solver failure, never a crash
            return None, "solver_exception", self.clock() - t0, ""
        dt = self.clock() - t0
        a = np.asarray(res.action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            return None, "solver_nonfinite", dt, ""
        if dt > self.budget_s:
            return None, "solver_over_budget", dt, ""
        if res.status == "fallback":
            if res.reason.startswith(("contact", "clearance")):
                code = "plan_contact" if res.reason.startswith("contact") else "plan_below_clearance"
                return None, code, dt, res.reason
            if is_tuned and res.reason.startswith("infeasible"):
                return res, "tuned_infeasible", dt, ""  # the defined minimum-violation plan
            return None, "solver_failure" if is_tuned else "solver_not_converged", dt, ""
        return res, "", dt, ""

    def solve(self, a_rl: np.ndarray, obstacles: np.ndarray, weights: np.ndarray | None,
              use_tuned: bool = False, points: np.ndarray | None = None) -> Solve:
        """a_RL (2,) clean; obstacles (M, 2) finite; weights (2+M,) valid or None (tuned/passthrough);
        points (K, 2) every scan return, or None."""
        reasons: list[str] = []
        total = 0.0
        if self.mode == "passthrough":
            shield, is_tuned = None, False
        elif use_tuned or self.mode == "tuned":
            shield, is_tuned = self.tuned if self.mode != "tuned" else self.primary, True
        else:
            shield, is_tuned = self.primary, False
        res, why, dt, refusal = self._try(shield, is_tuned, a_rl, obstacles, weights, points)
        total += dt
        if why:
            reasons.append(why)
        used_fallback_shield = use_tuned
        if res is None and not is_tuned and self.solver_fallback == "tuned" and self.tuned is not None:
            res, why, dt, refused_too = self._try(self.tuned, True, a_rl, obstacles, None, points)
            refusal = refused_too or refusal
            total += dt
            if why:
                reasons.append(why)
            used_fallback_shield = True
        if res is None:
            return Solve(self.policy.stop(), None, "stop", reasons, total, refusal)
        action = self.policy.clip(np.asarray(res.action, dtype=np.float64).reshape(2))
        if isinstance(res, PassthroughResult):
            status = "passthrough"
        else:
            status = "tuned" if used_fallback_shield else "optimal"
        return Solve(action, res, status, reasons, total, refusal)


# ----------------------------------------------------------------------------- the layer

@dataclass
class Command:
    """One /cmd_vel to publish, with everything the diagnostics and RViz topics need."""

    action: np.ndarray
    """(2,) (v, ω), finite, inside the bounds."""
    decision: str
    """optimal | passthrough | tuned | stop | decelerate."""
    reasons: list[str]
    level: int
    source: str
    """tick (a control tick) or watchdog."""
    result: Any = None
    obstacles: np.ndarray | None = None
    solve_s: float = 0.0
    scan_stamp_ns: int | None = None
    scan_received: float | None = None
    detail: str = ""


class RollingStats:
    """Median / p99 / max of the last `n` samples."""

    def __init__(self, n: int = 1000):
        self.x: deque = deque(maxlen=n)

    def add(self, v: float) -> None:
        self.x.append(float(v))

    def summary(self, scale: float = 1.0) -> dict[str, float]:
        if not self.x:
            return {"median": math.nan, "p99": math.nan, "max": math.nan}
        a = np.asarray(self.x) * scale
        return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class SafetyLayer:
    """Combines sources, optimisation and fallback policy; the node calls it with arrays.

    put_scan / put_odom / put_task / put_weights / event → a Command to publish or None;
    watchdog(now) → a Command or None; diagnostics(now) → (level, message, values).
    """

    def __init__(self, cfg: Config, params: SafetyParams, primary=None, tuned=None, perf_clock=None):
        self.cfg, self.p = cfg, validate_params(params)
        self.mode = params.mode
        self.policy = FallbackPolicy(cfg, params)
        self.shield = GuardedShield(cfg, self.mode, primary, tuned, params.solver_fallback, self.policy, perf_clock)
        if self.mode == "dynamic" and params.weights_fallback == "tuned" and tuned is None:
            raise ValueError("weights_fallback='tuned' needs a tuned shield")
        self.sources = {"scan": Source("scan", params.scan_timeout_s), "odom": Source("odom", params.odom_timeout_s),
                        "task": Source("task", params.velocity_timeout_s),
                        "weights": Source("weights", params.weights_timeout_s)}
        per_tick = ["scan", "task"] + (["weights"] if self.mode == "dynamic" else [])
        self.sync = TickSync(per_tick)
        self.default_weights = np.asarray(cfg.shield.default_weights, dtype=np.float64)
        self.period_s = 1.0 / params.watchdog_rate_hz
        # state
        self.engaged = False
        self.fault_since: float | None = None
        self.stopped_at: float | None = None   # when the ramp reached zero
        self.last_action = self.policy.stop()
        self.last_watchdog: float | None = None
        self.skipped_late = False  # the last watchdog call came late and judged nothing
        self.weights_wait_since: float | None = None  # scan and task command in, the weights not yet
        self.weights_owed = False  # a tick ran without its weights; no new scan since
        # what the diagnostics report
        self.counts: dict[str, int] = {"ticks": 0, "commands": 0, "watchdog_commands": 0, "fallbacks": 0,
                                       "unpaired": 0, "resets": 0, "watchdog_late": 0}
        self.reason_counts = {r: 0 for r in REASONS}
        self.solve_stats, self.latency_stats = RollingStats(), RollingStats()
        self.overhead_stats, self.scan_to_cmd_stats = RollingStats(), RollingStats()
        self.window_level = OK
        self.window_notes: dict[str, str] = {}
        self.last_decision = "none"
        self.last_reasons: list[str] = []
        self.scan_high_water: tuple[int, float] | None = None

    # ----- inputs -------------------------------------------------------------------------------
    def put_scan(self, now: float, scan: ScanInput) -> Command | None:
        hw = self.scan_high_water  # (newest stamp used, when it came)
        why = stamp_age_problem(scan.stamp_age_s, self.p.scan_stamp_max_age_s, scan.clock_unset)
        if scan.sectors is not None and why:
            scan = ScanInput(None, why, scan.stamp_ns, scan.stamp_age_s, scan.clock_unset)
        if scan.sectors is not None and scan.stamp_ns is not None:
            if hw is not None and scan.stamp_ns < hw[0] and now - hw[1] <= self.p.scan_timeout_s:
                # older than a scan of the last scan_timeout_s: a second publisher on /scan, or a replay
                scan = ScanInput(None, f"stamp {scan.stamp_ns * 1e-9:.3f} s is before the {hw[0] * 1e-9:.3f} s "
                                       "of a recent scan (a second publisher?)", scan.stamp_ns)
            else:  # newer, or the newest one's source has gone quiet (a restarted clock)
                self.scan_high_water = (scan.stamp_ns, now)
        self.sources["scan"].put(now, (scan.problem or "malformed scan") if scan.sectors is None else "")
        self.sync.put("scan", scan, now)
        self.weights_owed = False  # weights from now on answer this scan
        return self._maybe_tick(now)

    def put_odom(self, now: float, problem: str = "") -> None:
        self.sources["odom"].put(now, problem)

    def put_task(self, now: float, vel: Any) -> Command | None:
        self.engaged = True
        self.sources["task"].put(now)
        self.sync.put("task", vel, now)
        return self._maybe_tick(now)

    def put_weights(self, now: float, values: Any) -> Command | None:
        self.sources["weights"].put(now)
        if self.mode != "dynamic":
            return None
        if self.weights_owed and not self.sync.slots["scan"].fresh:
            self.weights_owed = False  # the late answer of the tick that went on without it
            self.counts["unpaired"] += 1
            return None
        self.sync.put("weights", values, now)
        return self._maybe_tick(now)

    def event(self, now: float, kind: str, sim_time_s: float | None = None) -> None:
        """/episode/events: "reset" drops the shield's warm start."""
        if kind == "reset":
            self.shield.reset()
            self.counts["resets"] += 1

    def reset(self) -> None:
        self.shield.reset()

    # ----- the control tick ---------------------------------------------------------------------
    def _unpair_leftovers(self) -> None:
        """A task command or weights that arrived before the newest scan belong to an earlier tick."""
        sl = self.sync.slots
        if not sl["scan"].fresh:
            return
        for n in self.sync.per_tick[1:]:
            if n == "task" and self.weights_wait_since is not None:
                continue  # this tick's command, waiting for its weights: a faster lidar's scans go on
            if sl[n].fresh and sl[n].t < sl["scan"].t - self.p.pair_window_s:
                sl[n].fresh = False
                self.counts["unpaired"] += 1

    def _maybe_tick(self, now: float) -> Command | None:
        self._unpair_leftovers()
        if not self.sync.ready():
            sl = self.sync.slots
            if self.mode == "dynamic" and self.weights_wait_since is None and sl["scan"].fresh and sl["task"].fresh:
                self.weights_wait_since = now
            return None
        return self._tick(now, self.sync.take(), with_weights=True)

    def _tick(self, now: float, values: dict, with_weights: bool) -> Command:
        self.counts["ticks"] += 1
        self.weights_wait_since = None
        self.weights_owed = self.mode == "dynamic" and not with_weights
        scan: ScanInput = values["scan"]
        received = self.sync.slots["scan"].t
        # the tick's scan is the newest (put_scan updates both); it may have waited for the task command
        faults = [f for f in (self.sources["scan"].fault(now), self.sources["odom"].fault(now)) if f]
        if faults:
            cmd = Command(self.policy.stop(), "stop", [f[0] for f in faults], ERROR, "tick",
                          scan_stamp_ns=scan.stamp_ns, scan_received=received, detail="; ".join(f[1] for f in faults))
            self._note_fault(now)
            return self._emit(cmd)
        task = self.sources["task"].fault(now)
        if task:  # the command waited past velocity_timeout_s (for its weights, or in a starved process)
            cmd = Command(self.policy.decelerate(self.last_action, self.cfg.robot.dt_s), "decelerate", ["task_timeout"],
                          WARN, "tick", scan_stamp_ns=scan.stamp_ns, scan_received=received, detail=task[1])
            self._note_fault(now)
            return self._emit(cmd)
        reasons: list[str] = []
        a_rl, why = check_task(values["task"], self.cfg)
        excess = task_bound_excess(np.asarray(values["task"], dtype=np.float64).reshape(-1), self.cfg) \
            if why == "task_out_of_bounds" else ""
        if why:
            reasons.append(why)
        weights, use_tuned = None, False
        if self.mode == "dynamic":
            w_val = values.get("weights") if with_weights else None
            weights, why = check_weights(w_val, self.cfg, self.sources["weights"].age(now), self.p.weights_timeout_s)
            if why:
                reasons.append(why)
                if self.p.weights_fallback == "tuned":
                    use_tuned = True
                else:
                    weights = self.default_weights
        s = self.shield.solve(a_rl, scan.sectors, weights, use_tuned, scan.points)
        reasons += s.reasons
        level = max([REASONS[r] for r in reasons], default=OK)
        cmd = Command(s.action, s.status, reasons, level, "tick", s.result, scan.sectors, s.solve_s,
                      scan.stamp_ns, received, detail="; ".join(d for d in (s.detail, excess) if d))
        self.solve_stats.add(s.solve_s)
        self.fault_since = self.stopped_at = None  # a healthy tick ends any fault episode
        return self._emit(cmd)

    # ----- the watchdog -------------------------------------------------------------------------
    def watchdog(self, now: float) -> Command | None:
        """Called at watchdog_rate_hz: the weights deadline of a pending tick, and the fault commands."""
        late = self.last_watchdog is not None and now - self.last_watchdog > 3.0 * self.period_s
        dt = self.period_s if self.last_watchdog is None else min(now - self.last_watchdog, 3.0 * self.period_s)
        self.last_watchdog = now
        if late and not self.skipped_late:  # this process was starved: messages may be queued unseen,
            self.counts["watchdog_late"] += 1  # judge them next time; a second late call in a row judges
            self.skipped_late = True
            return None
        self.skipped_late = False
        sl = self.sync.slots
        if self.mode == "dynamic" and sl["scan"].fresh and sl["task"].fresh and not sl["weights"].fresh \
                and self.weights_wait_since is not None and now - self.weights_wait_since >= self.p.weights_wait_s:
            # counted from when scan and task command were first both in: a lidar faster than the
            # wait would otherwise restart it with every scan and the shield would never command
            return self._tick(now, self.sync.take(), with_weights=False)
        faults = [f for f in (self.sources["scan"].fault(now), self.sources["odom"].fault(now)) if f]
        task = self.sources["task"].fault(now)
        if not faults and not task:
            self.fault_since = self.stopped_at = None
            return None
        if not self.engaged:
            return None
        self._note_fault(now)
        if faults:
            if now - self.fault_since > self.p.stop_publish_duration_s:
                return None
            return self._emit(Command(self.policy.stop(), "stop", [f[0] for f in faults], ERROR, "watchdog",
                                      detail="; ".join(f[1] for f in faults)))
        # only the task command is missing: ramp down, then hold zero for the bounded time
        stop = self.policy.stop()
        if np.allclose(self.last_action, stop):
            self.stopped_at = now if self.stopped_at is None else self.stopped_at
            if now - self.stopped_at > self.p.stop_publish_duration_s:
                return None
            action = stop
        else:
            action = self.policy.decelerate(self.last_action, dt)
        return self._emit(Command(action, "decelerate", ["task_timeout"], WARN, "watchdog",
                                  detail=task[1]))

    def _note_fault(self, now: float) -> None:
        if self.fault_since is None:
            self.fault_since = now

    # ----- bookkeeping --------------------------------------------------------------------------
    def _emit(self, cmd: Command) -> Command:
        a = np.asarray(cmd.action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):  # cannot happen; never publish it anyway
            a = self.policy.stop()
        cmd.action = self.policy.clip(a)
        self.engaged = True
        self.last_action = cmd.action.copy()
        self.counts["commands"] += 1
        if cmd.source == "watchdog":
            self.counts["watchdog_commands"] += 1
        if cmd.reasons or cmd.decision in ("stop", "decelerate", "tuned"):
            self.counts["fallbacks"] += 1
        for r in cmd.reasons:
            self.reason_counts[r] += 1
            self.window_notes[r] = self._describe(r, cmd)
        self.window_level = max(self.window_level, cmd.level)
        self.last_decision, self.last_reasons = cmd.decision, list(cmd.reasons)
        return cmd

    def _describe(self, reason: str, cmd: Command) -> str:
        """One human-readable line per reason: what was wrong → what was published."""
        if reason.startswith("weights_"):
            then = "tuned shield" if self.p.weights_fallback == "tuned" else "default weights"
            return f"{reason.replace('_', ' ', 1)} → {then}"
        if REASONS[reason] == ERROR or reason == "task_timeout":
            text = next((d for d in cmd.detail.split("; ") if d.startswith(reason.split("_")[0])), reason)
            return f"{text} → {'decelerate to zero' if reason == 'task_timeout' else 'stop'}"
        if reason == "task_out_of_bounds":
            text = next((d for d in cmd.detail.split("; ") if d.startswith("task command")), reason)
            return f"{text} → {cmd.decision}"
        if reason in ("plan_contact", "plan_below_clearance") and cmd.detail:
            return f"{reason.replace('_', ' ')} ({cmd.detail.split('; ')[0]}) → {cmd.decision}"
        return f"{reason.replace('_', ' ')} → {cmd.decision}"

    def record_latency(self, cmd: Command, in_node_s: float, now: float) -> None:
        """The node's measurement: callback entry → /cmd_vel published, and scan receipt → published."""
        if cmd.source != "tick":
            return
        self.latency_stats.add(in_node_s)
        self.overhead_stats.add(max(in_node_s - cmd.solve_s, 0.0))
        if cmd.scan_received is not None:
            self.scan_to_cmd_stats.add(now - cmd.scan_received)

    def diagnostics(self, now: float) -> tuple[int, str, dict[str, Any]]:
        """(level, message, key → value) of the last window; starts a new window."""
        state = [f for f in (self.sources["scan"].fault(now), self.sources["odom"].fault(now)) if f]
        task = self.sources["task"].fault(now)  # after the bounded stop the watchdog is silent; say so here
        level = max(self.window_level, ERROR if state else OK, WARN if task else OK)
        notes = dict(self.window_notes)
        for code, text in state:
            notes.setdefault(code, text)
        if task:
            notes.setdefault("task_timeout", f"{task[1]} → not commanding the robot")
        msg = "; ".join(notes.values()) if notes else f"ok: {self.mode} shield"
        solve, lat = self.solve_stats.summary(1e3), self.latency_stats.summary(1e3)
        over, s2c = self.overhead_stats.summary(1e3), self.scan_to_cmd_stats.summary(1e3)
        values: dict[str, Any] = {
            "mode": self.mode, "weights_fallback": self.p.weights_fallback, "solver_fallback": self.p.solver_fallback,
            "solve_ms_median": solve["median"], "solve_ms_p99": solve["p99"], "solve_ms_max": solve["max"],
            "in_node_ms_median": lat["median"], "in_node_ms_p99": lat["p99"],
            "overhead_ms_median": over["median"], "overhead_ms_p99": over["p99"],
            "scan_to_cmd_ms_median": s2c["median"], "scan_to_cmd_ms_p99": s2c["p99"],
            "fallbacks_total": self.counts["fallbacks"],
            **{f"fallback_{r}": n for r, n in self.reason_counts.items()},
            **{f"{k}_total": v for k, v in self.counts.items() if k != "fallbacks"},
            **{f"age_{n}_s": s.age(now) for n, s in self.sources.items()},
            **{f"source_{n}": (s.fault(now) or ("ok",))[0] for n, s in self.sources.items()
               if n in ("scan", "odom", "task") or self.mode == "dynamic"},
            "last_decision": self.last_decision, "last_reasons": ",".join(self.last_reasons) or "-",
        }
        self.window_level, self.window_notes = OK, {}
        return level, msg, values
