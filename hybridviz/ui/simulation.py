"""The Simulation folder of one session: Play, Pause, Step, Reset, speed, mode, live plots, warnings.

Each tab owns one :class:`~hybridviz.sim.Simulation`, stepped by its own background thread so the page
never freezes. The thread steps the simulation under the panel's lock, then draws the arm from the
simulation's configuration (at ``FRAME_HZ``) and the uPlot plots (at ``PLOT_HZ``) under the session's
lock, never holding both (the session takes them in the other order on a scene change).
"""

from __future__ import annotations

import html
import threading
import time
from collections import deque

import numpy as np

from hybridviz.errors import HybridvizError

MODES = ("west_asada", "p_ap", "selection", "no_force")
FRAME_HZ = 30.0  # arm redraws per second while playing
PLOT_HZ = 8.0  # plot redraws per second
PLOT_SECONDS = 6.0  # the plots show the last this many simulated seconds
PLOT_POINTS = 300  # at most this many points per series
STEP_SECONDS = 0.01  # simulated time per press of Step
COLORS = ("#1e5adc", "#f08200", "#009646", "#8e44ad", "#c82828", "#555555")


class SimulationPanel:
    """The per-session simulation: GUI, background thread, drawing of the arm and the plots."""

    def __init__(self, session):
        self.session = session
        self.gui = session.gui
        self.lock = threading.Lock()  # guards self.sim
        self.sim = None
        self.playing = False
        self.active = False  # the arm shows the simulation (from the first step until Reset)
        self._closed = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._warned: set[str] = set()
        self._last_plot = 0.0
        self.frames = 0  # arm redraws since start (for tests and the frame rate)
        self.plot_updates = 0
        gui = self.gui
        self.folder = gui.add_folder("Simulation", order=11)
        with self.folder:
            self.status = gui.add_html("", order=0)
            row = gui.add_button_group("Run", ("Play", "Pause", "Step", "Reset"), order=1)
            row.on_click(lambda event: self._button(event.target.value))
            self.speed = gui.add_slider("Speed (× real time)", min=0.1, max=4.0, step=0.1, initial_value=1.0, order=2)
            self.mode = gui.add_dropdown("Mode", MODES, initial_value="west_asada", order=3)
            self.mode.on_update(lambda _e: self._set_mode())
        self.plots: list = []
        self._samples: deque = deque(maxlen=int(PLOT_SECONDS * FRAME_HZ * 2))  # (t, values per plot)
        self._quiet = False

    # --------------------------------------------------------------------------------- building
    def rebuild(self, session) -> None:
        """Make a fresh simulation of the session's scene and plots with its series."""
        from hybridviz.sim import Simulation

        with self.lock:
            self.playing = False
            self.active = False
            try:
                self.sim = Simulation(session.scene, mode="west_asada")
            except HybridvizError as exc:
                self.sim = None
                session.notify("No simulation for this scene", str(exc))
            self._warned.clear()
            self._samples.clear()
        self._quiet = True
        try:
            self.mode.value = "west_asada"
        finally:
            self._quiet = False
        for plot in self.plots:
            plot.remove()
        self.plots = []
        self._series = self._series_of(session)
        with self.folder:
            for i, (title, names, _) in enumerate(self._series):
                empty = tuple(np.zeros(1) for _ in range(len(names) + 1))
                series = ({"label": "t [s]"},) + tuple(
                    {"label": name, "stroke": COLORS[j % len(COLORS)], "width": 1.5,
                     **({"dash": [6, 4]} if "target" in name else {})} for j, name in enumerate(names))
                self.plots.append(self.gui.add_uplot(
                    empty, series, title=title, scales={"x": {"time": False}}, aspect=2.0, order=4 + i))
        self._status_text(None)

    @staticmethod
    def _series_of(session) -> list:
        """Return (title, series names, pick(record) -> list of values) for the three plots."""
        scene = session.scene
        axes = scene.force_axis_names()
        forces = [axes.index(a) for a in scene.essential_force] or [0, 1]
        force_names = [f"{axes[i]} [N]" for i in forces] + [f"{axes[i]} target" for i in forces]
        error_names = [f"{a} error [{'mrad' if a == 'phi' else 'mm'}]" for a in scene.essential_position]
        active = [i for i, j in enumerate(session.mechanism.joints) if j.active]
        torque_names = [f"τ {session.mechanism.joints[i].name}" for i in active]
        return [
            ("Contact force vs target", force_names,
             lambda r: [r.contact_force[i] for i in forces] + [r.force_target[i] for i in forces]),
            ("Essential tracking error", error_names, lambda r: [1e3 * e for e in r.essential_error]),
            ("Joint torques [N m]", torque_names, lambda r: [r.tau[i] for i in active]),
        ]

    # ----------------------------------------------------------------------------------- events
    def _button(self, name: str) -> None:
        if name == "Play":
            self.play()
        elif name == "Pause":
            self.pause()
        elif name == "Step":
            self.step(max(1, int(round(STEP_SECONDS / self.session.scene.dt))))
        elif name == "Reset":
            self.reset()

    def _activate(self, active: bool) -> None:
        """The arm shows the simulation (ghost arms hidden) or the kinematic state again."""
        self.active = active
        for ghost in self.session.ghosts:
            ghost.set_visible(not active)

    def play(self) -> None:
        with self.lock:
            if self.sim is None:
                return
            self.playing = True
            self._activate(True)
        self._ensure_thread()
        self._wake.set()

    def pause(self) -> None:
        with self.lock:
            self.playing = False

    def step(self, n: int) -> None:
        with self.lock:
            if self.sim is None:
                return
            self.playing = False
            self._activate(True)
            record = self.sim.step(n)
        self._draw(record, plots=True)

    def reset(self) -> None:
        with self.lock:
            if self.sim is None:
                return
            self.playing = False
            self._activate(False)
            self.sim.reset()
            self._warned.clear()
            self._samples.clear()
        with self.session.lock:
            self.session._draw(self.session.analysis, full=False)
        self._draw(None, plots=True)

    def _set_mode(self) -> None:
        if self._quiet:
            return
        with self.lock:
            if self.sim is None:
                return
            old = self.sim.mode
            try:
                self.sim.set_mode(self.mode.value)
                return
            except HybridvizError as exc:
                message = str(exc)
        self.session.notify("Mode not applied", message)
        self._quiet = True
        try:
            self.mode.value = old
        finally:
            self._quiet = False

    def set_target_offset(self, dr) -> None:
        """Let a drag move the simulated task's target while the simulation runs."""
        with self.lock:
            if self.sim is not None and self.active:
                self.sim.set_target_offset(np.asarray(dr, dtype=float))

    # ----------------------------------------------------------------------------------- thread
    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._run, name="hybridviz-sim", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        """The thread: never dies silently; an unexpected error stops the run and says so."""
        try:
            self._loop()
        except Exception as exc:  # noqa: BLE001 - reported to the student and on stderr
            import traceback

            traceback.print_exc()
            self.playing = False
            self.session.notify("Simulation stopped", f"{type(exc).__name__}: {exc}")

    def _loop(self) -> None:
        frame = 1.0 / FRAME_HZ
        while not self._closed.is_set():
            if not self.playing:
                self._wake.wait(0.2)
                self._wake.clear()
                continue
            start = time.perf_counter()
            with self.lock:
                if not self.playing or self.sim is None:
                    continue
                n = max(1, int(round(float(self.speed.value) * frame / self.sim.dt)))
                try:
                    record = self.sim.step(n)
                except HybridvizError as exc:
                    self.playing = False
                    record, error = None, str(exc)
                else:
                    error = None
            if error is not None:
                self.session.notify("Simulation stopped", error)
                continue
            now = time.perf_counter()
            self._draw(record, plots=now - self._last_plot >= 1.0 / PLOT_HZ)
            self._closed.wait(max(0.0, frame - (time.perf_counter() - start)))

    def close(self) -> None:
        """Stop the thread (the tab closed)."""
        self.playing = False
        self._closed.set()
        self._wake.set()

    # ---------------------------------------------------------------------------------- drawing
    def _draw(self, record, plots: bool) -> None:
        """Draw the arm at `record` (None: nothing new) and, if `plots`, the plots of the samples."""
        session = self.session
        with session.lock:
            if self.sim is None or self.sim.scene is not session.scene:
                return  # the scene changed meanwhile
            if record is not None:
                self._samples.append((record.t, [pick(record) for _, _, pick in self._series]))
            with session.owner.atomic():
                if record is not None:
                    session.mechanism_view.update(record.q)
                self._status_text(record)
                if plots:
                    self._plot()
        self.frames += 1
        if record is not None:
            self._warn(record)

    def _plot(self) -> None:
        """Send the last PLOT_SECONDS of samples (one per drawn frame) to the plots."""
        self._last_plot = time.perf_counter()
        samples = list(self._samples)
        if samples:
            t_end = samples[-1][0]
            samples = [s for s in samples if s[0] >= t_end - PLOT_SECONDS]
            samples = samples[::max(1, len(samples) // PLOT_POINTS)]
        for i, (plot, (_, names, _)) in enumerate(zip(self.plots, self._series)):
            if not samples:
                plot.data = tuple(np.zeros(1) for _ in range(len(names) + 1))
                continue
            t = np.array([s[0] for s in samples], dtype=float)
            values = np.array([s[1][i] for s in samples], dtype=float).reshape(len(samples), len(names))
            values = np.where(np.isfinite(values), values, 0.0)
            plot.data = (t, *values.T)
        self.plot_updates += 1

    def _status_text(self, record) -> None:
        if record is None:
            self.status.content = '<p class="hv-note">t = 0.000 s. Press Play to run the hybrid controller.</p>'
            return
        warning = ""
        if record.warnings:
            warning = "".join(f'<p class="hv-badge bad">⚠ {html.escape(w)}</p>' for w in record.warnings)
        state = "running" if self.playing else "paused"
        self.status.content = (f'<p class="hv-note" data-sim-t="{record.t:.4f}">t = {record.t:.3f} s, {state}, '
                               f'mode {html.escape(self.sim.mode)}</p>{warning}')

    def _warn(self, record) -> None:
        """Notify once per kind of trouble (contact lost, torque limit) until the next Reset."""
        for kind, happened, text in (("contact", not record.in_contact, "Contact lost"),
                                     ("torque", record.torque_saturated, "Torque limit hit")):
            if happened and kind not in self._warned:
                self._warned.add(kind)
                detail = next((w for w in record.warnings if kind in w), text)
                self.session.notify(text, f"t = {record.t:.3f} s: {detail}")
