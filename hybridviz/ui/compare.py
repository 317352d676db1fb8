"""The four controllers side by side in a tab, and the process that runs the lesson's long computations.

One button runs ``west_asada``, ``p_ap``, ``selection`` and ``no_force`` on the tab's task
(:func:`hybridviz.sim.compare.compare`) in :class:`LessonJobs`' process, off the server's GIL and at a
lower priority; the panel shows a progress bar, then one summary row per mode with its sentence, one
plot per quantity overlaying the four traces, and replays the four arms as ghosts in their colours.
"""

from __future__ import annotations

import html
import logging
import multiprocessing
import pickle
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from hybridviz import snapshot
from hybridviz.errors import HybridvizError
from hybridviz.sim import compare as core
from hybridviz.ui import drawing
from hybridviz.ui.panels import set_gui_prop
from hybridviz.ui.workers import one_per_server

MODE_COLORS = {"west_asada": (30, 90, 220), "p_ap": (240, 130, 0), "selection": (0, 150, 70),
               "no_force": (142, 68, 173)}
MODE_LABELS = {"west_asada": "West & Asada (F_p, F_f)", "p_ap": "P_ap alone (11)",
               "selection": "Raibert & Craig selection", "no_force": "no force loop"}
MAX_WAITING = 12  # jobs waiting for the job process, server-wide; more are refused with a sentence
CACHE_SIZE = 16  # comparisons remembered (a class pressing the button on one task runs it once)
REPLAY_HZ = 30.0
_LOG = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------------
# The job process


@dataclass
class Job:
    """One request to the job process: a comparison or a feasibility map of one tab."""

    owner: int  # id() of the panel that asked
    kind: str  # "compare" | "map"
    payload: tuple
    on_progress: object  # f(fraction, payload), on the reader thread
    on_done: object  # f(result or None, error message or ""), on the reader thread
    id: int = 0
    cancelled: bool = field(default=False)


