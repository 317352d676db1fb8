"""Lessons as data: the paper's design procedure in eight steps, read from ``lessons/*.toml``.

A lesson names the scenes it fits (``"*"``: any) and gives per step a title, a few plain sentences,
what the figure highlights, equations (from :data:`EQUATIONS` by name, or the teacher's own MathML)
whose placeholders (``{P_ap}``) are filled with the live numbers of an
:class:`~hybridviz.analysis.Analysis`, and an optional predict-then-reveal question with its scorer.
Every problem in a file is one :class:`LessonError` naming the file and the field. The rendered MathML
uses only presentation elements (Chromium draws them with its own fonts: nothing is fetched).
"""

from __future__ import annotations

import math
import re
import string
import sys
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from html import escape
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from hybridviz.analysis import Analysis
from hybridviz.errors import LessonError
from hybridviz.feasibility import FeasibilityTable
from hybridviz.fields import FieldError, Fields
from hybridviz.scene import FORCE_AXES, POSITION_AXES, Scene

LESSONS_DIR = Path(__file__).resolve().parent.parent / "lessons"
STEPS = ("constraint", "allowable_motion", "essential", "filter", "forces", "feasibility", "controller",
         "comparison")
"""The eight steps, in the paper's order: (6) and the virtual pairs; (11) and dr'; (15); (29) and dr'';
(12), (30); feasibility; Figure 7; the four controllers side by side."""

MATRICES = ("J_t", "J_c", "J_t_pinv", "P_ap", "P_af", "P_af_active", "E_p", "E_f", "wP_ep", "jP_ep", "F_p",
            "wP_ef", "jP_ef", "F_f", "wP_ap", "wP_af", "wF_p")
VECTORS = ("dr", "dr_allowable", "dr_filtered", "dtheta_requested", "dtheta_allowable", "dtheta_filtered",
           "contact_force", "tau_requested", "tau_filtered")
SCALARS = ("n", "k", "alpha", "beta", "allowable_dof", "force_dof", "rank_J_c", "rank_jP_ep",
           "rank_jP_ep_P_ap", "rank_jP_ef", "rank_jP_ef_P_af", "error_dr_allowable", "error_dr_filtered")
TEXTS = ("position_names", "force_names", "joint_names")
PLACEHOLDERS = MATRICES + VECTORS + SCALARS + TEXTS
FIGURE_PARTS = ("arm", "virtual_joints", "contact", "gizmo", "ghost_allowable", "ghost_filtered",
                "allowable_motion", "essential_motion", "allowable_force", "essential_force", "twist_inset",
                "essential_toggles", "checks", "feasibility_table", "feasibility_map", "simulation",
                "figure7", "comparison", "force_arrow")
HIGHLIGHTS = FIGURE_PARTS + VECTORS + MATRICES
"""What a step may highlight: parts of the figure and panels, arrows (vectors) and matrices by name."""

QUESTION_KINDS = ("predict", "feasible_choice")
PREDICT_TARGETS = ("dr_filtered", "dr_allowable")
FULL_MARKS = 0.05
"""A predicted motion within this share of the requested motion's size gets full marks."""
MATHML_NS = "http://www.w3.org/1998/Math/MathML"
MAX_TEXT = 1200  # characters of a step's text, a question's prompt or explanation
MAX_TITLE = 120  # characters of a title
MAX_FILE = 256 * 1024  # bytes of a lesson file
MAX_MATHML = 20000  # characters of a teacher's equation

_ELEMENTS = frozenset((
    "math", "mrow", "mi", "mo", "mn", "ms", "mtext", "mspace", "msub", "msup", "msubsup", "mfrac", "msqrt",
    "mroot", "mover", "munder", "munderover", "mtable", "mtr", "mtd", "mstyle", "mpadded", "mphantom",
    "menclose", "semantics", "annotation"))
_ATTRIBUTES = frozenset((
    "display", "displaystyle", "mathvariant", "stretchy", "fence", "separator", "form", "lspace", "rspace",
    "columnalign", "rowalign", "columnspacing", "rowspacing", "columnlines", "rowlines", "frame", "notation",
    "linethickness", "width", "height", "depth", "scriptlevel", "accent", "accentunder", "movablelimits",
    "largeop", "symmetric", "class", "encoding", "data-symbol"))
