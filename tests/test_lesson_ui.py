"""The Lesson folder in the browser: every step's MathML with the analysis's live numbers, the
exploration put back on close, predict-then-reveal scored, Figure 7 live during a run, a snapshot
that opens on a lesson step (Playwright and Debian's Chromium against the live app of conftest.py).

Numbers are compared with an analysis computed here from the session's state, not with the page's
own source of them.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from hybridviz import lesson, snapshot
from hybridviz.analysis import analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene
from hybridviz.tools.browser import dismiss_notifications, wait_until

pytestmark = pytest.mark.browser
LESSON = ".hv-lesson"


def _open_lesson(page) -> None:
    page.get_by_role("button", name="Lesson", exact=True).click()
    page.locator(LESSON).first.wait_for(timeout=10_000)


def _step_on_page(page, step_id: str) -> None:
    page.locator(f'{LESSON}[data-step="{step_id}"]').wait_for(timeout=10_000)


def _numbers(text: str) -> list[float]:
    return [float(t) for t in re.findall(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text.replace("−", "-"))]


def _symbols_on_page(page) -> list[tuple[str, list[float], str]]:
    """Each live value of the step's equations: (placeholder, its numbers, its tag); not those
    concealed until a question's Reveal."""
    return page.evaluate("""() => [...document.querySelectorAll('.hv-lesson math [data-symbol]:not([data-concealed])')].map(e =>
        [e.dataset.symbol, [...e.querySelectorAll('mn')].map(n => n.textContent).concat(
            e.tagName.toLowerCase() === 'mn' ? [e.textContent] : []), e.tagName.toLowerCase()])""")


def _independent_analysis(session):
    """The session's state analysed here, on a mechanism of our own."""
    return analyze(Mechanism(load_scene(session.scene.id)), session.q, session.dr, session.settings)


def _assert_live_numbers(page, session, where: str) -> int:
    a = _independent_analysis(session)
    live = lesson.values(a)
    checked = 0
    for name, texts, tag in _symbols_on_page(page):
        value = live[name]
        if isinstance(value, tuple) or tag == "mtext":
            continue
        got = np.array([float(t.replace("−", "-")) for t in texts])
        want = np.asarray(value, float).ravel()
        assert got.shape == want.shape, f"{where}: {name} shows {got.size} numbers, the analysis has {want.size}"
        scale = float(np.abs(want).max(initial=0.0))
        assert np.all(np.abs(got - want) <= 5e-4 * np.abs(want) + 1e-11 * max(scale, 1.0)), \
            f"{where}: {name} on the page {got} is not the analysis's {want}"
        checked += 1
    return checked


def _camera(session):
    c = session.owner.camera
    return np.array([*c.position, *c.look_at])


