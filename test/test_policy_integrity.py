"""Policy files carry their own integrity: a damaged, truncated or code-carrying file is refused by
every entry point with one line naming the file, exit code 2, no traceback."""
import json
import os
import shutil

import pytest
import torch
from policy_files import make_policy_files

from dynshield_ros.cli import evaluate as evaluate_cli
from dynshield_ros.core.config import default_config
from dynshield_ros.core.manifest import PolicyFileError, verify, write_manifest
from dynshield_ros.core.sac import load_policy
from dynshield_ros.nodes import policy_nodes

CFG = default_config("env1")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _Payload:
    """Pickles to a call of os.getcwd: what torch.load(weights_only=False) would run."""

    def __reduce__(self):
        return (os.getcwd, ())


def damage(folder: str, name: str, how: str) -> str:
    path = os.path.join(folder, name)
    data = bytearray(open(path, "rb").read())
    if how == "overwritten":  # 64 bytes in the middle: still a zip torch might read
        mid = len(data) // 2
        data[mid:mid + 64] = bytes(64)
    elif how == "truncated":
        data = data[: len(data) // 2]
    elif how == "code":  # a valid pickle with code in it, and a manifest that vouches for it
        torch.save({"format": "dynshield_policy", "metadata": {}, "x": _Payload()}, path)
        write_manifest(folder)
        return path
    with open(path, "wb") as f:
        f.write(bytes(data))
    return path


@pytest.fixture
def folder(tmp_path):
    f = make_policy_files(str(tmp_path / "pol"), CFG)
    shutil.copy(os.path.join(ROOT, "policies", "env1", "ours", "config.json"), f)
    write_manifest(f)
    return f


def test_a_folder_with_a_manifest_loads_verified_and_the_shipped_ones_verify():
    for env in ("env1", "env2", "env3"):
        for method in os.listdir(os.path.join(ROOT, "policies", env)):
            d = os.path.join(ROOT, "policies", env, method)
            for name in ("task.pt", "supervisor.pt", "config.json"):
                if os.path.exists(os.path.join(d, name)):
                    assert verify(os.path.join(d, name)), f"{d}/{name} has no manifest entry"
    manifest = json.load(open(os.path.join(ROOT, "policies", "env1", "ours", "manifest.json")))
    assert set(manifest["sha256"]) == {"task.pt", "supervisor.pt", "config.json"} and manifest["config_sha256"]
    assert load_policy(os.path.join(ROOT, "policies", "env1", "ours", "task.pt")).verified


@pytest.mark.parametrize("how", ["overwritten", "truncated", "code"])
@pytest.mark.parametrize("agent", ["task", "supervisor"])
def test_a_bad_file_is_refused_by_the_core_loader_in_one_line(folder, how, agent):
    path = damage(folder, f"{agent}.pt", how)
    with pytest.raises(PolicyFileError) as err:
        load_policy(path)
    msg = str(err.value)
    assert path in msg and "\n" not in msg
    assert {"overwritten": "damaged", "truncated": "damaged", "code": "holds code"}[how] in msg


def test_a_truncated_file_without_a_manifest_is_still_one_line(folder):
    os.remove(os.path.join(folder, "manifest.json"))
    path = damage(folder, "task.pt", "truncated")
    with pytest.raises(PolicyFileError, match="not a usable policy file: unreadable"):
        load_policy(path)


@pytest.mark.parametrize("how", ["overwritten", "truncated", "code"])
@pytest.mark.parametrize("main, agent", [(policy_nodes.task_main, "task"), (policy_nodes.supervisor_main, "supervisor")])
def test_the_policy_nodes_refuse_a_bad_file_with_exit_2_and_one_line(folder, how, main, agent, capsys, monkeypatch):
    from conftest import unique_domain_id

    monkeypatch.setenv("ROS_DOMAIN_ID", str(unique_domain_id()))
    path = damage(folder, f"{agent}.pt", how)
    rc = main(["node", "--ros-args", "-p", f"policy_path:={path}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: ") and path in err[0] and "Traceback" not in err[0]


@pytest.mark.parametrize("how", ["overwritten", "truncated", "code"])
@pytest.mark.parametrize("agent", ["task", "supervisor"])
def test_evaluate_refuses_a_bad_file_with_exit_2_and_one_line(folder, how, agent, capsys):
    path = damage(folder, f"{agent}.pt", how)
    rc = evaluate_cli.main(["--policy", folder, "--episodes", "1"])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("pybullet")]
    assert rc == 2 and len(err) == 1 and path in err[0], err
