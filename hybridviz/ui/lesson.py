"""The Lesson folder of one tab: the paper's procedure one step a screen, on the scene that is open.

A button opens it; each step shows its progress, title, plain sentences and equations as MathML with
the live numbers of the session's analysis (re-rendered on every redraw while it is open), emphasises
the figure parts it is about (the rest dimmed, ``drawing.Emphasis``), may tick the essential
variables it needs, and may ask a predict-then-reveal question. The controller's step shows Figure 7
with the running simulation's latest values, refreshed at ``FIGURE7_HZ``. Closing the lesson puts
back the exploration as it was when the lesson opened: configuration, dr, settings and camera. A
scene change, Reset arm or an import ends the lesson (what it would restore is gone). The text and
the scoring are the core's (:mod:`hybridviz.lesson`, :mod:`hybridviz.figure7`); here only widgets.
"""

from __future__ import annotations

import html
import logging
import math
import threading

import numpy as np

from hybridviz import feasibility, figure7
from hybridviz import lesson as core
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import wrap_angle
from hybridviz.ui import drawing

FIGURE7_HZ = 4.0  # Figure 7's live values, refreshes a second (not per simulation step)
MATH_FONTS = "math, 'STIX Two Math', 'Cambria Math', 'Latin Modern Math', 'DejaVu Math TeX Gyre'"
PREDICTION_BOUNDS = (0.6, 0.6, math.pi)  # [m, m, rad] a prediction's components, either sign
PREDICTION_COLOR = (150, 40, 170)
STYLE = (f"<style>.hv-lesson math {{ font-family: {MATH_FONTS}; font-size: 0.95em; }}"
         ".hv-lesson .hv-progress { color: #556; font-size: 0.85em; margin: 0 0 4px 0; }"
         ".hv-lesson h4 { margin: 2px 0 6px 0; } .hv-lesson p { margin: 0 0 6px 0; }"
         ".hv-lesson .hv-equation { overflow-x: auto; margin: 4px 0; }"
         ".hv-lesson [data-concealed] { color: #a03; }"
         ".hv-lesson-result { border-left: 3px solid #1e5adc; padding-left: 6px; }</style>")
_LOG = logging.getLogger(__name__)


INSET_PARTS = {"twist_inset", "allowable_motion", "essential_motion", "dr", "dr_allowable", "dr_filtered"}
"""The figure parts the twist-space inset draws: a step that highlights none of them dims it."""