def test_every_step_of_every_lesson_of_every_scene_shows_mathml_with_the_live_numbers(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    lessons, problems = lesson.load_lessons()
    assert not problems
    for scene_id in discover():
        if session.scene.id != scene_id:
            with session.lock:
                session.set_scene(scene_id)
            page.get_by_text(load_scene(scene_id).title + ".").first.wait_for(timeout=10_000)
        fitting = lesson.lessons_for(scene_id, lessons)
        assert fitting, f"no lesson fits {scene_id}"
        for item in fitting:
            if session.lesson.lesson is None:
                _open_lesson(page)
            if session.lesson.lesson.id != item.id:
                session.lesson.open(item.id)
            _step_on_page(page, item.steps[0].id)
            for i, step in enumerate(item.steps):
                where = f"{scene_id}, lesson {item.id}, step {step.id}"
                _step_on_page(page, step.id)
                progress = page.locator(f"{LESSON} .hv-progress").inner_text()
                assert f"Step {i + 1} of {len(item.steps)}" in progress, where
                assert page.locator(f"{LESSON} math").count() == len(step.equations) + bool(step.mathml), where
                if step.equations:
                    assert page.evaluate("() => document.querySelector('.hv-lesson math').namespaceURI") \
                        == lesson.MATHML_NS, f"{where}: the equation is not MathML in the DOM"
                assert _assert_live_numbers(page, session, where) >= (1 if step.equations else 0), where
                if i + 1 < len(item.steps):
                    page.get_by_role("button", name="Next", exact=True).click()
            page.get_by_role("button", name="Close lesson", exact=True).click()
            wait_until(lambda: session.lesson.lesson is None, message="the lesson to close")


def test_the_numbers_follow_a_toggle_and_closing_puts_the_exploration_back_exactly(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    page.get_by_role("checkbox", name="y", exact=True).uncheck()  # an exploration of its own: x alone
    wait_until(lambda: session.analysis.position_names == ("x",), message="the toggle")
    session.drag(*(session.analysis.T_world_ee[0] + np.array([0.05, 0.02])), session.analysis.T_world_ee[1] + 0.1,
                 snap=True)
    camera = session.owner.camera  # a pan of the exploration's own
    position, look_at = np.asarray(camera.position) + [0.07, -0.03, 0.0], np.asarray(camera.look_at) + [0.07, -0.03, 0.0]
    camera.position, camera.look_at = tuple(position), tuple(look_at)
    wanted = np.array([*position, *look_at])  # the page reports the pan back (and only then it is the page's)
    wait_until(lambda: np.allclose(_camera(session), wanted, rtol=1e-6, atol=1e-4), 10, message="the pan")
    page.wait_for_timeout(500)
    saved = (session.q.copy(), session.dr.copy(), session.settings, _camera(session))

    _open_lesson(page)
    for step_id in ("allowable_motion", "essential"):
        page.get_by_role("button", name="Next", exact=True).click()
        _step_on_page(page, step_id)
    # The jig hand's step 3 ticks the task's x and y, and the equation shows the new E_p.
    wait_until(lambda: session.analysis.position_names == ("x", "y"), message="step 3's essential variables")
    page.wait_for_function("() => document.querySelector('.hv-lesson [data-symbol=\"E_p\"]')"
                           " && document.querySelector('.hv-lesson [data-symbol=\"E_p\"]').querySelectorAll('mtr')"
                           ".length === 3 && document.querySelector('.hv-lesson [data-symbol=\"E_p\"] mtr')"
                           ".querySelectorAll('mtd').length === 2", timeout=10_000)
    assert _assert_live_numbers(page, session, "step 3") >= 3
    # A toggle during the lesson refreshes the live numbers.
    page.get_by_role("checkbox", name="phi", exact=True).check()
    wait_until(lambda: "phi" in session.analysis.position_names, message="the phi toggle")
    page.wait_for_function("() => document.querySelector('.hv-lesson [data-symbol=\"E_p\"] mtr')"
                           ".querySelectorAll('mtd').length === 3", timeout=10_000)
    assert _assert_live_numbers(page, session, "step 3 with phi") >= 3
    page.get_by_role("checkbox", name="phi", exact=True).uncheck()
    wait_until(lambda: "phi" not in session.analysis.position_names, message="phi unticked")
    # The step dims what it is not about, and the camera moves during the lesson.
    assert session.lesson.emphasis.dimmed(), "step 3 dims nothing"
    assert any(n.startswith("/mech/link/") for n in session.lesson.emphasis.dimmed())
    camera.position = tuple(np.asarray(camera.position) + np.array([-0.2, 0.1, 0.0]))
    for step_id in ("filter", "forces"):
        page.get_by_role("button", name="Next", exact=True).click()
        _step_on_page(page, step_id)
    for step_id in ("filter", "essential"):
        page.get_by_role("button", name="Back", exact=True).click()
        _step_on_page(page, step_id)

    page.get_by_role("button", name="Close lesson", exact=True).click()
    wait_until(lambda: session.lesson.lesson is None, message="the lesson to close")
    wait_until(lambda: session.settings == saved[2], message="the exploration's settings back")
    assert np.array_equal(session.q, saved[0]) and np.array_equal(session.dr, saved[1])
    assert page.get_by_role("checkbox", name="x", exact=True).is_checked()
    wait_until(lambda: not page.get_by_role("checkbox", name="y", exact=True).is_checked(), 10,
               message="the y checkbox unticked again")
    assert not page.get_by_role("checkbox", name="phi", exact=True).is_checked()
    wait_until(lambda: np.allclose(_camera(session), saved[3], rtol=1e-6, atol=1e-4), 10, message="the camera back")
    assert not session.lesson.emphasis.dimmed(), "something stays dimmed after the lesson"
    assert page.locator(LESSON).count() == 0


def _prediction_inputs(page):
    for_id = page.locator("label", has_text="Your prediction").first.get_attribute("for")
    row = page.locator(f'[id="{for_id}"]').locator("xpath=ancestor::div[count(.//input)=3][1]")
    return row.locator("input")


def _predict(page, values) -> None:
    inputs = _prediction_inputs(page)
    for i, v in enumerate(values):
        inputs.nth(i).fill(f"{v:.4f}")
        inputs.nth(i).press("Enter")


def test_predict_then_reveal_hides_the_answer_and_scores_dr_filtered_full_and_dr_allowable_not(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    _open_lesson(page)
    for step_id in ("allowable_motion", "essential", "filter"):
        page.get_by_role("button", name="Next", exact=True).click()
        _step_on_page(page, step_id)
    a = _independent_analysis(session)
    # Before Reveal: the real dr'' arrow, its numbers and the Motion folder are hidden.
    assert page.evaluate("() => window.__viserMutable.nodeRefFromName['/vectors'].visible") is False
    assert page.locator(f'{LESSON} [data-symbol="dr_filtered"][data-concealed]').count() == 1
    assert page.locator('[data-vector="dr_filtered"]').count() == 0 or \
        not page.locator('[data-vector="dr_filtered"]').first.is_visible()
    # the twist-space inset beside the canvas draws dr'' too: hidden until Reveal
    assert not page.locator("svg[data-inset]").first.is_visible()
    for target, full in ((a.dr_filtered, True), (a.dr_allowable, False)):
        _predict(page, target)
        wait_until(lambda: np.allclose(session.lesson._predicted(), np.round(target, 4), atol=2e-4),
                   message="the typed prediction")
        page.get_by_role("button", name="Reveal", exact=True).click()
        result = page.locator(".hv-lesson-result")
        result.wait_for(timeout=10_000)
        assert result.get_attribute("data-full-marks") == str(full).lower(), result.inner_text()
        # The score is the distance to dr'' of this analysis, a turn weighted by the foot's link length.
        W = np.array([1.0, 1.0, lesson.angle_length(session.scene)])
        error = float(np.linalg.norm(W * (np.round(target, 4) - a.dr_filtered)))
        assert abs(float(result.get_attribute("data-error-mm")) - 1000 * error) < 0.5, result.inner_text()
        assert ("essential part kept: yes" in result.inner_text()) == full
        # Revealed: the arrows and the numbers are back.
        assert page.evaluate("() => window.__viserMutable.nodeRefFromName['/vectors'].visible") is True
        assert page.locator("svg[data-inset]").first.is_visible()
        assert page.locator(f'{LESSON} [data-concealed]').count() == 0
        assert _assert_live_numbers(page, session, "revealed") >= 3
        page.get_by_role("button", name="Back", exact=True).click()
        _step_on_page(page, "essential")
        page.get_by_role("button", name="Next", exact=True).click()
        _step_on_page(page, "filter")
    page.get_by_role("button", name="Close lesson", exact=True).click()
    wait_until(lambda: session.lesson.lesson is None, message="the lesson to close")


def test_figure7_shows_the_running_simulations_live_values(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    _open_lesson(page)
    session.lesson.open("jig_hand", "controller")
    _step_on_page(page, "controller")
    svg = page.locator("svg.hv-figure7")
    svg.wait_for(timeout=10_000)
    assert svg.get_attribute("data-running") == "false"
    assert "eq. (29)" in svg.text_content() and "eq. (30)" in svg.text_content()
    page.get_by_role("button", name="Play", exact=True).click()
    page.wait_for_function("() => document.querySelector('svg.hv-figure7').dataset.running === 'true'",
                           timeout=20_000)

    def shown(signal):
        return page.locator(f'svg.hv-figure7 [data-signal="{signal}"] .hv-value').text_content()

    def shown_t():
        return _numbers(page.locator('svg.hv-figure7 [data-signal="t"]').text_content() or "")

    wait_until(lambda: shown_t() and shown_t()[0] > 0.3, 20, message="Figure 7 to show the run's time")
    live = ("tau", "theta", "e", "f_m", "x")
    first, first_t = [shown(name) for name in live], shown_t()[0]
    wait_until(lambda: shown_t()[0] > first_t + 0.2 and [shown(name) for name in live] != first, 30,
               message="Figure 7's time and values to change during the run")
    record = session.simulation.sim.last_record
    tau = _numbers(shown("tau"))
    assert len(tau) == len(record.tau), shown("tau")
    assert len(_numbers(shown("f_m"))) == len(record.contact_force)
    assert _numbers(shown("f_c")) == [0.0, -20.0, 0.0], shown("f_c")  # the scene's 20 N, pressing down
    # The measured wrench on the diagram comes to the target as the run holds the contact.
    wait_until(lambda: abs(_numbers(shown("f_m"))[1] + 20.0) < 5.0, 20, message="f_m near the target")
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_until(lambda: session.simulation.sim.t == 0.0, message="the simulation reset")
    page.get_by_role("button", name="Close lesson", exact=True).click()
    wait_until(lambda: session.lesson.lesson is None, message="the lesson to close")


def test_a_snapshot_opens_on_step_4_of_the_jig_hand_and_an_unknown_step_is_refused(open_tab, tmp_path):
    page, session = open_tab()
    dismiss_notifications(page)
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    a = analyze(mechanism, mechanism.q_start, np.array([0.03, -0.02, 0.1]), session.settings)
    good = tmp_path / "step4.json"
    good.write_text(snapshot.dumps(mechanism, a, lesson=("jig_hand", "filter")))
    bad = tmp_path / "bad.json"
    data = json.loads(good.read_text())
    data["lesson"]["step"] = "step_four"
    bad.write_text(json.dumps(data))

    before = (session.q.copy(), session.dr.copy(), session.settings)
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Import snapshot").click()
    chooser.value.set_files(str(bad))
    page.get_by_text("lesson 'jig_hand' has no step 'step_four'").first.wait_for(timeout=10_000)
    assert session.lesson.lesson is None
    assert np.array_equal(session.dr, before[1]) and session.settings == before[2]

    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Import snapshot").click()
    chooser.value.set_files(str(good))
    _step_on_page(page, "filter")
    assert "Step 4 of 8" in page.locator(f"{LESSON} .hv-progress").inner_text()
    assert np.allclose(session.dr, [0.03, -0.02, 0.1])
    shown = {name: texts for name, texts, _ in _symbols_on_page(page)}
    assert [float(t.replace("−", "-")) for t in shown["dr"]] == [0.03, -0.02, 0.1]
    assert json.loads(session.snapshot_text())["lesson"] == {"id": "jig_hand", "step": "filter"}
    page.get_by_role("button", name="Close lesson", exact=True).click()
    wait_until(lambda: session.lesson.lesson is None, message="the lesson to close")
    assert "lesson" not in json.loads(session.snapshot_text())
