"""Lessons as data: the shipped lessons render on every scene with the live numbers; bad files are one
clear error; the predict-then-reveal scorers."""

from __future__ import annotations

import dataclasses
import re
import xml.etree.ElementTree as ElementTree

import numpy as np
import pytest

from hybridviz import feasibility, lesson, snapshot
from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.errors import SceneError
from hybridviz.scene import discover, load_scene, parse_scene

SCENES = sorted(discover())
NS = "{http://www.w3.org/1998/Math/MathML}"
# Two contacts on one robot (the braced arm of branch i18b's tests/scenes/braced_peg.toml): force axes
# table.fx ... hole.mz, a 6-row J_c.
BRACED_PEG = """
# A 4-joint arm braces its second link on a table and holds a peg in an inclined hole: two contacts on
# one robot (issue 18, item 1: the hole's sensor charged the table's force to the peg).
title = "Braced arm holding a peg"

[[robots]]
name = "arm"
base = [0.0, 0.4]
links = [
    { name = "l1", length = 0.6, mass = 1.5, q = 0.3 },
    { name = "l2", length = 0.5, mass = 1.2, q = -1.2 },
    { name = "l3", length = 0.4, mass = 0.8, q = 1.5 },
    { name = "l4", length = 0.3, mass = 0.5, q = -1.6 },
]

[end_effector]
robot = "arm"
link = "l4"

[[features]]
name = "table"
type = "line"
point = [0.0, 0.24907256]
direction = [1.0, 0.0]
length = 2.0

[[features]]
name = "hole"
type = "hole"
point = [1.34921667, 0.20113785]
direction = [0.54030231, -0.84147098]
width = 0.05
depth = 0.2

[[attachments]]
name = "brace"
role = "leg"
robot = "arm"
link = "l2"
shape = "segment"
start = [0.3, 0.0]
end = [0.3, -0.15]

[[attachments]]
name = "peg"
role = "peg"
robot = "arm"
link = "l4"
shape = "segment"
start = [0.15, 0.0]
end = [0.3, 0.0]
mass = 0.1

[[contacts]]
name = "table"
type = "surface"
feature = "table"
at = { robot = "arm", link = "l2", point = [0.3, -0.15] }

[[contacts]]
name = "hole"
type = "hole"
feature = "hole"
at = { robot = "arm", link = "l4", point = [0.3, 0.0] }

[defaults]
essential_position = ["y"]
essential_force = ["table.fy", "hole.fx"]
contact_force = [0.0, -10.0, 0.0, 0.0, 0.0, 0.0]
dr = [0.0, -0.01, 0.0]

[task]
duration = 2.0
waypoints = [[0.0, -0.04, 0.0]]
force = [0.0, -10.0, 0.0, 0.0, 0.0, 0.0]
settle = 0.5
"""


@pytest.fixture(scope="module")
def shipped():
    lessons, problems = lesson.load_lessons()
    assert problems == ()
    return lessons


@pytest.fixture(scope="module", params=SCENES)
def state(request):
    scene = load_scene(request.param)
    mechanism = Mechanism(scene)
    a = analyze(mechanism, mechanism.q_start, scene.dr, Settings.from_scene(scene))
    return scene, mechanism, a, snapshot.to_dict(mechanism, a)


def _sentences(text: str) -> int:
    return len(re.findall(r"[.!?](?=\s+[A-Z]|\s*$)", text.strip()))


def test_the_shipped_lessons_have_the_eight_steps_in_plain_sentences(shipped):
    assert {"jig_hand", "paper"} <= set(shipped)
    assert shipped["paper"].scenes == ("*",) and shipped["jig_hand"].scenes == ("jig_hand",)
    for item in shipped.values():
        assert tuple(step.id for step in item.steps) == lesson.STEPS
        for step in item.steps:
            assert 2 <= _sentences(step.text) <= 3, (item.id, step.id, step.text)
            assert step.equations and step.highlight
        assert any(step.question is not None and step.question.kind == "predict" for step in item.steps)


