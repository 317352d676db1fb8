"""One browser tab's session: its scene, configuration, settings, dr, drawing and panels.

Events change the state under the session's lock and call :meth:`Session.refresh`, which analyses and
redraws in one ``atomic()`` block; a state is committed only after its analysis succeeded
(docs/design.md, "A drag, from event to redraw"). :class:`HeadlessOwner` draws with no browser.
"""

from __future__ import annotations

import html
import logging
import math
import statistics
import threading
import time
from dataclasses import replace

import numpy as np

from hybridviz import geometry, motion, snapshot
from hybridviz.analysis import METRIC_NOTE, Analysis, Settings, analyze
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism, wrap_angle
from hybridviz.catalog import Scenes
from hybridviz.ui import drawing, export, panels
from hybridviz.ui.lesson import LessonPanel
from hybridviz.ui.guard import file_label, markdown_text
from hybridviz.ui.workers import drag_queue, motion_queue, settings_pusher

DR_MAX_TRANSLATION = 0.3  # [m] a drag further than this (times motion.size_factor) from the end effector is clamped
DR_MAX_ROTATION = 1.0  # [rad]
INVERSE_LABELS = {"Moore-Penrose": "moore_penrose", "1,2-inverse": "one_two"}
METRIC_LABELS = {"Identity (paper)": "identity", "Mass (MR 11.6)": "mass"}
CAMERA_FOV = math.radians(3.0)
PNG_SIZE = (1200, 800)  # [px] the exported figure, shrunk to fit a smaller canvas
IMPORT_MISMATCHES_SHOWN = 3  # mismatches named in a refused import's notification
RUN_REACH = 0.8  # a run's target goes at most this fraction of the way to where its arm stops
MAX_TILT = 2e-3  # [rad] a camera looking further than this off straight down is set back
ZOOM_OUT_MAX = 6.0  # the farthest zoom-out, in fitted distances
ZOOM_IN_MAX = 20.0  # the nearest zoom-in, in fitted distances
_LOG = logging.getLogger(__name__)


