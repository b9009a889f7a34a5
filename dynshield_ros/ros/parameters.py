"""Node parameters: the nodes' base class (integers accepted for doubles), descriptors with
ranges, the config sections declared as `section.key` parameters, and the lidar mounting
parameters."""
from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import inspect
import math
import os
from typing import Any, Iterable

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core import config as core_config
from ..core.config import Config
from .convert import LidarMount

# parameter → (default, description, range)
MOUNT_PARAMS = {
    "lidar_yaw_offset_rad": (0.0, "lidar mounting yaw in base_link", -3.1416, 3.1416),
    "lidar_offset_xy_m": ([0.0, 0.0], "lidar position [x, y] in base_link [m], each within ±2 m (the laser joint's "
                          "origin in the URDF); returns are re-centred on base_link"),
    "frames.scan": ("", "required frame_id of /scan (the frame the mounting values describe); empty: any"),
}


def _is_number(v: Any) -> bool:
    """A finite number (an integer too: `-p lidar_yaw_offset_rad:=0` is 0.0); not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _declared_type(value: Any, descriptor: ParameterDescriptor | None) -> Parameter.Type | None:
    """The type a declaration with this default (a value or a Parameter.Type) fixes; None for a
    dynamically typed one."""
    if descriptor is not None and descriptor.dynamic_typing:
        return None
    if isinstance(value, Parameter.Type):
        return value
    try:
        return Parameter.Type.from_parameter_value(value)
    except TypeError:
        return None


def as_double(param: Parameter, declared: Parameter.Type | None) -> Parameter:
    """`param` as a double (array) where it is an integer (array) and `declared` says double: ROS
    users write `-p scan_timeout_s:=0`, and rcl reads `0` as an integer. Anything else unchanged."""
    if declared == Parameter.Type.DOUBLE and param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if declared == Parameter.Type.DOUBLE_ARRAY and param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(x) for x in param.value])
    return param


class ParameterNode(Node):
    """The nodes' base: a Node whose double parameters take integer values, given at start-up
    (`--ros-args -p`, `--params-file`, parameter_overrides) or set later, and that names the
    values it was given but does not declare (`warn_undeclared_overrides`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.add_pre_set_parameters_callback(self._doubles_from_integers)

    def declare_parameters(self, namespace, parameters, ignore_override=False):
        for entry in parameters:
            if len(entry) < 2:
                continue
            name = f"{namespace}.{entry[0]}" if namespace else entry[0]
            given = self._parameter_overrides.get(name)
            if given is not None:
                self._parameter_overrides[name] = as_double(
                    given, _declared_type(entry[1], entry[2] if len(entry) > 2 else None))
        return super().declare_parameters(namespace, parameters, ignore_override)

    def undeclared_overrides(self, shared: Iterable[str] = ()) -> list[tuple[str, str | None]]:
        """(name, nearest declared name or None) of each value given to this node that it did not
        declare, so ignores; names in `shared` (a wildcard section's, meant for several nodes) left out."""
        declared = sorted(self._parameters)
        skip = set(shared)
        return [(n, nearest_name(n, declared)) for n in sorted(self._parameter_overrides)
                if n not in self._parameters and n not in skip]

    def warn_undeclared_overrides(self, shared: Iterable[str] = ()) -> list[str]:
        """Log one warning per undeclared override (see `undeclared_overrides`); returns them."""
        lines = []
        for name, near in self.undeclared_overrides(shared):
            hint = f"; did you mean {near!r}?" if near else ""
            lines.append(f"parameter {name!r} is not a parameter of {self.get_name()} and is ignored{hint} "
                         "(`dynshield params` lists them all)")
            self.get_logger().warning(lines[-1])
        return lines

    def _doubles_from_integers(self, params: list[Parameter]) -> list[Parameter]:
        out = []
        for prm in params:
            desc = self._descriptors.get(prm.name)
            declared = Parameter.Type(desc.type) if desc is not None and not desc.dynamic_typing else None
            out.append(as_double(prm, declared))
        return out


def nearest_name(name: str, declared: Iterable[str]) -> str | None:
    """The declared parameter name `name` was most likely meant to be: one with the same last part
    (`horizon` → `shield.horizon`), else the closest by difflib; None when nothing is close."""
    declared = list(declared)
    leaf = name.rsplit(".", 1)[-1]
    same_leaf = [d for d in declared if d.rsplit(".", 1)[-1] == leaf]
    if same_leaf:
        return difflib.get_close_matches(name, same_leaf, n=1, cutoff=0.0)[0]
    close = difflib.get_close_matches(name, declared, n=1, cutoff=0.6)
    if close:
        return close[0]
    by_leaf: dict[str, str] = {}
    for d in declared:
        by_leaf.setdefault(d.rsplit(".", 1)[-1], d)
    close = difflib.get_close_matches(leaf, list(by_leaf), n=1, cutoff=0.75)
    return by_leaf[close[0]] if close else None


def _ros_args(argv: Iterable[str]) -> list[str]:
    """The arguments inside `--ros-args … [--]` sections of a command line."""
    out, inside = [], False
    for a in argv:
        if a == "--ros-args":
            inside = True
        elif a == "--":
            inside = False
        elif inside:
            out.append(a)
    return out


def _file_names(tree: Any, wildcard: bool, out: dict[str, bool]) -> None:
    """Dotted parameter names of a ROS parameters file's (sub)tree → whether only wildcard
    sections (`/**`, `/**/node`) set them."""
    if not isinstance(tree, dict):
        return
    for key, sub in tree.items():
        if key == "ros__parameters":
            for name in _flat(sub):
                out[name] = out.get(name, True) and wildcard
        else:
            _file_names(sub, wildcard or "*" in str(key), out)


def _flat(tree: Any, prefix: str = "") -> list[str]:
    """Dotted names of a nested `ros__parameters` mapping ({"shield": {"horizon": 5}} → shield.horizon)."""
    if not isinstance(tree, dict):
        return [prefix[:-1]]
    return [n for k, v in tree.items() for n in _flat(v, f"{prefix}{k}.")]


def shared_parameter_names(argv: Iterable[str]) -> set[str]:
    """Names that a `--params-file` of the command line sets only in wildcard sections (`/**:`) and
    no `-p` sets: values meant for several nodes, not each of which declares every one (the
    robot profile gives all nodes `world.arena_size_m`). Unreadable files count as none."""
    import yaml  # noqa: PLC0415

    args = _ros_args(argv)
    explicit, only_wildcard = set(), {}
    for flag, value in zip(args, args[1:]):
        if flag in ("-p", "--param"):
            explicit.add(value.split(":=", 1)[0].rsplit(":", 1)[-1])
        elif flag == "--params-file":
            try:
                with open(value, encoding="utf-8") as f:
                    _file_names(yaml.safe_load(f), False, only_wildcard)
            except (OSError, yaml.YAMLError):
                continue
    return {n for n, wild in only_wildcard.items() if wild and n not in explicit}


def lidar_mount(values: dict) -> LidarMount:
    """A LidarMount from parameter values (missing ones: the defaults), checked as strictly as the
    nodes declare them; ValueError names a bad one."""
    v = {n: values.get(n, d[0]) for n, d in MOUNT_PARAMS.items()}
    xy, yaw, frame = v["lidar_offset_xy_m"], v["lidar_yaw_offset_rad"], v["frames.scan"]
    if not isinstance(xy, (str, bytes, dict)) and hasattr(xy, "__len__"):
        xy = list(xy)  # a list, or array.array('d') from a parameters file
    if not (isinstance(xy, list) and len(xy) == 2 and all(_is_number(c) and abs(c) <= 2.0 for c in xy)):
        raise ValueError(f"parameter lidar_offset_xy_m={xy!r}: expected [x, y] in metres, each within ±2 m")
    if not (_is_number(yaw) and abs(yaw) <= 3.1416):
        raise ValueError(f"parameter lidar_yaw_offset_rad={yaw!r}: expected radians within ±3.1416")
    if not isinstance(frame, str):
        raise ValueError(f"parameter frames.scan={frame!r}: expected a frame id (a string; empty: any)")
    return LidarMount(float(yaw), (float(xy[0]), float(xy[1])), frame)


def declare_lidar_mount(node) -> LidarMount:
    """Declare the mounting parameters on `node` and return them."""
    return lidar_mount({n: node.declare_parameter(n, d[0], describe(n, d[1], *d[2:])).value
                        for n, d in MOUNT_PARAMS.items()})




# ----- parameters --------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The one-line docstrings written under dataclass fields (used as parameter descriptions)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(getattr(b, "value", None), ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = b.value.value.strip()
    return docs


# Ranges for the ROS parameter descriptors (cross-field checks live in core.config.validate).
_RANGES = {
    "robot.radius_m": (0.01, 2.0), "robot.v_min_mps": (-2.0, 2.0), "robot.v_max_mps": (0.0, 5.0),
    "robot.omega_max_radps": (0.01, 10.0), "robot.dt_s": (0.01, 2.0),
    "lidar.n_beams": (4, 4000), "lidar.range_min_m": (0.0, 10.0), "lidar.range_max_m": (0.1, 100.0),
    "lidar.n_sectors": (1, 100), "lidar.noise_std_m": (0.0, 1.0), "lidar.dropout_prob": (0.0, 0.99),
    "world.max_steps": (1, 1_000_000), "world.stuck_steps": (1, 10_000),
    "world.goal_tolerance_m": (0.01, 5.0), "world.arena_size_m": (2.5, 100.0),
    "world.stuck_motion_m": (0.0, 1.0), "world.wall_thickness_m": (0.01, 2.0),
    "world.obstacle_height_m": (0.01, 10.0), "world.clearance_m": (0.0, 10.0),
    "world.min_goal_distance_m": (0.0, 100.0), "lidar.height_m": (0.01, 5.0),
    "shield.horizon": (2, 100), "shield.dist_eps_m": (1e-4, 1.0), "shield.w_max": (0.0, 1e4),
    "shield.w_min": (0.0, 1e4), "shield.min_clearance_m": (0.0, 1.0),
    "shield.time_budget_s": (1e-4, 1.0), "shield.tuned_clearance_m": (0.0, 2.0),
    "shield.weight_smoothing": (0.0, 0.99),
}


def describe(name: str, description: str, lo=None, hi=None, read_only: bool = True) -> ParameterDescriptor:
    """Read-only by default: every node reads its parameters once, at start-up, so a later `ros2
    param set` is refused ("read-only") rather than accepted and ignored."""
    d = ParameterDescriptor(name=name, description=description, read_only=read_only)
    if isinstance(lo, float) or isinstance(hi, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    elif lo is not None:
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def warn_if_smoothing_set(node, cfg: Config) -> None:
    """shield.weight_smoothing is declared with every shield setting but only supervisor_node
    applies it: a node that ignores it says so rather than seem to smooth."""
    if cfg.shield.weight_smoothing:
        node.get_logger().warn(f"shield.weight_smoothing={cfg.shield.weight_smoothing}: applied by supervisor_node, "
                               f"not by {node.get_name()}; set it there")


def default_config_files() -> list[str]:
    return [core_config.config_path(n) for n in ("sim.yaml", "shield.yaml")]


def declare_config(node, sections: Iterable[str] = core_config.SECTIONS) -> Config:
    """Declare `config_file` and every `section.key` parameter (with description and range),
    then build the validated Config: defaults ← config files ← parameters.

    Raises ValueError with the offending parameter named; the node should log it and exit.
    """
    files_param = node.declare_parameter(
        "config_files", [p for p in default_config_files() if os.path.exists(p)],
        describe("config_files", "YAML files overlaid on the built-in defaults, in order")).value
    cfg = core_config.load_config(*files_param)
    overrides: dict[str, dict[str, Any]] = {}
    for section in sections:
        values = getattr(cfg, section)
        cls = type(values)
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            name = f"{section}.{f.name}"
            default = getattr(values, f.name)
            if isinstance(default, tuple):
                default = [float(x) for x in default]
            lo_hi = _RANGES.get(name, (None, None))
            desc = describe(name, docs.get(f.name, ""), *lo_hi)
            try:
                value = node.declare_parameter(name, default, desc).value
            except Exception as exc:  # out of range or wrong type from --ros-args
                raise ValueError(f"parameter {name}: {exc}") from exc
            if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
                value = list(value)
            overrides.setdefault(section, {})[f.name] = value
    return core_config.from_dict(overrides, cfg)