def test_a_scene_finds_its_lesson_first(shipped):
    assert [x.id for x in lesson.lessons_for("jig_hand", shipped)] == ["jig_hand", "paper"]
    assert [x.id for x in lesson.lessons_for("peg_in_hole", shipped)] == ["paper"]
    assert shipped["jig_hand"].fits("jig_hand") and not shipped["jig_hand"].fits("peg_in_hole")
    assert all(shipped["paper"].fits(s) for s in SCENES)
    assert [x.id for x in lesson.lessons_for("jig_hand", shipped, named="paper")] == ["paper", "jig_hand"]
    assert [x.id for x in lesson.lessons_for("jig_hand", shipped, named="missing")] == ["jig_hand", "paper"]


def test_a_scene_file_names_its_lesson(shipped):
    jig = load_scene(discover()["jig_hand"])
    assert jig.lesson == "jig_hand"
    text = discover()["jig_hand"].read_text().replace('lesson = "jig_hand"', 'lesson = "paper"')
    named = parse_scene(text, "jig_hand")
    assert [x.id for x in lesson.lessons_for(named.id, shipped, named=named.lesson)] == ["paper", "jig_hand"]
    assert parse_scene(text.replace('lesson = "paper"', ""), "jig_hand").lesson is None
    with pytest.raises(SceneError, match=r"field 'lesson': expected a lesson's id .* got '\.\./etc'"):
        parse_scene(text.replace('lesson = "paper"', 'lesson = "../etc"'), "jig_hand")


def test_a_step_is_found_by_lesson_and_step_name(shipped):
    item, index = lesson.find_step(shipped, "jig_hand", "filter")
    assert item is shipped["jig_hand"] and index == 3  # step 4 of the jig hand
    with pytest.raises(lesson.LessonError, match="no lesson 'nope': the lessons are jig_hand, paper"):
        lesson.find_step(shipped, "nope", "filter")
    with pytest.raises(lesson.LessonError, match="lesson 'paper' has no step 'intro': its steps are constraint"):
        lesson.find_step(shipped, "paper", "intro")
    with pytest.raises(lesson.LessonError, match="has no step 3"):
        lesson.find_step(shipped, "paper", 3)


def test_every_catalogue_equation_is_safe_mathml():
    for name, template in lesson.EQUATIONS.items():
        names = lesson.check_mathml(template, name)
        assert names, name  # each shows live numbers


def _expected(name: str, snap: dict, a) -> np.ndarray | float | str:
    """The value of a placeholder from the snapshot (or from numpy), not from the lesson module."""
    matrices, checks = snap["matrices"], snap["checks"]
    if name in matrices:
        return np.array(matrices[name])
    if name in snap["motion"]:
        return np.array(snap["motion"][name])
    if name in snap["force"]:
        return np.array(snap["force"][name])
    settings = snap["settings"]
    ranks = checks["ranks"]
    table = {
        "J_t_pinv": np.linalg.pinv(np.array(matrices["J_t"])),
        "E_p": np.array(settings["essential_position"]).reshape(-1, 3).T,
        "E_f": np.array(settings["essential_force"]).reshape(-1, 3 * len(snap["mechanism"]["contacts"])).T,
        "n": len(snap["mechanism"]["joints"]), "k": len(snap["mechanism"]["contacts"]),
        "alpha": len(settings["essential_position"]), "beta": len(settings["essential_force"]),
        "allowable_dof": ranks["J_t P_ap"], "force_dof": ranks["P_af_active"], "rank_J_c": ranks["J_c"],
        "rank_jP_ep": ranks["jP_ep"], "rank_jP_ep_P_ap": ranks["jP_ep P_ap"], "rank_jP_ef": ranks["jP_ef"],
        "rank_jP_ef_P_af": ranks["jP_ef P_af_active"],
        "error_dr_allowable": checks["essential_error"]["dr_allowable"],
        "error_dr_filtered": checks["essential_error"]["dr_filtered"],
        "position_names": ", ".join(settings["essential_position_names"]),
        "force_names": ", ".join(settings["essential_force_names"]),
        "joint_names": ", ".join(j["name"] for j in snap["mechanism"]["joints"]),
    }
    return table[name]


