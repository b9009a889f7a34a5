"""Configuration dataclasses: the one place that holds every default number.

`config/*.yaml` mirrors these sections; `load_config` overlays a YAML file on the defaults and
rejects unknown keys or wrongly typed values with an error naming the key and what was expected.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import subprocess
from dataclasses import dataclass, field
from typing import Any, Mapping

import yaml


@dataclass(frozen=True)
class RobotConfig:
    radius_m: float = 0.22
    """Footprint radius used for collision checks and the shield's distance."""
    v_min_mps: float = 0.0
    """Lowest linear velocity the agents and shield may command."""
    v_max_mps: float = 0.5
    """Highest linear velocity the agents and shield may command."""
    omega_max_radps: float = 1.0
    """Angular velocity bound, symmetric: ω ∈ [−omega_max, omega_max]."""
    dt_s: float = 0.2
    """Control period (5 Hz)."""


@dataclass(frozen=True)
class LidarConfig:
    n_beams: int = 100
    """Beams of the adapted scan over 360° (DESIGN §4)."""
    range_min_m: float = 0.1
    """Returns closer than this are 'no return' in the simulator's lidar."""
    range_max_m: float = 5.0
    """Maximum range; the adapted scan is divided by it."""
    n_sectors: int = 4
    """M: sectors of the adapted scan, one obstacle point each."""
    noise_std_m: float = 0.0
    """Gaussian range noise of the simulated lidar."""
    dropout_prob: float = 0.0
    """Probability that a simulated beam reports no return (NaN)."""
    height_m: float = 0.2
    """Height of the simulated lidar's rays above the floor."""


@dataclass(frozen=True)
class WorldConfig:
    env: str = "env1"
    """Environment id: env1 (5 pillars), env2 (6 pillars + 6 L walls), env3 (8 + 8)."""
    arena_size_m: float = 9.0
    """Side of the walled square arena."""
    goal_tolerance_m: float = 0.3
    """A goal counts as reached when the robot centre is this close."""
    max_steps: int = 500
    """Episode time limit (truncation)."""
    stuck_steps: int = 30
    """Consecutive steps without moving that end an episode as stuck."""
    stuck_motion_m: float = 0.01
    """Moving less than this in one step counts as 'not moving'."""
    pillar_radius_m: tuple = (0.15, 0.35)
    """Range of pillar radii, sampled per pillar."""
    wall_length_m: tuple = (0.8, 1.6)
    """Range of L-wall leg lengths, sampled per leg."""
    wall_thickness_m: float = 0.1
    """Thickness of L-walls and of the arena walls."""
    obstacle_height_m: float = 0.5
    """Height of all obstacles."""
    clearance_m: float = 0.3
    """Minimum free space between obstacles and robot start or goal."""
    min_goal_distance_m: float = 1.5
    """Goals are sampled at least this far from the robot."""


