"""`colcon build` into a temp workspace gives the layout `ros2 run dynshield_ros <exe>` uses."""
import importlib.util
import os
import shutil
import subprocess
import sys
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


def test_launch_file_installed_and_names_installed_executables(workspace):
    """launch/rosbot_xl.launch.py is in share/dynshield_ros/launch and starts the three control-loop
    executables with the profile (read from its source: `launch` is not installed here; where it is,
    its description is built and checked too)."""
    import ast  # noqa: PLC0415

    path = workspace / "share" / "dynshield_ros" / "launch" / "rosbot_xl.launch.py"
    assert path.is_file()
    tree = ast.parse(path.read_text())
    nodes = next(ast.literal_eval(n.value) for n in ast.walk(tree)
                 if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "NODES")
    assert list(nodes) == ["task_policy_node", "supervisor_node", "shield_node"]
    for exe in nodes:
        assert (workspace / "lib" / "dynshield_ros" / exe).is_file(), exe
    assert (workspace / "share" / "dynshield_ros" / "config" / "rosbot_xl.yaml").is_file()
    if importlib.util.find_spec("launch") is None or importlib.util.find_spec("launch_ros") is None:
        return
    spec = importlib.util.spec_from_file_location("rosbot_xl_launch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    from launch_ros.actions import Node  # noqa: PLC0415

    os.environ["AMENT_PREFIX_PATH"] = f"{workspace}:{os.environ.get('AMENT_PREFIX_PATH', sys.prefix)}"
    desc = mod.generate_launch_description()
    assert [a.node_executable for a in desc.entities if isinstance(a, Node)] == list(nodes)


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
