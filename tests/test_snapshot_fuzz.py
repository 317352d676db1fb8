"""Fuzz the snapshot reader (hypothesis): mutations of a valid snapshot, of its values and of its text.

Whatever the file holds, ``snapshot.check`` (what ``snapshot --check`` and the browser's import run)
either recomputes it or raises the project's own error, whose one line names the file and the field
(or, for text that is not JSON, the line and column), within a few seconds.
"""

from __future__ import annotations

import copy
import json
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybridviz import snapshot
from hybridviz.analysis import Settings, analyze
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene

SOURCE = "fuzzed.json"
NAMES_A_PLACE = re.compile(r"field '[^']+'|at line \d+, column \d+|top level|not UTF-8|bytes, a snapshot")
FUZZ = settings(max_examples=150, deadline=3000, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


def _valid(scene_id: str) -> str:
    scene = load_scene(scene_id)
    mechanism = Mechanism(scene)
    return snapshot.dumps(mechanism, analyze(mechanism, mechanism.q_start, scene.dr, Settings.from_scene(scene)))


VALID = {scene: _valid(scene) for scene in ("jig_hand", "two_robot_grasp")}


def _paths(value, prefix=()):
    """Every path (a tuple of keys and indices) into a parsed snapshot."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, prefix + (i,))


def _set(data, path, value):
    if not path:
        return value
    target = data
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return data


def _deep(depth: int):
    value = 0
    for _ in range(depth):
        value = [value]
    return value


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**40, 10**40) | st.integers(0, 1)
    | st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from([1e308, -1e308, 5e-324, 0.0, -0.0])
    | st.text(max_size=30) | st.sampled_from(["jig_hand", "/etc/passwd.toml", "../pyproject", "jig\x00hand",
                                              "moore_penrose", "x", ""]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=10) | st.integers(30, 200).map(_deep)


def _check(text) -> None:
    try:
        result = snapshot.check(text, source=SOURCE)
    except HybridvizError as exc:
        message = str(exc)
        assert "\n" not in message, message
        assert message.startswith(f"{SOURCE}: "), message
        assert NAMES_A_PLACE.search(message), message
    else:
        assert isinstance(result, list) and all(isinstance(line, str) and "\n" not in line for line in result)


@FUZZ
@given(scene=st.sampled_from(sorted(VALID)), data=st.data())
def test_a_value_replaced_anywhere(scene, data):
    parsed = json.loads(VALID[scene])
    paths = list(_paths(parsed))
    path = data.draw(st.sampled_from(paths), label="path")
    _check(json.dumps(_set(copy.deepcopy(parsed), path, data.draw(JSON_VALUES, label="value"))))


@FUZZ
@given(scene=st.sampled_from(sorted(VALID)), data=st.data())
def test_a_key_removed_or_added(scene, data):
    parsed = json.loads(VALID[scene])
    dicts = [p for p in _paths(parsed) if isinstance(_get(parsed, p), dict)]
    path = data.draw(st.sampled_from(dicts), label="object")
    target = _get(parsed, path)
    if target and data.draw(st.booleans(), label="remove"):
        del target[data.draw(st.sampled_from(sorted(target)), label="key")]
    else:
        target[data.draw(st.text(max_size=10), label="key")] = data.draw(JSON_VALUES, label="value")
    _check(json.dumps(parsed))


def _get(data, path):
    for key in path:
        data = data[key]
    return data


PAYLOADS = ["9" * 320, "9" * 4400, "-" + "1" * 5000, "[" * 990 + "]" * 990, "{" * 995, "1e999", "NaN", "-Infinity",
            '"\\u0000"', "\x00", "true", "0", "1", "\xff\xfe", '"' + "a" * 10000 + '"', "[1,", "}"]


@FUZZ
@given(scene=st.sampled_from(sorted(VALID)), data=st.data())
def test_the_text_cut_or_spliced(scene, data):
    text = VALID[scene]
    at = data.draw(st.integers(0, len(text)), label="at")
    cut = data.draw(st.integers(0, 40), label="cut")
    insert = data.draw(st.sampled_from(PAYLOADS) | st.text(max_size=20), label="insert")
    spliced = text[:at] + insert + text[at + cut:]
    raw = data.draw(st.booleans(), label="as latin-1 bytes")
    _check(spliced.encode("latin-1", errors="replace") if raw else spliced)


@pytest.mark.parametrize("number", ["9" * 320, "9" * 4400], ids=["320 digits", "4400 digits"])
@pytest.mark.parametrize("field", ['"version": 1', '"q": '], ids=["version", "q"])
def test_the_issue_s_huge_integers(number, field):
    text = VALID["jig_hand"].replace(field, field.replace("1", number) if field.endswith("1") else f"{field}{number}, \"x\": ", 1)
    with pytest.raises(HybridvizError, match=rf"{SOURCE}: .*an integer of {len(number)} digits"):
        snapshot.check(text, source=SOURCE)


def test_the_issue_s_nesting_nul_version_and_booleans():
    text = VALID["jig_hand"]
    cases = {
        text.replace('"motion": {', '"deep": ' + "[" * 990 + "]" * 990 + ', "motion": {'): r"nested deeper than 32 at line",
        text.replace('"scene": "jig_hand"', '"scene": "jig\\u0000hand"'): r"field 'scene': unknown scene",
        text.replace('"version": 1', '"version": true'): r"field 'version': .*got true",
    }
    for bad, pattern in cases.items():
        with pytest.raises(HybridvizError, match=rf"^{SOURCE}: .*{pattern}"):
            snapshot.check(bad, source=SOURCE)
    assert snapshot.check(text, source=SOURCE) == []
    for true in ('"position_feasible": true', '"force_feasible": true'):
        assert true in text
        lines = snapshot.check(text.replace(true, true.replace("true", "1")), source=SOURCE)
        assert lines == [f"checks.{true.split(chr(34))[1]}: snapshot has 1, recomputed true"]