_SPEC = re.compile(r"\.[1-6][fge]")


@dataclass(frozen=True)
class Question:
    """A predict-then-reveal question: drag where a motion goes, or tick the feasible choices."""

    kind: str  # "predict" | "feasible_choice"
    prompt: str
    target: str = "dr_filtered"  # predict: the motion to predict
    choices: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = ()  # feasible_choice: (position, force)
    explanation: str = ""  # shown with the answer


@dataclass(frozen=True)
class Step:
    id: str  # one of STEPS
    title: str
    text: str  # plain sentences; may hold scalar and name placeholders
    highlight: tuple[str, ...]
    equations: tuple[str, ...]  # names in EQUATIONS
    mathml: str  # a teacher's own <math> template, or ""
    question: Question | None
    essential: tuple[tuple[str, ...], tuple[str, ...]] | None = None  # (position, force) the step ticks


@dataclass(frozen=True)
class Lesson:
    id: str
    title: str
    scenes: tuple[str, ...]  # scene ids it fits; ("*",) fits every scene
    steps: tuple[Step, ...]
    source: str

    def fits(self, scene_id: str) -> bool:
        return "*" in self.scenes or scene_id in self.scenes


@dataclass(frozen=True)
class RenderedStep:
    """A step with its live numbers: what the panel shows."""

    id: str
    title: str
    text: str  # plain text (escape it as any other text)
    highlight: tuple[str, ...]
    equations: tuple[str, ...]  # MathML, one <math> element each (EQUATIONS' are display="block")
    question: Question | None


# --------------------------------------------------------------------------------------------------
# The equations, as MathML templates (the paper's symbols; the reading notes' versions of (15)-(20)).


def _s(base: str, sub: str, sup: str = "") -> str:
    """A symbol with a subscript (and a superscript): J_c, J_t^+."""
    if sup:
        return f"<msubsup><mi>{base}</mi><mi>{sub}</mi><mo>{sup}</mo></msubsup>"
    return f"<msub><mi>{base}</mi><mi>{sub}</mi></msub>"


def _p(space: str, kind: str) -> str:
    """A projector with its space prefix: jP_ap, wP_ep (the prefix as a presubscript in words)."""
    prefix = f"<msub><mi></mi><mi>{space}</mi></msub>" if space else ""
    return f"<mrow>{prefix}{_s('P', kind)}</mrow>"