def _number(text: str) -> float:
    return float(text.replace("−", "-"))


def _check_live_numbers(equation: str, snap: dict, a) -> set[str]:
    root = ElementTree.fromstring(equation)
    assert root.tag == f"{NS}math" and root.get("display") == "block"
    shown = set()
    for element in root.iter():
        name = element.get("data-symbol")
        if name is None:
            continue
        shown.add(name)
        expected = _expected(name, snap, a)
        if isinstance(expected, str):
            assert element.text == expected
            continue
        if isinstance(expected, np.ndarray):
            cells = [[_number(mn.text) for mn in row.iter(f"{NS}mn")] for row in element.iter(f"{NS}mtr")]
            if expected.size == 0:
                assert element.text == "(none)"
                continue
            got = np.array(cells)
            want = expected.reshape(-1, 1) if expected.ndim == 1 else expected
            assert got.shape == want.shape, name
            # 4 significant digits: within 5e-4 relative, entries below the matrix's noise shown as 0
            np.testing.assert_allclose(got, want, rtol=5.1e-4, atol=1e-9 * max(1.0, np.abs(want).max()),
                                       err_msg=name)
        else:
            assert _number(element.text) == pytest.approx(expected, rel=5.1e-4, abs=1e-12), name
    return shown


def test_every_step_renders_on_every_scene_with_the_live_numbers(shipped, state):
    scene, _, a, snap = state
    for item in lesson.lessons_for(scene.id, shipped):
        for step in item.steps:
            rendered = lesson.render_step(step, a, scene)
            assert "{" not in rendered.text and "}" not in rendered.text
            assert len(rendered.equations) == len(step.equations)
            for name, equation in zip(step.equations, rendered.equations):
                placeholders = set(lesson.check_mathml(lesson.EQUATIONS[name], name))
                assert _check_live_numbers(equation, snap, a) == placeholders, (item.id, step.id, name)
                assert "style" not in equation and "href" not in equation and "@font" not in equation


def test_the_generic_lesson_renders_on_a_scene_with_two_contacts(shipped):
    scene = parse_scene(BRACED_PEG, "braced_peg")
    mechanism = Mechanism(scene)
    a = analyze(mechanism, mechanism.q_start, scene.dr, Settings.from_scene(scene))
    snap = snapshot.to_dict(mechanism, a)
    assert [x.id for x in lesson.lessons_for(scene.id, shipped)] == ["paper"]
    for step in shipped["paper"].steps:
        rendered = lesson.render_step(step, a, scene)
        for name, equation in zip(step.equations, rendered.equations):
            assert _check_live_numbers(equation, snap, a) == set(lesson.check_mathml(lesson.EQUATIONS[name]))
    forces = lesson.render_step(shipped["paper"].steps[4], a, scene).text
    assert "(table.fy, hole.fx)" in forces
    # The tick question on 512 choices: each verdict is the rank condition of E_p^T J_t N.
    table = feasibility.feasibility_table(mechanism, mechanism.q_start, Settings.from_scene(scene))
    assert len(table.rows) == 512 and table.force_axes[3:] == ("hole.fx", "hole.fy", "hole.mz")
    question = next(s.question for s in shipped["paper"].steps if s.id == "feasibility")
    J_t, J_c = np.array(snap["matrices"]["J_t"]), np.array(snap["matrices"]["J_c"])
    _, sv, Vt = np.linalg.svd(J_c)
    N = Vt[int(np.sum(sv > 1e-9)):].T
    rows = {"x": 0, "y": 1, "phi": 2}
    truth = [np.linalg.matrix_rank(np.eye(3)[[rows[x] for x in position]] @ J_t @ N, tol=1e-8) == len(position)
             for position, _ in question.choices]
    assert truth == [True, False]  # one allowable freedom: x alone, never x, y and phi
    assert lesson.score_choices(question, {i for i, t in enumerate(truth) if t}, table).score == 1.0