class LessonPanel:
    """The Lesson folder of one session; the session calls :meth:`update` after every redraw and
    :meth:`rebuild` after a scene loads. Every method runs under the session's lock."""

    def __init__(self, session, lessons_dir=core.LESSONS_DIR):
        self.session = session
        self.lessons, self.problems = core.load_lessons(lessons_dir)
        gui = session.gui
        self.open_button = gui.add_button("Lesson", order=1.5, hint="walk through West and Asada's method "
                                          "step by step on this scene")
        self.open_button.on_click(lambda _e: self._guarded(self.open))
        self.folder = gui.add_folder("Lesson", order=1.6, visible=False)
        with self.folder:
            self.lesson_choice = gui.add_dropdown("Lesson file", ("",), order=0)
            self.lesson_choice.on_update(lambda _e: self._guarded(self._choose_lesson))
            self.step_html = gui.add_html("", order=1)
            self.figure_html = gui.add_html("", order=2, visible=False)
            self.question_html = gui.add_html("", order=3, visible=False)
            self.prediction = gui.add_vector3("Your prediction (dx, dy, dφ)", (0.0, 0.0, 0.0), step=1e-4,
                                              min=tuple(-b for b in PREDICTION_BOUNDS), max=PREDICTION_BOUNDS,
                                              order=4, visible=False)
            self.prediction.on_update(lambda _e: self._guarded(self._prediction_typed))
            self.reveal_button = gui.add_button("Reveal", order=6, visible=False)
            self.reveal_button.on_click(lambda _e: self._guarded(self.reveal))
            self.result_html = gui.add_html("", order=7, visible=False)
            self.back_button = gui.add_button("Back", order=8)
            self.back_button.on_click(lambda _e: self._guarded(lambda: self.go(-1)))
            self.next_button = gui.add_button("Next", order=9)
            self.next_button.on_click(lambda _e: self._guarded(lambda: self.go(+1)))
            self.close_button = gui.add_button("Close lesson", order=10,
                                               hint="back to the exploration as it was when the lesson opened")
            self.close_button.on_click(lambda _e: self._guarded(self.close_lesson))
        self.choices: list = []  # a feasible_choice question's checkboxes
        self.emphasis = drawing.Emphasis(session.scene_api)
        self.prediction_view: PredictionView | None = None
        self.lesson: core.Lesson | None = None  # the lesson open, or None
        self.index = 0
        self.revealed = True  # the current question's answer is shown (or there is no question)
        self.score = None  # a PredictionScore or ChoiceScore once revealed
        self.saved = None  # the exploration to put back: (q, dr, settings, camera pose or None)
        self._quiet = False
        self._figure_thread: threading.Thread | None = None
        self._figure_stop = threading.Event()
        self._shown: dict[object, str] = {}  # handle -> the content last sent

    # ------------------------------------------------------------------------------- the session
    def _guarded(self, action) -> None:
        if not self._quiet:
            self.session._guarded(action)  # noqa: SLF001 - the session's one way of running GUI actions

    def rebuild(self, session) -> None:
        """A scene was loaded (scene change, Reset arm, import): the lesson ends, nothing restored."""
        self._end(restore=False)
        view = self.prediction_view  # kept where the scene's nodes were kept (a Reset of an unchanged scene)
        if view is None or not view.drawn():
            self.prediction_view = PredictionView(session.scene_api)
        self.emphasis = drawing.Emphasis(session.scene_api)

    def update(self, analysis) -> None:
        """Refill the step's live numbers from `analysis` (the session's redraw calls this)."""
        if self.lesson is None:
            return
        self._render(analysis)

    def close(self) -> None:
        """The tab went away: stop Figure 7's refresh."""
        self._figure_stop.set()

    def position(self) -> tuple[str, str] | None:
        """(lesson id, step id) on screen, for a snapshot; None when the lesson is closed."""
        return None if self.lesson is None else (self.lesson.id, self.lesson.steps[self.index].id)

    # --------------------------------------------------------------------------------- opening
    def fitting(self) -> list[core.Lesson]:
        scene = self.session.scene
        return core.lessons_for(scene.id, self.lessons, named=scene.lesson)

    def open(self, lesson_id: str | None = None, step_id: str | None = None) -> None:
        """Open the lesson (the scene's best, or `lesson_id`) on its first step (or `step_id`),
        remembering the exploration to put back on close."""
        s = self.session
        with s.lock:
            fitting = self.fitting()
            if self.problems:
                s.notify("Some lessons did not load", "; ".join(self.problems))
            if s.scene.lesson is not None and s.scene.lesson not in self.lessons:
                s.notify("The scene's lesson is missing",
                         f"the scene names lesson {s.scene.lesson!r}, which is not in lessons/: add "
                         f"lessons/{s.scene.lesson}.toml or change the scene's lesson field")
            if not fitting:
                raise core.LessonError(f"no lesson fits scene {s.scene.id!r}: add one to lessons/ with "
                                       f"scenes = [\"{s.scene.id}\"] or [\"*\"]")
            chosen = fitting[0] if lesson_id is None else self.lessons[lesson_id]
            index = 0 if step_id is None else core.find_step(self.lessons, chosen.id, step_id)[1]
            if self.lesson is None:
                self.saved = (s.q.copy(), s.dr.copy(), s.settings, _camera_pose(s.owner))
            self.lesson = chosen
            self._quiet = True
            try:
                self.lesson_choice.options = tuple(item.id for item in fitting)
                self.lesson_choice.value = chosen.id
            finally:
                self._quiet = False
            self.folder.visible = True
            self.open_button.visible = False
            self._show_step(index)

    def _choose_lesson(self) -> None:
        if self.lesson is not None and self.lesson_choice.value != self.lesson.id:
            self.lesson = self.lessons[self.lesson_choice.value]
            self._show_step(0)

    def go(self, delta: int) -> None:
        """Next (+1) or Back (-1)."""
        if self.lesson is None:
            return
        index = min(max(self.index + delta, 0), len(self.lesson.steps) - 1)
        if index != self.index:
            self._show_step(index)

    def close_lesson(self) -> None:
        """Close the lesson and put back the exploration as it was when the lesson opened."""
        self._end(restore=True)

    def _end(self, restore: bool) -> None:
        s = self.session
        self._figure_stop.set()
        if self.lesson is None:
            return
        self._hide_answer(False)
        self.lesson = None
        self._clear_question()
        self.emphasis.set(None)
        self.session.figure_panel.set_dimmed(False)
        for handle in (self.figure_html, self.result_html, self.question_html):
            handle.visible = False
        self._set(self.step_html, "")
        self.folder.visible = False
        self.open_button.visible = True
        saved, self.saved = self.saved, None
        if restore and saved is not None:
            q, dr, settings, camera = saved
            s.restore(q, dr, settings)
            _set_camera(s.owner, camera)

    # ---------------------------------------------------------------------------------- a step
    def _show_step(self, index: int) -> None:
        s = self.session
        self.index = index
        step = self.lesson.steps[index]
        self._hide_answer(False)
        self._clear_question()
        self.score = None
        self.revealed = step.question is None
        if step.essential is not None:
            try:
                s.tick_essential(*step.essential)
            except HybridvizError as exc:  # impossible here (a teacher's lesson): the step shows anyway
                s.notify("Not applied", f"this step's essential variables: {exc}")
        self.back_button.disabled = index == 0
        self.next_button.disabled = index == len(self.lesson.steps) - 1
        self.emphasis.set(step.highlight)
        # the twist-space inset is an SVG beside the canvas (panels.FigurePanel), not a scene node
        self.session.figure_panel.set_dimmed(not set(step.highlight) & INSET_PARTS)
        if step.question is not None:
            self._build_question(step.question)
        self._start_figure(step)
        self._render(s.analysis)

    def _render(self, analysis) -> None:
        s, step = self.session, self.lesson.steps[self.index]
        conceal = () if self.revealed else core.concealed(step.question)
        try:
            rendered = core.render_step(step, analysis, s.scene, conceal=conceal)
        except HybridvizError as exc:
            self._set(self.step_html, f'<div class="hv-lesson"><p>This step cannot be shown on scene '
                                      f'{html.escape(s.scene.id)}: {html.escape(str(exc))}</p></div>')
            return
        matrices = [name for name in step.highlight if name in core.MATRICES]
        self._set(self.step_html, step_html(self.lesson, self.index, rendered, matrices))
        if self.prediction_view is not None and step.question is not None and step.question.kind == "predict":
            self.prediction_view.update(analysis, self._predicted())

    # ------------------------------------------------------------------------------ a question
    def _build_question(self, question: core.Question) -> None:
        s = self.session
        self.question_html.visible = True
        self._set(self.question_html, f'<p><b>Predict:</b> {html.escape(question.prompt)}</p>')
        if question.kind == "predict":
            self._hide_answer(True)
            start = np.array(s.dr, float)  # the prediction starts at the request: move it where dr'' goes
            self._set_prediction(start)
            self.prediction.visible = True
            self.prediction_view.show(s.analysis, start, self._on_prediction_gizmo)
        else:
            for i, (position, force) in enumerate(question.choices):
                with self.folder:
                    box = s.gui.add_checkbox(choice_label(position, force), False, order=5 + i / 100)
                self.choices.append(box)
        self.reveal_button.visible = True

    def _clear_question(self) -> None:
        for box in self.choices:
            box.remove()
        self.choices = []
        self.prediction.visible = False
        self.reveal_button.visible = False
        self.question_html.visible = False
        self.result_html.visible = False
        if self.prediction_view is not None:
            self.prediction_view.hide()

    def _predicted(self) -> np.ndarray:
        return np.array(self.prediction.value, dtype=float)

    def _set_prediction(self, value: np.ndarray) -> None:
        value = np.clip(value, [-b for b in PREDICTION_BOUNDS], PREDICTION_BOUNDS)
        self._quiet = True
        try:
            self.prediction.value = tuple(round(float(v), 6) for v in value)
        finally:
            self._quiet = False

    def _prediction_typed(self) -> None:
        if self.lesson is not None:
            self.prediction_view.update(self.session.analysis, self._predicted(), place=True)

    def _on_prediction_gizmo(self, _event) -> None:
        """The prediction's gizmo moved: the prediction is its pose minus the end effector's."""
        def moved():
            if self.lesson is None or self.revealed:
                return
            a = self.session.analysis
            x, y, angle = self.prediction_view.pose()
            p_ee, angle_ee = a.T_world_ee
            self._set_prediction(np.array([x - p_ee[0], y - p_ee[1], wrap_angle(angle - angle_ee)]))
            self.prediction_view.update(a, self._predicted())
        self._guarded(moved)

    def reveal(self) -> None:
        """Score the student's answer and show the real one."""
        s = self.session
        if self.lesson is None:
            return
        step = self.lesson.steps[self.index]
        question, a = step.question, s.analysis
        if question is None:
            return
        if question.kind == "predict":
            self.score = core.score_prediction(a, self._predicted(), core.angle_length(s.scene), question.target)
            text = prediction_result(self.score, question)
        else:
            table = feasibility.feasibility_table(s.mechanism, a.q, a.settings)
            ticked = [i for i, box in enumerate(self.choices) if box.value]
            self.score = core.score_choices(question, ticked, table)
            text = choices_result(self.score, question)
        self.revealed = True
        self._hide_answer(False)
        self.reveal_button.visible = False
        self.result_html.visible = True
        self._set(self.result_html, text)
        self._render(a)

    def _hide_answer(self, hidden: bool) -> None:
        """Hide (or show again) what gives a predict question's answer away: the arrows dr' and dr''
        and their labels, the twist-space inset, the ghost arms and the numbers of the Motion and
        Checks folders; and dr's gizmo (dr stays as it is while the student predicts). The lesson
        draws dr and the student's prediction itself meanwhile."""
        s = self.session
        nodes = getattr(s.scene_api, "_handle_from_node_name", {})
        if "/vectors" in nodes:
            nodes["/vectors"].visible = not hidden
        # the page's inset is the docked SVG (the world-space /twist is drawn only into a PNG export)
        s.figure_panel.html.handle.visible = not hidden
        running = s._running()  # noqa: SLF001 - the simulation hides the ghosts while it drives the arm
        for ghost in s.ghosts:
            ghost.set_visible(not hidden and not running)
        s.motion_folder.visible = not hidden
        s.checks_folder.visible = not hidden
        s.gizmo.handle.visible = not hidden  # the prediction's gizmo stands where dr's would be

    # ------------------------------------------------------------------------------- Figure 7
    def _start_figure(self, step) -> None:
        self._figure_stop.set()
        shows = step.id == "controller" or "figure7" in step.highlight
        self.figure_html.visible = shows
        if not shows:
            return
        self._refresh_figure()
        self._figure_stop = stop = threading.Event()
        self._figure_thread = threading.Thread(target=self._figure_loop, args=(stop,), daemon=True,
                                               name="lesson-figure7")
        self._figure_thread.start()

    def _figure_loop(self, stop: threading.Event) -> None:
        while not stop.wait(1.0 / FIGURE7_HZ):
            if not self.session.lock.acquire(timeout=1.0):
                continue
            try:
                if not stop.is_set() and not self.session.closed:
                    self._refresh_figure()
            except Exception:  # noqa: BLE001 - a bug must not kill the refresh silently
                _LOG.exception("Figure 7 refresh failed")
            finally:
                self.session.lock.release()

    def _refresh_figure(self) -> None:
        panel = getattr(self.session, "simulation", None)
        sim = getattr(panel, "sim", None)
        record = getattr(sim, "last_record", None) if getattr(panel, "active", False) else None
        a = self.session.analysis
        values = None if record is None else figure7.record_values(record, a.position_names, a.force_names)
        self._set(self.figure_html, figure_html(values, record is not None))

    def _set(self, handle, content: str) -> None:
        if self._shown.get(id(handle)) != content:
            handle.content = content
            self._shown[id(handle)] = content