@dataclass(frozen=True)
class ShieldConfig:
    horizon: int = 10
    """T: prediction steps (T·dt = 2 s)."""
    r_diag: tuple = (0.01, 0.01)
    """R = diag(r_v, r_ω): weight on a_1..a_{T-1}."""
    dist_eps_m: float = 0.05
    """ε of the obstacle barrier: ω/gap for gap ≥ ε, below ε its C² quadratic continuation, which
    keeps growing through contact (core/shield/formulation.py). gap = ‖p − o‖ − radius [m]."""
    barrier_margin_m: float = 0.0
    """The dynamic shield's barrier measures its gap from a circle this much wider than the
    footprint (the sector points are a coarse picture of walls and pillars); contact checks use
    the footprint itself."""
    r0_min: float = 0.01
    """Lower end of the supervisor's log-scale map to R0 entries."""
    r0_max: float = 100.0
    """Upper end of the supervisor's log-scale map to R0 entries."""
    w_min: float = 0.1
    """Lower end of the supervisor's map to obstacle weights ω_j ∈ [w_min, w_max]: > 0, so that no
    supervisor action can switch an obstacle off (0 only to reproduce the first shield generation)."""
    w_max: float = 1.0
    """Upper end of the supervisor's map to obstacle weights ω_j ∈ [w_min, w_max]."""
    w_scale: str = "linear"
    """Scale of the supervisor's map to obstacle weights: linear or log (log needs w_min > 0)."""
    check_scan_returns: bool = False
    """Also check the first action against every return of the scan, not only the sector points
    (beyond the paper; stop where the next step would touch one). Off in the comparison config,
    on in config/rosbot_xl.yaml."""
    min_clearance_m: float = 0.0
    """Optional hard floor (beyond the paper): a dynamic plan whose predicted gap falls below it is
    replaced by the tuned shield's plan, or a stop. 0: off; contact (gap ≤ 0) is always refused."""
    tuned_r0: tuple = (1.0, 1.0)
    """Fixed R0 of the tuned (hard-constraint) shield."""
    tuned_clearance_m: float = 0.1
    """δ of the tuned shield: obstacle centre distance ≥ radius + δ."""
    default_weights: tuple = (1.0, 1.0, 0.2, 0.2, 0.2, 0.2)
    """Fallback weights (r_v, r_ω, ω_1..ω_M) when the supervisor's are missing or invalid."""
    time_budget_s: float = 0.05
    """A solve slower than this is treated as a failure and falls back."""
    n_starts: int = 10
    """Initial guesses of the dynamic shield's multi-start Newton solver (warm start first)."""
    n_polish: int = 3
    """Dynamic shield: rounds of polish after the starts (the best plan's speed profile moved one
    step later / earlier, re-solved; repeated while it improves)."""
    tuned_n_starts: int = 4
    """Tuned shield: initial guesses of its multi-start barrier method (warm start first)."""
    tuned_n_starts_inside: int = 8
    """Tuned shield: initial guesses when an obstacle is inside the clearance (the OCP may be infeasible)."""
    tuned_mu0: float = 1e-2
    """Tuned shield: first barrier parameter μ of a cold start."""
    tuned_mu0_warm: float = 1e-3
    """Tuned shield: first barrier parameter μ of the warm start (shifted previous plan)."""
    weight_smoothing: float = 0.0
    """α of a low-pass on the supervisor's action before it becomes the dynamic shield's weights,
    a_f ← α·a_f + (1 − α)·a (R0 on its log scale, ω_j linear); 0: off, as in the paper and in
    training. Evaluation and the node graph only."""


