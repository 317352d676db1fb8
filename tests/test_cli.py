"""The command line as a user runs it: real processes, exit codes, one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "app.py"), *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def test_snapshot_flags_write_a_file_that_checks(tmp_path):
    out = tmp_path / "snap.json"
    result = run("snapshot", "--scene", "jig_hand", "--dr", "0.02", "0.01", "0", "--essential-position", "x",
                 "y", "--essential-force", "fy", "--inverse", "moore_penrose", "--out", str(out))
    assert result.returncode == 0, result.stderr
    data = json.loads(out.read_text())
    assert data["motion"]["dr"] == [0.02, 0.01, 0.0]
    assert data["motion"]["dr_filtered"][:2] == pytest.approx([0.02, 0.01], abs=1e-12)
    check = run("snapshot", "--check", str(out))
    assert check.returncode == 0 and "agrees" in check.stdout


def test_snapshot_to_stdout_uses_scene_defaults():
    result = run("snapshot", "--scene", "two_robot_grasp", "--inverse", "one_two")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["settings"]["essential_position_names"] == ["x", "y", "phi"]
    assert data["settings"]["inverse"] == "one_two"


def test_check_reports_each_mismatch_with_exit_2(tmp_path):
    data = json.loads(run("snapshot", "--scene", "peg_in_hole").stdout)
    data["matrices"]["P_ap"][0][0] += 0.5
    data["motion"]["dr_filtered"][1] = 9.0
    tampered = tmp_path / "tampered.json"
    tampered.write_text(json.dumps(data))
    result = run("snapshot", "--check", str(tampered))
    assert result.returncode == 2
    assert "mismatch: matrices.P_ap[0][0]" in result.stdout
    assert "mismatch: motion.dr_filtered[1]" in result.stdout


@pytest.mark.parametrize("args, message", [
    (("snapshot", "--scene", "nope"), "unknown scene 'nope'"),
    (("snapshot", "--scene", "jig_hand", "--dr", "0.1", "abc", "0"), "invalid float value: 'abc'"),
    (("snapshot", "--scene", "jig_hand", "--dr", "0.1", "nan", "0"), "dr must be 3 finite numbers"),
    (("snapshot", "--scene", "jig_hand", "--essential-position", "q"), "unknown essential position 'q'"),
    (("snapshot", "--scene", "jig_hand", "--essential-force", "fz"), "unknown essential force 'fz'"),
    (("snapshot", "--scene", "jig_hand", "--contact-force", "1", "2"), "--contact-force needs 3 numbers"),
    (("snapshot", "--scene", "jig_hand", "--inverse", "best"), "invalid choice: 'best'"),
    (("snapshot", "--check", "does/not/exist.json"), "cannot read does/not/exist.json"),
    (("snapshot",), "snapshot needs --scene"),
    # the server refuses a scene whose loop does not close before it serves a tab (not once in every tab)
    (("--port", "0", "--scene", "tests/scenes/peg_outside_hole.toml"), "outside the mouth of hole 'hole'"),
    (("--port", "0", "--scene", "tests/scenes/impossible_default_task.toml"), "the default task is impossible"),
])
def test_bad_input_is_one_line_and_exit_2(args, message):
    result = run(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_broken_snapshot_file_is_one_line_and_exit_2(tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": "hybridviz-snapshot", "version": 1, "scene": "jig_hand"')
    result = run("snapshot", "--check", str(broken))
    assert result.returncode == 2 and "invalid JSON" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