class PredictionView:
    """The student's prediction in the view: a gizmo to drag, an arrow from the end effector to it
    and one for the request dr (the session's own arrows are hidden until Reveal)."""

    def __init__(self, scene_api, root: str = "/lesson"):
        self.scene_api = scene_api
        self.root = root
        self.gizmo = None
        self.arrows = None
        self.label = None

    def show(self, analysis, predicted: np.ndarray, on_change) -> None:
        api = self.scene_api
        if self.gizmo is None:
            self.gizmo = api.add_transform_controls(f"{self.root}/prediction", scale=0.2,
                                                    active_axes=(True, True, False), depth_test=False,
                                                    line_width=2.0)
            self.gizmo.on_update(on_change)
            colors = np.array([drawing._rgb("dr"), drawing._linear(PREDICTION_COLOR)], np.uint8)  # noqa: SLF001
            self.arrows = api.add_arrows(f"{self.root}/arrows", points=np.zeros((2, 2, 3), np.float32),
                                         colors=colors, shaft_radius=0.008, head_radius=0.02, head_length=0.036)
            self.label = api.add_label(f"{self.root}/label", "your prediction", position=(0.0, 0.0, 0.1),
                                       font_screen_scale=0.9, anchor="bottom-left")
        for node in (self.gizmo, self.arrows, self.label):
            node.visible = True
        self.update(analysis, predicted, place=True)

    def update(self, analysis, predicted: np.ndarray, place: bool = False) -> None:
        if self.gizmo is None or not self.gizmo.visible:
            return
        (x0, y0), angle = analysis.T_world_ee
        z = drawing.Z_ARROWS + 0.01
        points = np.array([[[x0, y0, z], [x0 + analysis.dr[0], y0 + analysis.dr[1], z]],
                           [[x0, y0, z + 0.002], [x0 + predicted[0], y0 + predicted[1], z + 0.002]]], np.float32)
        drawing.set_props(self.arrows, points=points)
        self.label.position = (float(x0 + predicted[0]) + 0.012, float(y0 + predicted[1]) - 0.03, z)
        if place:
            self.gizmo.position = (float(x0 + predicted[0]), float(y0 + predicted[1]), 0.12)
            self.gizmo.wxyz = tuple(float(c) for c in drawing.geometry.quaternion_z(angle + predicted[2]))

    def drawn(self) -> bool:
        """Whether this view's nodes are still in the scene (a scene rebuild removes every node)."""
        nodes = getattr(self.scene_api, "_handle_from_node_name", {})
        return self.gizmo is None or nodes.get(self.gizmo.name) is self.gizmo

    def pose(self) -> tuple[float, float, float]:
        w, _, _, z = (float(v) for v in self.gizmo.wxyz)
        x, y = (float(v) for v in self.gizmo.position[:2])
        return x, y, 2.0 * math.atan2(z, w)

    def hide(self) -> None:
        for node in (self.gizmo, self.arrows, self.label):
            if node is not None:
                node.visible = False