@dataclass(frozen=True)
class Config:
    robot: RobotConfig = field(default_factory=RobotConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    extra: Mapping[str, Any] = field(default_factory=dict)
    """Sections this module does not type (e.g. `train`), kept verbatim for their owners."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


ENVIRONMENTS = ("env1", "env2", "env3")
SECTIONS = ("robot", "lidar", "world", "shield")
"""The typed config sections; every other top-level key goes to Config.extra."""


def typed_sections(data: Mapping[str, Any]) -> dict:
    """The robot/lidar/world/shield sections of a stored config (e.g. a run's config.json),
    without the sections other modules own (`train`, ...), ready for `from_dict`."""
    return {k: data[k] for k in SECTIONS if k in data}


def _coerce(section: str, key: str, default: Any, value: Any) -> Any:
    where = f"{section}.{key}"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"config {where}={value!r}: expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config {where}={value!r}: expected an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"config {where}={value!r}: expected a finite number")
        return float(value)
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(default):
            raise ValueError(f"config {where}={value!r}: expected a list of {len(default)} numbers")
        return tuple(_coerce(section, key, d, v) for d, v in zip(default, value))
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f"config {where}={value!r}: expected a string")
        return value
    return value


def _overlay(section: str, obj: Any, values: Mapping[str, Any]) -> Any:
    known = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in values.items():
        if key not in known:
            raise ValueError(
                f"config {section}.{key}: unknown key; expected one of {sorted(known)}")
        changes[key] = _coerce(section, key, getattr(obj, key), value)
    return dataclasses.replace(obj, **changes)


def validate(cfg: Config) -> Config:
    """Range checks that span fields. Raises ValueError naming the bad value."""
    r, l, w, s = cfg.robot, cfg.lidar, cfg.world, cfg.shield
    checks = [
        (r.radius_m > 0, f"robot.radius_m={r.radius_m}: expected > 0"),
        (r.v_max_mps > r.v_min_mps, f"robot.v_max_mps={r.v_max_mps}: expected > v_min_mps={r.v_min_mps}"),
        # every stop (fallback, watchdog, refused plan) is zero clipped to [v_min, v_max]: with
        # v_min > 0 (or v_max < 0) it would drive on at that bound into what made the shield stop
        (r.v_min_mps <= 0.0, f"robot.v_min_mps={r.v_min_mps}: expected <= 0 (the shield must be able to stop)"),
        (r.v_max_mps >= 0.0, f"robot.v_max_mps={r.v_max_mps}: expected >= 0 (the shield must be able to stop)"),
        (r.omega_max_radps > 0, f"robot.omega_max_radps={r.omega_max_radps}: expected > 0"),
        (r.dt_s > 0, f"robot.dt_s={r.dt_s}: expected > 0"),
        (l.n_beams >= l.n_sectors >= 1, f"lidar.n_beams={l.n_beams}, n_sectors={l.n_sectors}: expected n_beams >= n_sectors >= 1"),
        (l.n_beams % l.n_sectors == 0, f"lidar.n_beams={l.n_beams}: expected a multiple of n_sectors={l.n_sectors}"),
        (0 <= l.range_min_m < l.range_max_m, f"lidar.range_min_m={l.range_min_m}, range_max_m={l.range_max_m}: expected 0 <= min < max"),
        (l.noise_std_m >= 0, f"lidar.noise_std_m={l.noise_std_m}: expected >= 0"),
        (0 <= l.dropout_prob < 1, f"lidar.dropout_prob={l.dropout_prob}: expected in [0, 1)"),
        (w.env in ENVIRONMENTS, f"world.env={w.env!r}: expected one of {list(ENVIRONMENTS)}"),
        (w.arena_size_m > 2, f"world.arena_size_m={w.arena_size_m}: expected > 2"),
        (w.max_steps >= 1, f"world.max_steps={w.max_steps}: expected >= 1"),
        (w.stuck_steps >= 1, f"world.stuck_steps={w.stuck_steps}: expected >= 1"),
        (w.goal_tolerance_m > 0, f"world.goal_tolerance_m={w.goal_tolerance_m}: expected > 0"),
        (w.stuck_motion_m >= 0, f"world.stuck_motion_m={w.stuck_motion_m}: expected >= 0"),
        (0 < w.pillar_radius_m[0] <= w.pillar_radius_m[1],
         f"world.pillar_radius_m={list(w.pillar_radius_m)}: expected 0 < min <= max"),
        (0 < w.wall_length_m[0] <= w.wall_length_m[1],
         f"world.wall_length_m={list(w.wall_length_m)}: expected 0 < min <= max"),
        (w.wall_thickness_m > 0, f"world.wall_thickness_m={w.wall_thickness_m}: expected > 0"),
        (w.obstacle_height_m > 0, f"world.obstacle_height_m={w.obstacle_height_m}: expected > 0"),
        (w.clearance_m >= 0, f"world.clearance_m={w.clearance_m}: expected >= 0"),
        (w.min_goal_distance_m >= 0, f"world.min_goal_distance_m={w.min_goal_distance_m}: expected >= 0"),
        (l.height_m > 0, f"lidar.height_m={l.height_m}: expected > 0"),
        (2 <= s.horizon <= 100, f"shield.horizon={s.horizon}: expected 2 to 100"),
        (min(s.r_diag) >= 0, f"shield.r_diag={s.r_diag}: expected >= 0"),
        (s.dist_eps_m > 0, f"shield.dist_eps_m={s.dist_eps_m}: expected > 0"),
        (0 < s.r0_min < s.r0_max, f"shield.r0_min={s.r0_min}, r0_max={s.r0_max}: expected 0 < min < max"),
        (0 <= s.w_min <= s.w_max, f"shield.w_min={s.w_min}, w_max={s.w_max}: expected 0 <= w_min <= w_max"),
        (s.w_scale in ("linear", "log"), f"shield.w_scale={s.w_scale!r}: expected 'linear' or 'log'"),
        (s.w_scale == "linear" or s.w_min > 0, f"shield.w_scale='log' with w_min={s.w_min}: expected w_min > 0"),
        (0 <= s.barrier_margin_m < 1.0, f"shield.barrier_margin_m={s.barrier_margin_m}: expected in [0, 1) m"),
        (s.min_clearance_m >= 0, f"shield.min_clearance_m={s.min_clearance_m}: expected >= 0"),
        (len(s.default_weights) == 2 + l.n_sectors, f"shield.default_weights has {len(s.default_weights)} values: expected 2 + n_sectors = {2 + l.n_sectors}"),
        (len(s.default_weights) != 2 + l.n_sectors
         or all(s.w_min <= w <= s.w_max for w in s.default_weights[2:]),
         f"shield.default_weights={list(s.default_weights)}: obstacle weights expected in [w_min, w_max] = "
         f"[{s.w_min}, {s.w_max}]"),
        (len(s.default_weights) != 2 + l.n_sectors
         or all(s.r0_min <= w <= s.r0_max for w in s.default_weights[:2]),
         f"shield.default_weights={list(s.default_weights)}: r_v and r_ω (the first two) expected in "
         f"[r0_min, r0_max] = [{s.r0_min}, {s.r0_max}]"),
        (s.time_budget_s > 0, f"shield.time_budget_s={s.time_budget_s}: expected > 0"),
        (s.n_starts >= 1, f"shield.n_starts={s.n_starts}: expected >= 1"),
        (s.n_polish >= 0, f"shield.n_polish={s.n_polish}: expected >= 0"),
        (s.tuned_n_starts >= 1, f"shield.tuned_n_starts={s.tuned_n_starts}: expected >= 1"),
        (s.tuned_n_starts_inside >= 1, f"shield.tuned_n_starts_inside={s.tuned_n_starts_inside}: expected >= 1"),
        (s.tuned_mu0 > 0, f"shield.tuned_mu0={s.tuned_mu0}: expected > 0"),
        (s.tuned_mu0_warm > 0, f"shield.tuned_mu0_warm={s.tuned_mu0_warm}: expected > 0"),
        (0 <= s.weight_smoothing <= 0.99, f"shield.weight_smoothing={s.weight_smoothing}: expected in [0, 0.99]"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"invalid config: {msg}")
    return cfg


def from_dict(data: Mapping[str, Any] | None, base: Config | None = None) -> Config:
    """Overlay a nested mapping {section: {key: value}} on `base` (defaults if None)."""
    cfg = base or Config()
    data = dict(data or {})
    typed = {}
    extra = dict(cfg.extra)
    for section, values in data.items():
        if section in SECTIONS:
            if not isinstance(values, Mapping):
                raise ValueError(f"config {section}: expected a mapping, got {values!r}")
            typed[section] = _overlay(section, getattr(cfg, section), values)
        else:  # train:, sac:, …: merged key by key, so an experiment file names only what it changes
            extra[section] = _merge(extra.get(section), values)
    return validate(dataclasses.replace(cfg, **typed, extra=extra))


def _merge(base: Any, over: Any) -> Any:
    """`over` laid on `base`, recursively where both are mappings."""
    if isinstance(base, Mapping) and isinstance(over, Mapping):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base.get(k), v)
        return out
    return over


def share_dir() -> str:
    """The installed share/dynshield_ros (colcon/pip) or the source tree root."""
    try:
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415

        return get_package_share_directory("dynshield_ros")
    except Exception:  # not installed through ament: use the source checkout
        return os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def config_path(name: str) -> str:
    """Path of config/<name> in the source tree if present, else in the installed share dir."""
    src = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "config", name)
    if os.path.exists(src):
        return src
    return os.path.join(share_dir(), "config", name)


def overlay_file(path: str, base: Config) -> Config:
    """`base` overlaid with one YAML config file; ValueError naming the file if it is not one."""
    with open(path, encoding="utf-8") as f:
        try:
            data = yaml.safe_load(f) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f"config file {path}: not valid YAML ({exc})") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"config file {path}: expected a mapping at top level, got {type(data).__name__}")
    return from_dict(data, base)


def load_config(*paths: str, overrides: Mapping[str, Any] | None = None) -> Config:
    """Defaults, then each YAML file in order, then `overrides`; validated."""
    cfg = Config()
    for path in paths:
        cfg = overlay_file(path, cfg)
    if overrides:
        cfg = from_dict(overrides, cfg)
    return cfg


def default_config(env: str | None = None) -> Config:
    """config/sim.yaml + config/shield.yaml (+ train.yaml if present), optionally for `env`."""
    paths = [config_path(n) for n in ("sim.yaml", "shield.yaml", "train.yaml")]
    cfg = load_config(*[p for p in paths if os.path.exists(p)])
    if env is not None:
        cfg = from_dict({"world": {"env": env}}, cfg)
    return cfg


# what a run's outputs change, not the code it runs: edits there do not make the version -dirty
DATA_DIRS = ("results", "policies", "docs")


@functools.lru_cache(maxsize=1)
def code_version(path: str | None = None) -> str:
    """`git describe` of the source tree, with -dirty when a tracked file outside DATA_DIRS differs
    from the commit, or the package version outside a checkout. Asked once per process (a trainer
    asks when it is made): later edits of the tree are not the code it runs."""
    here = path or os.path.dirname(os.path.abspath(__file__))
    try:
        def git(*args: str) -> subprocess.CompletedProcess:
            return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=5)

        out = git("describe", "--always", "--abbrev=12")
        if out.returncode == 0 and out.stdout.strip():
            status = git("status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                         *[f":(top,exclude){d}" for d in DATA_DIRS])
            dirty = status.returncode != 0 or bool(status.stdout.strip())
            return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    from .. import __version__  # noqa: PLC0415

    return __version__
