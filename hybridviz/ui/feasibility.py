"""The Feasibility folder of one tab: the feasibility table and the feasibility map (the lesson's step 6).

The table lists every choice of essential axes with the core's verdict and reason
(:func:`hybridviz.feasibility.feasibility_table`); a click on a row ticks that choice. The map
(:func:`hybridviz.feasibility.feasibility_map`) is computed in the lesson's job process
(:class:`hybridviz.ui.compare.LessonJobs`), filled in with a progress bar, and drawn as an image in the
panel: a colour per end-effector cell, the current configuration marked, the last run's path on it.
It is an image in the panel, not in the 3D view, because the 3D view is already full where the map
lies (the arm, its ghosts, the arrows and the gizmo sit on the very positions the map colours) and a
drag redraws that view 20 times a second; beside the panel's other figures it keeps its colour bar and
axes in metres, and a drag never redraws it.
"""

from __future__ import annotations

import base64
import html
import struct
import threading
import time
import zlib

import numpy as np

from hybridviz import feasibility
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.ui.compare import MODE_COLORS, Job, lesson_jobs
from hybridviz.ui.panels import set_gui_prop
from hybridviz.ui.workers import one_per_server

TABLE_HEIGHT = 320  # [px] the table scrolls inside this height
MAP_WIDTH, MAP_HEIGHT = 380, 260  # [px] the map's largest drawing area
MAP_REDRAW = 0.3  # [s] between redraws of the map while it fills in
PATH_REDRAW = 1.0  # [s] between redraws of a run's path on the map
PATH_POINTS = 2000  # a run's path keeps at most this many points (every other dropped beyond)
VIRIDIS = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], float)
UNREACHABLE = (200, 40, 40)  # a cell where sigma_min is 0: the essential motions cannot all be made

_table_threads = one_per_server(lambda: _TableThread())


