"""The snapshot's optional lesson field: written, read back, checked by `snapshot
--check`, and refused with one line naming the field when wrong; a snapshot without it reads as
before (version 1 either way). The comparison field is tested with its panel (tests/test_compare*.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hybridviz import errors, lesson, snapshot
from hybridviz.analysis import Settings, analyze
from hybridviz.errors import SnapshotError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def jig():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    a = analyze(mechanism, mechanism.q_start, scene.dr, Settings.from_scene(scene))
    return mechanism, a


def test_lesson_error_lives_with_the_other_errors_and_keeps_its_old_name():
    assert lesson.LessonError is errors.LessonError
    assert issubclass(errors.LessonError, errors.HybridvizError)


def test_a_snapshot_on_step_4_of_the_jig_hand_reads_back_and_checks_clean(jig):
    mechanism, a = jig
    text = snapshot.dumps(mechanism, a, lesson=("jig_hand", "filter"))
    data = json.loads(text)
    assert data["version"] == snapshot.VERSION == 1 and data["lesson"] == {"id": "jig_hand", "step": "filter"}
    assert snapshot.check(text) == []
    state, _, _ = snapshot.load(text)
    assert state.lesson == ("jig_hand", "filter") and state.comparison is None
    _, index = lesson.find_step(lesson.load_lessons()[0], *state.lesson)
    assert index == 3  # step 4


def test_a_snapshot_without_the_optional_fields_reads_as_before(jig):
    mechanism, a = jig
    text = snapshot.dumps(mechanism, a)
    assert "lesson" not in json.loads(text) and "comparison" not in json.loads(text)
    state, _, _ = snapshot.load(text)
    assert state.lesson is None and state.comparison is None
    assert snapshot.check(text) == []


@pytest.mark.parametrize("field, value, words", [
    ("lesson", {"id": "jig_hand", "step": "step_four"}, "field 'lesson.step': lesson 'jig_hand' has no step 'step_four'"),
    ("lesson", {"id": "nope", "step": "filter"}, "field 'lesson.id': no lesson 'nope'"),
    ("lesson", {"id": "jig_hand"}, "field 'lesson.step': missing"),
    ("lesson", {"id": 4, "step": "filter"}, "field 'lesson.id': expected str"),
    ("lesson", "jig_hand", "field 'lesson': expected dict"),
])
def test_a_wrong_lesson_field_is_one_line_naming_it_on_import_and_check(jig, field, value, words):
    mechanism, a = jig
    data = json.loads(snapshot.dumps(mechanism, a))
    data[field] = value
    text = json.dumps(data)
    for read in (snapshot.load, snapshot.check):
        with pytest.raises(SnapshotError) as info:
            read(text, source="handout.json")
        message = str(info.value)
        assert words in message and message.startswith("handout.json: ") and "\n" not in message


def test_a_lesson_for_another_scene_is_refused(jig):
    scene = load_scene("peg_in_hole")
    mechanism = Mechanism(scene)
    a = analyze(mechanism, mechanism.q_start, scene.dr, Settings.from_scene(scene))
    text = snapshot.dumps(mechanism, a, lesson=("jig_hand", "filter"))
    with pytest.raises(SnapshotError, match="field 'lesson.id': lesson 'jig_hand' is not for scene 'peg_in_hole'"):
        snapshot.load(text)
    assert snapshot.load(snapshot.dumps(mechanism, a, lesson=("paper", "filter")))[0].lesson == ("paper", "filter")


def test_the_command_line_writes_a_handout_on_a_lesson_step_and_refuses_a_wrong_one(tmp_path):
    out = tmp_path / "step4.json"
    ok = subprocess.run([sys.executable, "app.py", "snapshot", "--scene", "jig_hand", "--lesson", "jig_hand",
                         "filter", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(out.read_text())["lesson"] == {"id": "jig_hand", "step": "filter"}
    check = subprocess.run([sys.executable, "app.py", "snapshot", "--check", str(out)], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    bad = subprocess.run([sys.executable, "app.py", "snapshot", "--scene", "jig_hand", "--lesson", "jig_hand",
                          "step4"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.strip().count("\n") == 0 and "has no step 'step4'" in bad.stderr


def test_a_state_read_back_is_the_state_written(jig):
    mechanism, a = jig
    state, _, b = snapshot.load(snapshot.dumps(mechanism, a, lesson=("jig_hand", "essential")))
    assert np.array_equal(state.q, a.q) and np.array_equal(state.dr, a.dr)
    assert np.allclose(b.dr_filtered, a.dr_filtered, atol=1e-12)
