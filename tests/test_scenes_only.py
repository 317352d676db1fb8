"""Files are read only from scenes/ (or --scenes DIR): a snapshot or a client names a scene by id, a
path comes only from the command line, and no message tells whether some other file exists."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hybridviz import snapshot
from hybridviz.catalog import Scenes, from_command_line
from hybridviz.errors import HybridvizError, SceneError
from hybridviz.scene import SCENES_DIR
from hybridviz.ui.server import network_warning

ROOT = Path(__file__).resolve().parent.parent


def run(*args):
    return subprocess.run([sys.executable, str(ROOT / "app.py"), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


@pytest.fixture()
def elsewhere(tmp_path):
    """A valid scene file outside scenes/ (a copy of the jig hand named 'outside') and a snapshot of it."""
    folder = tmp_path / "other"
    folder.mkdir()
    path = folder / "outside.toml"
    shutil.copy(SCENES_DIR / "jig_hand.toml", path)
    out = tmp_path / "outside.json"
    result = run("snapshot", "--scene", str(path), "--out", str(out))
    assert result.returncode == 0, result.stderr
    return path, out


def _message(text: str, scene: str) -> str:
    data = json.loads(text)
    data["scene"] = scene
    with pytest.raises(HybridvizError) as info:
        snapshot.load(json.dumps(data), source="upload.json")
    return re.sub(r"unknown scene .*?: a scene is", "unknown scene NAME: a scene is", str(info.value))


def test_a_snapshot_naming_a_file_outside_scenes_gets_one_message_whether_it_exists_or_not(elsewhere, tmp_path):
    path, out = elsewhere
    text = out.read_text()
    assert json.loads(text)["scene"] == "outside"
    messages = {_message(text, name) for name in (
        str(path), str(tmp_path / "other" / "missing.toml"), "outside", "missing", "../pyproject",
        str(ROOT / "pyproject.toml"), "/etc/passwd", "/etc/nonexistent.toml", "jig_hand/../../pyproject")}
    assert len(messages) == 1, messages
    (message,) = messages
    assert message.startswith("upload.json: field 'scene': unknown scene NAME: a scene is named by its id")
    assert "jig_hand" in message  # it says which ids there are


def test_a_client_s_scene_is_an_id_of_the_directory_only(tmp_path):
    scenes = Scenes()
    assert scenes.load("jig_hand").id == "jig_hand"
    (tmp_path / "extra.toml").write_text((SCENES_DIR / "jig_hand.toml").read_text())
    for bad in ("../scenes/jig_hand", str(SCENES_DIR / "jig_hand.toml"), "jig_hand.toml", "", None, 7,
                str(tmp_path / "extra.toml"), "extra"):
        with pytest.raises(SceneError, match="a scene is named by its id"):
            scenes.path(bad)
    assert Scenes(tmp_path).ids() == ("extra",)  # --scenes DIR
    assert Scenes(paths=[tmp_path / "extra.toml"]).path("extra") == tmp_path / "extra.toml"  # --scene PATH


def test_check_of_a_snapshot_of_a_scene_given_by_path(elsewhere):
    path, out = elsewhere
    plain = run("snapshot", "--check", str(out))
    assert plain.returncode == 2 and plain.stderr.count("\n") == 1
    assert "field 'scene': unknown scene 'outside'" in plain.stderr and "--scene PATH" in plain.stderr
    for given in (("--scene", str(path)), ("--scenes", str(path.parent))):
        again = run("snapshot", "--check", str(out), *given)
        assert again.returncode == 0 and "agrees" in again.stdout, again.stderr


def test_command_line_scene_paths_and_folders_are_checked(tmp_path):
    with pytest.raises(SceneError, match="no such file"):
        from_command_line(str(tmp_path / "none.toml"))
    with pytest.raises(SceneError, match="not a directory"):
        from_command_line("jig_hand", tmp_path / "none")
    scenes, scene_id = from_command_line(str(SCENES_DIR / "peg_in_hole.toml"), tmp_path)
    assert scene_id == "peg_in_hole" and scenes.ids() == ("peg_in_hole",)


@pytest.mark.parametrize("args, message", [
    (("serve", "--port", "70000"), "expected a port number from 0 to 65535, got 70000"),
    (("serve", "--port", "-1"), "expected a port number from 0 to 65535, got -1"),
    (("serve", "--port", "eighty"), "expected a port number from 0 to 65535, got 'eighty'"),
    (("serve", "--host", "999.1.1.1"), "expected an IP address of this machine"),
    (("serve", "--host", "example.org"), "expected an IP address of this machine"),
    (("serve", "--host", "203.0.113.9", "--port", "0"), "cannot serve on 203.0.113.9"),
    (("serve", "--scenes", "/nonexistent-dir"), "--scenes /nonexistent-dir: not a directory"),
    (("snapshot", "--check", "a\x01b.json"), "cannot read"),
])
def test_bad_serve_arguments_are_one_line_and_exit_2(args, message):
    result = run(*args)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_an_open_network_is_warned_of_with_the_addresses_students_open():
    warning = network_warning("0.0.0.0", 8138, addresses=["192.168.1.20", "10.0.0.5"])
    assert warning.startswith("warning: --host 0.0.0.0 opens the app to every network")
    assert "http://192.168.1.20:8138/" in warning and "http://10.0.0.5:8138/" in warning
    assert "0.0.0.0:8138" not in warning
    assert network_warning("127.0.0.1", 8138) is None