class _TableThread:
    """One server thread that computes the tabs' feasibility tables in turn (64 analyses, ~0.1 s each
    table, each tab with a Mechanism of its own: the analysis memo and Pinocchio's data are per mechanism)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._line: dict[int, object] = {}
        threading.Thread(target=self._run, name="hybridviz-feasibility", daemon=True).start()

    def put(self, panel) -> None:
        with self._cond:
            self._line[id(panel)] = panel
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._line:
                    self._cond.wait()
                key = next(iter(self._line))
                panel = self._line.pop(key)
            try:
                panel._compute_table()
            except Exception:  # noqa: BLE001 - one tab's table must not stop the others'
                import traceback
                traceback.print_exc()


class FeasibilityPanel:
    """The folder "Feasibility: table and map" of one tab."""

    def __init__(self, session, order: float = 11.2):
        self.session = session
        self.gui = session.gui
        self._lock = threading.Lock()
        self.shown = False  # the student asked for the table and the map (computing costs CPU)
        self.table: feasibility.FeasibilityTable | None = None
        self._table_key = None  # what the table was asked for: (scene id, q, inverse, metric, force)
        self._table_done = None  # ... and what it was computed for
        self._map_key = None
        self._mechanism: Mechanism | None = None
        self._mechanism_scene = None
        self._map = None  # dict: positions (m, 2), values (m,), current, complete, stopped, cell, key
        self._map_drawn = 0.0
        self._path: list[tuple[float, float]] = []
        self._path_t = -1.0
        self._path_drawn = 0.0
        self.closed = False
        self.computing = False  # a map job is waiting or running
        self.map_cell = feasibility.MAP_CELL  # [m] the map's grid
        self.map_samples = feasibility.MAP_MAX_SAMPLES  # the map's sample budget
        self.map_time_limit = feasibility.MAP_TIME_LIMIT  # [s] of the job process's wall time
        gui = self.gui
        self.folder = gui.add_folder("Feasibility: table and map", order=order, expand_by_default=False)
        with self.folder:
            self.show_button = gui.add_button("Show the table and the map", hint="every choice of essential "
                                              "variables with its verdict; how well the current one is "
                                              "conditioned wherever the arm can go (computed in the background)")
            self.show_button.on_click(lambda _e: self.session._guarded(self.show))
            self.row = gui.add_text("Row", initial_value="", hint="a row number of the table (a click on a row "
                                    "sets it): ticks that row's essential variables", visible=False)
            self.row.on_update(lambda _e: self._on_row())
            self.table_html = gui.add_html("")
            self.map_status = gui.add_html("")
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.map_html = gui.add_html("")
        self._quiet = False

    # ------------------------------------------------------------------------------- lifecycle
    def rebuild(self, session) -> None:
        """The scene changed: drop the old table and map (their jobs cancelled), compute again if shown."""
        lesson_jobs().cancel(id(self), "map")
        with self._lock:
            self.table, self._table_key, self._table_done, self._map_key, self._map = None, None, None, None, None
            self._path, self._path_t = [], -1.0
        set_gui_prop(self.table_html, "content", "")
        set_gui_prop(self.map_html, "content", "")
        set_gui_prop(self.map_status, "content", "")
        self.progress.visible = False
        if session.analysis is not None:
            self.on_analysis(session.analysis)

    def close(self) -> None:
        self.closed = True
        lesson_jobs().cancel(id(self))

    def show(self) -> None:
        """Compute and show the table and the map; from now on they follow the tab's state."""
        self.shown = True
        self.show_button.visible = False
        self.row.visible = True
        self.on_analysis(self.session.analysis, force=True)

    # ------------------------------------------------------------------------ following the tab
    def on_analysis(self, analysis, force: bool = False) -> None:
        """The tab drew `analysis` (under its lock, at every drag: returns at once unless q or the
        settings changed). Starts the table's and the map's computations when their inputs changed."""
        if not self.shown or analysis is None or self.closed:
            return
        s = analysis.settings
        q = analysis.q.tobytes()
        table_key = (analysis.scene_id, q, s.inverse, s.metric, s.contact_force)
        map_key = (analysis.scene_id, q, s.essential_position)
        with self._lock:
            table_changed = force or table_key != self._table_key
            map_changed = force or map_key != self._map_key
            self._table_key, self._map_key = table_key, map_key
            current = (s.essential_position, s.essential_force)
        if table_changed:
            _table_threads().put(self)
            self._status_table("Computing the table ...")
        elif self.table is not None and current != self._current_drawn:
            self._draw_table()
        if map_changed:
            self._start_map(analysis)

    def on_run_record(self, record) -> None:
        """A simulation step was drawn: extend the run's path on the map (redrawn at most every PATH_REDRAW)."""
        if not self.shown:
            return
        with self._lock:
            if record.t < self._path_t:  # a new run
                self._path = []
            self._path_t = float(record.t)
            self._path.append((float(record.ee_position[0]), float(record.ee_position[1])))
            if len(self._path) > PATH_POINTS:
                self._path = self._path[::2]
            due = time.monotonic() - self._path_drawn >= PATH_REDRAW
        if due:
            self._draw_map()

    # ------------------------------------------------------------------------------------ table
    _current_drawn = None

    def _compute_table(self) -> None:
        """On the table thread: the table for the tab's state as it is now (a Mechanism of its own)."""
        session = self.session
        if self.closed:
            return
        with session.lock:
            scene, q, settings = session.scene, session.q.copy(), session.settings
        with self._lock:
            key = self._table_key
        if self._mechanism is None or self._mechanism_scene is not scene:
            self._mechanism, self._mechanism_scene = Mechanism(scene), scene
        try:
            table = feasibility.feasibility_table(self._mechanism, q, settings)
        except HybridvizError as exc:
            self._status_table(f"No table here: {exc}")
            return
        with self._lock:
            if key != self._table_key:  # changed meanwhile: the newer request is in line
                return
            self.table, self._table_done = table, key
        self._draw_table()

    def _status_table(self, text: str) -> None:
        set_gui_prop(self.table_html, "content", f'<p class="hv-note">{html.escape(text)}</p>')

    def _draw_table(self) -> None:
        table = self.table
        if table is None:
            return
        settings = self.session.settings
        current = (settings.essential_position, settings.essential_force)
        self._current_drawn = current
        set_gui_prop(self.table_html, "content", table_html(table, current, self.row._impl.uuid))
        index = next((i for i, r in enumerate(table.rows)
                      if (r.settings.essential_position, r.settings.essential_force) == current), None)
        self._quiet = True
        try:
            self.row.value = "" if index is None else str(index + 1)
        finally:
            self._quiet = False

    def _on_row(self) -> None:
        """The Row field changed (a click on a row sets it): tick that row's essential variables."""
        if self._quiet:
            return
        text = self.row.value.strip()
        table = self.table
        if not text or table is None:
            return
        try:
            index = int(text) - 1
            if not 0 <= index < len(table.rows):
                raise ValueError
        except ValueError:
            self.session.notify("Not applied", f"row {text[:20]!r} is not in the table: give a number from 1 to "
                                f"{len(table.rows)}, or click a row")
            return
        row = table.rows[index]
        try:
            self.session.set_essential(row.position, row.force)
        except HybridvizError as exc:
            self.session.notify("Not applied", str(exc))

    # -------------------------------------------------------------------------------------- map
    def _start_map(self, analysis) -> None:
        s = analysis.settings
        with self._lock:
            self._map = None
        if not s.essential_position:
            lesson_jobs().cancel(id(self), "map")
            self.computing = False
            self.progress.visible = False
            set_gui_prop(self.map_html, "content", "")
            self._map_status("No map: the map shows how well the essential motions are conditioned; tick at "
                             "least one essential position variable.")
            return
        key = self._map_key
        positions: list = []
        values: list = []

        def progress(fraction, batch) -> None:
            with self._lock:
                if self._map_key != key:
                    return
                positions.append(batch[0])
                values.append(batch[1])
            self.progress.value = float(np.clip(100.0 * fraction, 0.0, 100.0))
            if time.monotonic() - self._map_drawn >= MAP_REDRAW:
                self._set_map(np.concatenate(positions), np.concatenate(values), None, False, "", key)

        def done(result, error: str) -> None:
            with self._lock:
                if self._map_key != key:
                    return
            self.computing = False
            self.progress.visible = False
            if result is None:
                self._map_status(f"No map: {error}")
                return
            p, v, current, complete, stopped, cell = result
            self._set_map(p, v, current, complete, stopped, key, cell)

        try:
            lesson_jobs().submit(Job(id(self), "map", (self.session.scene, analysis.q.copy(), s, self.map_cell,
                                                 self.map_samples, self.map_time_limit), progress, done))
        except HybridvizError as exc:
            self.computing = False
            self._map_status(f"No map: {exc}")
            return
        self.computing = True
        self.progress.value = 0.0
        self.progress.visible = True
        self._map_status("Computing the map ...")

    def _set_map(self, positions, values, current, complete, stopped, key, cell=feasibility.MAP_CELL) -> None:
        with self._lock:
            if self._map_key != key:
                return
            self._map = {"positions": positions, "values": values, "current": current, "complete": complete,
                         "stopped": stopped, "cell": cell}
        self._draw_map()

    def _map_status(self, text: str, current: float | None = None) -> None:
        attr = "" if current is None else f' data-current-value="{current!r}"'
        set_gui_prop(self.map_status, "content", f'<p class="hv-note" data-map-status{attr}>{html.escape(text)}</p>')

    def _draw_map(self) -> None:
        with self._lock:
            m = self._map
            path = list(self._path)
            self._map_drawn = self._path_drawn = time.monotonic()
        if m is None or len(m["values"]) == 0:
            return
        names = ", ".join(self.session.analysis.position_names) if self.session.analysis else ""
        set_gui_prop(self.map_html, "content", map_svg(m["positions"], m["values"], m["cell"], path, names))
        count = len(m["values"])
        if m["current"] is None:
            self._map_status(f"Filling in: {count} configurations so far ...")
            return
        end = "every cell the arm reaches with its contacts kept" if m["complete"] else m["stopped"]
        self._map_status(f"σ_min(E_p^T J_t N) at the current configuration: {m['current']:.4g} "
                         f"({names}); {count} configurations ({end}).", m["current"])


