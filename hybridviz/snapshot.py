"""Snapshots: one JSON object that carries everything needed to recompute every matrix by hand.

Format ``hybridviz-snapshot``, version 1 (docs/design.md): write from an
:class:`~hybridviz.analysis.Analysis`, read with every field validated (one SnapshotError naming the
field, never a half-loaded session), check by recomputing and listing the mismatches.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridviz.analysis import INVERSES, METRICS, Analysis, Settings, analyze
from hybridviz.errors import HybridvizError, SnapshotError
from hybridviz.lesson import Lesson, find_step, load_lessons
from hybridviz.mechanism import Mechanism
from hybridviz.catalog import Scenes
from hybridviz.scene import SCENES_DIR

FORMAT = "hybridviz-snapshot"
VERSION = 1
MATRIX_NAMES = ("J_t", "J_c", "P_ap", "P_af", "P_af_active", "wP_ep", "jP_ep", "F_p", "wP_ef", "jP_ef",
                "F_f", "wP_ap", "wP_af", "wF_p")
MOTION_NAMES = ("dr", "dr_allowable", "dr_filtered", "dtheta_requested", "dtheta_allowable",
                "dtheta_filtered")
FORCE_NAMES = ("contact_force", "tau_requested", "tau_filtered")
CHECK_TOL = 1e-7  # agreement of a recomputed number: |a - b| <= CHECK_TOL * (1 + |b|)
MAX_BYTES = 5_000_000  # a snapshot is ~20 kB
MAX_DEPTH = 32  # nesting of arrays and objects (a snapshot's is 4)
MAX_INT_DIGITS = 30  # an integer literal longer than this is no number of a snapshot


@dataclass(frozen=True)
class SnapshotState:
    """What a snapshot restores: the scene, the configuration, the settings and dr."""

    scene_id: str
    q: np.ndarray
    dr: np.ndarray
    settings: Settings
    comparison: dict | None = None  # the side-by-side run's summary (validated; not recomputed), or None
    lesson: tuple[str, str] | None = None  # (lesson id, step id) the snapshot opens on, or None


def to_dict(mechanism: Mechanism, analysis: Analysis, comparison: dict | None = None,
            lesson: tuple[str, str] | None = None) -> dict:
    """Return the snapshot of `analysis` as a JSON-ready dict (with `comparison`, a
    :func:`comparison_dict`, when the four controllers were run side by side, and `lesson`, (lesson id,
    step id), when it opens on a lesson's step)."""
    q = analysis.q
    positions = mechanism.joint_positions(q)
    joints = []
    for joint, q_i, p in zip(mechanism.joints, q, positions):
        entry = {"name": joint.name, "type": joint.type, "active": bool(joint.active),
                 "virtual": bool(joint.virtual), "q": float(q_i), "position": _list(p)}
        if joint.type == "prismatic":
            entry["axis"] = list(joint.axis)
        joints.append(entry)
    p_ee, angle_ee = analysis.T_world_ee
    ee = mechanism.scene.end_effector
    contacts = []
    for i, (contact, point) in enumerate(zip(mechanism.scene.contacts, mechanism.contact_points(q))):
        branch_a, branch_b = mechanism.branches(i)
        contacts.append({"name": contact.name, "type": contact.type, "point": _list(point),
                         "branch_a": list(branch_a), "branch_b": list(branch_b)})
    c = analysis.checks
    out = {
        "format": FORMAT,
        "version": VERSION,
        "scene": analysis.scene_id,
        "settings": {
            "inverse": analysis.settings.inverse,
            "essential_position": [list(col) for col in analysis.settings.essential_position],
            "essential_force": [list(col) for col in analysis.settings.essential_force],
            "essential_position_names": list(analysis.position_names),
            "essential_force_names": list(analysis.force_names),
            "contact_force": list(analysis.settings.contact_force),
            "metric": analysis.settings.metric,
        },
        "mechanism": {
            "joints": joints,
            "end_effector": {"position": _list(p_ee), "angle": float(angle_ee),
                             "chain": list(mechanism.chain(ee.robot, ee.link))},
            "contacts": contacts,
        },
        "motion": {key: _list(getattr(analysis, key)) for key in MOTION_NAMES},
        "force": {key: _list(getattr(analysis, key)) for key in FORCE_NAMES},
        "matrices": {name: _rows(getattr(analysis, name)) for name in MATRIX_NAMES},
        "raibert_craig_I_minus_S": (None if analysis.selection_I_minus_S is None
                                    else _rows(analysis.selection_I_minus_S)),
        "checks": {
            "position_feasible": c.position_feasible,
            "force_feasible": c.force_feasible,
            "position_reason": c.position_reason,
            "force_reason": c.force_reason,
            "verdict": c.verdict,
            "residuals": {"position": c.residuals_position, "force": c.residuals_force},
            "idempotence": c.idempotence,
            "J_c_P_ap": c.J_c_P_ap,
            "P_af_T_P_ap": c.P_af_T_P_ap,
            "work": c.work,
            "ranks": c.ranks,
            "essential_error": analysis.essential_error,
        },
    }
    if comparison is not None:
        out["comparison"] = comparison
    if lesson is not None:
        out["lesson"] = {"id": lesson[0], "step": lesson[1]}
    return out


COMPARISON_FIGURES = ("essential_error_rms", "force_error_rms", "time_without_contact", "time_in_contact")
COMPARISON_MODES = ("west_asada", "p_ap", "selection", "no_force")  # sim.control.MODES (the core imports no sim)
MAX_SENTENCE = 2000  # characters of a comparison row's sentence


def comparison_dict(scene_id: str, duration: float, rows) -> dict:
    """Return the snapshot's record of a side-by-side run: per mode whether it ran, its figures and its
    sentence. `rows`: (mode, ran, summary dict or None, sentence), as sim.compare's rows give them."""
    out_rows = []
    for mode, ran, summary, sentence in rows:
        entry = {"mode": mode, "ran": bool(ran), "sentence": sentence}
        for key in COMPARISON_FIGURES:
            if not ran:
                entry[key] = None
            elif key == "time_in_contact":
                entry[key] = float(summary["t"]) - float(summary["time_without_contact"])
            else:
                entry[key] = float(summary[key])
        out_rows.append(entry)
    return {"scene": scene_id, "duration": float(duration), "rows": out_rows}


def _comparison(data: dict, scene_id: str) -> dict | None:
    """Validate the optional `comparison` field (its figures cannot be recomputed without running it)."""
    if "comparison" not in data or data["comparison"] is None:
        return None
    c = _field(data, "comparison", dict)
    if _field(c, "scene", str, "comparison.scene") != scene_id:
        raise SnapshotError(f"field 'comparison.scene': expected the snapshot's scene {scene_id!r}, "
                            f"got {_short(c['scene'])}")
    duration = _number(c, "duration", "comparison.duration")
    if duration <= 0:
        raise SnapshotError(f"field 'comparison.duration': expected seconds > 0, got {duration:g}")
    rows = _field(c, "rows", list, "comparison.rows")
    if not 1 <= len(rows) <= len(COMPARISON_MODES):
        raise SnapshotError(f"field 'comparison.rows': expected 1 to {len(COMPARISON_MODES)} rows, got {len(rows)}")
    seen = set()
    out = []
    for i, row in enumerate(rows):
        where = f"comparison.rows[{i}]"
        if not isinstance(row, dict):
            raise SnapshotError(f"field '{where}': expected an object")
        mode = _field(row, "mode", str, f"{where}.mode")
        if mode not in COMPARISON_MODES or mode in seen:
            raise SnapshotError(f"field '{where}.mode': expected one of {', '.join(COMPARISON_MODES)}, each "
                                f"once, got {_short(mode)}")
        seen.add(mode)
        ran = row.get("ran")
        if not isinstance(ran, bool):
            raise SnapshotError(f"field '{where}.ran': expected true or false, got {_short(ran)}")
        sentence = _field(row, "sentence", str, f"{where}.sentence")
        if len(sentence) > MAX_SENTENCE or "\0" in sentence:
            raise SnapshotError(f"field '{where}.sentence': expected one sentence of at most {MAX_SENTENCE} "
                                "characters")
        entry = {"mode": mode, "ran": ran, "sentence": sentence}
        for key in COMPARISON_FIGURES:
            if not ran:
                if row.get(key) is not None:
                    raise SnapshotError(f"field '{where}.{key}': a mode that did not run has null figures")
                entry[key] = None
                continue
            value = _number(row, key, f"{where}.{key}")
            if value < 0:
                raise SnapshotError(f"field '{where}.{key}': expected a number >= 0, got {value:g}")
            entry[key] = value
        out.append(entry)
    return {"scene": scene_id, "duration": duration, "rows": out}


def dumps(mechanism: Mechanism, analysis: Analysis, comparison: dict | None = None,
          lesson: tuple[str, str] | None = None) -> str:
    """Return the snapshot JSON text (indented, stable key order)."""
    return _format(to_dict(mechanism, analysis, comparison, lesson), 0)


def _format(value, depth: int) -> str:
    """JSON with one line per vector or matrix row, so a snapshot reads like the panel."""
    pad, inner = " " * depth, " " * (depth + 1)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_format(v, depth + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list) and value and all(isinstance(v, (list, dict)) for v in value):
        return "[\n" + ",\n".join(inner + _format(v, depth + 1) for v in value) + "\n" + pad + "]"
    if isinstance(value, list):
        return "[" + ", ".join(_format(v, depth + 1) for v in value) + "]"
    return json.dumps(value, allow_nan=False)


def _list(v) -> list[float]:
    return [float(x) for x in np.asarray(v).ravel()]


def _rows(A) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(A)]


