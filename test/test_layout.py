"""The package's layers (DESIGN §2): core computes without ROS, ros converts, nodes are thin, cli
is the command; imports go one way and never in a circle (function-level imports included)."""
import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "dynshield_ros"
LAYERS = ("core", "ros", "nodes", "cli")
ALLOWED = {"core": {"core"}, "ros": {"core", "ros"}, "nodes": {"core", "ros", "nodes"},
           "cli": {"core", "ros", "nodes", "cli"}}
ROS_PACKAGES = {"rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "nav_msgs", "diagnostic_msgs",
                "builtin_interfaces", "rcl_interfaces", "rosgraph_msgs", "mcap", "mcap_ros2"}


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in PKG.rglob("*.py"):
        parts = path.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _resolve(module: str, path: pathlib.Path, node: ast.ImportFrom) -> list[str]:
    """The dynshield_ros modules an ImportFrom names (a package's submodules where it imports them)."""
    if node.level:
        package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    names = [f"{base}.{a.name}" for a in node.names]
    return [n for n in names if n in MODULES] or ([base] if base in MODULES else [])


def imports(module: str) -> tuple[set[str], set[str]]:
    """(dynshield_ros modules, other top-level packages) that `module` imports anywhere in it."""
    path = MODULES[module]
    inner, outer = set(), set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                (inner if a.name in MODULES else outer).add(a.name if a.name in MODULES else a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            if node.level or (node.module or "").startswith("dynshield_ros"):
                inner.update(_resolve(module, path, node))
            else:
                outer.add((node.module or "").split(".")[0])
    inner.discard(module)
    return inner, outer


def layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_every_module_sits_in_a_layer():
    loose = [m for m in MODULES if m != "dynshield_ros" and layer(m) is None]
    assert not loose, f"modules outside core/ros/nodes/cli: {loose}"
    for name in LAYERS:
        assert f"dynshield_ros.{name}" in MODULES, f"dynshield_ros/{name}/ has no __init__.py"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if layer(m)))
def test_imports_go_one_way(module):
    inner, outer = imports(module)
    own = layer(module)
    wrong = sorted(m for m in inner if layer(m) not in ALLOWED[own] and m != "dynshield_ros")
    assert not wrong, f"{module} ({own}) imports {wrong}; {own} may import only {sorted(ALLOWED[own])}"
    if own == "core":
        ros = sorted(outer & ROS_PACKAGES)
        assert not ros, f"{module} is core and imports ROS packages {ros}"


def test_no_import_circles():
    graph = {m: imports(m)[0] for m in MODULES}
    state: dict[str, int] = {}  # 1: on the path, 2: done
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_the_rules_see_a_violation(tmp_path, monkeypatch):
    """The checker itself: a core module importing a node, and a circle, are found."""
    src = {"dynshield_ros.core.x": "from ..nodes import shield_node\n",
           "dynshield_ros.cli.a": "from . import b\n", "dynshield_ros.cli.b": "def f():\n    from .a import g\n"}
    fake = {}
    for name, text in src.items():
        p = tmp_path / (name.replace(".", "/") + ".py")
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        fake[name] = p
    monkeypatch.setattr(__import__(__name__), "MODULES", {**MODULES, **fake})
    assert "dynshield_ros.nodes.shield_node" in imports("dynshield_ros.core.x")[0]
    assert "dynshield_ros.cli.b" in imports("dynshield_ros.cli.a")[0]
    assert "dynshield_ros.cli.a" in imports("dynshield_ros.cli.b")[0]
    with pytest.raises(pytest.fail.Exception, match="import circle"):
        test_no_import_circles()