def test_text_placeholders_get_the_live_values(state):
    scene, _, a, snap = state
    text = lesson.render_text("{allowable_dof} left for {alpha} ({position_names}), {n} joints.", a)
    ranks = snap["checks"]["ranks"]
    names = ", ".join(snap["settings"]["essential_position_names"])
    assert text == (f"{ranks['J_t P_ap']} left for {len(snap['settings']['essential_position'])} ({names}), "
                    f"{len(snap['mechanism']['joints'])} joints.")


def test_a_teachers_mathml_is_rendered_and_names_are_escaped(state):
    scene, _, a, snap = state
    template = ('<math xmlns="http://www.w3.org/1998/Math/MathML"><mtext>&lt;b&gt; {{not a field}}</mtext>'
                '<mi>P</mi><mo>=</mo>{P_ap:.2f}<mtext>{joint_names}</mtext></math>')
    lesson.check_mathml(template)
    hostile = dataclasses.replace(a, joint_names=("<script>", "a&b"))
    out = lesson.render_equation(template, hostile)
    root = ElementTree.fromstring(out)  # still well-formed
    assert "<script>" not in out and "&lt;script&gt;, a&amp;b" in out and "{not a field}" in out
    assert not [e for e in root.iter() if e.tag.endswith("script")]
    cells = [_number(mn.text) for mn in root.iter(f"{NS}mn")]
    np.testing.assert_allclose(cells, np.round(np.array(snap["matrices"]["P_ap"]).ravel(), 2), atol=1e-12)


GOOD_STEP = """
[[steps]]
step = "filter"
title = "The filter"
text = "One sentence. Two sentences."
highlight = ["dr_filtered", "F_p"]
equations = ["eq29"]
"""


def _lesson(body: str, head: str = 'title = "T"\nscenes = ["*"]\n') -> str:
    return head + body