# -------------------------------------------------------------------------------------- the HTML


def step_html(item: core.Lesson, index: int, rendered: core.RenderedStep, matrices=()) -> str:
    """The step's screen: progress, title, text (escaped) and equations (checked MathML); the
    matrices it highlights are outlined in the Matrices folder and in its equations, the others
    dimmed there."""
    style = STYLE
    if matrices:
        chosen = ", ".join(f'[data-matrix-box="{html.escape(m)}"]' for m in matrices)
        symbols = ", ".join(f'.hv-lesson [data-symbol="{html.escape(m)}"]' for m in matrices)
        style += (f"<style>[data-matrix-box] {{ opacity: 0.4; }} {chosen} {{ opacity: 1; outline: 2px solid "
                  f"#1e5adc; }} {symbols} {{ color: #1e5adc; }}</style>")
    equations = "".join(f'<div class="hv-equation">{eq}</div>' for eq in rendered.equations)
    paragraphs = "".join(f"<p>{html.escape(p.strip())}</p>" for p in rendered.text.split("\n") if p.strip())
    return (f'{style}<div class="hv-lesson" data-lesson="{html.escape(item.id)}" data-step="{html.escape(rendered.id)}">'
            f'<p class="hv-progress">Step {index + 1} of {len(item.steps)} · {html.escape(item.title)}</p>'
            f'<h4>{html.escape(rendered.title)}</h4>{paragraphs}{equations}</div>')


