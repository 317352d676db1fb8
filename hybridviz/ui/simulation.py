"""The Simulation folder of one session: Play, Pause, Step, Reset, speed, mode, live plots, warnings.

The tab's simulation follows its essential variables and refuses, saying why, an impossible task;
with the worker pool, one drawing thread for all tabs draws each tab's latest frame
(docs/design.md, "A simulation frame, from tab to page").
"""

from __future__ import annotations

import html
import threading
import time
from collections import deque

import numpy as np

from hybridviz.analysis import column_names
from hybridviz.errors import HybridvizError
from hybridviz.ui.panels import set_gui_prop
from hybridviz.ui.workers import drag_queue, one_per_server

MODES = ("west_asada", "p_ap", "selection", "no_force")
FRAME_HZ = 30.0  # arm redraws per second while playing
LOADED_FRAME_HZ = 15.0  # ... while the server is loaded (see ServerLoad)
LOADED_WAIT = 0.010  # [s] the server is loaded while drags wait longer than this for the drag thread
UNLOADED_WAIT = 0.004  # [s] ... and no longer loaded once they wait less than this (on average)
PLOT_HZ = 5.0  # plot redraws per second (the arm is drawn at FRAME_HZ)
LOADED_PLOT_HZ = 2.0  # ... while the server is loaded (each redraw sends every plot's last seconds)
STATUS_HZ = 5.0  # status-line clock refreshes per second while playing (changes of state at once)
PLOT_SECONDS = 6.0  # the plots show the last this many simulated seconds
PLOT_POINTS = 300  # at most this many points per series
STEP_SECONDS = 0.01  # simulated time per press of Step
COLORS = ("#1e5adc", "#f08200", "#009646", "#8e44ad", "#c82828", "#555555")
PREVIOUS_ALPHA = "55"  # the previous run's lines: the same colours, faint (hex alpha)
# Per plot (by title): the y-axis title and the smallest y-span drawn, so that rounding noise on a
# well-tracked value (0.004 N on 20 N) is not stretched to the plot's full height.
PLOT_AXES = {"Contact force vs target": ("force [N, N m]", 2.0),
             "Essential tracking error": ("error [mm, mrad]", 2.0),
             "Joint torques [N m]": ("torque [N m]", 2.0)}
Y_GUTTER = 64  # [px] room for tick labels such as -19.998 and the axis title