@pytest.mark.parametrize("text, field, words", [
    (_lesson(GOOD_STEP.replace('"filter"', '"intro"')), "steps[0].step", "expected one of constraint"),
    (_lesson(GOOD_STEP.replace('"eq29"', '"eq99"')), "steps[0].equations", "unknown equation 'eq99'"),
    (_lesson(GOOD_STEP.replace('"F_p"', '"F_q"')), "steps[0].highlight", "unknown part 'F_q'"),
    (_lesson(GOOD_STEP + 'mathml = "<math>{P_xx}</math>"\n'), "steps[0].mathml", "unknown placeholder {P_xx}"),
    (_lesson(GOOD_STEP + 'mathml = "<math>{P_ap!r}</math>"\n'), "steps[0].mathml", "bad placeholder"),
    (_lesson(GOOD_STEP + 'mathml = "<math>{P_ap:>9}</math>"\n'), "steps[0].mathml", "bad placeholder"),
    (_lesson(GOOD_STEP + 'mathml = "<math>{P_ap</math>"\n'), "steps[0].mathml", "bad placeholder"),
    (_lesson(GOOD_STEP + 'mathml = "<math><script>x</script></math>"\n'), "steps[0].mathml", "<script>"),
    (_lesson(GOOD_STEP + 'mathml = "<math><mi onclick=\'x\'>a</mi></math>"\n'), "steps[0].mathml", "onclick"),
    (_lesson(GOOD_STEP + 'mathml = "<math><mi style=\'x\'>a</mi></math>"\n'), "steps[0].mathml", "style"),
    (_lesson(GOOD_STEP + 'mathml = "<math><mi>a</math>"\n'), "steps[0].mathml", "not well-formed"),
    (_lesson(GOOD_STEP + 'mathml = "<mrow><mi>a</mi></mrow>"\n'), "steps[0].mathml", "one <math> element"),
    (_lesson(GOOD_STEP + 'mathml = "<math><mi class=\'{F_p}\'>a</mi></math>"\n'), "steps[0].mathml",
     "text only"),
    (_lesson(GOOD_STEP.replace("Two sentences.", "{P_ap}")), "steps[0].text", "unknown placeholder {P_ap}"),
    (_lesson(GOOD_STEP, 'title = 3\nscenes = ["*"]\n'), "title", "expected a non-empty string"),
    (_lesson(GOOD_STEP, 'title = "T"\nscenes = "jig_hand"\n'), "scenes", "expected a list of strings"),
    (_lesson(GOOD_STEP, 'title = "T"\nscenes = []\n'), "scenes", "at least one scene"),
    (_lesson(GOOD_STEP, 'title = "' + "T" * 200 + '"\nscenes = ["*"]\n'), "title", "one line of 1 to 120"),
    (_lesson(GOOD_STEP.replace("Two sentences.", "x" * 1300)), "steps[0].text", "1314 characters"),
    (_lesson(GOOD_STEP + 'colour = "red"\n'), "steps[0].colour", "unknown field"),
    (_lesson(GOOD_STEP + GOOD_STEP), "steps[1].step", "appears twice"),
    (_lesson(GOOD_STEP.replace('["eq29"]', '"eq29"')), "steps[0].equations", "expected a list of strings"),
    (_lesson(GOOD_STEP + '[steps.question]\nkind = "guess"\nprompt = "?"\n'), "steps[0].question.kind",
     "expected one of predict"),
    (_lesson(GOOD_STEP + '[steps.question]\nkind = "feasible_choice"\nprompt = "?"\n'
                         '[[steps.question.choices]]\nposition = ["x"]\n'), "steps[0].question.choices",
     "at least two"),
    (_lesson(GOOD_STEP + '[steps.question]\nkind = "feasible_choice"\nprompt = "?"\n'
                         '[[steps.question.choices]]\nposition = ["z"]\n[[steps.question.choices]]\n'),
     "steps[0].question.choices[0].position", "unknown axis 'z'"),
    (_lesson(GOOD_STEP + '[steps.essential]\nposition = ["x", "z"]\n'), "steps[0].essential.position",
     "unknown axis 'z'"),
    (_lesson(GOOD_STEP + '[steps.essential]\nforce = ["fq"]\n'), "steps[0].essential.force", "unknown axis 'fq'"),
    (_lesson(GOOD_STEP + '[steps.essential]\nposition = ["x"]\nspeed = 2\n'), "steps[0].essential.speed",
     "unknown field"),
], ids=lambda v: "lesson" if "\n" in v else v)
def test_a_bad_lesson_is_one_error_naming_the_file_and_field(tmp_path, text, field, words):
    path = tmp_path / "broken.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(lesson.LessonError) as info:
        lesson.load_lesson(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: field '{field}': "), message
    assert words in message, message


def test_files_that_are_not_lessons_at_all(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(_lesson(GOOD_STEP).replace("One", "Caf\xe9").encode("latin-1"))
    with pytest.raises(lesson.LessonError, match=r"latin1\.toml: not UTF-8 text .*save the lesson as UTF-8"):
        lesson.load_lesson(path)
    path = tmp_path / "broken.toml"
    path.write_text("title = \n", encoding="utf-8")
    with pytest.raises(lesson.LessonError, match=r"broken\.toml: not valid TOML"):
        lesson.load_lesson(path)
    with pytest.raises(lesson.LessonError, match="unknown lesson 'nope': the lessons are jig_hand, paper"):
        lesson.load_lesson("nope")
    path = tmp_path / "huge.toml"
    path.write_bytes(b"#" * (lesson.MAX_FILE + 1))
    with pytest.raises(lesson.LessonError, match=r"huge\.toml: 262145 bytes; a lesson file has at most 256 KiB"):
        lesson.load_lesson(path)


def test_a_bad_file_does_not_hide_the_good_ones(tmp_path):
    (tmp_path / "good.toml").write_text(_lesson(GOOD_STEP), encoding="utf-8")
    (tmp_path / "bad.toml").write_text(_lesson(GOOD_STEP.replace('"eq29"', '"eq99"')), encoding="utf-8")
    lessons, problems = lesson.load_lessons(tmp_path)
    assert list(lessons) == ["good"]
    assert len(problems) == 1 and "bad.toml: field 'steps[0].equations'" in problems[0]


def test_a_question_naming_a_force_axis_the_scene_lacks(tmp_path):
    text = _lesson(GOOD_STEP + '[steps.question]\nkind = "feasible_choice"\nprompt = "?"\n'
                               '[[steps.question.choices]]\nforce = ["foot.fy"]\n[[steps.question.choices]]\n')
    item = lesson.parse_lesson(text, "t")
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    a = analyze(mechanism, mechanism.q_start, scene.dr, Settings.from_scene(scene))
    with pytest.raises(lesson.LessonError, match="'foot.fy' is not an axis of scene 'jig_hand'"):
        lesson.render_step(item.steps[0], a, scene)


# --------------------------------------------------------------------------------------------------
# Predict, then reveal


@pytest.fixture(scope="module")
def jig():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene)
    a = analyze(mechanism, mechanism.q_start, scene.dr, settings)
    return scene, mechanism, settings, a


def test_a_drag_equal_to_dr_filtered_scores_full_marks_and_dr_allowable_does_not(jig):
    scene, _, _, a = jig
    length = lesson.angle_length(scene)
    assert length == 0.5  # the wrist link carries the end effector
    right = lesson.score_prediction(a, a.dr_filtered, length)
    assert right.full_marks and right.error_essential == 0.0 and right.error_overall == 0.0
    wrong = lesson.score_prediction(a, a.dr_allowable, length)
    assert not wrong.full_marks
    # The essential error of dr' is the analysis's (x and y are unit axes, so no weighting enters).
    assert wrong.error_essential == pytest.approx(a.essential_error["dr_allowable"], rel=1e-12)
    assert wrong.essential < 0.75 and wrong.overall < wrong.essential
    assert lesson.score_prediction(a, a.dr_allowable, length, target="dr_allowable").full_marks


def test_a_prediction_wrong_only_in_the_arbitrary_angle_keeps_its_essential_marks(jig):
    scene, _, _, a = jig
    guess = a.dr_filtered + np.array([0.0, 0.0, 0.05])
    score = lesson.score_prediction(a, guess, lesson.angle_length(scene))
    assert score.essential == 1.0 and score.error_essential == 0.0
    assert score.error_overall == pytest.approx(0.05 * 0.5, rel=1e-12)  # 0.05 rad at 0.5 m
    assert score.overall == pytest.approx(1.0 - 0.025 / score.size, rel=1e-12)
    near = a.dr_filtered + np.array([0.2 * lesson.FULL_MARKS * score.size, 0.0, 0.0])
    assert lesson.score_prediction(a, near, 0.5).full_marks
    far = a.dr_filtered + np.array([3 * score.size, 0.0, 0.0])
    assert lesson.score_prediction(a, far, 0.5).essential == 0.0
    with pytest.raises(lesson.LessonError, match="3 finite numbers"):
        lesson.score_prediction(a, [0.0, np.nan, 0.0], 0.5)
    with pytest.raises(lesson.LessonError, match="angle's length"):
        lesson.score_prediction(a, a.dr, float("inf"))
    with pytest.raises(lesson.LessonError, match="unknown prediction target"):
        lesson.score_prediction(a, a.dr, 0.5, target="dr")


def test_ticking_the_feasible_tasks_of_the_jig_hand(shipped, jig):
    scene, mechanism, settings, _ = jig
    question = next(s.question for s in shipped["jig_hand"].steps if s.id == "feasibility")
    table = feasibility.feasibility_table(mechanism, mechanism.q_start, settings)
    # The paper's facts: two allowable freedoms, the normal force the only controllable one.
    assert question.choices == ((("x", "y"), ("fy",)), (("x", "y", "phi"), ("fy",)), (("x", "y"), ("fx",)),
                                (("x",), ("fy",)))
    assert lesson.score_choices(question, {0, 3}, table).score == 1.0
    answer = lesson.score_choices(question, {1}, table)
    assert answer.feasible == (True, False, False, True) and answer.score == 0.25
    with pytest.raises(lesson.LessonError, match="indices below 4"):
        lesson.score_choices(question, {7}, table)


def test_what_the_jig_hand_lesson_says_is_true(shipped, jig):
    """The sentences of lessons/jig_hand.toml, checked on the mechanism."""
    scene, mechanism, settings, _ = jig
    text = {s.id: s.text for s in shipped["jig_hand"].steps}
    right = analyze(mechanism, mechanism.q_start, (0.02, 0.0, 0.0), settings)
    # Step 2: "Drag the gizmo to the right: dr' ... comes out shorter in x and turned".
    assert "shorter in x and turned" in text["allowable_motion"]
    assert 0.0 < right.dr_allowable[0] < 0.02 and abs(right.dr_allowable[2]) > 1e-4
    assert np.abs(right.J_c @ right.dtheta_allowable).max() < 1e-12  # and stays on the constraint
    # Step 4: "dr'' is unique: any generalized inverse gives the same end-effector motion".
    assert "any generalized inverse gives the same" in text["filter"]
    other = analyze(mechanism, mechanism.q_start, scene.dr, dataclasses.replace(settings, inverse="one_two"))
    first = analyze(mechanism, mechanism.q_start, scene.dr, settings)
    np.testing.assert_allclose(other.dr_filtered, first.dr_filtered, atol=1e-12)
    assert np.abs(other.dr_allowable - first.dr_allowable).max() > 1e-4  # dr' does depend on it
    # Step 7: "moves the part 0.3 m along the surface while pressing with 20 N".
    assert "0.3 m along the surface while pressing with 20 N" in text["controller"]
    assert scene.task.waypoints[-1] == (0.3, 0.0, 0.0) and scene.task.force == (0.0, -20.0, 0.0)


def test_the_jig_hand_step_3_ticks_the_papers_essential_variables(shipped, jig):
    scene, mechanism, settings, _ = jig
    step = shipped["jig_hand"].steps[2]
    assert step.id == "essential" and step.essential == (("x", "y"), ("fy",))
    a = analyze(mechanism, mechanism.q_start, scene.dr, settings.with_names(scene, position=step.essential[0],
                                                                           force=step.essential[1]))
    assert a.checks.position_feasible and a.checks.force_feasible  # the step never ticks an impossible task
    assert all(s.essential is None for s in shipped["paper"].steps)  # the generic lesson keeps the scene's


def test_an_essential_force_the_scene_lacks_is_refused_when_rendered(tmp_path, state):
    scene, _, a, _ = state
    path = tmp_path / "forces.toml"
    path.write_text(_lesson(GOOD_STEP + '[steps.essential]\nforce = ["hole.fx"]\n'), encoding="utf-8")
    step = lesson.load_lesson(path).steps[0]
    if "hole.fx" in scene.force_axis_names():
        assert lesson.render_step(step, a, scene).id == step.id
    else:
        with pytest.raises(lesson.LessonError, match="its essential force 'hole.fx' is not an axis of scene"):
            lesson.render_step(step, a, scene)


def test_a_predict_questions_answer_is_concealed_until_reveal_and_nothing_else_is(shipped, jig):
    scene, _, _, a = jig
    step = next(s for s in shipped["jig_hand"].steps if s.id == "filter")
    conceal = lesson.concealed(step.question)
    assert conceal == ("dr_filtered", "error_dr_filtered")
    hidden = lesson.render_step(step, a, scene, conceal=conceal)
    shown = lesson.render_step(step, a, scene)
    for name in conceal:
        roots = [ElementTree.fromstring(eq) for eq in hidden.equations]
        found = [e for r in roots for e in r.iter() if e.get("data-symbol") == name]
        assert found and all(e.text == "?" and e.get("data-concealed") == "true" for e in found), name
    # Every other live value is the same as when nothing is concealed.
    def live(equations):
        return [(e.get("data-symbol"), "".join(e.itertext())) for eq in equations
                for e in ElementTree.fromstring(eq).iter() if e.get("data-symbol") not in (None, *conceal)]
    assert live(hidden.equations) == live(shown.equations) and live(shown.equations)
    assert lesson.concealed(None) == () and lesson.concealed(shipped["jig_hand"].steps[5].question) == ()
    allowable = next(s for s in shipped["paper"].steps if s.id == "allowable_motion").question
    assert lesson.concealed(allowable) == ("dr_allowable", "error_dr_allowable")