def figure_html(values: dict | None, running: bool) -> str:
    caption = ("Live values of the running simulation (latest step)." if running else
               "Press Play in the Simulation folder: each signal then shows its live value.")
    return (f'<div class="hv-figure7-box"><p class="hv-caption"><b>Figure 7</b> <span>the hybrid controller '
            f'(reconstructed). {caption}</span></p>{figure7.figure7_svg(values, running)}</div>')


def choice_label(position, force) -> str:
    """A feasible_choice checkbox's label: ``x, y · force fy`` (no position: ``none``)."""
    return (f"motion {', '.join(position) or 'none'} · force {', '.join(force) or 'none'}")


def prediction_result(score: core.PredictionScore, question: core.Question) -> str:
    """The scored prediction in one paragraph: how far from the real motion, essential part kept?"""
    name = "dr''" if question.target == "dr_filtered" else "dr'"
    what = "the filter's" if question.target == "dr_filtered" else "the projection's"
    verdict = "full marks" if score.full_marks else f"score {score.overall:.0%} overall, {score.essential:.0%} essential"
    kept = "yes" if score.essential == 1.0 else "no"
    return (f'<div class="hv-lesson-result" data-full-marks="{str(score.full_marks).lower()}" '
            f'data-error-mm="{score.error_overall * 1000:.3f}"><p>Your {name} was '
            f'{score.error_overall * 1000:.1f} mm from {what} ({score.error_essential * 1000:.1f} mm along the '
            f'essential directions); essential part kept: {kept}. <b>{verdict}</b>.</p>'
            f'<p>{html.escape(question.explanation)}</p></div>')


def choices_result(score: core.ChoiceScore, question: core.Question) -> str:
    rows = "".join(f"<li>{html.escape(choice_label(p, f))}: {'feasible' if ok else 'not feasible'} "
                   f"({'right' if right else 'wrong'})</li>"
                   for (p, f), ok, right in zip(question.choices, score.feasible, score.right))
    return (f'<div class="hv-lesson-result" data-score="{score.score:.3f}"><p><b>{sum(score.right)} of '
            f'{len(score.right)} right.</b></p><ul>{rows}</ul><p>{html.escape(question.explanation)}</p></div>')


def _camera_pose(owner):
    camera = getattr(owner, "camera", None)
    try:
        return (tuple(float(v) for v in camera.position), tuple(float(v) for v in camera.look_at),
                tuple(float(v) for v in camera.up_direction), float(camera.fov))
    except (AttributeError, AssertionError, TypeError, ValueError):
        return None


def _set_camera(owner, pose) -> None:
    camera = getattr(owner, "camera", None)
    if pose is None or camera is None:
        return
    position, look_at, up, fov = pose
    camera.up_direction = up
    camera.position = position  # moves look_at along: set it after
    camera.look_at = look_at
    camera.fov = fov