class SimulationPanel:
    """The per-session simulation: GUI, background thread, drawing of the arm and the plots."""

    def __init__(self, session):
        self.session = session
        self.gui = session.gui
        # Guards self.sim; taken after the session's lock, never held across a wait for the worker:
        # its requests are sent and their replies carried out later (_send), so no drag waits on them.
        self.lock = threading.RLock()
        self.sim = None
        self._epoch = 0  # simulations made (rebuilds): replies for an earlier one change nothing
        self._resets = 0  # Resets pressed: replies sent before one change nothing (unless kept)
        self._starting = None  # the Play or Step waiting for the worker to take the tab's settings
        self.playing = False
        self.active = False  # the arm shows the simulation (from the first step until Reset)
        self._closed = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._warned: set[str] = set()
        self._wanted = None  # the tab's settings, pushed by the session
        self._refused: str | None = None  # why the tab's settings are not the simulation's, if they are not
        self._essential_cache = (None, "")
        self._last_plot = 0.0
        self._last_status = 0.0  # when the status line's clock was last sent
        self._status_key = None  # the status line's content but the clock, as last sent
        self._mail: list = []  # (kind, value) from the worker, for the thread to draw (remote runs)
        self._mail_lock = threading.Lock()
        self._pace = None  # the pacing of the remote run, from its last frame
        self._pending_offset = None  # the latest drag's target offset, for a simulation stepped here
        self._last_frame = 0.0  # when the drawing thread last drew this tab's mail
        self._behind_said = False
        self.frames = 0  # arm redraws since start (for tests and the frame rate)
        self.plot_updates = 0
        gui = self.gui
        self.folder = gui.add_folder("Simulation", order=11)
        with self.folder:
            self.status = gui.add_html("", order=0)
            row = gui.add_button_group("Run", ("Play", "Pause", "Step", "Reset"), order=1)
            row.on_click(lambda event: self._button(event.target.value))
            self.speed = gui.add_slider("Speed (× real time)", min=0.1, max=4.0, step=0.1, initial_value=1.0, order=2)
            self.speed.on_update(lambda _e: self._speed_changed())
            self.mode = gui.add_dropdown("Mode", MODES, initial_value="west_asada", order=3)
            self.mode.on_update(lambda _e: self._set_mode())
        self.plots: list = []
        self._samples: deque = deque(maxlen=int(PLOT_SECONDS * FRAME_HZ * 2))  # [t, values of every plot]
        self._previous: np.ndarray | None = None  # the last run's rows, for the faint comparison lines
        self._y_ranges: list = []  # per plot, the y range on the page
        self._quiet = False

    # --------------------------------------------------------------------------------- building
    def rebuild(self, session) -> None:
        """Make a fresh simulation of the session's scene and plots with its series."""
        from hybridviz.sim.plant import Simulation

        with session.lock, self.lock:
            self.playing = False
            self.active = False
            self._epoch += 1
            self._starting = None
            self._wanted, self._refused = session.settings, None
            self._close_sim()
            self.sim = None
            self._clear_mail()
            try:
                if getattr(session, "sim_pool", None) is not None:  # stepped in a worker process
                    self.sim = session.sim_pool.create(session.scene, mode="west_asada", on_event=self._on_event,
                                                       on_created=self._on_reply(self._created))
                    self.sim.on_wait = self._waited
                else:  # no pool: stepped by this panel's thread in the server process
                    self.sim = Simulation(session.scene, mode="west_asada")
            except HybridvizError as exc:
                self.sim = None
                session.notify("No simulation for this scene", str(exc))
            else:
                self._adopt_wanted()  # an impossible choice is refused (and said) at Play
            self._warned.clear()
            self._samples.clear()
            self._pending_offset = None
            self._quiet = True
            try:
                self.mode.value = "west_asada"
            finally:
                self._quiet = False
            self._rebuild_plots()
            self._status_text(None)

    def _created(self, error) -> None:
        """The worker made the simulation, or says why it cannot (then the tab has none)."""
        if error is None:
            return
        self.sim = None
        self.session.notify("No simulation for this scene", str(error))
        self._rebuild_plots()
        self._status_text(None)

    def _waited(self, op: str, seconds: float) -> None:
        """A round trip to the worker waited `seconds`: counted when the tab's lock was held (the
        drag path's; never, by design: the load report and the tests check it)."""
        if self.session.lock._is_owned():  # noqa: SLF001 - RLock's own "held by this thread"
            waits = self.session.worker_waits_locked
            waits.append((op, seconds))
            del waits[:-1000]

    def _rebuild_plots(self) -> None:
        """Replace the plots by ones with the series of the simulation's essential variables."""
        session = self.session
        with session.lock:  # the thread draws the plots under it
            self._replace_plots(session)

    def _replace_plots(self, session) -> None:
        for plot in self.plots:
            plot.remove()
        self.plots = []
        self._samples.clear()
        if self.sim is None:
            self._series = []
            return
        series_before = [names for _, names, _ in getattr(self, "_series", [])]
        self._series = self._series_of(session, self.sim.settings)
        if [names for _, names, _ in self._series] != series_before:
            self._previous = None  # other columns: the last run cannot be compared
        self._y_ranges = [None] * len(self._series)
        with self.folder:
            for i, (title, names, _) in enumerate(self._series):
                empty = tuple(np.zeros(1) for _ in range(2 * len(names) + 1))
                series = ({"label": "t [s]"},) + tuple(
                    {"label": name, "stroke": COLORS[j % len(COLORS)], "width": 1.5,
                     **({"dash": [6, 4]} if "target" in name else {})} for j, name in enumerate(names)) + tuple(
                    {"label": f"{name}, previous run", "stroke": COLORS[j % len(COLORS)] + PREVIOUS_ALPHA,
                     "width": 1.0, **({"dash": [6, 4]} if "target" in name else {})}
                    for j, name in enumerate(names))
                y_title = PLOT_AXES.get(title, ("", 0.0))[0]
                axes = ({"label": "t [s]"}, {"label": y_title, "size": Y_GUTTER})
                self.plots.append(self.gui.add_uplot(
                    empty, series, title=title, scales={"x": {"time": False}}, axes=axes,
                    legend={"show": False}, aspect=2.0, order=4 + i))

    @staticmethod
    def _series_of(session, settings) -> list:
        """Return (title, series names, pick(record) -> list of values) for the three plots.

        The force plot shows the essential force components E_f^T f (fx and fy when there are none),
        the error plot the record's essential error, both for the essential variables of `settings`.
        """
        axes = session.scene.force_axis_names()
        E_f = np.array(settings.essential_force, dtype=float).reshape(-1, len(axes))
        if not len(E_f):
            E_f = np.eye(len(axes))[:2]
        names = column_names(E_f, session.scene.force_directions())  # task-frame columns by name
        unit = lambda a: "N m" if a.split(".")[-1] == "mz" else "N"  # noqa: E731 - a moment is in N m
        force_names = [f"{a} [{unit(a)}]" for a in names] + [f"{a} target [{unit(a)}]" for a in names]
        error_names = [f"{a} error [{'mrad' if a == 'phi' else 'mm'}]"
                       for a in column_names(settings.essential_position, session.scene.position_directions())]
        error_names += ["target 0"] if error_names else []  # the error's target, drawn
        active = [i for i, j in enumerate(session.mechanism.joints) if j.active]
        torque_names = [f"τ {session.mechanism.joints[i].name}" for i in active]
        series = [
            ("Contact force vs target", force_names,
             lambda r: (E_f @ r.contact_force).tolist() + (E_f @ r.force_target).tolist()),
            ("Essential tracking error", error_names, lambda r: [1e3 * e for e in r.essential_error] + [0.0]),
            ("Joint torques [N m]", torque_names, lambda r: [r.tau[i] for i in active]),
        ]
        return [plot for plot in series if plot[1]]  # nothing essential: no plot (uPlot needs a series)

    # ----------------------------------------------------------------------------------- settings
    def _adopt_wanted(self) -> None:
        """Give the simulation the tab's settings if they differ, quietly (a refusal is kept in
        ``_refused`` and said at Play). Holds the session and panel locks (the caller's)."""
        if self.sim is None or self._wanted is None or self._wanted == self.sim.settings:
            self._refused = None
            return
        wanted, before = self._wanted, _essential(self.sim.settings)

        def adopted(error) -> None:
            if wanted != self._wanted:
                return  # a later choice is on its way
            self._refused = None if error is None else str(error)
            if _essential(self.sim.settings) != before:
                self._rebuild_plots()
            self._status_text(None if not self.active else self._last_record())

        self._send("set_settings", (wanted,), adopted)

    def set_settings(self, settings) -> None:
        """Follow the tab's new settings (the session calls this after a checkbox or Inverse change).

        Before a run they are taken now, or refused at Play. During a run (playing or paused) the
        filters are rebuilt on the fly from the next step; an impossible task pauses the run instead.
        Both are said in a notification and on the status line once the worker has answered; the
        request is sent without waiting for it.
        """
        with self.session.lock, self.lock:
            if self.sim is None:
                return
            self._wanted = settings
            if settings == self.sim.settings:
                self._refused = None
                self._status_text(self._last_record() if self.active else None)
                return
            before = _essential(self.sim.settings)
            self._send("set_settings", (settings,), lambda error: self._settings_answered(settings, before, error))

    def _settings_answered(self, settings, before: tuple, error) -> None:
        """The worker took (error None) or refused the tab's `settings` (under both locks)."""
        if settings != self._wanted:
            return  # a later choice is on its way: its answer says what the run uses
        running, t, was_playing = self.active, self.sim.t, self.playing
        self._refused = None if error is None else str(error)
        if error is not None and running and was_playing:  # an impossible task pauses the run
            self.playing = False
            self._starting = None
            self._send("pause", (), None)
        changed = _essential(self.sim.settings) != before
        if changed:
            self._rebuild_plots()
        if running and error is not None and _essential(settings) != before:
            self.session.notify("Simulation paused" if was_playing else "Simulation keeps its task",
                                f"t = {t:.3f} s: the new essential variables are not used. {error}")
        elif running and changed:
            self.session.notify("Simulation updated",
                                f"From t = {t:.3f} s the controller's filters use {self._essential_text()}.",
                                error=False)
        self._status_text(self._last_record() if running else None)

    # ------------------------------------------------------------------------- worker requests
    def _send(self, op: str, args, then, keep: bool = False) -> None:
        """Carry out `op` on the simulation without waiting for a worker: one stepped here at once,
        one in a worker by a request whose reply ``then(error)`` (error: None or what the worker
        raised) carries out later, on the drawing thread; `then` may be None. The caller holds the
        session and panel locks, and `then` runs holding them, unless the tab has moved on
        meanwhile (another simulation, a closed tab, or a Reset unless `keep`): then only the
        handle's state follows.
        """
        sim = self.sim
        if not self.remote:
            try:
                getattr(sim, op)(*args)
            except HybridvizError as exc:
                error = exc
            else:
                error = None
            if then is not None:
                then(error)
            return
        try:
            sim.ask(op, args, self._on_reply(then, keep) if then is not None else None)
        except HybridvizError as exc:  # the worker is gone
            if then is not None:
                then(exc)

    def answered(self) -> bool:
        """Whether every request to the worker has been answered and carried out (tests, tools)."""
        with self.session.lock, self._mail_lock:  # the drawing thread carries replies out under it
            if any(kind == "reply" for kind, _ in self._mail):
                return False
            return not self.remote or self.sim.unanswered == 0

    def _on_reply(self, then, keep: bool = False):
        """The reader-thread callback that hands a reply to the drawing thread, for `then` to run
        under the session's lock if the tab is still on this simulation (and, unless `keep`, no
        Reset came since)."""
        since = (self._epoch, None if keep else self._resets)

        def answered(error) -> None:  # the pool's reader thread: never draw or lock here
            with self._mail_lock:
                self._mail.append(("reply", (since, then, error)))
            _drawer().wake(self, urgent=True)

        return answered

    def _last_record(self):
        return self.sim.last_record if self.sim is not None else None

    def _essential_text(self, sim=None) -> str:
        """Name the essential variables the controller uses (cached per settings)."""
        settings = (sim or self.sim).settings
        if self._essential_cache[0] is settings:
            return self._essential_cache[1]
        scene = self.session.scene  # a task-frame column by its name (hole.axis), not its numbers
        position = ", ".join(column_names(settings.essential_position, scene.position_directions())) or "none"
        force = ", ".join(column_names(settings.essential_force, scene.force_directions())) or "none"
        text = f"essential position {position}, essential force {force}"
        if settings.inverse != "moore_penrose":  # the controller's filters are Moore-Penrose's
            text += "; Moore-Penrose inverses (your Inverse choice applies to the analysis only)"
        if getattr(settings, "metric", "identity") != "identity":  # and its P_ap the identity metric's
            text += "; the identity metric (your Metric choice applies to the analysis only)"
        self._essential_cache = (settings, text)
        return text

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
        """The arm shows the simulation (ghost arms hidden; from the first step drawn) or the
        kinematic state again (Reset).

        The caller holds the session lock (and the panel lock, if any, after it): a scene
        rebuild (Reset, Apply, a new scene) replaces the ghost handles under the session lock, so
        only the current ones are touched, never those a rebuild has just removed.
        """
        self.active = active
        self.session.show_ghosts(not active)

    @property
    def remote(self) -> bool:
        """True when the simulation is stepped in a worker process (the app's pool)."""
        return self.sim is not None and hasattr(self.sim, "play")

    def play(self) -> None:
        """Run with the tab's current settings; refuse (and say why) when their task is impossible.

        With settings the simulation does not have yet, the run starts when the worker has taken
        them (a Pause or Reset meanwhile cancels it); nothing here waits for the worker.
        """
        self._start(self._play_now)

    def _play_now(self) -> None:
        """Run (the settings are the simulation's; under the session and panel locks)."""
        if self.remote:
            try:
                self.sim.play(float(self.speed.value))
            except HybridvizError as exc:
                self.playing = False
                self.session.notify("Simulation stopped", str(exc))
                return
            self.playing = True
            self._behind_said = False
            self._status_text(self._last_record() if self.active else None)  # the press is taken, at once
            _drawer().wake(self)
            return
        self.playing = True
        self._ensure_thread()
        self._wake.set()

    def _speed_changed(self) -> None:
        with self.lock:
            if self.remote and self.playing:
                try:
                    self.sim.set_speed(float(self.speed.value))
                except HybridvizError:
                    pass  # said by the lost-worker notification

    def _start(self, go) -> None:
        """Adopt the tab's settings, then ``go()`` under the session and panel locks: at once when
        the simulation has them, else when the worker has taken them. A refused task is said
        ("Simulation not started") and nothing runs; a Pause, a Reset or another start meanwhile
        cancels `go`."""
        with self.session.lock, self.lock:
            if self.sim is None:
                return
            self._wanted = self.session.settings  # the tab's choice now, its push landed or not
            lost = getattr(self.sim, "lost", None)
            if lost is not None:
                self.playing = False
                self.session.notify("Simulation stopped", lost)
                return
            token = self._starting = object()
            before = _essential(self.sim.settings)
            if self._wanted == self.sim.settings:
                self._started(token, before, go, None)
                return
            self._send("set_settings", (self._wanted,), lambda error: self._started(token, before, go, error))

    def _started(self, token, before: tuple, go, error) -> None:
        """The simulation has the tab's settings (error None) or refused them (under both locks)."""
        if self._starting is not token:
            return  # a Pause, a Reset or another start since
        self._starting = None
        self._refused = None if error is None or getattr(self.sim, "lost", None) is not None else str(error)
        if _essential(self.sim.settings) != before:
            self._rebuild_plots()
        if error is not None:
            self.playing = False
            self.session.notify("Simulation not started", str(error))
            self._status_text(self._last_record() if self.active else None)
            return
        go()  # the arm shows the run from its first step drawn (_draw)

    def pause(self) -> None:
        with self.session.lock, self.lock:
            self.playing = False
            self._starting = None
            if self.remote and self.sim.lost is None:  # the arm is drawn where the worker stopped it
                self._send("pause", (), lambda _error: self._paused())
            else:
                self._paused()

    def _paused(self) -> None:
        record = self._last_record() if self.active else None
        if record is not None:  # the status line's clock is throttled while playing: say where it stopped
            self._draw(record, plots=True)

    def step(self, n: int) -> None:
        self._start(lambda: self._step_now(n))

    def _step_now(self, n: int) -> None:
        self.playing = False
        self._take_offset()
        self._send("step", (n,), self._stepped)

    def _stepped(self, error) -> None:
        if error is not None:
            self.session.notify("Simulation stopped", str(error))
            return
        self._draw(self._last_record(), plots=True)

    def reset(self) -> None:
        """Back to t = 0 with the same settings; the arm shows the kinematic state again. The
        worker's reset is sent, not waited for: its frames from before are dropped."""
        session = self.session
        with session.lock:  # before the panel lock: _activate touches the session's ghosts
            if getattr(self.sim, "lost", None) is not None:  # its worker died: a new simulation
                self._activate(False)
                self.rebuild(session)
                session._draw(session.analysis, full=False)
                return
            with self.lock:
                if self.sim is None:
                    return
                self.playing = False
                self._starting = None
                self._resets += 1
                self._activate(False)
                self._warned.clear()
                self._keep_previous()
                self._samples.clear()
                self._clear_mail()
                self._pending_offset = None
                self._send("reset", (), self._reset_answered)
                session._draw(session.analysis, full=False)
                self._draw(None, plots=True)

    def _reset_answered(self, error) -> None:
        if error is not None:
            self.session.notify("Simulation stopped", str(error))
        self._status_text(None)

    def _set_mode(self) -> None:
        if self._quiet:
            return
        with self.session.lock, self.lock:
            if self.sim is None:
                return
            old = self.sim.mode
            self._send("set_mode", (self.mode.value,), lambda error: self._mode_answered(old, error), keep=True)

    def _mode_answered(self, old: str, error) -> None:
        if error is None:
            return
        self.session.notify("Mode not applied", str(error))
        self._quiet = True
        try:
            self.mode.value = old
        finally:
            self._quiet = False

    def set_target_offset(self, dr) -> None:
        """Let a drag move the simulated task's target while the simulation runs.

        Never waits (the server's one drag thread calls it for every tab): not even for this
        panel's lock, which the thread fallback holds while it steps. A worker's
        simulation takes the offset at once (its handle queues it without waiting); one stepped
        here (no workers) takes the latest at its next step.
        """
        sim = self.sim
        if sim is None or not self.active:
            return
        if not self.remote:
            self._pending_offset = np.array(dr, dtype=float)
            return
        try:
            sim.set_target_offset(np.asarray(dr, dtype=float))
        except HybridvizError:
            pass  # said by the lost-worker notification

    def _take_offset(self) -> None:
        """Give a simulation stepped here the latest drag's offset (the caller holds the lock)."""
        offset, self._pending_offset = self._pending_offset, None
        if offset is not None and self.sim is not None:
            self.sim.set_target_offset(offset)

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

    # --------------------------------------------------------------------------- remote frames
    def _on_event(self, kind: str, value) -> None:
        """From the pool's reader thread: keep it for this panel's thread (never draw here)."""
        with self._mail_lock:
            self._mail.append((kind, value))
            if len(self._mail) > 128:  # the page is far behind: keep the latest frames (and all else)
                self._mail = [m for m in self._mail[:-64] if m[0] != "frame"] + self._mail[-64:]
        if kind == "lost":
            self.playing = False
        _drawer().wake(self, urgent=kind != "frame")

    def _due(self, now: float, interval: float) -> float:
        """Seconds until this tab's mail should be drawn (<= 0: now); a stop or a lost worker is
        drawn at once, frames at most once per `interval` seconds."""
        with self._mail_lock:
            if any(kind != "frame" for kind, _ in self._mail):
                return 0.0
        return self._last_frame + interval - now

    def _clear_mail(self) -> None:
        with self._mail_lock:
            self._mail.clear()
        self._pace = None

    def _drain(self, plot_interval: float = 1.0 / PLOT_HZ) -> None:
        """Carry out the worker's replies (:meth:`_send`), in order, and draw the latest frame it
        streamed (older ones only add plot samples), and the plots if they were last drawn
        `plot_interval` seconds ago or more.

        Called by the drawing thread (:class:`_Drawer`) with the session's lock held.
        """
        if self._closed.is_set():
            return
        with self._mail_lock:
            mail, self._mail = self._mail, []
        if not mail:
            return
        self._last_frame = time.perf_counter()
        records = [v[0] for k, v in mail if k == "frame"]
        for kind, value in mail:
            if kind == "frame":
                self._pace = value[1]
            elif kind == "reply":
                (epoch, resets), then, error = value
                with self.lock:
                    if (epoch == self._epoch and resets in (None, self._resets) and self.sim is not None
                            and not self._closed.is_set()):
                        then(error)
            elif kind in ("stopped", "lost"):
                self.playing = False
                self.session.notify("Simulation stopped", str(value))
        if not records:
            if any(k in ("stopped", "lost") for k, _ in mail):
                self._draw(None, plots=False)
            return
        now = time.perf_counter()
        self._draw(records[-1], plots=now - self._last_plot >= plot_interval, earlier=records[:-1])
        pace = self._pace
        if pace is not None and pace.get("behind") and not self._behind_said and self.playing:
            self._behind_said = True
            self.session.notify("Simulation behind real time",
                                f"The server is busy: the simulation runs at {pace['real_time_fraction']:.2f}x "
                                f"real time ({pace['lag']:.2f} s behind the wall clock).")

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
                self._take_offset()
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
        """Stop the thread and free the worker's simulation (the tab closed)."""
        self.playing = False
        self._closed.set()
        self._wake.set()
        with self.lock:
            self._starting = None
            self._close_sim()
        self._clear_mail()

    def _close_sim(self) -> None:
        if self.sim is not None and hasattr(self.sim, "close"):
            self.sim.close()

    # ---------------------------------------------------------------------------------- drawing
    def _draw(self, record, plots: bool, earlier=()) -> None:
        """Draw the arm at `record` (None: nothing new) and, if `plots`, the plots of the samples
        (`earlier` records, streamed but not drawn, add their samples)."""
        session = self.session
        with session.lock:
            if self.sim is None or self.sim.scene is not session.scene:
                return  # the scene changed meanwhile
            if record is not None and not self.active:  # the run's first step: the arm shows it from now
                self._activate(True)  # (until then, with a worker far behind, drags move the kinematic arm)
            for r in (*earlier, *((record,) if record is not None else ())):
                row = [r.t]
                for _, names, pick in self._series:
                    values = pick(r)
                    if len(values) != len(names):
                        break  # a step from before a settings change
                    row += values
                else:
                    self._samples.append(row)  # t, then every plot's values in turn
            with session.owner.atomic():
                if record is not None:
                    session.mechanism_view.update(record.q)
                    session.follow_run(record)  # the gizmo at the simulated target
                self._status_text(record, throttle=record is not None and self.playing)
                if plots:
                    self._plot()
        self.frames += 1
        if record is not None:
            self._warn(record)

    def _plot(self) -> None:
        """Send the last PLOT_SECONDS of samples (one per drawn frame) to the plots."""
        self._last_plot = time.perf_counter()
        columns = 1 + sum(len(names) for _, names, _ in self._series)
        rows = np.array(self._samples, dtype=float).reshape(-1, columns) if self._samples else None
        if rows is not None:  # one array for all three plots: the last PLOT_SECONDS, at most PLOT_POINTS
            rows = rows[rows[:, 0] >= rows[-1, 0] - PLOT_SECONDS]
            rows = rows[::max(1, len(rows) // PLOT_POINTS)]
            rows[:, 1:] = np.where(np.isfinite(rows[:, 1:]), rows[:, 1:], 0.0)
        start = 1
        for i, (plot, (title, names, _)) in enumerate(zip(self.plots, self._series)):
            if rows is None:
                set_gui_prop(plot, "data", tuple(np.zeros(1) for _ in range(2 * len(names) + 1)))
                continue
            columns = [rows[:, start + j].copy() for j in range(len(names))]
            previous = self._previous_columns(rows[:, 0], start, columns)
            set_gui_prop(plot, "data", (rows[:, 0].copy(), *columns, *previous))
            self._set_y_range(i, plot, PLOT_AXES.get(title, ("", 0.0))[1], columns + previous)
            start += len(names)
        self.plot_updates += 1

    def _keep_previous(self) -> None:
        """Keep the run that ends (a Reset) for the faint comparison lines of the next one."""
        if self._samples:
            self._previous = np.array(self._samples, dtype=float).reshape(len(self._samples), -1)

    def _previous_columns(self, t: np.ndarray, start: int, current: list) -> list:
        """The previous run's values of one plot at the times `t` (its last value past its end), or
        the current values where there is no previous run (drawn under them, so invisible)."""
        rows = self._previous
        if rows is None or rows.shape[1] < start + len(current):
            return [c.copy() for c in current]
        values = np.where(np.isfinite(rows), rows, 0.0)
        return [np.interp(t, values[:, 0], values[:, start + j]) for j in range(len(current))]

    def _set_y_range(self, index: int, plot, min_span: float, columns: list) -> None:
        """Fix the plot's y range to its data with at least `min_span`, on round numbers; sent only
        when the data leaves the range on the page or fills less than a quarter of it."""
        values = np.concatenate(columns) if columns else np.zeros(1)
        lo, hi = float(values.min()), float(values.max())
        shown = self._y_ranges[index] if index < len(self._y_ranges) else None
        if shown is not None and shown[0] <= lo and hi <= shown[1] and (hi - lo) * 4 >= shown[1] - shown[0] - 1e-12:
            return
        if shown is not None and shown[0] <= lo and hi <= shown[1] and shown[1] - shown[0] <= min_span * 1.5:
            return  # already at the smallest span
        middle, half = (lo + hi) / 2.0, max(hi - lo, min_span) * 0.6
        step = 10.0 ** np.floor(np.log10(half / 2.0))
        y_range = (float(np.floor((middle - half) / step) * step), float(np.ceil((middle + half) / step) * step))
        if index < len(self._y_ranges):
            self._y_ranges[index] = y_range
        set_gui_prop(plot, "scales", {"x": {"time": False}, "y": {"auto": False, "range": list(y_range)}})

    def _status_text(self, record, throttle: bool = False) -> None:
        """Say the simulation's state; with `throttle` (a streamed frame), the clock alone is
        refreshed at most STATUS_HZ times a second, any other change at once. Under the session's
        lock (a rebuild replaces the simulation under it)."""
        sim = self.sim
        essential = ""
        if sim is not None:
            essential = (f'<p class="hv-note" data-sim-essential>Controller: '
                         f'{html.escape(self._essential_text(sim))}.</p>')
        if self._refused is not None:
            essential += (f'<p class="hv-badge bad" data-sim-refused>Your essential variables are not used: '
                          f'{html.escape(self._refused)}</p>')
        lost = getattr(sim, "lost", None)
        if record is None and lost is not None:
            essential += f'<p class="hv-badge bad" data-sim-lost>⚠ {html.escape(lost)}</p>'
        if record is None:
            t = sim.t if sim is not None else 0.0
            self._status_key = None
            prompt = ("Starting the run…" if self.playing and self.remote  # until the worker's first step
                      else "Press Play to run the hybrid controller.")
            self._set_status(f'<p class="hv-note">t = {t:.3f} s. {prompt}</p>{essential}')
            return
        warning = ""
        if record.warnings:
            warning = "".join(f'<p class="hv-badge bad">⚠ {html.escape(w)}</p>' for w in record.warnings)
        state = "running" if self.playing else "paused"
        pace = self._pace if self.playing and self.remote else None
        if pace is not None and pace.get("behind"):
            warning += (f'<p class="hv-badge bad" data-sim-behind>⚠ Behind real time: '
                        f'{pace["real_time_fraction"]:.2f}x (the server is busy)</p>')
        if lost is not None:
            warning += f'<p class="hv-badge bad" data-sim-lost>⚠ {html.escape(lost)}</p>'
            state = "stopped"
        key = (state, sim.mode, essential, warning)
        now = time.perf_counter()
        if throttle and key == self._status_key and now - self._last_status < 1.0 / STATUS_HZ:
            return
        self._status_key, self._last_status = key, now
        self._set_status(f'<p class="hv-note" data-sim-t="{record.t:.4f}">t = {record.t:.3f} s, {state}, '
                         f'mode {html.escape(sim.mode)}</p>{essential}{warning}')

    def _set_status(self, content: str) -> None:
        if content != self.status.content:  # as viser's setter, which set_gui_prop skips: changes only
            set_gui_prop(self.status, "content", content)

    def _warn(self, record) -> None:
        """Notify once per kind of trouble (contact lost, torque limit) until the next Reset."""
        for kind, happened, text in (("contact", not record.in_contact, "Contact lost"),
                                     ("torque", record.torque_saturated, "Torque limit hit")):
            if happened and kind not in self._warned:
                self._warned.add(kind)
                detail = next((w for w in record.warnings if kind in w), text)
                self.session.notify(text, f"t = {record.t:.3f} s: {detail}")


class ServerLoad:
    """Whether the server is loaded, judged by what a student feels: how long drag updates waited
    for the drag thread (from arrival to the start of their drawing), on average over the last
    `window` seconds, with hysteresis (loaded above LOADED_WAIT, no longer below UNLOADED_WAIT).

    `waits` returns the running totals (seconds waited, drags drawn), e.g. the drag queue's; `clock`
    is injectable for tests.
    """

    def __init__(self, waits, window: float = 1.0, clock=time.perf_counter):
        self.window, self._waits, self._clock = window, waits, clock
        self._since = (clock(), *waits())
        self.loaded = False

    def update(self) -> bool:
        """Re-measure once per window; return whether the server is loaded."""
        now = self._clock()
        if now - self._since[0] >= self.window:
            waited, drawn = self._waits()
            n = drawn - self._since[2]
            mean = (waited - self._since[1]) / n if n else 0.0
            self.loaded = mean > (UNLOADED_WAIT if self.loaded else LOADED_WAIT)
            self._since = (now, waited, drawn)
        return self.loaded

    def frame_interval(self) -> float:
        """Seconds between two arm redraws of one playing tab: 1/FRAME_HZ, or 1/LOADED_FRAME_HZ
        while the server is loaded (every streamed frame still adds its plot sample)."""
        return 1.0 / (LOADED_FRAME_HZ if self.update() else FRAME_HZ)

    def plot_interval(self) -> float:
        """Seconds between two plot redraws of one playing tab: 1/PLOT_HZ, or 1/LOADED_PLOT_HZ while
        the server is loaded (as judged by the last :meth:`frame_interval`)."""
        return 1.0 / (LOADED_PLOT_HZ if self.loaded else PLOT_HZ)


class _Drawer:
    """The one thread that draws every tab's streamed simulation frames, in turn.

    A panel with new mail (a frame, a stop) is marked dirty; the thread takes the dirty panels and
    draws each one's latest frame under its session's lock, at most once per frame interval
    (:class:`ServerLoad`: 30 Hz, 15 Hz while drags wait for the server; a stop at once). A session
    whose lock is taken (a drag being drawn) is left for the next turn rather than waited for, so
    one busy tab never holds up the others; its mail keeps, and only its latest frame is drawn.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._dirty: dict[int, SimulationPanel] = {}
        self.load = ServerLoad(drag_queue().waits)
        self._thread = threading.Thread(target=self._run, name="hybridviz-sim-drawer", daemon=True)
        self._thread.start()

    def wake(self, panel: SimulationPanel, urgent: bool = False) -> None:
        """Mark `panel` as having mail; a panel already marked waits for its turn (its frame is not
        due yet) unless the mail is `urgent` (a stop)."""
        with self._cond:
            if id(panel) in self._dirty and not urgent:
                return
            self._dirty[id(panel)] = panel
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._dirty:
                    self._cond.wait()
                batch = list(self._dirty.values())
                self._dirty.clear()
            interval, later, drawn = self.load.frame_interval(), [], 0
            plot_interval = self.load.plot_interval()
            for panel in batch:
                wait = panel._due(time.perf_counter(), interval)
                if wait > 0.0:
                    later.append(wait)
                    with self._cond:
                        self._dirty.setdefault(id(panel), panel)
                    continue
                lock = panel.session.lock
                if not lock.acquire(blocking=False):
                    later.append(0.003)  # its drag is being drawn: next turn
                    with self._cond:
                        self._dirty.setdefault(id(panel), panel)
                    continue
                error = None
                try:
                    panel._drain(plot_interval)
                except Exception as exc:  # noqa: BLE001 - reported to the student and on stderr
                    import traceback

                    traceback.print_exc()
                    panel.playing = False
                    error = f"{type(exc).__name__}: {exc}"
                finally:
                    lock.release()
                drawn += 1
                if error is not None:
                    panel.session.notify("Simulation stopped", error)
            if later and not drawn:  # nothing to draw yet: sleep until the first tab is due
                with self._cond:
                    self._cond.wait(min(later))


_drawer = one_per_server(_Drawer)


def _essential(settings) -> tuple:
    """The part of the settings the controller uses: the essential position and force columns."""
    return settings.essential_position, settings.essential_force
