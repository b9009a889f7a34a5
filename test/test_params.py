"""docs/parameters.md is what the nodes declare: regenerated from the nodes it must not change, and
every parameter says what it is for."""
import os

from dynshield_ros.cli import params

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "parameters.md")


def test_the_reference_is_current_and_complete(ros_context):
    text = params.reference(ros_context)
    with open(DOC, encoding="utf-8") as f:
        assert f.read() == text, "docs/parameters.md is out of date: run `dynshield params --write docs/parameters.md`"
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| `")]
    assert len(rows) > 80
    undescribed = [r[0] for r in rows if not r[-1].strip(" |")]
    assert not undescribed, f"parameters without a description: {undescribed}"
    for node in ("shield_node", "task_policy_node", "supervisor_node", "rosbot_sim_node", "trainer_node",
                 "replay_node"):  # every executable but the CLI, as their --help promises
        assert f"## {node}" in text
    assert "| `steps_per_callback` | integer | `50` | 1 … 100000 |" in text  # trainer_node
    assert "| `record_every` | integer | `50` |" in text
    assert "| `path` | string | `\"\"` |  | the .mcap recording to play |" in text  # replay_node
    assert "| `topics` | string_array | unset |" in text
    # parameters a real robot needs are in it, with the range the node enforces
    assert "| `cmd_vel_timeout_s` | double | `1` | 0.01 … 60 |" in text
    assert "| `tick_at_dt` | bool | `true` |" in text
    assert "| `robot.dt_s` | double | `0.2` | 0.01 … 2 |" in text
    assert os.sep + "work" not in text.replace("<share>", "")  # no path of this machine


def test_check_names_a_stale_file(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(params, "reference", lambda context=None: "# Node parameters\n")
    stale = tmp_path / "parameters.md"
    stale.write_text("# Node parameters (old)\n")
    assert params.main(["--check", str(stale)]) == 1
    assert "out of date" in capsys.readouterr().err
    assert params.main(["--write", str(stale)]) == 0
    assert params.main(["--check", str(stale)]) == 0
    assert params.main(["--check", str(tmp_path / "missing.md")]) == 2