# ------------------------------------------------------------------------------------------ HTML


def table_html(table: feasibility.FeasibilityTable, current, row_uuid: str) -> str:
    """The table as HTML: a row per choice, the current one marked; a click writes the row's number
    into the Row field (viser's React input, set as a typing student would) so the server ticks it."""
    # The click sets the input's value through the native setter and fires an input event: React's
    # onChange reads it and sends the value to the server like a typed one (checked there as any value).
    # One handler on the table (a row's number from the clicked row), not one per row: 512 rows with two contacts.
    click = ("var r=event.target.closest('tr[data-row]');if(!r)return;"
             "var l=document.querySelector('label[for=\\'%s\\']');for(var e=l;e&amp;&amp;!e.querySelector('input');"
             "e=e.parentElement);if(e){var i=e.querySelector('input');Object.getOwnPropertyDescriptor("
             "HTMLInputElement.prototype,'value').set.call(i,r.dataset.row);i.dispatchEvent(new Event("
             "'input',{bubbles:true}));}" % html.escape(row_uuid))
    rows = []
    for i, r in enumerate(table.rows):
        mine = (r.settings.essential_position, r.settings.essential_force) == current
        verdict = "feasible" if r.feasible else "infeasible"
        rows.append(
            f'<tr data-row="{i + 1}" data-position="{html.escape(" ".join(r.position))}" '
            f'data-force="{html.escape(" ".join(r.force))}" data-verdict="{verdict}" '
            f'data-position-feasible="{str(r.position_feasible).lower()}" '
            f'data-force-feasible="{str(r.force_feasible).lower()}"{" data-current" if mine else ""} '
            f'class="hv-choice {verdict}{" current" if mine else ""}" style="cursor:pointer;'
            f'{"background:#dfe9ff;" if mine else ""}">'
            f'<td>{i + 1}</td><td>{html.escape(", ".join(r.position) or "none")}</td>'
            f'<td>{html.escape(", ".join(r.force) or "none")}</td>'
            f'<td style="color:{"#1a7f37" if r.feasible else "#b42318"}">{"yes" if r.feasible else "no"}</td>'
            f'<td class="hv-why">{html.escape(r.reason)}</td></tr>')
    feasible = sum(r.feasible for r in table.rows)
    return (f'<p class="hv-note">{feasible} of {len(table.rows)} choices are feasible here. Click a row to '
            'tick its essential variables.</p>'
            f'<div class="hv-scroll" data-feasibility-box style="max-height:{TABLE_HEIGHT}px;overflow:auto">'
            f'<table class="hv-matrix" data-feasibility onclick="{click}">'
            '<tr><th>#</th><th>positions</th><th>forces</th>'
            '<th>feasible</th><th>why</th></tr>' + "".join(rows) + "</table></div>")