_JT, _JTP, _JC, _JCP = _s("J", "t"), _s("J", "t", "+"), _s("J", "c"), _s("J", "c", "+")
_EQ = "<mo>=</mo>"
_DR = "<mi>δ</mi><mi>r</mi>"
EQUATIONS = {
    "eq6": f"<mi>δ</mi>{_s('x', 'c')}{_EQ}{_JC}<mi>δ</mi><mi>θ</mi>{_EQ}<mn>0</mn><mo>,</mo><mspace width='1em'/>"
           f"{_JC}{_EQ}{{J_c}}",
    "eq11": f"{_p('j', 'ap')}{_EQ}<mi>I</mi><mo>−</mo>{_JCP}{_JC}{_EQ}{{P_ap}}",
    "dr_allowable": f"<mi>δ</mi><msup><mi>r</mi><mo>′</mo></msup>{_EQ}{_JT}{_p('j', 'ap')}{_JTP}{_DR}{_EQ}"
                    f"{{wP_ap}}{{dr}}{_EQ}{{dr_allowable}}",
    "eq15": f"{_p('w', 'ep')}{_EQ}{_s('E', 'p')}<msup><mrow><mo>(</mo><msubsup><mi>E</mi><mi>p</mi><mi>T</mi>"
            f"</msubsup>{_s('E', 'p')}<mo>)</mo></mrow><mrow><mo>−</mo><mn>1</mn></mrow></msup>"
            f"<msubsup><mi>E</mi><mi>p</mi><mi>T</mi></msubsup>{_EQ}{{wP_ep}}<mo>,</mo><mspace width='1em'/>"
            f"{_s('E', 'p')}{_EQ}{{E_p}}",
    "eq19": f"{_p('j', 'ep')}{_EQ}{_JTP}{_p('w', 'ep')}{_JT}{_EQ}{{jP_ep}}",
    "eq29": f"{_s('F', 'p')}{_EQ}{_p('j', 'ap')}<msup><mrow><mo>(</mo>{_p('j', 'ep')}{_p('j', 'ap')}<mo>)</mo>"
            f"</mrow><mo>+</mo></msup>{_p('j', 'ep')}{_EQ}{{F_p}}",
    "dr_filtered": f"<mi>δ</mi><msup><mi>r</mi><mo>″</mo></msup>{_EQ}{_JT}{_s('F', 'p')}{_JTP}{_DR}{_EQ}"
                   f"{{wF_p}}{{dr}}{_EQ}{{dr_filtered}}",
    "essential_error": f"<mo>‖</mo>{_p('w', 'ep')}<mo>(</mo><mi>δ</mi><msup><mi>r</mi><mo>′</mo></msup><mo>−</mo>"
                       f"{_DR}<mo>)</mo><mo>‖</mo>{_EQ}{{error_dr_allowable}}<mo>,</mo><mspace width='1em'/>"
                       f"<mo>‖</mo>{_p('w', 'ep')}<mo>(</mo><mi>δ</mi><msup><mi>r</mi><mo>″</mo></msup><mo>−</mo>"
                       f"{_DR}<mo>)</mo><mo>‖</mo>{_EQ}{{error_dr_filtered}}",
    "eq12": f"{_p('j', 'af')}{_EQ}<msup><mrow><mo>(</mo>{_JCP}{_JC}<mo>)</mo></mrow><mi>T</mi></msup>{_EQ}"
            f"{{P_af}}",
    "active_force": f"{_p('j', 'af')}<mo>∩</mo><mi>span</mi><mo>(</mo><mi>A</mi><mo>)</mo>{_EQ}{{P_af_active}}",
    "eq20": f"{_p('j', 'ef')}{_EQ}<msubsup><mi>J</mi><mi>c</mi><mi>T</mi></msubsup>{_p('w', 'ef')}"
            f"<msup><mrow><mo>(</mo><msubsup><mi>J</mi><mi>c</mi><mi>T</mi></msubsup><mo>)</mo></mrow><mo>+</mo>"
            f"</msup>{_EQ}{{jP_ef}}",
    "eq30": f"{_s('F', 'f')}{_EQ}{_p('j', 'af')}<msup><mrow><mo>(</mo>{_p('j', 'ef')}{_p('j', 'af')}<mo>)</mo>"
            f"</mrow><mo>+</mo></msup>{_p('j', 'ef')}{_EQ}{{F_f}}",
    "tau_filtered": f"<mi>τ</mi>{_EQ}{_s('F', 'f')}<msubsup><mi>J</mi><mi>c</mi><mi>T</mi></msubsup>"
                    f"{_s('f', 'c')}{_EQ}{{tau_filtered}}<mo>,</mo><mspace width='1em'/>{_s('f', 'c')}{_EQ}"
                    f"{{contact_force}}",
    "feasibility": f"<mi>rank</mi><mo>(</mo>{_p('j', 'ep')}{_p('j', 'ap')}<mo>)</mo>{_EQ}{{rank_jP_ep_P_ap}}"
                   f"<mo>,</mo><mspace width='0.5em'/><mi>rank</mi><mo>(</mo>{_p('j', 'ep')}<mo>)</mo>{_EQ}"
                   f"{{rank_jP_ep}}<mo>;</mo><mspace width='1em'/><mi>rank</mi><mo>(</mo>{_p('j', 'ef')}"
                   f"{_p('j', 'af')}<mo>)</mo>{_EQ}{{rank_jP_ef_P_af}}<mo>,</mo><mspace width='0.5em'/>"
                   f"<mi>rank</mi><mo>(</mo>{_p('j', 'ef')}<mo>)</mo>{_EQ}{{rank_jP_ef}}",
    "figure7": f"<mi>τ</mi>{_EQ}{_s('K', 'p')}{_s('F', 'p')}<mo>(</mo>{_s('θ', 'd')}<mo>−</mo><mi>θ</mi><mo>)</mo>"
               f"<mo>+</mo>{_s('K', 'd')}{_s('F', 'p')}<mo>(</mo><msub><mover><mi>θ</mi><mo>˙</mo></mover><mi>d</mi>"
               f"</msub><mo>−</mo><mover><mi>θ</mi><mo>˙</mo></mover><mo>)</mo><mo>+</mo>{_s('F', 'f')}<mo>[</mo>"
               f"{_s('τ', 'f')}<mo>+</mo>{_s('K', 'f')}<mo>(</mo>{_s('τ', 'f')}<mo>−</mo>{_s('τ', 'm')}<mo>)</mo>"
               f"<mo>]</mo><mo>+</mo><mi>g</mi><mo>(</mo><mi>θ</mi><mo>)</mo><mo>,</mo><mspace width='1em'/>"
               f"{_s('F', 'f')}{_s('τ', 'f')}{_EQ}{{tau_filtered}}",
}
# The templates' own fences enclose symbols only: they keep their size (else a fence stretches to the
# tallest thing in its row, a matrix further on). The brackets of a live matrix stretch around it.
EQUATIONS = {name: f'<math xmlns="{MATHML_NS}" display="block">'
                   + re.sub(r"<mo>([()\[\]‖])</mo>", r'<mo stretchy="false">\1</mo>', body) + "</math>"
             for name, body in EQUATIONS.items()}