class Session:
    """The state and views of one browser tab. Every public method takes the session lock."""

    def __init__(self, owner, scene_id: str, on_scene_change=None, sim_pool=None, scenes: Scenes | None = None):
        self.owner = owner
        self.scenes = scenes or Scenes()  # the scenes this tab may load, by id (never a client's path)
        self.sim_pool = sim_pool  # a hybridviz.sim.pool.SimPool (the app's), or None: a thread here
        self.gui = owner.gui
        self.scene_api = owner.scene
        self.lock = threading.RLock()
        self._push_lock = threading.Lock()  # one settings push to the simulation at a time (SettingsPusher)
        self.on_scene_change = on_scene_change  # hook for the simulation panel
        self._quiet = False  # True while Python sets GUI values (their callbacks must not refresh)
        self.timings: list[float] = []  # seconds per drag update, event to end of atomic()
        self.analysis: Analysis | None = None
        self.extra_panels: list = []  # objects with rebuild(session) called on scene change
        self._camera_fitted = False
        self._fitted_canvas = None  # (width, height) [px] of the canvas the view was fitted to
        self._fitted_pose = None  # (position, look_at) the fit set: the view is the automatic one while it holds
        self._view_distance = None  # [m] the top view's camera distance (its zoom), as last fitted or reported
        self.drags_dropped = 0  # stale gizmo updates merged into a newer one (see _on_gizmo)
        self.worker_waits_locked: list[tuple[str, float]] = []  # (request, seconds): round trips to the
        # simulation's worker made holding this lock, which the drags need (none by design; the load report says)
        self._run_record = None  # the simulation's latest drawn step while it drives the arm
        self._run_offset = np.zeros(3)  # the target offset last sent to the simulation
        self._dragging = False  # the student holds the gizmo
        self._motions_key: tuple | None = None  # (q, dr, settings) of the motions below
        self._motions: tuple[motion.Motion | None, motion.Motion | None] = (None, None)
        self._motions_followed_at = -math.inf  # when the motion thread last followed this tab's ghosts
        self._run_reach = None  # (a run's last reach, its settings): the next one's warm start
        self.closed = False
        self.lesson: LessonPanel | None = None  # the Lesson folder (ui/lesson.py)
        with self.lock:
            self._build_gui(scene_id)
            self.simulation = _simulation_panel(self)
            if self.simulation is not None:
                self.extra_panels.append(self.simulation)
            self.lesson = LessonPanel(self)
            self.extra_panels.append(self.lesson)
            self.feasibility, self.comparison = _lesson_panels(self)
            self.extra_panels += [p for p in (self.feasibility, self.comparison) if p is not None]
            self._load(scene_id)

    # ---------------------------------------------------------------------------------- building
    def _build_gui(self, scene_id: str) -> None:
        gui = self.gui
        try:
            gui.configure_theme(control_width="large", dark_mode=False, show_logo=False,
                                show_share_button=False, brand_color=(30, 90, 220))
        except TypeError:  # a headless owner or an older theme signature
            pass
        main_panel = getattr(gui, "main_panel", None)
        if main_panel is not None:  # docked: the canvas is beside the panel, never under it
            main_panel.dock_right()
        self.figure_panel = panels.FigurePanel(gui)  # the twist-space inset and legend, docked left
        gui.add_html(f"<style>{panels.css()}</style>", order=0)
        self.scene_dropdown = gui.add_dropdown("Scene", self.scenes.ids(), initial_value=scene_id, order=1)
        self.scene_dropdown.on_update(lambda _e: self._guarded(lambda: self.set_scene(self.scene_dropdown.value)))
        self.description = gui.add_markdown("", order=2)
        self.apply_button = gui.add_button("Apply motion", order=3,
                                           hint="follow dr'' along the constraint to the essential target")
        self.apply_button.on_click(lambda _e: self._guarded(self.apply_motion))
        self.reset_button = gui.add_button("Reset arm", order=4,
                                           hint="restore the scene's start: arm, dr and settings")
        self.reset_button.on_click(lambda _e: self._guarded(self.reset))
        self.reset_view_button = gui.add_button("Reset view", order=4.5, hint="fit the top view again")
        self.reset_view_button.on_click(lambda _e: self._guarded(self.reset_view))
        self.inverse = gui.add_dropdown("Inverse", tuple(INVERSE_LABELS), initial_value="Moore-Penrose", order=5)
        self.inverse.on_update(lambda _e: self._on_toggle())
        self.metric = gui.add_dropdown("Metric", tuple(METRIC_LABELS), initial_value="Identity (paper)", order=5.1,
                                       hint=METRIC_NOTE)
        self.metric.on_update(lambda _e: self._on_toggle())
        gui.add_html(f'<p class="hv-note" data-metric-note>{html.escape(METRIC_NOTE)}</p>', order=5.2)
        self.toggles: panels.EssentialToggles | None = None
        self.toggles_order = 6.0
        self.motion_folder = gui.add_folder("Motion: dr, dr', dr''", order=8)
        with self.motion_folder:
            self.motion_panel = panels.HtmlPanel(gui, panels.motion_html, order=0)
            self.landing_panel = panels.HtmlPanel(gui, lambda args: panels.landing_html(*args), order=1)
        self.checks_folder = gui.add_folder("Checks", order=9, expand_by_default=False)  # the verdict is above
        with self.checks_folder:
            self.checks_panel = panels.HtmlPanel(gui, panels.checks_html, order=0)
        self.matrix_folder = gui.add_folder("Matrices", order=10, expand_by_default=False)
        with self.matrix_folder:
            self.matrix_panel = panels.HtmlPanel(gui, lambda a: panels.matrices_html(a, self.scene), order=0)
        self.snapshot_folder = gui.add_folder("Snapshot", order=12)
        with self.snapshot_folder:
            buttons = (("Export snapshot", self.export_snapshot), ("Export PNG", self.export_png),
                       ("Export GLB", self.export_glb), ("Export HTML", self.export_html))
            for label, action in buttons:
                gui.add_button(label).on_click(lambda _e, action=action: self._guarded(action))
            self.upload = gui.add_upload_button("Import snapshot", mime_type="application/json")
            self.upload.on_upload(lambda _e: self._guarded(self._import_upload))

    def _guarded(self, action) -> None:
        """Run a GUI action unless Python itself is setting values; report user errors."""
        if self._quiet:
            return
        try:
            with self.lock:
                action()
        except HybridvizError as exc:
            self.notify("Not applied", str(exc))
        except Exception:  # a bug, not the student's input: the log keeps it, the page gets a sentence
            _LOG.exception("session action failed")
            self.notify("Something went wrong", "That action failed inside the app (the server log has "
                        "the details). Try again, or press Reset arm.")

    def notify(self, title: str, body: str, error: bool = True) -> None:
        """Show a notification in this tab."""
        self.owner.add_notification(title, body, auto_close_seconds=8.0, color="red" if error else "blue")

    def _load(self, scene_id: str, state: snapshot.SnapshotState | None = None,
              mechanism: Mechanism | None = None, keep_views: bool = False) -> None:
        """Switch to a scene (validated first: on error nothing changes).

        keep_views: the scene is the one shown (same mechanism): keep its scene nodes and redraw them
        instead of building them again.
        """
        scene = mechanism.scene if mechanism is not None else self.scenes.load(scene_id)
        mechanism = mechanism or Mechanism(scene)
        if state is None:
            q, dr, settings = mechanism.q_start, np.asarray(scene.dr, float), Settings.from_scene(scene)
        else:
            q, dr, settings = state.q, state.dr, state.settings
        analysis = analyze(mechanism, q, dr, settings)  # raises before anything changes
        self.scene, self.mechanism = scene, mechanism
        self.q, self.dr, self.settings = np.array(q, float), np.array(dr, float), settings
        if not keep_views:
            self._build_scene_views()
        self._quiet = True
        try:
            self.scene_dropdown.value = scene.id
            if self.toggles is None:
                self.toggles = panels.EssentialToggles(self.gui, scene, self._on_toggle, self.toggles_order)
            else:
                self.toggles.build_force(scene)
            self.toggles.show(analysis.position_names, analysis.force_names)
            self.inverse.value = next(k for k, v in INVERSE_LABELS.items() if v == settings.inverse)
            self.metric.value = next(k for k, v in METRIC_LABELS.items() if v == settings.metric)
        finally:
            self._quiet = False
        notes = motion.start_overlaps(mechanism) + _size_note(scene) + _gain_notes(mechanism)
        overlaps = "".join(f"\n\n*{markdown_text(note)}*" for note in notes)
        self.description.content = (f"**{markdown_text(scene.title)}.** {markdown_text(scene.description)}"
                                    f"{overlaps}")
        self._draw(analysis, full=True)
        self._fit_camera()
        for extra in self.extra_panels:
            extra.rebuild(self)

    def _build_scene_views(self) -> None:
        api, mech = self.scene_api, self.mechanism
        api.reset()
        drawing.flat_lighting(api)  # the camera is far away: fog would wash out colours
        box = _bounds(mech)
        self.inset_origin = (box[1, 0] + 0.6, (box[0, 1] + box[1, 1]) / 2.0)
        # The exports' figure: the mechanism, the inset and the legend drawn beside it in the world.
        self.view_box = np.array([[box[0, 0] - 0.1, box[0, 1] - 0.45],
                                  [self.inset_origin[0] + 0.5, box[1, 1] + 0.15]])
        # The page's: the mechanism and its scale bar (the inset and legend are in the docked column).
        # and room for the gizmo and the arrows around the end effector.
        p_ee, _ = mech.end_effector_pose(mech.q_start)
        reach = drawing.GIZMO_SCALE + 0.1
        self.figure_box = np.array([[min(box[0, 0] - 0.1, p_ee[0] - reach), box[0, 1] - 0.2],
                                    [max(box[1, 0] + 0.1, p_ee[0] + reach), max(box[1, 1], p_ee[1] + reach) + 0.05]])
        self.mechanism_view = drawing.MechanismView(api, mech)
        self.ghosts = [drawing.GhostArm(api, mech, "allowable", geometry.PALETTE["ghost_allowable"]),
                       drawing.GhostArm(api, mech, "filtered", geometry.PALETTE["ghost_filtered"])]
        self.arrows = drawing.VectorArrows(api)
        self.run_target = drawing.RunTarget(api)
        # The world-space inset and legend appear only in the exported PNG (the page has them docked).
        self.twist_view = drawing.TwistSpaceView(api, self.inset_origin)
        self.twist_view.group.visible = False
        drawing.ScaleBar(api, (self.figure_box[0, 0] + 0.05, self.figure_box[0, 1] + 0.06))
        self.scene_legend = drawing.SceneLegend(api, (self.view_box[0, 0] + 0.75, self.view_box[0, 1] + 0.3))
        self.scene_legend.group.visible = False
        # A tab's own scene (a client's) has no other viewer for viser to echo the dragged pose to.
        self.gizmo = drawing.DragGizmo(api, self._on_gizmo_async,
                                       echo=getattr(self.owner, "client_id", None) is None)

    def camera_pose(self, aspect: float = 16 / 9, covered: float = 0.0, box=None) -> dict:
        """Return the near-orthographic top view that fits `box` ((2, 2) [m]; the exports' figure
        ``view_box`` by default) in the part of a canvas of `aspect` (width / height) left
        uncovered by a panel (the right `covered` fraction)."""
        (x0, y0), (x1, y1) = self.view_box if box is None else box
        free = aspect * (1.0 - covered)  # visible width per unit of height, left of the panel
        half = max((y1 - y0) / 2.0, (x1 - x0) / 2.0 / free) * 1.08
        width = 2.0 * half * aspect
        cx, cy = x0 - (2.0 * half * free - (x1 - x0)) / 2.0 + width / 2.0, (y0 + y1) / 2.0
        distance = half / math.tan(CAMERA_FOV / 2.0)
        return {"position": (cx, cy - 1e-3, distance), "look_at": (cx, cy, 0.0), "up": (0.0, 1.0, 0.0),
                "fov": CAMERA_FOV}

    def _fit_camera(self) -> None:
        camera = getattr(self.owner, "camera", None)
        if camera is None:
            return
        try:
            pose = self.camera_pose(aspect=float(camera.aspect), box=self.figure_box)  # the panels are docked
            camera.up_direction = pose["up"]
            camera.position = pose["position"]
            camera.look_at = pose["look_at"]
            camera.fov = pose["fov"]
            distance = pose["position"][2]
            camera.far = distance * ZOOM_OUT_MAX * 2.0  # zoomed out to the limit, the scene is still drawn
            self._camera_fitted = True
            self._fitted_canvas = (camera.image_width, camera.image_height)
            self._fitted_pose = (np.asarray(pose["position"], float), np.asarray(pose["look_at"], float))
            self._view_distance = float(distance)
        except (AssertionError, ValueError):  # the browser has not reported its camera yet
            self._camera_fitted = False

    def reset_view(self) -> None:
        """Fit the top view to the scene again (the arm, dr and settings stay as they are)."""
        with self.lock:
            self._fit_camera()

    def on_camera(self) -> None:
        """Fit the camera the first time the browser reports it; after that keep the view planar."""
        with self.lock:
            camera = getattr(self.owner, "camera", None)
            canvas = (getattr(camera, "image_width", None), getattr(camera, "image_height", None))
            if not self._camera_fitted:
                self._fit_camera()  # the first report
            elif canvas != self._fitted_canvas and self._at_fitted_pose(camera):
                self._fit_camera()  # the canvas changed size (the docked panels laid out, a resized window)
            else:  # under the automatic view; a view the student (or a lesson) set stays as it is
                self._fitted_canvas = canvas
                self._keep_top_view()
            self._place_labels_for_zoom()

    def _at_fitted_pose(self, camera) -> bool:
        """Whether the camera is where the last fit put it (neither panned nor zoomed since)."""
        try:
            position, look_at = np.asarray(camera.position, float), np.asarray(camera.look_at, float)
        except (AssertionError, AttributeError, TypeError, ValueError):
            return False
        fitted = self._fitted_pose
        scale = 1e-4 * max(1.0, float(np.linalg.norm(position - look_at)))
        return (fitted is not None and np.allclose(position, fitted[0], rtol=0, atol=scale)
                and np.allclose(look_at, fitted[1], rtol=0, atol=scale))

    def _place_labels_for_zoom(self) -> None:
        """Place the arrows' labels again when the zoom changed (they keep their size on screen)."""
        camera = getattr(self.owner, "camera", None)
        try:
            distance = float(np.linalg.norm(np.asarray(camera.position, float) - np.asarray(camera.look_at, float)))
            ppm = float(camera.image_height) / (2.0 * distance * math.tan(float(camera.fov) / 2.0))
            cx, cy = (float(v) for v in np.asarray(camera.look_at, float)[:2])
            half_w, half_h = float(camera.image_width) / ppm / 2.0, float(camera.image_height) / ppm / 2.0
        except (AssertionError, AttributeError, TypeError, ValueError, ZeroDivisionError):
            return
        window = (cx - half_w, cy - half_h, cx + half_w, cy + half_h)
        self.run_target.ppm, self.run_target.window = ppm, window
        if self.analysis is not None and self.arrows.set_view(ppm, window):
            with self.owner.atomic():
                self.arrows.update(self.analysis)
            self.owner.flush()

    def _keep_top_view(self) -> None:
        """A drag on empty canvas orbits viser's camera (there is no orbit lock): set its look
        direction back to straight down the z axis, keeping where it looks (pan) and how far it is
        (zoom), and the screen's up along +y."""
        camera = getattr(self.owner, "camera", None)
        try:
            position, look_at = np.asarray(camera.position, float), np.asarray(camera.look_at, float)
            up = np.asarray(camera.up_direction, float)
            fov = float(camera.fov)
        except (AssertionError, AttributeError, TypeError, ValueError):
            return
        if abs(fov - CAMERA_FOV) > 1e-4:  # a report from before the fit reached the browser
            return
        offset = position - look_at
        distance = float(np.linalg.norm(offset))
        if not np.isfinite(distance) or distance <= 0.0:
            return
        tilted = math.hypot(offset[0], offset[1]) > MAX_TILT * distance or offset[2] <= 0.0
        if not tilted and abs(up[0]) <= MAX_TILT and up[1] > 0.0:
            self._view_distance = distance  # the student's zoom
            return
        # An orbit keeps the distance; a stale report from before the fit reached the browser (viser's
        # default camera, 5 m away) does not: the zoom is the top view's own, not the report's.
        distance = self._view_distance or distance
        camera.up_direction = (0.0, 1.0, 0.0)
        camera.position = (float(look_at[0]), float(look_at[1]) - 1e-3, distance)  # moves look_at along:
        camera.look_at = (float(look_at[0]), float(look_at[1]), 0.0)  # so set it after the position

    # ----------------------------------------------------------------------------------- refresh
    def refresh(self) -> float:
        """Recompute the analysis of the current state and redraw; return the seconds it took."""
        with self.lock:
            start = time.perf_counter()
            analysis = analyze(self.mechanism, self.q, self.dr, self.settings)
            self._draw(analysis, full=False)
            return time.perf_counter() - start

    def _draw(self, analysis: Analysis, full: bool, place_gizmo: bool = True, follow: bool = True) -> None:
        """Draw `analysis` in one atomic block; the matrices only when they can have changed.

        follow: also follow the motions along the constraint to the ghosts' end points now; a drag's
        update does not (its first-order redraw is the answer) and leaves them to the motion thread
        (:meth:`_follow_motions`), which draws them with the landing panel shortly after.
        """
        matrices_changed = full or self.analysis is None or not (
            np.array_equal(self.analysis.q, analysis.q) and self.analysis.settings == analysis.settings)
        motions = self.motions(analysis) if follow else None
        with self.owner.atomic():
            if not self._running():
                self.mechanism_view.update(analysis.q)  # else the simulation draws the arm
            if motions is not None:
                self._draw_motions(analysis, *motions)
            self.arrows.update(analysis)
            self.figure_panel.update(analysis)
            if place_gizmo:  # never while the student holds it: that would fight the drag
                self.gizmo.place(analysis)
            self.motion_panel.update(analysis)
            self.checks_panel.update(analysis)
            if matrices_changed:
                self.matrix_panel.update(analysis)
            if self.lesson is not None:  # the open step's live numbers
                self.lesson.update(analysis)
        self.owner.flush()  # send the answer now, not after viser's 1/60 s window
        self.analysis = analysis
        for extra in self.extra_panels:  # the feasibility table and map follow q and the settings
            if hasattr(extra, "on_analysis"):
                extra.on_analysis(analysis)

    def _draw_motions(self, analysis: Analysis, filtered, allowable) -> None:
        """Pose the ghosts where the motions end and say where Apply lands (inside an atomic block)."""
        self.ghosts[0].update(None if allowable is None else allowable.q)
        self.ghosts[1].update(None if filtered is None else filtered.q)
        self.landing_panel.update((analysis, filtered, allowable))

    def _follow_motions(self) -> None:
        """Follow the motions of the tab's latest state and draw the ghosts there (the motion thread
        calls this holding the lock, :class:`~hybridviz.ui.workers.MotionQueue`)."""
        analysis = self.analysis
        if self.closed or analysis is None or self._running():
            return
        key = (analysis.q.tobytes(), analysis.dr.tobytes(), analysis.settings)
        if key == self._motions_key:
            return
        motions = self.motions(analysis)
        with self.owner.atomic():
            self._draw_motions(analysis, *motions)
        self.owner.flush()

    def _running(self) -> bool:
        """Whether the simulation drives the arm (from its first step until its Reset)."""
        return any(getattr(extra, "active", False) for extra in self.extra_panels)

    def motions(self, analysis: Analysis) -> tuple[motion.Motion | None, motion.Motion | None]:
        """Return (filtered, allowable): where following dtheta'' to the essential target and
        dtheta' along the constraint end (:mod:`hybridviz.motion`), for the analysis's q, dr and
        settings (computed once per state). The filtered one is None when the task is infeasible:
        no motion keeps the essential variables.

        Always the whole path from q: a warm start from the last drag's ends lands elsewhere where
        the essential variables do not fix the configuration (the two robots' joints drifted by more
        than a millimetre over a quarter turn of a drag), and the ghosts must show where Apply lands.
        A drag's updates leave this to the motion thread, at a bounded rate (``_follow_motions``).
        """
        key = (analysis.q.tobytes(), analysis.dr.tobytes(), analysis.settings)
        if key == self._motions_key:
            return self._motions
        s, mech = analysis.settings, self.mechanism
        filtered = None
        if analysis.checks.position_feasible:
            filtered = motion.follow_filtered(mech, analysis.q, analysis.dr, analysis.E_p, s.inverse)
        allowable = motion.follow_allowable(mech, analysis.q, analysis.dr, s.inverse, metric=s.metric,
                                            E_p=analysis.E_p)
        self._motions_key, self._motions = key, (filtered, allowable)
        return self._motions

    def show_ghosts(self, visible: bool) -> None:
        """Show or hide the ghost arms and allow Apply (the simulation hides and disables them while
        it drives the arm: Apply would move a kinematic arm nobody sees).

        Under the session lock: the ghosts are the current scene's, never handles that a rebuild
        (``_build_scene_views``, which resets the scene) has removed.
        """
        with self.lock:
            for ghost in self.ghosts:
                ghost.set_visible(visible)
            self.apply_button.disabled = not visible
            self.arrows.set_visible(visible)  # they show the kinematic arm's dr, not the run's
            if visible:
                self.run_target.hide()
            if not visible:  # a run starts from its own target, with no offset
                self._run_record, self._run_offset, self._run_reach = None, np.zeros(3), None
            elif self.analysis is not None:
                self.gizmo.place(self.analysis)  # back at the kinematic arm
                self.arrows.update(self.analysis)
                self._draw_motions(self.analysis, *self.motions(self.analysis))  # drags while hidden

    def follow_run(self, record) -> None:
        """Keep the gizmo at the simulated task's target while a run drives the arm (the drawing of
        a simulation step calls this under the lock), unless the student holds it."""
        self._run_record = record
        for extra in self.extra_panels:  # the run's path on the feasibility map
            if hasattr(extra, "on_run_record"):
                extra.on_run_record(record)
        if not self._dragging:
            target = np.asarray(record.ee_target, float)
            self.gizmo.place_at(float(target[0]), float(target[1]), float(target[2]))

    def _run_target_offset(self, x: float, y: float, angle: float, snap: bool) -> np.ndarray:
        """During a run: the offset that moves the simulated target to the gizmo pose, its essential
        part limited to RUN_REACH of what the mechanism can reach from the simulated configuration
        with its contacts kept (an unreachable target drives the arm into its torque limits, off the
        surface and, held there, to divergence)."""
        record = self._run_record
        if record is None:
            return self._run_offset
        wanted = np.array([x, y, angle], dtype=float)
        try:
            q = self.mechanism.close(np.asarray(record.q, float))
            p_sim, angle_sim = self.mechanism.end_effector_pose(q)
            x_sim = np.array([p_sim[0], p_sim[1], angle_sim])
            request = wanted - x_sim
            request[2] = wrap_angle(request[2])
            analysis = analyze(self.mechanism, q, request, self.settings)
        except HybridvizError:
            return self._run_offset
        limit = ""
        if analysis.checks.position_feasible:
            # Warm-started from the last reach's end (a closed configuration near this target): a
            # step or two per drag update instead of the whole path from the simulated arm.
            last, settings = self._run_reach or (None, None)
            start = last.q if last is not None and settings == self.settings else None
            reach = motion.follow_filtered(self.mechanism, q, request, analysis.E_p, self.settings.inverse,
                                           start=start)
            self._run_reach = (reach, self.settings)
            if not reach.reached:
                P = analysis.wP_ep
                wanted = x_sim + request - P @ (request - RUN_REACH * reach.moved)
                limit = reach.reason
        current = np.asarray(record.ee_target, float)
        step = wanted - current
        step[2] = wrap_angle(step[2])
        self._run_offset = self._run_offset + step
        with self.owner.atomic():  # the answer on the page: where the arm is sent
            self.run_target.update(x_sim[:2], wanted[:2], float(wanted[2]))
        self.owner.flush()
        if snap:
            self.gizmo.place_at(float(wanted[0]), float(wanted[1]), float(wanted[2]))
            if limit:
                self.notify("Target limited", f"the target is limited to what the arm can reach with its "
                            f"contact kept: {limit}.", error=False)
        return self._run_offset

    def _commit(self, q=None, dr=None, settings=None, place_gizmo: bool = True, follow: bool = True) -> bool:
        """Analyse a proposed state; commit and draw it, or notify and keep the old one (follow: see _draw)."""
        q = self.q if q is None else np.asarray(q, float)
        dr = self.dr if dr is None else np.asarray(dr, float)
        settings = self.settings if settings is None else settings
        analysis = analyze(self.mechanism, q, dr, settings)  # HybridvizError -> notification
        self.q, self.dr, self.settings = q, dr, settings
        self._draw(analysis, full=False, place_gizmo=place_gizmo, follow=follow)
        return True

    # ------------------------------------------------------------------------------------ events
    def _on_gizmo(self, event) -> None:
        """One gizmo event: queue this tab's drag for the server's drag thread (:class:`DragQueue`).

        Only the latest pose counts: an update that finds this tab already waiting in line merges
        into it (counted in ``drags_dropped``; the drag drawn reads the gizmo's latest pose), so a
        slow moment never builds a queue. The end of a drag is never lost (it places the gizmo).
        """
        if not drag_queue().put(self, end=event.phase == "end"):
            self.drags_dropped += 1

    async def _on_gizmo_async(self, event) -> None:
        """viser runs an ``async`` callback at once on its event loop, in order, instead of on its
        thread pool; queueing a drag never blocks, so this is the gizmo's callback."""
        self._on_gizmo(event)

    def _gizmo_drag(self, arrived: float, end: bool):
        """Draw the drag to the gizmo's latest pose (the drag thread calls this holding the lock);
        return dr for the simulation's target (sent after the lock is released), or None."""
        if self.closed:  # the tab went away while its drag waited in line
            return None
        try:
            dr = self._drag_locked(*self.gizmo.pose(), snap=end)
        except HybridvizError as exc:
            self.notify("Drag not applied", str(exc))
            return None
        self.timings.append(time.perf_counter() - arrived)
        del self.timings[:-1000]
        return dr

    def drag(self, x: float, y: float, angle: float, snap: bool = False) -> None:
        """Set dr from a gizmo pose (x, y, angle): the gizmo minus the end effector, clamped."""
        with self.lock:
            dr = self._drag_locked(x, y, angle, snap)
        self.send_target_offset(dr)

    def _drag_locked(self, x: float, y: float, angle: float, snap: bool) -> np.ndarray:
        values = np.array([x, y, angle], dtype=float)
        if not np.all(np.isfinite(values)):
            raise HybridvizError("the gizmo pose is not finite; the drag was ignored")
        self._dragging = not snap
        if self._running():  # the drag moves the simulation's target, not the kinematic arm's dr
            return self._run_target_offset(x, y, angle, snap)
        p_ee, angle_ee = self.analysis.T_world_ee
        dr = np.array([x - p_ee[0], y - p_ee[1], wrap_angle(angle - angle_ee)])
        norm = math.hypot(dr[0], dr[1])
        reach = DR_MAX_TRANSLATION * motion.size_factor(self.mechanism)  # a 5 mm arm is not dragged 30 cm
        clamped = norm > reach or abs(dr[2]) > DR_MAX_ROTATION
        if norm > reach:
            dr[:2] *= reach / norm
        dr[2] = float(np.clip(dr[2], -DR_MAX_ROTATION, DR_MAX_ROTATION))
        if not snap:  # the first-order answer now; the ghosts follow on the motion thread
            self._commit(dr=dr, place_gizmo=False, follow=False)
            motion_queue().put(self)
            return self.dr
        dr, limit = self._reachable(dr)
        self._commit(dr=dr, place_gizmo=True)
        if limit:
            self.notify("Drag limited", f"dr is limited to what the mechanism can reach: {limit}.",
                        error=False)
        elif clamped:
            self.notify("Drag clamped", f"dr is limited to {reach:.3g} m and "
                        f"{DR_MAX_ROTATION} rad from the end effector.", error=False)
        return self.dr

    def _reachable(self, dr: np.ndarray) -> tuple[np.ndarray, str]:
        """Return dr with its essential part cut to where following dtheta'' stops, and why it stops
        ("" when the request is reached, or when the task is infeasible: then nothing reaches it
        and the view says so instead)."""
        if self._running():  # the simulation's target: its own limits apply (ui/simulation.py)
            return dr, ""
        analysis = analyze(self.mechanism, self.q, dr, self.settings)
        filtered, _ = self.motions(analysis)
        if filtered is None or filtered.reached:
            return dr, ""
        limited = dr - analysis.wP_ep @ (dr - filtered.moved)  # the essential part of what was reached
        reached = analyze(self.mechanism, self.q, limited, self.settings)
        allowable = motion.follow_allowable(self.mechanism, self.q, limited, self.settings.inverse,
                                            metric=self.settings.metric, E_p=analysis.E_p)
        self._motions_key = (reached.q.tobytes(), reached.dr.tobytes(), reached.settings)
        self._motions = (filtered, allowable)  # the same path ends there: no need to follow it again
        return limited, filtered.reason

    def send_target_offset(self, dr: np.ndarray) -> None:
        """Let a running simulation follow dr (a pipe write to its worker: never under the lock,
        where a worker busy stepping would stall this tab's drawing)."""
        for extra in self.extra_panels:
            if hasattr(extra, "set_target_offset"):
                extra.set_target_offset(dr)

    def set_scene(self, scene_id: str) -> None:
        """Load another scene with its defaults (on error the session keeps its scene)."""
        with self.lock:
            if scene_id == self.scene.id:
                return
            try:
                self._load(scene_id)
            except HybridvizError:
                self._quiet = True
                try:
                    self.scene_dropdown.value = self.scene.id
                finally:
                    self._quiet = False
                raise

    def _on_toggle(self) -> None:
        """A checkbox or the Inverse dropdown changed: redraw under the lock, then let the
        simulation follow, off viser's callback thread (SettingsPusher; the panel sends the
        settings to its worker and carries out the answer when it comes, never waiting for it)."""
        if self._quiet:
            return
        self._guarded(self._settings_changed)
        settings_pusher().push(self)

    def _settings_changed(self) -> None:
        position, force = self.toggles.names()
        settings = self.settings.with_names(self.scene, position=position, force=force)
        settings = replace(settings, inverse=INVERSE_LABELS[self.inverse.value],
                           metric=METRIC_LABELS[self.metric.value])
        try:
            self._commit(settings=settings)
        except HybridvizError:
            self._quiet = True
            try:
                self.toggles.show(self.analysis.position_names, self.analysis.force_names)
                self.inverse.value = next(k for k, v in INVERSE_LABELS.items() if v == self.settings.inverse)
                self.metric.value = next(k for k, v in METRIC_LABELS.items() if v == self.settings.metric)
            finally:
                self._quiet = False
            raise

    def _push_settings(self) -> None:
        """The simulation follows the tab's essential variables (the settings as they are now)."""
        for extra in self.extra_panels:
            if hasattr(extra, "set_settings"):
                extra.set_settings(self.settings)

    def set_essential(self, position: tuple[str, ...], force: tuple[str, ...]) -> None:
        """Tick exactly these essential axes and refresh (as if the student clicked them)."""
        self._show_essential(position, force)
        self._push_settings()

    def tick_essential(self, position: tuple[str, ...], force: tuple[str, ...]) -> None:
        """set_essential for a caller that may hold the lock (a lesson step): the simulation follows
        off the lock (SettingsPusher)."""
        self._show_essential(position, force)
        settings_pusher().push(self)

    def _show_essential(self, position: tuple[str, ...], force: tuple[str, ...]) -> None:
        with self.lock:
            self._quiet = True  # the boxes' own callbacks stay silent: one refresh for the lot
            try:
                self.toggles.show(position, force)
            finally:
                self._quiet = False
            self._settings_changed()

    def restore(self, q: np.ndarray, dr: np.ndarray, settings: Settings) -> None:
        """Put back a state this tab had (the lesson's close): the configuration (not during a run,
        where the simulation drives the arm), dr, the settings and their toggles."""
        with self.lock:
            self._commit(q=None if self._running() else q, dr=dr, settings=settings)
            self._quiet = True
            try:
                self.toggles.show(self.analysis.position_names, self.analysis.force_names)
                self.inverse.value = next(k for k, v in INVERSE_LABELS.items() if v == settings.inverse)
            finally:
                self._quiet = False
        settings_pusher().push(self)

    def apply_motion(self) -> None:
        """Follow dtheta'' along the constraint, re-linearised in small steps, until the essential
        coordinates reach the request (or say why it stopped); the gizmo target stays where it is."""
        with self.lock:
            if self._running():
                raise HybridvizError("Apply moves the kinematic arm, and the simulation drives the arm "
                                     "now: press Reset in the Simulation folder first")
            filtered, _ = self.motions(self.analysis)
            if filtered is None:
                raise HybridvizError("the task is infeasible (see Checks): no motion keeps every essential "
                                     "coordinate; untick an essential position to Apply")
            target = self.analysis.T_world_ee[0] + self.dr[:2], self.analysis.T_world_ee[1] + self.dr[2]
            q = filtered.q
            p_ee, angle_ee = self.mechanism.end_effector_pose(q)
            dr = np.array([target[0][0] - p_ee[0], target[0][1] - p_ee[1], wrap_angle(target[1] - angle_ee)])
            self._commit(q=q, dr=dr)
            if not filtered.reached:
                self.notify("Apply stopped short", f"{filtered.reason[0].upper()}{filtered.reason[1:]}.",
                            error=False)

    def reset(self) -> None:
        """Restore the scene's start: configuration, dr and settings from the scene file.

        The file is read again (a teacher may have changed it). When it has not changed, the tab's
        scene nodes are kept and redrawn: building them again costs ~35 ms of server CPU and ~300
        messages, and a class presses Reset often.
        """
        with self.lock:
            scene = self.scenes.load(self.scene.id)
            unchanged = scene == self.scene
            self._load(scene.id, mechanism=self.mechanism if unchanged else Mechanism(scene),
                       keep_views=unchanged)

    def close(self) -> None:
        """Stop what runs for this tab (the simulation thread); a drag still in line is not drawn."""
        self.closed = True
        for extra in self.extra_panels:
            if hasattr(extra, "close"):
                extra.close()

    # ---------------------------------------------------------------------------------- snapshots
    def snapshot_text(self) -> str:
        """Return the snapshot JSON of the current state (exactly ``snapshot.dumps``)."""
        with self.lock:
            comparison = self.comparison.snapshot_field() if self.comparison is not None else None
            lesson = None if self.lesson is None else self.lesson.position()
            return snapshot.dumps(self.mechanism, self.analysis, comparison, lesson=lesson)

    def export_snapshot(self) -> None:
        self.owner.send_file_download(f"hybridviz-{self.scene.id}.json", self.snapshot_text().encode("utf-8"),
                                      save_immediately=True)

    def export_png(self) -> None:
        """Download a PNG of the whole figure (arm, ghosts, arrows, inset, legend) fitted to the
        image from its own top view, whatever the student's pan and zoom, without the gizmo."""
        camera = getattr(self.owner, "camera", None)
        width, height = PNG_SIZE
        try:  # a render cannot be larger than the browser's canvas
            scale = min(1.0, float(camera.image_width) / width, float(camera.image_height) / height)
            width, height = int(width * scale), int(height * scale)
        except (AttributeError, TypeError, ValueError, AssertionError, ZeroDivisionError):
            pass
        pose = self.camera_pose(aspect=width / height, covered=0.0)
        with self.lock:  # the figure: no gizmo, the inset and legend beside the mechanism
            self.gizmo.handle.visible = False
            self.twist_view.update(self.analysis)
            self.twist_view.group.visible = self.scene_legend.group.visible = True
            self.owner.flush()
        try:
            image = self.owner.get_render(height=height, width=width, wxyz=(0.0, 1.0, 0.0, 0.0),
                                          position=pose["position"], fov=pose["fov"],
                                          transport_format="png", timeout=20.0)
        finally:
            with self.lock:
                self.gizmo.handle.visible = True
                self.twist_view.group.visible = self.scene_legend.group.visible = False
        self.owner.send_file_download(f"hybridviz-{self.scene.id}.png", export.png_bytes(image),
                                      save_immediately=True)

    def export_glb(self) -> None:
        with self.lock:
            a = self.analysis
            filtered, allowable = self.motions(a)
            P = geometry.PALETTE
            ghosts = [(name, end.q, P[f"ghost_{name}"]) for name, end in
                      (("allowable", allowable), ("filtered", filtered)) if end is not None]
            p_ee = a.T_world_ee[0]
            arrows = [(key, p_ee, p_ee + getattr(a, key)[:2], P[key]) for key in ("dr", "dr_allowable", "dr_filtered")
                      if key != "dr_filtered" or a.checks.position_feasible]
            data = geometry.scene_glb(self.mechanism, self.q, ghosts=ghosts, arrows=arrows)
        self.owner.send_file_download(f"hybridviz-{self.scene.id}.glb", data, save_immediately=True)

    def export_html(self) -> None:
        with self.lock:
            page = export.standalone_html(self)
        self.owner.send_file_download(f"hybridviz-{self.scene.id}.html", page.encode("utf-8"),
                                      save_immediately=True)

    def _import_upload(self) -> None:
        """Import the uploaded file, then forget it (the upload button would keep it until the next)."""
        upload = self.upload.value
        try:
            self.upload._impl.value = None  # noqa: SLF001 - viser has no API to drop an upload
        except AttributeError:
            pass
        if upload is not None:
            self.import_snapshot(upload.content, source=file_label(upload.name))

    def import_snapshot(self, data: bytes, source: str = "snapshot") -> None:
        """Restore scene, configuration, settings and dr from snapshot bytes (all or nothing)."""
        with self.lock:
            try:
                mismatches = snapshot.check(data, self.scenes, source=source)  # what `app.py snapshot --check` lists
                state, mechanism, _ = snapshot.load(data, self.scenes, source=source)
            except HybridvizError as exc:
                self.notify("Import failed", str(exc))
                return
            if mismatches:
                shown = "; ".join(mismatches[:IMPORT_MISMATCHES_SHOWN])
                more = len(mismatches) - IMPORT_MISMATCHES_SHOWN
                self.notify("Import failed", f"{len(mismatches)} numbers of the snapshot disagree with their "
                            f"recomputation, so it was changed after export: {shown}"
                            + (f"; and {more} more" if more > 0 else "")
                            + ". Nothing was changed; `python app.py snapshot --check FILE` lists them all.")
                return
            self._load(state.scene_id, state=state, mechanism=mechanism)
            if state.comparison is not None and self.comparison is not None:
                self.comparison.show_recorded(state.comparison)
            if state.lesson is not None and self.lesson is not None:  # checked by snapshot.check
                self.lesson.open(*state.lesson)
            self.notify("Snapshot imported", f"scene {state.scene_id}" + (
                "" if state.lesson is None else f", lesson {state.lesson[0]} at step {state.lesson[1]}"), error=False)