def colors_of(values: np.ndarray, top: float) -> np.ndarray:
    """RGB (m, 3) of the map's values on a viridis-like scale from 0 to `top`; 0 itself in red."""
    x = np.clip(np.asarray(values, float) / top, 0.0, 1.0) * (len(VIRIDIS) - 1) if top > 0 else np.zeros(len(values))
    lo = np.minimum(np.floor(x).astype(int), len(VIRIDIS) - 2)
    f = (x - lo)[:, None]
    rgb = VIRIDIS[lo] * (1.0 - f) + VIRIDIS[lo + 1] * f
    rgb[np.asarray(values) <= 0.0] = UNREACHABLE
    return np.round(rgb).astype(np.uint8)


def png(rgba: np.ndarray) -> bytes:
    """A PNG file of an (h, w, 4) uint8 image (no filter, zlib), for an <image> in the map's SVG."""
    h, w, _ = rgba.shape
    raw = b"".join(b"\x00" + rgba[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def map_svg(positions: np.ndarray, values: np.ndarray, cell: float, path, names: str) -> str:
    """The map as SVG: a pixel per sampled end-effector cell (world x right, y up), the start
    configuration (the first sample: the tab's current one) ringed, a run's path as a line, a colour bar."""
    keys = np.floor(positions / cell + 0.5).astype(int)
    lo, hi = keys.min(axis=0), keys.max(axis=0)
    w, h = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    top = float(values.max())
    image = np.zeros((h, w, 4), np.uint8)
    image[hi[1] - keys[:, 1], keys[:, 0] - lo[0], :3] = colors_of(values, top)
    image[hi[1] - keys[:, 1], keys[:, 0] - lo[0], 3] = 255
    scale = min(MAP_WIDTH / w, MAP_HEIGHT / h, 40.0)  # px per cell
    pw, ph = w * scale, h * scale
    left, top_px = 44.0, 8.0
    x0, y1 = (lo[0] - 0.5) * cell, (hi[1] + 0.5) * cell  # world corner at the image's top left

    def to_px(x, y):
        return left + (x - x0) / cell * scale, top_px + (y1 - y) / cell * scale

    data = base64.b64encode(png(image)).decode("ascii")
    parts = [f'<image x="{left}" y="{top_px}" width="{pw:.1f}" height="{ph:.1f}" preserveAspectRatio="none" '
             f'style="image-rendering:pixelated" href="data:image/png;base64,{data}"/>']
    if len(path) > 1:
        pts = " ".join("%.1f,%.1f" % to_px(x, y) for x, y in path)
        parts.append(f'<polyline data-run-path points="{pts}" fill="none" stroke="#ffffff" stroke-width="3"/>'
                     f'<polyline points="{pts}" fill="none" stroke="{_hex(MODE_COLORS["west_asada"])}" '
                     'stroke-width="1.5"/>')
    cx, cy = to_px(*positions[0])
    parts.append(f'<circle data-current cx="{cx:.1f}" cy="{cy:.1f}" r="6" fill="none" stroke="#000" '
                 f'stroke-width="2"/><circle cx="{cx:.1f}" cy="{cy:.1f}" r="8" fill="none" stroke="#fff" '
                 'stroke-width="1.5"/>')
    fs = 'font-size="10" font-family="system-ui, sans-serif"'
    parts.append(f'<text x="{left}" y="{top_px + ph + 12:.1f}" {fs}>x {x0:.2f} m</text>'
                 f'<text x="{left + pw:.1f}" y="{top_px + ph + 12:.1f}" {fs} text-anchor="end">'
                 f'{x0 + w * cell:.2f} m</text>'
                 f'<text x="{left - 4}" y="{top_px + 8:.1f}" {fs} text-anchor="end">y {y1:.2f}</text>'
                 f'<text x="{left - 4}" y="{top_px + ph:.1f}" {fs} text-anchor="end">{y1 - h * cell:.2f}</text>')
    bar_y = top_px + ph + 22
    stops = "".join(f'<stop offset="{i / (len(VIRIDIS) - 1):.2f}" '
                    f'stop-color="rgb({int(c[0])},{int(c[1])},{int(c[2])})"/>' for i, c in enumerate(VIRIDIS))
    parts.append(f'<defs><linearGradient id="hv-viridis">{stops}</linearGradient></defs>'
                 f'<rect x="{left}" y="{bar_y:.1f}" width="160" height="8" fill="url(#hv-viridis)"/>'
                 f'<text x="{left}" y="{bar_y + 20:.1f}" {fs}>0</text>'
                 f'<text x="{left + 160}" y="{bar_y + 20:.1f}" {fs} text-anchor="end">{top:.3g}</text>'
                 f'<rect x="{left + 176}" y="{bar_y:.1f}" width="8" height="8" fill="rgb{UNREACHABLE}"/>'
                 f'<text x="{left + 188}" y="{bar_y + 8:.1f}" {fs}>σ_min = 0: infeasible</text>')
    height = bar_y + 26
    caption = (f"σ_min(E_p^T J_t N) for {names}: how fast the end effector can move along its essential "
               "directions per unit of allowable joint motion, wherever the contact holds. Ringed: the current "
               "configuration; line: the last run's path.")
    return (f'<svg data-feasibility-map width="{left + max(pw, 260) + 8:.0f}" height="{height:.0f}" '
            f'xmlns="http://www.w3.org/2000/svg">{"".join(parts)}</svg>'
            f'<p class="hv-note">{html.escape(caption)}</p>')


def _hex(color) -> str:
    return "#%02x%02x%02x" % tuple(color)