# --------------------------------------------------------------------------------------------------
# Reading


def parse(text: str | bytes, source: str = "snapshot") -> dict:
    """Parse snapshot JSON text, rejecting NaN, Infinity, huge integers and deep nesting; raise
    SnapshotError naming `source` (the file) and the field, or the line and column, on bad input."""
    try:
        return _parse(text)
    except SnapshotError as exc:
        raise SnapshotError(f"{source}: {exc}") from None


def _parse(text: str | bytes) -> dict:
    if len(text) > MAX_BYTES:
        raise SnapshotError(f"not a snapshot: {len(text)} bytes, a snapshot has at most {MAX_BYTES}")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")  # a leading byte-order mark, as Notepad saves UTF-8, is dropped
        except UnicodeDecodeError as exc:
            raise SnapshotError(f"not a snapshot: the file is not UTF-8 text (byte {exc.start}; expected "
                                "hybridviz JSON)") from None
    text = text[1:] if text.startswith("\ufeff") else text

    def reject(token):
        raise _BadToken(token, "is not a finite number")

    def integer(token: str) -> int:
        if len(token.lstrip("-")) > MAX_INT_DIGITS:
            raise _BadToken(token, f"is an integer of {len(token.lstrip('-'))} digits (a snapshot's numbers "
                            f"have at most {MAX_INT_DIGITS} digits)")
        return int(token)

    def real(token: str) -> float:
        value = float(token)
        if not math.isfinite(value):
            raise _BadToken(token, "is not a finite number")
        return value

    def unique(pairs):  # a key given twice would be read as its last value, another reader its first
        data = dict(pairs)
        if len(data) < len(pairs):
            seen = set()
            twice = next(k for k, _ in pairs if k in seen or seen.add(k))
            raise _BadToken(json.dumps(twice), "is a key given twice in one object (which value counts?)")
        return data

    try:
        data = json.loads(text, parse_constant=reject, parse_int=integer, parse_float=real, object_pairs_hook=unique)
    except json.JSONDecodeError as exc:
        raise SnapshotError(f"not a snapshot: invalid JSON at line {exc.lineno}, column {exc.colno} "
                            f"({exc.msg})") from None
    except _BadToken as exc:
        at = text.find(exc.token)  # the first such literal (the parser stopped at it)
        line = text.count("\n", 0, at) + 1
        column = at - (text.rfind("\n", 0, at) + 1) + 1
        raise SnapshotError(f"not a valid snapshot: {_clip(exc.token)} {exc.reason}, at line {line}, "
                            f"column {column}") from None
    except RecursionError:
        raise SnapshotError(f"not a snapshot: arrays or objects nested deeper than {MAX_DEPTH} "
                            f"{_where_too_deep(text)}") from None
    if not isinstance(data, dict):
        raise SnapshotError("not a snapshot: expected a JSON object at the top level")
    too_deep = _too_deep(data)
    if too_deep is not None:
        raise SnapshotError(f"field '{too_deep}': nested deeper than {MAX_DEPTH} (a snapshot's fields "
                            "are at most 4 deep)")
    if data.get("format") != FORMAT:
        raise SnapshotError(f"field 'format': expected {FORMAT!r}, got {_short(data.get('format'))}")
    version = data.get("version")
    if type(version) is not int or version != VERSION:
        raise SnapshotError(f"field 'version': this hybridviz reads version {VERSION}, "
                            f"got {_short(version)}")
    return data