_BOUNDS: list = []  # (scene, q_start bytes, box) for the last few scenes
_BOUNDS_LOCK = threading.Lock()


def _gain_notes(mechanism) -> tuple[str, ...]:
    """Say before a run what the scene's dt and gains will degrade, and why (the load's hybridviz.gains)."""
    return tuple(f"Simulation: {note}." for note in getattr(mechanism, "gain_notes", ()))


def _size_note(scene) -> tuple[str, ...]:
    """Say so when a scene's robots are far smaller or larger than the view draws well: links, joints,
    the gizmo and the arrows are drawn at sizes for arms of 1 to 10 m (motion.SIZE_RANGE); the
    method and the drags scale with the scene, the drawing does not."""
    reach = motion.longest_reach(scene)
    low, high = motion.SIZE_RANGE
    if low <= reach <= high:
        return ()
    return (f"This scene's longest robot reaches {reach:.3g} m. The view draws links, joints, the gizmo and "
            f"the arrows at sizes made for arms of {low:g} to {high:g} m, so here they are "
            f"{'far too thick and hide the arm' if reach < low else 'hard to see'}; the numbers, the drags and "
            f"the motions scale with the scene. To see it well, scale the scene so that its arm reaches {low:g} "
            f"to {high:g} m: the method has no scale of its own.",)


