"""`colcon build` into a temp workspace gives the layout `ros2 run dynshield_ros <exe>` uses."""
import importlib.util
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from setup import EXECUTABLES  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("colcon") is None and not (Path(sys.prefix) / "bin" / "colcon").exists(),
                                reason="colcon not installed")


def _module_exists(target: str) -> bool:
    return importlib.util.find_spec(target.split(":")[0]) is not None


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "dynshield_ros"
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, check=True,
                           capture_output=True, text=True).stdout.split()
    for f in files:
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix)
    colcon = str(Path(sys.prefix) / "bin" / "colcon")
    # the README's line (colcon-package-selection gives --packages-select, colcon-bash setup.bash)
    r = subprocess.run([colcon, "build", "--packages-select", "dynshield_ros"], cwd=ws, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return ws / "install" / "dynshield_ros"


def test_install_setup_bash_puts_the_package_on_the_paths(workspace):
    """`source install/setup.bash` (the README's next step) finds the installed package, not the source."""
    setup = workspace.parent / "setup.bash"
    assert setup.is_file()
    code = "import dynshield_ros, sys; print(dynshield_ros.__file__)"
    r = subprocess.run(["bash", "-c", f"source {setup} && echo $AMENT_PREFIX_PATH && python3 -c '{code}'"],
                       cwd=workspace, capture_output=True, text=True, timeout=60,
                       env={k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH")}
                       | {"PATH": f"{Path(sys.prefix) / 'bin'}:{os.environ['PATH']}"})
    assert r.returncode == 0, r.stdout + r.stderr
    prefix, module = r.stdout.split()[-2:]
    assert str(workspace) in prefix.split(":")
    assert module.startswith(str(workspace)), module


def test_ament_index_and_share_files(workspace):
    assert (workspace / "share" / "ament_index" / "resource_index" / "packages" / "dynshield_ros").is_file()
    assert (workspace / "share" / "dynshield_ros" / "package.xml").is_file()
    for name in ("sim.yaml", "shield.yaml"):
        assert (workspace / "share" / "dynshield_ros" / "config" / name).is_file()
    assert (workspace / "share" / "dynshield_ros" / "policies").is_dir()


def _launch_stubs() -> dict[str, types.ModuleType]:
    """Stand-ins for `launch` and `launch_ros` (not on PyPI), with the keyword signatures of the
    Jazzy classes the launch file uses, so that a call the real ones would refuse fails here too."""

    class Entity:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class LaunchDescription(Entity):
        def __init__(self, initial_entities=None, *, deprecated_reason=None):
            super().__init__()
            self.entities = list(initial_entities or [])

    class DeclareLaunchArgument(Entity):
        def __init__(self, name, *, default_value=None, description=None, choices=None, **kwargs):
            super().__init__(name, default_value=default_value)
            self.name, self.default_value = name, default_value

    class OpaqueFunction(Entity):
        def __init__(self, *, function, args=None, kwargs=None, **more):
            super().__init__()
            self.function = function

    class Shutdown(Entity):
        def __init__(self, *, reason="reason not given", **kwargs):
            super().__init__(reason=reason)

    class LaunchConfiguration(Entity):
        def __init__(self, variable_name, *, default=None):
            super().__init__()
            self.name = variable_name

        def perform(self, context) -> str:
            return context.launch_configurations[self.name]

    class Node(Entity):
        def __init__(self, *, executable, package=None, name=None, namespace=None, exec_name=None,
                     parameters=None, remappings=None, ros_arguments=None, arguments=None, **kwargs):
            super().__init__(**kwargs)
            self.node_executable, self.parameters = executable, parameters

    mods = {n: types.ModuleType(n) for n in ("launch", "launch.actions", "launch.substitutions",
                                              "launch_ros", "launch_ros.actions")}
    mods["launch"].LaunchDescription = LaunchDescription
    mods["launch.actions"].__dict__.update(DeclareLaunchArgument=DeclareLaunchArgument,
                                           OpaqueFunction=OpaqueFunction, Shutdown=Shutdown)
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch_ros.actions"].Node = Node
    return mods


def test_launch_file_starts_bringups_graph_with_the_installed_executables(workspace, monkeypatch):
    """launch/rosbot_xl.launch.py is installed in share/dynshield_ros/launch and starts, with the
    profile, the nodes of `dynshield bringup`'s graph: with the default policy folder the three
    control-loop executables, each with its policy file; with a folder without a supervisor
    (mpc_tuned) no supervisor_node and the shield in tuned mode. `launch` is not installed here:
    the file runs against stand-ins with the real classes' signatures."""
    path = workspace / "share" / "dynshield_ros" / "launch" / "rosbot_xl.launch.py"
    assert path.is_file()
    for name, mod in _launch_stubs().items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{workspace}:{os.environ.get('AMENT_PREFIX_PATH', sys.prefix)}")
    spec = importlib.util.spec_from_file_location("rosbot_xl_launch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    desc = mod.generate_launch_description()
    args = {a.name: a.default_value for a in desc.entities if hasattr(a, "default_value")}
    share = workspace / "share" / "dynshield_ros"
    assert args == {"profile": str(share / "config" / "rosbot_xl.yaml"), "policy": str(share / "policies" / "env1" / "ours")}
    assert Path(args["profile"]).is_file()
    loop, = [a for a in desc.entities if hasattr(a, "function")]

    def nodes(policy: str) -> dict:
        context = types.SimpleNamespace(launch_configurations={**args, "policy": policy})
        return {n.node_executable: n.parameters for n in loop.function(context)}

    got = nodes(args["policy"])
    assert list(got) == ["task_policy_node", "supervisor_node", "shield_node"]
    assert got["task_policy_node"] == [args["profile"], {"policy_path": f"{args['policy']}/task.pt"}]
    assert got["supervisor_node"] == [args["profile"], {"policy_path": f"{args['policy']}/supervisor.pt"}]
    assert got["shield_node"] == [args["profile"]]
    tuned = str(share / "policies" / "env1" / "mpc_tuned")
    got = nodes(tuned)
    assert list(got) == ["task_policy_node", "shield_node"]
    assert got["shield_node"] == [args["profile"], {"mode": "tuned"}]
    for exe in ("task_policy_node", "supervisor_node", "shield_node"):
        assert (workspace / "lib" / "dynshield_ros" / exe).is_file(), exe


@pytest.mark.parametrize("exe", sorted(EXECUTABLES))
def test_executable_installed_and_starts(workspace, exe):
    if not _module_exists(EXECUTABLES[exe]):
        pytest.skip(f"{exe}: module not in this tree")
    path = workspace / "lib" / "dynshield_ros" / exe
    assert path.is_file() and os.access(path, os.X_OK)
    site = next((workspace / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=f"{workspace}:{sys.prefix}")
    # run from elsewhere so the source checkout is not what gets imported
    r = subprocess.run([str(path), "--help"], cwd=workspace, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip()


@pytest.mark.parametrize("exe, param", [("task_policy_node", "scan_timeout_s:=100.0"),
                                        ("rosbot_sim_node", "seed:=-5"), ("trainer_node", "steps:=0")])
def test_out_of_range_parameter_stops_the_node_with_its_name(workspace, exe, param, tmp_path):
    site = next((workspace / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=f"{workspace}:{sys.prefix}",
               ROS_DOMAIN_ID="91", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    r = subprocess.run([str(workspace / "lib" / "dynshield_ros" / exe), "--ros-args", "-p", param],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    name = param.split(":=")[0]
    assert r.returncode == 2, r.stdout + r.stderr
    assert "error:" in r.stderr and f"Parameter {name} out of range" in r.stderr and "Traceback" not in r.stderr
