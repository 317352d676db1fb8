"""Snapshots: round trip, recomputation check, and a clear error for every kind of broken file."""

import json

import numpy as np
import pytest

from hybridviz import snapshot
from hybridviz.analysis import Settings, analyze
from hybridviz.errors import SnapshotError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene


def _snapshot_text(scene_id, inverse="moore_penrose", dr=None):
    scene = load_scene(scene_id)
    mech = Mechanism(scene)
    settings = Settings(**{**vars(Settings.from_scene(scene)), "inverse": inverse})
    q = mech.move(mech.q_start, np.linspace(-0.02, 0.02, mech.n))  # a closed configuration off the start
    analysis = analyze(mech, q, scene.dr if dr is None else dr, settings)
    return snapshot.dumps(mech, analysis), analysis


@pytest.mark.parametrize("scene_id", list(discover()))
@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_round_trip_restores_the_same_state_and_numbers(scene_id, inverse):
    text, original = _snapshot_text(scene_id, inverse)
    state, _, restored = snapshot.load(text)
    assert state.scene_id == scene_id and state.settings == original.settings
    np.testing.assert_array_equal(state.q, original.q)
    for name in snapshot.MATRIX_NAMES:
        np.testing.assert_allclose(getattr(restored, name), getattr(original, name), atol=1e-12)
    assert snapshot.check(text) == []


def test_snapshot_carries_what_a_reader_needs_to_recompute_by_hand():
    data = json.loads(_snapshot_text("jig_hand")[0])
    joints = data["mechanism"]["joints"]
    assert [j["virtual"] for j in joints] == [False, False, False, True, True]
    assert joints[3]["type"] == "prismatic" and joints[3]["axis"] == [1.0, 0.0]
    assert data["mechanism"]["contacts"][0]["branch_b"] == ["foot_slide", "foot_pivot"]
    assert data["mechanism"]["end_effector"]["chain"] == ["shoulder", "elbow", "wrist"]
    J_t = np.array(data["matrices"]["J_t"])
    F_p = np.array(data["matrices"]["F_p"])
    dr = np.array(data["motion"]["dr"])
    # dr'' = J_t F_p J_t+ dr, from the file's own numbers.
    np.testing.assert_allclose(J_t @ F_p @ np.linalg.pinv(J_t) @ dr, data["motion"]["dr_filtered"], atol=1e-9)


def test_check_catches_a_changed_matrix_entry():
    text, _ = _snapshot_text("peg_in_hole")
    data = json.loads(text)
    data["matrices"]["F_p"][1][2] += 1e-4
    mismatches = snapshot.check(json.dumps(data))
    assert len(mismatches) == 1 and mismatches[0].startswith("matrices.F_p[1][2]")


def _broken(edit):
    data = json.loads(_snapshot_text("jig_hand")[0])
    edit(data)
    return json.dumps(data)


@pytest.mark.parametrize("text, message", [
    ("not json at all", "invalid JSON at line 1"),
    ("[1, 2]", "expected a JSON object"),
    (b"\xff\xfe", "not UTF-8"),
    ('{"format": "something-else", "version": 1}', "field 'format'"),
    (_broken(lambda d: d.update(version=7)), "field 'version'"),
    (_broken(lambda d: d.update(scene="moon_base")), "field 'scene': unknown scene 'moon_base'"),
    (_broken(lambda d: d["settings"].update(inverse="magic")), "settings.inverse"),
    (_broken(lambda d: d["settings"]["essential_position"][0].append(1.0)), "settings.essential_position[0]"),
    (_broken(lambda d: d["mechanism"]["joints"].pop()), "has 5 joints, the snapshot lists 4"),
    (_broken(lambda d: d["mechanism"]["joints"][1].update(q="fast")), "mechanism.joints[1].q"),
    (_broken(lambda d: d["mechanism"]["joints"][1].update(q=2.5)), "does not close the loop"),
    (_broken(lambda d: d["motion"].pop("dr")), "field 'motion.dr': missing"),
    (_broken(lambda d: d["motion"].update(dr=[0.1, 0.2])), "motion.dr': expected 3 numbers"),
    (_broken(lambda d: d["settings"].update(essential_position=[[1, 0, 0], [2, 0, 0]])), "cannot be analysed"),
])
def test_malformed_snapshot_gets_one_line_naming_the_field(text, message):
    with pytest.raises(SnapshotError) as info:
        snapshot.load(text)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_nan_anywhere_is_rejected():
    text = _snapshot_text("jig_hand")[0].replace('"dr": [', '"dr": [NaN, ', 1)
    with pytest.raises(SnapshotError, match="NaN is not a finite number"):
        snapshot.load(text)


def test_a_snapshot_saved_with_a_byte_order_mark_imports_as_the_same_state():
    """Windows Notepad saves UTF-8 with a byte-order mark: a snapshot opened and saved there was
    refused ("invalid JSON ... Unexpected UTF-8 BOM") while a scene file saved the same way loads."""
    text, original = _snapshot_text("jig_hand")
    for marked in (b"\xef\xbb\xbf" + text.encode("utf-8"), "\ufeff" + text):
        state, _, _ = snapshot.load(marked)
        np.testing.assert_array_equal(state.q, original.q)
        assert snapshot.check(marked) == []


def test_a_key_given_twice_is_refused_naming_it():
    """json.loads keeps a repeated key's last value, other readers its first: a snapshot that says
    two things about one field is refused, not read one way here and another way there."""
    text, _ = _snapshot_text("jig_hand")
    twice = text.replace('"version": 1', '"version": 1, "version": 1', 1)
    assert twice != text
    with pytest.raises(SnapshotError, match='"version" is a key given twice'):
        snapshot.load(twice)
    inner = text.replace('"scene": "jig_hand"', '"scene": "jig_hand", "scene": "peg_in_hole"', 1)
    with pytest.raises(SnapshotError, match='"scene" is a key given twice'):
        snapshot.load(inner)