def _bounds(mech: Mechanism) -> np.ndarray:
    """geometry.bounds at the start configuration, memoised per scene (a Reset rebuilds the view;
    the bounds build every mesh again, ~40 ms of CPU)."""
    key = np.asarray(mech.q_start, float).tobytes()
    with _BOUNDS_LOCK:
        for scene, q, box in _BOUNDS:
            if q == key and (scene is mech.scene or scene == mech.scene):
                return box.copy()
    box = geometry.bounds(mech, mech.q_start)
    with _BOUNDS_LOCK:
        _BOUNDS.insert(0, (mech.scene, key, box.copy()))
        del _BOUNDS[8:]
    return box


def _lesson_panels(session: Session):
    """Return the session's Feasibility folder and its four-controllers folder (None where the
    simulation is not available: the comparison needs it)."""
    from hybridviz.ui.feasibility import FeasibilityPanel
    try:
        from hybridviz.ui.compare import ComparePanel
    except ImportError:
        return FeasibilityPanel(session), None
    return FeasibilityPanel(session), ComparePanel(session)


def _simulation_panel(session: Session):
    """Return the session's Simulation folder, or None where the simulation is not available."""
    try:
        from hybridviz.ui.simulation import SimulationPanel
        import hybridviz.sim.plant  # noqa: F401 - the plant (pymunk); the panel needs it
    except ImportError:
        return None
    return SimulationPanel(session)


# -------------------------------------------------------------------------------------- benchmark


class HeadlessOwner:
    """A viser server standing in for a browser tab (no camera, no downloads), for benchmarks."""

    def __init__(self, server):
        self.server = server
        self.gui = server.gui
        self.scene = server.scene
        self.notifications: list[tuple[str, str]] = []

    def atomic(self):
        return self.server.atomic()

    def flush(self) -> None:
        self.server.flush()

    def add_notification(self, title: str, body: str, **_kwargs) -> None:
        self.notifications.append((title, body))

    def send_file_download(self, *_args, **_kwargs) -> None:
        pass