class LessonJobs:
    """One spawned process (``sim.compare.serve_jobs``) that runs the lesson's comparisons and maps one
    at a time, with a bounded line of jobs waiting (MAX_WAITING, server-wide).

    A tab has at most one job of each kind: a new one replaces its waiting one and cancels its running
    one. Cancelling a running job tells the process, which stops at its next check (a chunk of
    simulation steps, a map sample). A process that dies fails its running job with a sentence and is
    started again for the next. Callbacks run on the reader thread: they must not block.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._waiting: deque[Job] = deque()
        self._running: Job | None = None
        self._next_id = 1
        self._conn = None
        self._process = None

    def submit(self, job: Job) -> Job:
        """Queue `job` (replacing the owner's job of the same kind); HybridvizError when the line is full."""
        with self._lock:
            self._cancel_locked(job.owner, job.kind)
            if len(self._waiting) >= MAX_WAITING:
                raise HybridvizError(f"the server is busy with {len(self._waiting)} lesson computations for the "
                                     "class; try again in a minute")
            job.id, self._next_id = self._next_id, self._next_id + 1
            self._waiting.append(job)
            self._dispatch_locked()
        return job

    def cancel(self, owner: int, kind: str | None = None) -> None:
        """Cancel the owner's jobs (of `kind`, or all): a waiting one is dropped, a running one told."""
        with self._lock:
            for k in (kind,) if kind else ("compare", "map"):
                self._cancel_locked(owner, k)

    def waiting(self) -> int:
        with self._lock:
            return len(self._waiting) + (self._running is not None)

    def _cancel_locked(self, owner: int, kind: str) -> None:
        for job in [j for j in self._waiting if j.owner == owner and j.kind == kind]:
            self._waiting.remove(job)
            job.cancelled = True
        running = self._running
        if running is not None and running.owner == owner and running.kind == kind and not running.cancelled:
            running.cancelled = True
            try:
                self._conn.send(("cancel", running.id))
            except (OSError, ValueError, AttributeError):
                pass

    def _dispatch_locked(self) -> None:
        if self._running is not None or not self._waiting:
            return
        if self._process is None or not self._process.is_alive():
            self._start_locked()
        job = self._waiting.popleft()
        self._running = job
        try:
            self._conn.send((job.kind, job.id, *job.payload))
        except (OSError, ValueError) as exc:
            self._running = None
            threading.Thread(target=job.on_done, args=(None, f"the computation could not start ({exc})"),
                             daemon=True).start()

    def _start_locked(self) -> None:
        context = multiprocessing.get_context("spawn")
        parent, child = context.Pipe()
        process = context.Process(target=core.serve_jobs, args=(child,), name="hybridviz-lesson", daemon=True)
        process.start()
        child.close()
        self._conn, self._process = parent, process
        threading.Thread(target=self._read, args=(parent,), name="hybridviz-lesson-reader", daemon=True).start()

    def _read(self, conn) -> None:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                break
            kind, job_id = message[0], message[1]
            with self._lock:
                job = self._running if self._running is not None and self._running.id == job_id else None
                if job is not None and kind in ("done", "error"):
                    self._running = None
                    self._dispatch_locked()
            if job is None or job.cancelled:
                continue
            try:
                if kind == "progress":
                    job.on_progress(message[2], message[3])
                elif kind == "done":
                    job.on_done(message[2], "")
                else:
                    job.on_done(None, message[2])
            except Exception:  # noqa: BLE001 - one tab's drawing must not stop every tab's jobs
                _LOG.exception("a lesson job's callback failed")
        with self._lock:  # the process died: its job fails, the next ones get a new process
            job, self._running = self._running, None
            if conn is self._conn:
                self._process = None
            self._dispatch_locked()
        if job is not None and not job.cancelled:
            job.on_done(None, "the computation's process stopped; press the button again")


lesson_jobs = one_per_server(LessonJobs)
"""The server's job process for comparisons and feasibility maps (started on first use)."""


_CACHE: OrderedDict = OrderedDict()  # pickle of (scene, settings, duration) -> Comparison
_CACHE_LOCK = threading.Lock()


def _cache_key(scene, settings, duration) -> bytes:
    return pickle.dumps((scene, settings.essential_position, settings.essential_force, duration))


# --------------------------------------------------------------------------------------------------
# The panel


class ComparePanel:
    """The folder "Four controllers" of one tab: the button, progress, summary table, plots, ghosts."""

    def __init__(self, session, order: float = 11.5):
        self.session = session
        self.gui = session.gui
        self._lock = threading.Lock()  # guards the result and the replay
        self.comparison: core.Comparison | None = None
        self.result_key = None  # (scene id, settings) the result is of
        self.recorded: dict | None = None  # an imported snapshot's comparison (figures, no traces)
        self.ghosts: dict[str, drawing.GhostArm] = {}  # built at the first replay of a scene's views
        self._ghost_mechanism = None  # the mechanism whose views hold the ghosts
        self.plots: list = []
        self._replay_id = 0
        self.closed = False
        gui = self.gui
        self.folder = gui.add_folder("Four controllers side by side", order=order, expand_by_default=False)
        with self.folder:
            gui.add_html('<p class="hv-note">One task, four controllers: the paper\'s filters, P_ap alone, a '
                         'selection matrix and no force loop, simulated together on the same task.</p>')
            self.button = gui.add_button("Run the four controllers", hint="simulate the task in every mode (in "
                                         "the background; about a second of CPU per simulated second per mode)")
            self.button.on_click(lambda _e: self.session._guarded(self.start))
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.status = gui.add_html('<p class="hv-note" data-compare-status>Not run yet.</p>')
            self.table = gui.add_html("")
            self.replay_button = gui.add_button("Replay the four arms", disabled=True,
                                                hint="the four runs' arms as ghosts, in their colours, together")
            self.replay_button.on_click(lambda _e: self.session._guarded(self.replay))

    # ------------------------------------------------------------------------------- lifecycle
    def rebuild(self, session) -> None:
        """The scene changed (its views were rebuilt): forget the result, build the mode ghosts."""
        lesson_jobs().cancel(id(self), "compare")
        with self._lock:
            self._replay_id += 1
            self.comparison, self.result_key, self.recorded = None, None, None
        if self._ghost_mechanism is session.mechanism:  # the views were kept (a Reset): hide the ghosts
            for ghost in self.ghosts.values():
                ghost.update(None)
        else:  # the views were built again: the old ghosts went with them
            self.ghosts, self._ghost_mechanism = {}, None
        self._set_plots(None)
        self.progress.visible = False
        self.replay_button.disabled = True
        self.button.disabled = False
        set_gui_prop(self.table, "content", "")
        self._status("Not run yet.")

    def close(self) -> None:
        self.closed = True
        with self._lock:
            self._replay_id += 1
        lesson_jobs().cancel(id(self))

    # -------------------------------------------------------------------------------- running
    def start(self) -> None:
        """Run the four controllers on the tab's task with its essential variables (in the background)."""
        session = self.session
        scene, settings = session.scene, session.settings
        duration = scene.task.duration + scene.task.settle
        key = _cache_key(scene, settings, duration)
        with _CACHE_LOCK:
            cached = _CACHE.get(key)
            if cached is not None:
                _CACHE.move_to_end(key)
        if cached is not None:
            self._show(cached, (scene.id, settings))
            return
        job = Job(id(self), "compare", (scene, settings, duration), self._on_progress,
                  lambda result, error: self._on_done(result, error, key, (scene.id, settings)))
        lesson_jobs().submit(job)
        self.button.disabled = True
        self.progress.value = 0.0
        self.progress.visible = True
        self._status(f"Running the four controllers for {duration:g} s of simulated time each ...")

    def _on_progress(self, fraction: float, mode: str) -> None:
        if not self.closed:
            self.progress.value = float(np.clip(100.0 * fraction, 0.0, 100.0))

    def _on_done(self, result, error: str, key: bytes, result_key) -> None:
        if self.closed:
            return
        self.progress.visible = False
        self.button.disabled = False
        if result is None:
            self._status(f"Not run: {error}")
            return
        with _CACHE_LOCK:
            _CACHE[key] = result
            while len(_CACHE) > CACHE_SIZE:
                _CACHE.popitem(last=False)
        if self.session.scene.id != result.scene_id:  # the scene changed meanwhile (rebuild cancels)
            return
        self._show(result, result_key)

    def _show(self, result: core.Comparison, result_key) -> None:
        with self._lock:
            self.comparison, self.result_key = result, result_key
        set_gui_prop(self.table, "content", summary_html(result))
        self._set_plots(result)
        ran = [r for r in result.runs if r.ran]
        self.replay_button.disabled = not ran
        self._status(f"Done: {len(ran)} of {len(result.runs)} modes ran for {result.duration:g} s each. Press "
                     "Replay to see the four arms together.")
        if ran:
            self.replay()

    def show_recorded(self, recorded: dict) -> None:
        """Show an imported snapshot's comparison (validated by the snapshot reader): its rows and
        sentences; its traces were not recorded, so there are no plots or ghosts until it is run again."""
        with self._lock:
            self.recorded = recorded
        set_gui_prop(self.table, "content", recorded_html(recorded))
        self._status(f"From the snapshot: the four controllers run for {recorded['duration']:g} s each. Press the "
                     "button to run them again and see their traces and arms.")

    def snapshot_field(self) -> dict | None:
        """The snapshot's record of the last comparison of this scene (or the imported one), or None."""
        with self._lock:
            c, recorded = self.comparison, self.recorded
        if c is None:
            return recorded
        return snapshot.comparison_dict(c.scene_id, c.duration,
                                        [(r.mode, r.ran, r.summary, r.sentence) for r in c.runs])

    # -------------------------------------------------------------------------------- drawing
    def _status(self, text: str) -> None:
        set_gui_prop(self.status, "content", f'<p class="hv-note" data-compare-status>{html.escape(text)}</p>')

    def _set_plots(self, result: core.Comparison | None) -> None:
        for plot in self.plots:
            plot.remove()
        self.plots = []
        if result is None:
            return
        ran = [r for r in result.runs if r.ran]
        if not ran:
            return
        t = ran[0].trace.t
        series_x = {"label": "t [s]"}
        with self.folder:
            error = tuple(1000.0 * r.trace.essential_error_norm for r in ran)
            force = tuple(_force_norm(r.trace) for r in ran)
            target = _force_norm(ran[0].trace, target=True)
            for title, ys, extra in (("Essential error |E_p^T (x_d - x)| [mm, mrad]", error, ()),
                                     ("Essential contact force |E_f^T f| [N, N m]", force, (target,))):
                series = [series_x] + [{"label": r.mode, "stroke": _hex(MODE_COLORS[r.mode]), "width": 2}
                                       for r in ran]
                if extra:
                    series.append({"label": "target", "stroke": "#777777", "dash": [6, 4], "width": 1})
                self.plots.append(self.gui.add_uplot(
                    data=(t, *ys, *extra), series=tuple(series), title=title, aspect=1.6,
                    scales={"x": {"time": False}}))

    def replay(self) -> None:
        """Replay the runs' arms together as ghosts (in real time, in a thread; a new replay or a scene
        change stops the old one)."""
        with self._lock:
            result = self.comparison
            self._replay_id += 1
            replay_id = self._replay_id
        if result is None:
            raise HybridvizError("run the four controllers first")
        runs = [r for r in result.runs if r.ran]
        threading.Thread(target=self._replay, args=(replay_id, runs), name="hybridviz-replay", daemon=True).start()

    def _replay(self, replay_id: int, runs) -> None:
        t = runs[0].trace.t
        start = time.perf_counter()
        index = -1
        while not self.closed:
            with self._lock:
                if replay_id != self._replay_id:
                    return
            now = t[0] + (time.perf_counter() - start)
            new = min(int(np.searchsorted(t, now, side="right")) - 1, len(t) - 1)
            if new != index:
                if self.session.lock.acquire(timeout=0.1):
                    try:
                        with self._lock:
                            if replay_id != self._replay_id:
                                return
                        self._ensure_ghosts()
                        with self.session.owner.atomic():
                            for r in runs:
                                self.ghosts[r.mode].update(r.trace.q[max(new, 0)])
                        self.session.owner.flush()
                        index = new
                    finally:
                        self.session.lock.release()
            if index >= len(t) - 1:
                return
            time.sleep(1.0 / REPLAY_HZ)


    def _ensure_ghosts(self) -> None:
        """Build the four modes' ghost arms in the tab's views (under the session lock), once per views."""
        session = self.session
        if self._ghost_mechanism is not session.mechanism:
            self.ghosts = {mode: drawing.GhostArm(session.scene_api, session.mechanism, f"compare_{mode}", color)
                           for mode, color in MODE_COLORS.items()}
            self._ghost_mechanism = session.mechanism


def _force_norm(trace: core.Trace, target: bool = False) -> np.ndarray:
    """|E_f^T f| per point (|f| where no force is essential)."""
    values = trace.essential_force_target if target else trace.essential_force
    if values.shape[1] == 0:
        values = np.zeros_like(trace.contact_force) if target else trace.contact_force
    return np.linalg.norm(values, axis=1)


def _hex(color) -> str:
    return "#%02x%02x%02x" % tuple(color)


def recorded_html(recorded: dict) -> str:
    """The summary table of a snapshot's comparison record (the same columns as :func:`summary_html`)."""
    rows = []
    for r in recorded["rows"]:
        label = (f'<span class="hv-swatch" style="background:{_hex(MODE_COLORS[r["mode"]])}"></span>'
                 f'{html.escape(MODE_LABELS[r["mode"]])}')
        if not r["ran"]:
            rows.append(f'<tr data-mode="{r["mode"]}" data-ran="false"><th>{label}</th><td colspan="3">—</td>'
                        f'<td class="hv-why">{html.escape(r["sentence"])}</td></tr>')
            continue
        total = r["time_in_contact"] + r["time_without_contact"]
        rows.append(
            f'<tr data-mode="{r["mode"]}" data-ran="true" data-essential-error-rms="{r["essential_error_rms"]!r}" '
            f'data-force-error-rms="{r["force_error_rms"]!r}" data-time-in-contact="{r["time_in_contact"]!r}">'
            f'<th>{label}</th><td>{r["essential_error_rms"] * 1000:.3g}</td><td>{r["force_error_rms"]:.3g}</td>'
            f'<td>{r["time_in_contact"]:.3g} / {total:.3g}</td>'
            f'<td class="hv-why">{html.escape(r["sentence"])}</td></tr>')
    return _table(rows)


def _table(rows) -> str:
    return ('<div class="hv-scroll"><table class="hv-matrix hv-compare" data-compare>'
            '<tr><th>mode</th><th>RMS essential error [mm, mrad]</th><th>RMS force error [N, N m]</th>'
            '<th>in contact [s]</th><th>why</th></tr>' + "".join(rows) + "</table></div>")


def summary_html(result: core.Comparison) -> str:
    """One row per mode: its RMS essential error, force error, time in contact and sentence."""
    rows = []
    for r in result.runs:
        swatch = f'<span class="hv-swatch" style="background:{_hex(MODE_COLORS[r.mode])}"></span>'
        label = f"{swatch}{html.escape(MODE_LABELS[r.mode])}"
        if not r.ran:
            rows.append(f'<tr data-mode="{r.mode}" data-ran="false"><th>{label}</th><td colspan="3">—</td>'
                        f'<td class="hv-why">{html.escape(r.sentence)}</td></tr>')
            continue
        s = r.summary
        contact = s["t"] - s["time_without_contact"]
        rows.append(
            f'<tr data-mode="{r.mode}" data-ran="true" data-essential-error-rms="{s["essential_error_rms"]!r}" '
            f'data-force-error-rms="{s["force_error_rms"]!r}" data-time-in-contact="{contact!r}">'
            f'<th>{label}</th><td>{s["essential_error_rms"] * 1000:.3g}</td><td>{s["force_error_rms"]:.3g}</td>'
            f'<td>{contact:.3g} / {s["t"]:.3g}</td><td class="hv-why">{html.escape(r.sentence)}</td></tr>')
    return _table(rows)