"""The paper's equations by name, as MathML templates with placeholders for the live numbers."""


# --------------------------------------------------------------------------------------------------
# Loading


def discover_lessons(directory: Path | str = LESSONS_DIR) -> dict[str, Path]:
    """Return every lesson file in `directory`, keyed by lesson id (the file stem), sorted."""
    return {p.stem: p for p in sorted(Path(directory).glob("*.toml"))}


def load_lesson(name_or_path: str | Path, directory: Path | str = LESSONS_DIR) -> Lesson:
    """Load and validate a lesson by id (a file in `directory`) or by path; raise LessonError."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        found = discover_lessons(directory)
        if str(name_or_path) not in found:
            raise LessonError(f"unknown lesson {str(name_or_path)!r}: the lessons are "
                              f"{', '.join(found) or 'none'}")
        path = found[str(name_or_path)]
    try:
        size = path.stat().st_size
        if size > MAX_FILE:
            raise LessonError(f"{path}: {size} bytes; a lesson file has at most {MAX_FILE // 1024} KiB")
        data = path.read_bytes()
    except OSError as exc:
        raise LessonError(f"{path}: cannot read the file ({exc.strerror})") from None
    return parse_lesson(data, lesson_id=path.stem, source=str(path))


def load_lessons(directory: Path | str = LESSONS_DIR) -> tuple[dict[str, Lesson], tuple[str, ...]]:
    """Load every lesson of `directory`; return the good ones by id and one message per bad file.

    A bad file never hides the others: the app lists what loaded and says what did not.
    """
    lessons, problems = {}, []
    for lesson_id, path in discover_lessons(directory).items():
        try:
            lessons[lesson_id] = load_lesson(path)
        except LessonError as exc:
            problems.append(str(exc))
    return lessons, tuple(problems)


def lessons_for(scene_id: str, lessons: dict[str, Lesson], named: str | None = None) -> list[Lesson]:
    """Return the lessons for a scene, best first.

    First the lesson the scene names (`named`, for a scene file's ``lesson`` field), then the lessons
    that name the scene in their ``scenes``, then the generic ones (``scenes = ["*"]``), each group by id.
    """
    out = [lessons[named]] if named in lessons else []
    out += [lesson for _, lesson in sorted(lessons.items())
            if scene_id in lesson.scenes and lesson not in out]
    out += [lesson for _, lesson in sorted(lessons.items()) if "*" in lesson.scenes and lesson not in out]
    return out


def find_step(lessons: dict[str, Lesson], lesson_id, step_id) -> tuple[Lesson, int]:
    """Return a lesson and the index of one of its steps, e.g. from a snapshot's ``{lesson, step}``.

    Raises LessonError naming what does not exist (a snapshot that opens on step "filter" of the jig
    hand's lesson reads ``find_step(lessons, "jig_hand", "filter")``).
    """
    if not isinstance(lesson_id, str) or lesson_id not in lessons:
        raise LessonError(f"no lesson {lesson_id!r}: the lessons are {', '.join(sorted(lessons)) or 'none'}")
    item = lessons[lesson_id]
    ids = [step.id for step in item.steps]
    if not isinstance(step_id, str) or step_id not in ids:
        raise LessonError(f"lesson {lesson_id!r} has no step {step_id!r}: its steps are {', '.join(ids)}")
    return item, ids.index(step_id)


def parse_lesson(data: str | bytes, lesson_id: str, source: str = "<string>") -> Lesson:
    """Parse and validate lesson TOML (text, or bytes that must be UTF-8); raise LessonError."""
    if isinstance(data, bytes):
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise LessonError(f"{source}: not UTF-8 text (byte {exc.start}); save the lesson as UTF-8") from None
    try:
        raw = tomllib.loads(data)
    except tomllib.TOMLDecodeError as exc:
        raise LessonError(f"{source}: not valid TOML ({exc})") from None
    try:
        return _build_lesson(Fields(raw, ""), lesson_id, source)
    except FieldError as exc:
        raise LessonError(f"{source}: field '{exc.field}': {exc.message}") from None


def _build_lesson(f: Fields, lesson_id: str, source: str) -> Lesson:
    title = _short(f, "title")
    scenes = f.strings("scenes")
    if not scenes or not all(scenes):
        raise FieldError("scenes", "name at least one scene id, or \"*\" for every scene (no empty names)")
    steps = tuple(_step(t) for t in f.tables("steps"))
    seen = set()
    for i, step in enumerate(steps):
        if step.id in seen:
            raise FieldError(f"steps[{i}].step", f"step {step.id!r} appears twice: each step once")
        seen.add(step.id)
    f.finish()
    return Lesson(id=lesson_id, title=title, scenes=scenes, steps=steps, source=source)


def _step(f: Fields) -> Step:
    step_id = f.string("step", choices=STEPS)
    title = _short(f, "title")
    text = _text(f, "text")
    _placeholders(text, f"{f.path}.text", SCALARS + TEXTS)
    highlight = f.strings("highlight", default=[])
    for name in highlight:
        if name not in HIGHLIGHTS:
            raise FieldError(f"{f.path}.highlight", f"unknown part {name!r}: use names from "
                                                     f"{', '.join(HIGHLIGHTS)}")
    equations = f.strings("equations", default=[])
    for name in equations:
        if name not in EQUATIONS:
            raise FieldError(f"{f.path}.equations", f"unknown equation {name!r}: use names from "
                                                     f"{', '.join(EQUATIONS)}")
    mathml = f.string("mathml", default=" ").strip()
    if mathml:
        check_mathml(mathml, f"{f.path}.mathml")
    question_f = f.table("question", required=False)
    question = _question(question_f) if question_f is not None else None
    essential_f = f.table("essential", required=False)
    essential = _essential(essential_f) if essential_f is not None else None
    f.finish()
    return Step(step_id, title, text, highlight, equations, mathml, question, essential)


def _essential(f: Fields) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The essential variables a step ticks when it opens (``[steps.essential]``)."""
    position = _axes(f, "position")
    force = f.strings("force", default=[])
    for name in force:
        if name.rsplit(".", 1)[-1] not in FORCE_AXES:
            raise FieldError(f"{f.path}.force", f"unknown axis {name!r}: use fx, fy, mz "
                                                "(CONTACT.fx ... with several contacts)")
    f.finish()
    return position, force


def _axes(f: Fields, key: str) -> tuple[str, ...]:
    names = f.strings(key, default=[])
    for name in names:
        if name not in POSITION_AXES:
            raise FieldError(f"{f.path}.{key}", f"unknown axis {name!r}: use x, y, phi")
    return names


def _question(f: Fields) -> Question:
    kind = f.string("kind", choices=QUESTION_KINDS)
    prompt = _text(f, "prompt")
    explanation = _text(f, "explanation", default=" ")
    target, choices = "dr_filtered", ()
    if kind == "predict":
        target = f.string("target", default="dr_filtered", choices=PREDICT_TARGETS)
    else:
        rows = []
        for cf in f.tables("choices"):
            position = cf.strings("position", default=[])
            for name in position:
                if name not in POSITION_AXES:
                    raise FieldError(f"{cf.path}.position", f"unknown axis {name!r}: use x, y, phi")
            force = cf.strings("force", default=[])
            for name in force:
                if name.rsplit(".", 1)[-1] not in FORCE_AXES:
                    raise FieldError(f"{cf.path}.force", f"unknown axis {name!r}: use fx, fy, mz "
                                                         "(CONTACT.fx ... with several contacts)")
            cf.finish()
            rows.append((position, force))
        if len(rows) < 2:
            raise FieldError(f"{f.path}.choices", "give at least two choices to tick from")
        choices = tuple(rows)
    f.finish()
    return Question(kind, prompt, target, choices, explanation)


def _short(f: Fields, key: str) -> str:
    value = f.string(key).strip()
    if not value or len(value) > MAX_TITLE or "\n" in value:
        raise FieldError(f"{f.path}.{key}" if f.path else key,
                         f"a title is one line of 1 to {MAX_TITLE} characters, got {len(value)}")
    return value


def _text(f: Fields, key: str, default=None) -> str:
    value = f.string(key, default=default).strip()
    if len(value) > MAX_TEXT:
        raise FieldError(f"{f.path}.{key}", f"{len(value)} characters: keep it to a few sentences "
                                            f"(at most {MAX_TEXT})")
    return value


def _placeholders(template: str, field: str, allowed: tuple[str, ...]) -> list[str]:
    """Return the placeholder names of `template`; raise FieldError for an unknown or malformed one."""
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as exc:
        raise FieldError(field, f"bad placeholder ({exc}); write {{name}}, and {{{{ }}}} for a brace") from None
    names = []
    for _, name, spec, conversion in parts:
        if name is None:
            continue
        if name not in allowed:
            raise FieldError(field, f"unknown placeholder {{{name}}}: use names from {', '.join(allowed)}")
        if conversion is not None or (spec and not _SPEC.fullmatch(spec)):
            raise FieldError(field, f"bad placeholder {{{name}:{spec}}}: a format is .Nf, .Ng or .Ne, N in 1-6")
        names.append(name)
    return names


def check_mathml(template: str, field: str = "mathml") -> list[str]:
    """Check that `template` is one <math> element of presentation MathML; return its placeholders.

    Only the elements and attributes a formula needs are allowed (no script, style, link or event
    attribute), placeholders only in text. Raises FieldError naming `field`.
    """
    if len(template) > MAX_MATHML:
        raise FieldError(field, f"{len(template)} characters: an equation has at most {MAX_MATHML}")
    if "<!" in template or "<?" in template:
        raise FieldError(field, "no DOCTYPE, entity declarations, comments or processing instructions")
    try:
        root = ElementTree.fromstring(template)
    except ElementTree.ParseError as exc:
        raise FieldError(field, f"not well-formed MathML ({exc})") from None
    for element in root.iter():
        namespace, _, tag = element.tag.rpartition("}")
        if namespace.lstrip("{") not in ("", MATHML_NS) or tag not in _ELEMENTS:
            raise FieldError(field, f"element <{tag}> is not allowed: use presentation MathML "
                                    "(mi, mo, mn, mrow, msub, mfrac, mtable, ...)")
        for attribute, value in element.attrib.items():
            if attribute not in _ATTRIBUTES and attribute != "xmlns":
                raise FieldError(field, f"attribute {attribute!r} of <{tag}> is not allowed")
            if "{" in value or "}" in value:
                raise FieldError(field, f"attribute {attribute!r} of <{tag}>: placeholders go in text only")
    if root.tag.rpartition("}")[2] != "math":
        raise FieldError(field, "the equation must be one <math> element")
    return _placeholders(template, field, PLACEHOLDERS)


# --------------------------------------------------------------------------------------------------
# Rendering with the live numbers


def values(analysis: Analysis) -> dict[str, object]:
    """Return every placeholder's value for `analysis`: arrays, ints, floats or tuples of names."""
    r = analysis.checks.ranks
    out: dict[str, object] = {name: getattr(analysis, name) for name in MATRICES + VECTORS}
    out.update(
        n=len(analysis.q), k=analysis.J_c.shape[0] // 3, alpha=analysis.E_p.shape[1],
        beta=analysis.E_f.shape[1], allowable_dof=r["J_t P_ap"], force_dof=r["P_af_active"],
        rank_J_c=r["J_c"], rank_jP_ep=r["jP_ep"], rank_jP_ep_P_ap=r["jP_ep P_ap"], rank_jP_ef=r["jP_ef"],
        rank_jP_ef_P_af=r["jP_ef P_af_active"], error_dr_allowable=analysis.essential_error["dr_allowable"],
        error_dr_filtered=analysis.essential_error["dr_filtered"], position_names=analysis.position_names,
        force_names=analysis.force_names, joint_names=analysis.joint_names,
    )
    return out


def render_equation(template: str, analysis: Analysis, conceal: tuple[str, ...] = ()) -> str:
    """Return the MathML of `template` with every placeholder replaced by its live value.

    Matrices and vectors become bracketed <mtable>s (vectors as columns) marked
    ``data-symbol="NAME"``, numbers 4 significant digits (``.Ng`` etc. to change), names escaped text.
    `template` must have passed :func:`check_mathml` (every loaded lesson's and EQUATIONS' have).
    Placeholders named in `conceal` show as ``?`` (a question's answer, before it is revealed).

    >>> _number(-0.00004, ".2f"), _number(-1.5, ".4g"), _number(3, ".4g")
    ('0.00', '−1.5', '3')
    """
    live = values(analysis)
    out = []
    for literal, name, spec, _ in string.Formatter().parse(template):
        out.append(literal)
        if name in conceal:
            out.append(f'<mi data-symbol="{name}" data-concealed="true">?</mi>')
        elif name is not None:
            out.append(_mathml_value(name, live[name], spec or ".4g"))
    return "".join(out)


def render_text(template: str, analysis: Analysis) -> str:
    """Return a step's plain text with its scalar and name placeholders filled."""
    live = values(analysis)
    out = []
    for literal, name, spec, _ in string.Formatter().parse(template):
        out.append(literal)
        if name is not None:
            value = live[name]
            out.append(", ".join(value) if isinstance(value, tuple) else _number(value, spec or ".4g"))
    return "".join(out)


def concealed(question: Question | None) -> tuple[str, ...]:
    """Return the placeholders that give away `question`'s answer (shown as ``?`` until Reveal)."""
    if question is None or question.kind != "predict":
        return ()
    return (question.target, f"error_{question.target}")


def render_step(step: Step, analysis: Analysis, scene: Scene, conceal: tuple[str, ...] = ()) -> RenderedStep:
    """Return `step` with its equations and text filled from `analysis` of `scene`, the placeholders
    in `conceal` (see :func:`concealed`) shown as ``?``.

    Raises LessonError when a question or the step's essential variables name a force axis the scene
    does not have.
    """
    axes = scene.force_axis_names()
    if step.question is not None:
        for _, force in step.question.choices:
            bad = [name for name in force if name not in axes]
            if bad:
                raise LessonError(f"step {step.id!r}: the question's force {bad[0]!r} is not an axis of "
                                  f"scene {scene.id!r} ({', '.join(axes)})")
    if step.essential is not None:
        bad = [name for name in step.essential[1] if name not in axes]
        if bad:
            raise LessonError(f"step {step.id!r}: its essential force {bad[0]!r} is not an axis of scene "
                              f"{scene.id!r} ({', '.join(axes)})")
    equations = tuple(render_equation(EQUATIONS[name], analysis, conceal) for name in step.equations)
    if step.mathml:
        equations += (render_equation(step.mathml, analysis, conceal),)
    return RenderedStep(step.id, step.title, render_text(step.text, analysis), step.highlight, equations,
                        step.question)


def _number(v, spec: str) -> str:
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    v = float(v)
    if abs(v) < 1e-12:
        v = 0.0
    text = format(v, spec)
    if text.startswith("-") and not any(c in "123456789" for c in text.split("e")[0]):
        text = text[1:]  # -0.00: no minus sign on a number shown as zero
    return text.replace("-", "−")


def _mathml_value(name: str, value, spec: str) -> str:
    if isinstance(value, tuple):
        return f"<mtext data-symbol=\"{name}\">{escape(', '.join(value))}</mtext>"
    if not isinstance(value, np.ndarray):
        return f"<mn data-symbol=\"{name}\">{_number(value, spec)}</mn>"
    A = value.reshape(-1, 1) if value.ndim == 1 else value
    if A.size == 0:
        return f"<mtext data-symbol=\"{name}\">(none)</mtext>"
    scale = float(np.abs(A).max())
    rows = "".join("<mtr>" + "".join(f"<mtd><mn>{_number(x if abs(x) > 1e-12 * scale else 0.0, spec)}</mn></mtd>"
                                     for x in row) + "</mtr>" for row in A)
    return (f"<mrow data-symbol=\"{name}\"><mo>[</mo><mtable columnalign=\"right\">{rows}</mtable>"
            "<mo>]</mo></mrow>")


# --------------------------------------------------------------------------------------------------
# Predict, then reveal


@dataclass(frozen=True)
class PredictionScore:
    """How close a predicted motion is to the real one, in the essential directions and overall.

    Errors are in metres, a turn weighted by ``angle_length`` (a turn of 1 rad counts as that many
    metres); scores in [0, 1] are 1 - error / size, the size the larger of the requested and the real
    motion, and 1 within FULL_MARKS of it.
    """

    target: str
    error_essential: float
    error_overall: float
    size: float
    essential: float
    overall: float

    @property
    def full_marks(self) -> bool:
        return self.essential == 1.0 and self.overall == 1.0


def angle_length(scene: Scene) -> float:
    """Return the end effector's link length [m]: how far a turn of 1 rad moves that link's far end."""
    robot = scene.robot(scene.end_effector.robot)
    return next(link.length for link in robot.links if link.name == scene.end_effector.link)


def score_prediction(analysis: Analysis, predicted, length: float, target: str = "dr_filtered") -> PredictionScore:
    """Score a student's predicted end-effector motion (3,) against the real `target` of `analysis`.

    The essential error is the part of the difference along the essential directions (range(E_p)),
    the overall error the whole difference; both with turns weighted by `length` [m].
    """
    if target not in PREDICT_TARGETS:
        raise LessonError(f"unknown prediction target {target!r}: use {', '.join(PREDICT_TARGETS)}")
    predicted = np.asarray(predicted, dtype=float)
    if predicted.shape != (3,) or not np.all(np.isfinite(predicted)):
        raise LessonError(f"a prediction is 3 finite numbers (dx, dy, dphi), got {predicted.tolist()!r}")
    if not (isinstance(length, (int, float)) and math.isfinite(length) and length > 0):
        raise LessonError(f"the angle's length must be a positive number of metres, got {length!r}")
    W = np.array([1.0, 1.0, length])
    real = getattr(analysis, target)
    E = analysis.essential_twist_basis
    difference = predicted - real
    error_essential = float(np.linalg.norm(W * (E @ (E.T @ difference))))
    error_overall = float(np.linalg.norm(W * difference))
    size = max(float(np.linalg.norm(W * analysis.dr)), float(np.linalg.norm(W * real)), 1e-12)
    return PredictionScore(target, error_essential, error_overall, size, _score(error_essential, size),
                           _score(error_overall, size))


def _score(error: float, size: float) -> float:
    if error <= FULL_MARKS * size:
        return 1.0
    return max(0.0, 1.0 - error / size)


@dataclass(frozen=True)
class ChoiceScore:
    """The answer to a feasible_choice question: each choice's verdict and whether it was ticked right."""

    feasible: tuple[bool, ...]
    right: tuple[bool, ...]

    @property
    def score(self) -> float:
        return sum(self.right) / len(self.right)


def score_choices(question: Question, ticked, table: FeasibilityTable) -> ChoiceScore:
    """Score the choices a student ticked as feasible (indices into ``question.choices``) by the table."""
    ticked = set(ticked)
    if not ticked <= set(range(len(question.choices))):
        raise LessonError(f"ticked choices must be indices below {len(question.choices)}, got {sorted(ticked)}")
    feasible = []
    for position, force in question.choices:
        try:
            feasible.append(table.row(position, force).feasible)
        except KeyError:
            raise LessonError(f"the choice {list(position)} / {list(force)} is not a choice of this scene") from None
    right = tuple(f == (i in ticked) for i, f in enumerate(feasible))
    return ChoiceScore(tuple(feasible), right)