class _BadToken(Exception):
    """A number literal the reader refuses (raised inside json.loads, placed in the text after)."""

    def __init__(self, token: str, reason: str):
        super().__init__(token)
        self.token, self.reason = token, reason


def _too_deep(data) -> str | None:
    """The path of the first value nested deeper than MAX_DEPTH (iteratively: no recursion), or None."""
    stack = [(data, "", 1)]
    while stack:
        value, where, depth = stack.pop()
        if isinstance(value, (dict, list)) and depth > MAX_DEPTH:
            return _clip(where, 80) if where else "(top level)"
        if isinstance(value, dict):
            stack.extend((v, f"{where}.{_key(k)}" if where else _key(k), depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(value))
    return None


def _where_too_deep(text: str) -> str:
    """'at line L, column C': where the brackets of JSON `text` first open deeper than MAX_DEPTH."""
    depth, in_string, escaped, line, column = 0, False, False, 1, 0
    for char in text:
        column += 1
        if char == "\n":
            line, column = line + 1, 0
        elif in_string:
            escaped, in_string = (not escaped and char == "\\"), in_string and (escaped or char != '"')
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return f"at line {line}, column {column}"
        elif char in "]}":
            depth -= 1
    return "(somewhere)"


def _key(key: str) -> str:
    """An object key as a field path shows it (JSON-quoted unless a plain name: one printable line)."""
    return key if key.isidentifier() else json.dumps(key)


def _clip(text: str, length: int = 40) -> str:
    return text if len(text) <= length else text[:length - 3] + "..."


def read_state(data: dict, scenes_dir: Path | str | Scenes = SCENES_DIR,
               lessons: dict[str, Lesson] | None = None) -> tuple[SnapshotState, Mechanism]:
    """Validate a parsed snapshot against its scene and return what it restores and the mechanism.

    The snapshot names its scene by id, looked up among `scenes_dir`'s files (a directory or a
    :class:`~hybridviz.catalog.Scenes`), never as a path: a snapshot cannot make the app read a file
    elsewhere, nor tell whether one exists. The optional ``lesson`` is checked against `lessons`
    (default: the lessons of lessons/)."""
    scene_id = _field(data, "scene", str)
    scenes = scenes_dir if isinstance(scenes_dir, Scenes) else Scenes(scenes_dir)
    try:
        scene = scenes.load(scene_id)
    except HybridvizError as exc:
        raise SnapshotError(f"field 'scene': {exc}") from None
    mechanism = Mechanism(scene)
    settings_raw = _field(data, "settings", dict)
    inverse = _field(settings_raw, "inverse", str, "settings.inverse")
    if inverse not in INVERSES:
        raise SnapshotError(f"field 'settings.inverse': expected one of {', '.join(INVERSES)}, got {inverse!r}")
    metric = settings_raw.get("metric", "identity")  # absent in the first snapshots: the identity
    if metric not in METRICS:
        raise SnapshotError(f"field 'settings.metric': expected one of {', '.join(METRICS)}, got {_short(metric)}")
    k3 = 3 * mechanism.n_contacts
    ep = _matrix(settings_raw, "essential_position", None, 3, "settings.essential_position")
    ef = _matrix(settings_raw, "essential_force", None, k3, "settings.essential_force")
    f_c = _vector(settings_raw, "contact_force", k3, "settings.contact_force")
    settings = Settings(essential_position=tuple(map(tuple, ep)), essential_force=tuple(map(tuple, ef)),
                        contact_force=tuple(f_c), inverse=inverse, metric=metric)
    mech = _field(data, "mechanism", dict)
    joints = _field(mech, "joints", list, "mechanism.joints")
    if len(joints) != mechanism.n:
        raise SnapshotError(f"field 'mechanism.joints': scene {scene_id!r} has {mechanism.n} joints, "
                            f"the snapshot lists {len(joints)}")
    q = np.empty(mechanism.n)
    for i, (entry, joint) in enumerate(zip(joints, mechanism.joints)):
        where = f"mechanism.joints[{i}]"
        if not isinstance(entry, dict):
            raise SnapshotError(f"field '{where}': expected an object")
        if entry.get("name") != joint.name:
            raise SnapshotError(f"field '{where}.name': expected {joint.name!r}, got {entry.get('name')!r}")
        q[i] = _number(entry, "q", f"{where}.q")
    motion = _field(data, "motion", dict)
    dr = _vector(motion, "dr", 3, "motion.dr")
    residual = mechanism.closure_residual(q)
    if not np.max(np.abs(residual), initial=0.0) <= 1e-6:  # NaN (an overflow) does not close it either
        raise SnapshotError(f"field 'mechanism.joints': the configuration does not close the loop "
                            f"(residual {np.max(np.abs(residual)):.3g}); the file was changed by hand?")
    return SnapshotState(scene_id=scene_id, q=q, dr=dr, settings=settings,
                         comparison=_comparison(data, scene_id),
                         lesson=read_lesson(data, scene_id, lessons)), mechanism


def read_lesson(data: dict, scene_id: str, lessons: dict[str, Lesson] | None = None) -> tuple[str, str] | None:
    """Validate the optional ``lesson`` field, ``{"id": LESSON, "step": STEP}``: the lesson must be one
    of `lessons` (default: lessons/), fit the scene and have that step. Return (id, step) or None."""
    if "lesson" not in data:
        return None
    raw = _field(data, "lesson", dict)
    lesson_id = _field(raw, "id", str, "lesson.id")
    step_id = _field(raw, "step", str, "lesson.step")
    if lessons is None:
        lessons, _ = load_lessons()
    try:
        item, _ = find_step(lessons, lesson_id, step_id)
    except HybridvizError as exc:
        raise SnapshotError(f"field 'lesson.{'id' if lesson_id not in lessons else 'step'}': {exc}") from None
    if not item.fits(scene_id):
        raise SnapshotError(f"field 'lesson.id': lesson {lesson_id!r} is not for scene {scene_id!r} "
                            f"(it is for {', '.join(item.scenes)})")
    return lesson_id, step_id


def load(text: str | bytes, scenes_dir: Path | str | Scenes = SCENES_DIR,
         source: str = "snapshot", lessons: dict[str, Lesson] | None = None) -> tuple[SnapshotState, Mechanism, Analysis]:
    """Parse, validate and recompute a snapshot; raise SnapshotError naming `source` (the file) and
    the field for anything wrong with it."""
    data = parse(text, source)
    try:
        return _recompute(data, scenes_dir, lessons)
    except SnapshotError as exc:
        raise SnapshotError(f"{source}: {exc}") from None


def _recompute(data: dict, scenes_dir, lessons=None) -> tuple[SnapshotState, Mechanism, Analysis]:
    state, mechanism = read_state(data, scenes_dir, lessons)
    try:
        analysis = analyze(mechanism, state.q, state.dr, state.settings)
    except HybridvizError as exc:
        raise SnapshotError(f"field 'settings': the snapshot's settings cannot be analysed: {exc}") from None
    return state, mechanism, analysis


def check(text: str | bytes, scenes_dir: Path | str | Scenes = SCENES_DIR, source: str = "snapshot",
          lessons: dict[str, Lesson] | None = None) -> list[str]:
    """Recompute a snapshot from its mechanism and settings; return one line per mismatch (a bad
    optional ``lesson`` field raises SnapshotError, as any other bad field)."""
    data = parse(text, source)
    try:
        _, mechanism, analysis = _recompute(data, scenes_dir, lessons)
    except SnapshotError as exc:
        raise SnapshotError(f"{source}: {exc}") from None
    expected = to_dict(mechanism, analysis)
    mismatches: list[str] = []
    for section in ("motion", "force", "matrices", "mechanism", "checks", "raibert_craig_I_minus_S",
                    "settings"):
        _compare(data.get(section), expected[section], section, mismatches)
    return mismatches


def _compare(got, want, where: str, out: list[str]) -> None:
    if len(out) > 200:
        return
    if isinstance(want, dict):
        if not isinstance(got, dict):
            out.append(f"{where}: expected an object, got {_short(got)}")
            return
        for key in want:
            if key not in got:
                out.append(f"{where}.{key}: missing")
            else:
                _compare(got[key], want[key], f"{where}.{key}", out)
        return
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            out.append(f"{where}: expected a list of {len(want)}, got {_short(got)}")
            return
        for i, (g, w) in enumerate(zip(got, want)):
            _compare(g, w, f"{where}[{i}]", out)
        return
    if isinstance(want, bool) or want is None or isinstance(want, str):
        if type(got) is not type(want) or got != want:  # 1 is not true, 0 not false
            out.append(f"{where}: snapshot has {_short(got)}, recomputed {_short(want)}")
        return
    if isinstance(got, bool) or not isinstance(got, (int, float)):
        out.append(f"{where}: expected a number, got {_short(got)}")
    elif abs(got - want) > CHECK_TOL * (1.0 + abs(want)):
        out.append(f"{where}: snapshot has {got:.10g}, recomputed {want:.10g}")


def _short(v) -> str:
    text = json.dumps(v)
    return text if len(text) < 60 else text[:57] + "..."


def _field(obj: dict, key: str, kind: type, where: str | None = None):
    where = where or key
    if key not in obj:
        raise SnapshotError(f"field '{where}': missing")
    value = obj[key]
    if not isinstance(value, kind) or (kind is str and not value):
        raise SnapshotError(f"field '{where}': expected {kind.__name__}, got {_short(value)}")
    return value


def _number(obj: dict, key: str, where: str) -> float:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SnapshotError(f"field '{where}': expected a finite number, got {_short(value)}")
    return float(value)


def _vector(obj: dict, key: str, length: int, where: str) -> np.ndarray:
    value = _field(obj, key, list, where)
    if len(value) != length:
        raise SnapshotError(f"field '{where}': expected {length} numbers, got {len(value)}")
    return np.array([_number({"v": v}, "v", f"{where}[{i}]") for i, v in enumerate(value)])


def _matrix(obj: dict, key: str, rows: int | None, cols: int, where: str) -> np.ndarray:
    value = _field(obj, key, list, where)
    if rows is not None and len(value) != rows:
        raise SnapshotError(f"field '{where}': expected {rows} rows, got {len(value)}")
    out = np.empty((len(value), cols))
    for i, row in enumerate(value):
        if not isinstance(row, list):
            raise SnapshotError(f"field '{where}[{i}]': expected a list of {cols} numbers")
        out[i] = _vector({"r": row}, "r", cols, f"{where}[{i}]")
    return out
