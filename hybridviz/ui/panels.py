"""The control panel of one session: essential toggles, the numbers of dr, dr', dr'', the checks,
the live matrices as labelled tables, and the legend.

Each class owns a few GUI handles and has ``update(analysis)``; the HTML is built from the analysis's
numbers only (formatting, no method math). Names: twist rows ``x y φ``, wrench rows from
``scene.force_axis_names()``, joint columns by joint name with passive joints marked ``°``.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from hybridviz import geometry
from hybridviz.ui import drawing
from hybridviz.analysis import Analysis
from hybridviz.scene import POSITION_AXES, Scene

STATIC = Path(__file__).resolve().parent.parent.parent / "static"
TWIST_NAMES = ("x", "y", "φ")
PASSIVE_MARK = "°"
MATRICES = (  # name, what it is, rows, columns ("twist" | "joint" | "wrench" | "closure")
    ("J_t", "task Jacobian: joint rates → end-effector twist", "twist", "joint"),
    ("J_c", "contact Jacobian: joint rates → closure-loop twist, eq. (6)", "closure", "joint"),
    ("P_ap", "allowable motion projector, eq. (11)", "joint", "joint"),
    ("P_af", "allowable force projector, eq. (12)", "joint", "joint"),
    ("wP_ep", "essential position projector (work space), eq. (15)", "twist", "twist"),
    ("jP_ep", "essential position projector (joint space), eq. (19)", "joint", "joint"),
    ("F_p", "position filter, eq. (29)", "joint", "joint"),
    ("F_f", "force filter, eq. (30)", "joint", "joint"),
    ("wP_ap", "allowable motion seen at the end effector, eq. (17)", "twist", "twist"),
)


def css() -> str:
    """Return the style sheet of the matrix tables and panels (static/matrix.css)."""
    return (STATIC / "matrix.css").read_text(encoding="utf-8")


def fmt(value: float) -> str:
    """Format one matrix entry: three significant digits, rounding noise shown as 0."""
    v = float(value)
    if abs(v) < 5e-12:
        return "0"
    return f"{v:.3g}"


TWIST_UNITS = ("m", "m", "rad")


def _axis_names(kind: str, analysis: Analysis, scene: Scene) -> list[tuple[str, bool]]:
    """Return (label with its unit, passive) for each row or column of a matrix of `kind`."""
    if kind == "joint":
        units = {name: "m" if name.endswith("_slide") else "rad" for name in analysis.joint_names}
        return [(f"{name}{'' if active else PASSIVE_MARK} [{units[name]}]", not active)
                for name, active in zip(analysis.joint_names, analysis.active)]
    if kind == "twist":
        return [(f"{n} [{u}]", False) for n, u in zip(TWIST_NAMES, TWIST_UNITS)]
    if kind == "wrench":
        return [(f"{n} [{'N m' if n.endswith('mz') else 'N'}]", False) for n in scene.force_axis_names()]
    several = len(scene.contacts) > 1
    return [((f"{c.name}.{n}" if several else n) + f" [{u}]", False)
            for c in scene.contacts for n, u in zip(TWIST_NAMES, TWIST_UNITS)]


def matrix_table(name: str, caption: str, M: np.ndarray, rows, cols) -> str:
    """Return one labelled matrix as an HTML table (rows and cols are (label, passive) pairs)."""
    head = "".join(f'<th class="{"passive" if p else ""}">{html.escape(c)}</th>' for c, p in cols)
    body = []
    for (label, passive), row in zip(rows, np.asarray(M)):
        cells = "".join(f'<td class="{"zero" if fmt(v) == "0" else ""}">{fmt(v)}</td>' for v in row)
        body.append(f'<tr><th class="{"passive" if passive else ""}">{html.escape(label)}</th>{cells}</tr>')
    # The caption sits above its own scroll box: a wide table scrolls sideways by itself, and the
    # caption wraps at the panel's width, not at the width of the table's first column.
    return (f'<div class="hv-table" data-matrix-box="{html.escape(name)}"><p class="hv-caption">'
            f'<b>{html.escape(name)}</b> <span>{html.escape(caption)}</span></p><div class="hv-scroll">'
            f'<table class="hv-matrix" data-matrix="{html.escape(name)}"><tr><th></th>{head}</tr>'
            f'{"".join(body)}</table></div></div>')


def matrices_html(analysis: Analysis, scene: Scene) -> str:
    """Return every live matrix as labelled tables (and Raibert-Craig's I - S for the peg)."""
    parts = []
    for name, caption, row_kind, col_kind in MATRICES:
        parts.append(matrix_table(name, caption, getattr(analysis, name), _axis_names(row_kind, analysis, scene),
                                  _axis_names(col_kind, analysis, scene)))
    if analysis.selection_I_minus_S is not None:
        twist = _axis_names("twist", analysis, scene)
        parts.append('<div class="hv-side-by-side">'
                     + matrix_table("J_t F_p J_t+", "West & Asada's filter at the end effector",
                                    analysis.wF_p, twist, twist)
                     + matrix_table("I − S", "Raibert & Craig's selection (free directions)",
                                    analysis.selection_I_minus_S, twist, twist)
                     + "</div>")
    parts.append(f'<p class="hv-note">{PASSIVE_MARK} passive (virtual) joint. Rows and columns carry the '
                 'units of the quantity they stand for; an entry is a row unit per column unit. Joint-space '
                 f'metric: {"the mass matrix" if analysis.settings.metric == "mass" else "the identity in SI units"} '
                 '(it changes P_ap, not the essential part of dr\'\').</p>')
    return '<div class="hv-matrices">' + "".join(parts) + "</div>"


_MOTION_ROWS = tuple((key, html.escape(label)) for key, label in (  # escaped once, not at every drag
    ("dr", "dr (requested)"), ("dr_allowable", "dr' = J_t P_ap J_t+ dr"),
    ("dr_filtered", "dr'' = J_t F_p J_t+ dr")))
_CHECK_ROWS = tuple(html.escape(label) for label in (
    "P P − P (idempotence)", "J_c P_ap = 0, eqs. (6), (7)", "P_af^T P_ap = 0, eq. (10)",
    "F_p residuals, eqs. (22)-(25)", "F_f residuals (the force analogues of (22)-(25))",
    "τ^T dθ (allowable force, allowable motion)", "ranks"))
# What each residual checks, by its key: the position filter's are the paper's (22)-(25); the force
# filter's are their analogues ("a similar set of equations", p. 4), named by what they say.
_POSITION_RESIDUALS = {"eq22": "(22) P_ap dθ'' = dθ''", "eq23": "(23) jP_ep dθ'' = jP_ep dθ_r",
                       "eq24": "(24) P_ap F_p = F_p", "eq25": "(25) jP_ep F_p = jP_ep"}
_FORCE_RESIDUALS = {"eq22": "P_af τ'' = τ''", "eq23": "jP_ef τ'' = jP_ef τ_r",
                    "eq24": "P_af F_f = F_f", "eq25": "jP_ef F_f = jP_ef"}


def motion_html(analysis: Analysis) -> str:
    """Return the numbers of dr, dr', dr'' and the essential part each loses."""
    swatch = {key: geometry.PALETTE[key] for key in ("dr", "dr_allowable", "dr_filtered")}
    lost = {"dr": 0.0, "dr_allowable": analysis.essential_error["dr_allowable"],
            "dr_filtered": analysis.essential_error["dr_filtered"]}
    rows = []
    for key, label in _MOTION_ROWS:
        v = getattr(analysis, key)
        r, g, b = swatch[key]
        kept = "keeps it" if lost[key] < 1e-9 else f"loses {lost[key]:.3g}"
        rows.append(f'<tr data-vector="{key}"><th><span class="hv-swatch" style="background:rgb({r},{g},{b})">'
                    f'</span>{label}</th>' + "".join(f"<td>{fmt(x)}</td>" for x in v)
                    + f"<td>{kept}</td></tr>")
    essential = ", ".join(analysis.position_names) or "none"
    return ('<table class="hv-matrix hv-motion"><tr><th></th><th>dx [m]</th><th>dy [m]</th><th>dφ [rad]</th>'
            f'<th>essential part ({html.escape(essential)})</th></tr>' + "".join(rows) + "</table>")


def settings_html(analysis: Analysis, scene: Scene) -> str:
    """Return every setting of the state shown: scene, essential positions and forces, the
    requested contact force, the inverse, the joint-space metric and the configuration."""
    s = analysis.settings
    force_axes = scene.force_axis_names()
    rows = (("scene", f"{scene.title} ({scene.id})"),
            ("essential positions (E_p)", ", ".join(analysis.position_names) or "none"),
            ("essential forces (E_f)", ", ".join(analysis.force_names) or "none"),
            ("requested contact force f_c", ", ".join(f"{a} = {fmt(v)}" for a, v in zip(force_axes, s.contact_force))),
            ("generalized inverse", {"moore_penrose": "Moore-Penrose", "one_two": "1,2-inverse (A3)/(A4)"}
             .get(s.inverse, s.inverse)),
            ("joint-space metric", {"identity": "the identity in SI units", "mass": "the mass matrix M(q) "
                                    "(dynamically consistent, Modern Robotics 11.6)"}.get(s.metric, s.metric)),
            ("configuration q", ", ".join(f"{n} = {fmt(v)}" for n, v in zip(analysis.joint_names, analysis.q))))
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    return f'<table class="hv-matrix hv-check-table" data-settings>{body}</table>'


def landing_html(analysis: Analysis, filtered, allowable) -> str:
    """Return what the first-order numbers above mean for a finite drag, and where the ghosts land:
    the end of dtheta'' followed along the constraint (what Apply does) and of dtheta'.

    filtered, allowable: :class:`hybridviz.motion.Motion` or None (filtered: the task is infeasible).
    """
    c = analysis.checks
    feasible = c.position_feasible and c.force_feasible
    badge = ('<span class="hv-badge ok">Task feasible</span>' if feasible
             else f'<span class="hv-badge bad">Task infeasible</span> {html.escape(c.verdict)}')
    lines = [badge, "<b>First order:</b> dr' and dr'' are exact for a small dr. For a finite drag, Apply "
             "follows dr'' along the constraint in small steps until the essential coordinates reach "
             "the request; the ghosts show where each motion ends."]
    if filtered is None:
        lines.append('<span class="hv-bad" data-landing="infeasible">The task is infeasible: no motion keeps '
                     "every essential coordinate, so there is no dr'' to follow (untick an essential "
                     "position).</span>")
    else:
        moved = ", ".join(fmt(x) for x in filtered.moved)
        where = (f"Apply lands at a motion of ({moved}) [m, m, rad] in {filtered.steps} steps."
                 if filtered.reached else
                 f"Apply stops short after {filtered.steps} steps, at ({moved}): {html.escape(filtered.reason)}.")
        lines.append(f'<span data-landing="{"reached" if filtered.reached else "stopped"}">{where}</span>')
    if allowable is not None and not allowable.reached:
        lines.append(f"The dθ' ghost stops early: {html.escape(allowable.reason)}.")
    return '<p class="hv-note hv-landing">' + "<br>".join(lines) + "</p>"


def checks_html(analysis: Analysis) -> str:
    """Return the checks: the verdict in plain words, the notes (facts that are not problems, in the
    quiet note style), the paper's identities, the ranks."""
    c = analysis.checks
    feasible = c.position_feasible and c.force_feasible
    values = (", ".join(f"{k}: {fmt(v)}" for k, v in c.idempotence.items()),
              fmt(c.J_c_P_ap), fmt(c.P_af_T_P_ap),
              ", ".join(f"{_POSITION_RESIDUALS.get(k, k)}: {fmt(v)}" for k, v in c.residuals_position.items()),
              ", ".join(f"{_FORCE_RESIDUALS.get(k, k)}: {fmt(v)}" for k, v in c.residuals_force.items()),
              fmt(c.work),
              ", ".join(f"{k}: {v}" for k, v in c.ranks.items()))  # one per row of _CHECK_ROWS
    rows = "".join(f"<tr><th>{k}</th><td>{html.escape(v)}</td></tr>" for k, v in zip(_CHECK_ROWS, values))
    notes = "".join(f'<p class="hv-note hv-teach" data-check-note>{html.escape(n)}</p>' for n in c.notes)
    # The badge itself is in landing_html, in the Motion folder that stays open.
    return (f'<div class="hv-checks" data-feasible="{str(feasible).lower()}">'
            f'<p class="hv-verdict">{html.escape(c.verdict)}</p>{notes}'
            f'<table class="hv-matrix hv-check-table">{rows}</table></div>')


def legend_html() -> str:
    """Return the legend of the 3D view's colours and symbols."""
    entries = (("dr", "dr requested (the gizmo)"), ("dr_allowable", "dr' (P_ap projection) and its ghost arm"),
               ("dr_filtered", "dr'' (filtered by F_p) and its ghost arm"),
               ("allowable_space", "allowable subspace (inset): the end-effector motions the constraints allow, "
                                   "range(J_t P_ap)"),
               ("essential_space", "essential subspace (inset): range(E_p)"),
               ("link", "links"), ("active_joint", "● active joint"),
               ("virtual_joint", "○ / ▭ passive virtual joint (revolute / prismatic)"),
               ("contact", "contact point"), ("leg", "jig-hand leg"), ("peg", "peg"), ("object", "held object"))
    items = "".join(f'<li><span class="hv-swatch" style="background:rgb{geometry.PALETTE[k]}"></span>'
                    f"{html.escape(text)}</li>" for k, text in entries)
    return (f'<ul class="hv-legend">{items}</ul><p class="hv-note">Rotations: arcs at the end effector. Arrows at '
            'true scale. In the inset a subspace is a line, a disc (a plane) or a cube (all of R³); dashes join '
            'the tip of dr to the tips of dr\' and dr\'\'.</p>')


class FigurePanel:
    """A column docked at the canvas's left edge, outside the 3D view: the twist-space inset (an SVG
    of :class:`hybridviz.ui.drawing.TwistSpaceInset`) and the legend of the view's colours. Docked,
    it is in screen space: it keeps its place and size whatever the pan and zoom, and the canvas
    (hence the arm, its ghosts and the gizmo) is beside it, never under it."""

    WIDTH = drawing.TwistSpaceInset.WIDTH + 20  # [px]

    DIM_OPACITY = 0.25  # the inset's opacity while a lesson step is about something else

    def __init__(self, gui):
        self.inset = drawing.TwistSpaceInset()
        self.panel = None
        self.dimmed = False
        self._analysis = None
        add_panel = getattr(gui, "add_panel", None)
        if add_panel is None:  # a GUI without panels (a test's stand-in): the inset goes in the main panel
            self.html = HtmlPanel(gui, self._render, order=7.5)
            return
        self.panel = add_panel()
        with self.panel.add_tab("Twist space (Figs. 5, 6)"):
            self.html = HtmlPanel(gui, self._render, order=0)
            gui.add_html(legend_html(), order=1)
        self.panel.dock_left()
        self.panel.set_width(self.WIDTH)

    def _render(self, analysis: Analysis) -> str:
        svg = self.inset.svg(analysis)
        return f'<div style="opacity:{self.DIM_OPACITY}">{svg}</div>' if self.dimmed else svg

    def update(self, analysis: Analysis) -> None:
        self._analysis = analysis
        self.html.update(analysis)

    def set_dimmed(self, dimmed: bool) -> None:
        """Dim the inset (a lesson step about something else) or draw it as usual."""
        if dimmed != self.dimmed:
            self.dimmed = dimmed
            if self._analysis is not None:
                self.html.update(self._analysis)


class EssentialToggles:
    """The Essential position and Essential force checkboxes of one scene: the world axes (x, y, phi;
    fx, fy, mz per contact) and the scene's task frames (a feature's own axes, such as hole.axis),
    except those along a world axis (the same essential direction: its world axis's box stands for it)."""

    def __init__(self, gui, scene: Scene, on_change, order: float):
        self.gui = gui
        self.on_change = on_change
        self.position_folder = gui.add_folder("Essential position", order=order)
        self.force_folder = gui.add_folder("Essential force", order=order + 0.1)
        self.position = {}
        with self.position_folder:
            for axis in POSITION_AXES:
                self.position[axis] = self._box(axis, scene.essential_position)
        self.force = {}
        self.build_force(scene)

    def _box(self, axis: str, ticked: tuple[str, ...]):
        box = self.gui.add_checkbox(axis, initial_value=axis in ticked)
        box.on_update(lambda _event: self.on_change())
        return box

    def build_force(self, scene: Scene) -> None:
        """(Re)create the checkboxes that depend on `scene`: its contacts' force components and the
        position and force directions along its features' own axes."""
        for axis in [a for a in self.position if a not in POSITION_AXES]:
            self.position.pop(axis).remove()
        for box in self.force.values():
            box.remove()
        self.force = {}
        self._directions = (scene.position_directions(), scene.force_directions())
        world_p, world_f = POSITION_AXES, scene.force_axis_names()
        with self.position_folder:
            for axis in _task_frame_axes(self._directions[0], world_p):
                self.position[axis] = self._box(axis, scene.essential_position)
        with self.force_folder:
            for axis in world_f + _task_frame_axes(self._directions[1], world_f):
                self.force[axis] = self._box(axis, scene.essential_force)

    def names(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """Return the ticked position and force axis names, in axis order."""
        return (tuple(a for a, box in self.position.items() if box.value),
                tuple(a for a, box in self.force.items() if box.value))

    def show(self, position: tuple[str, ...], force: tuple[str, ...]) -> None:
        """Tick exactly the named axes, a direction without a box by the box along it (the caller
        suppresses the change callbacks)."""
        for boxes, names, directions in ((self.position, position, self._directions[0]),
                                         (self.force, force, self._directions[1])):
            ticked = {_box_along(name, boxes, directions) for name in names}
            for axis, box in boxes.items():
                box.value = axis in ticked


def _task_frame_axes(directions: dict, world: tuple[str, ...]) -> tuple[str, ...]:
    """Return the named directions that are not world axes and lie along none (up to sign)."""
    return tuple(name for name, d in directions.items() if name not in world
                 and not any(_parallel(d, directions[w]) for w in world))


def _box_along(name: str, boxes: dict, directions: dict) -> str | None:
    """Return the box for direction `name`: its own, or the first one along the same line."""
    if name in boxes or name not in directions:
        return name
    return next((axis for axis in boxes if _parallel(directions[name], directions[axis])), None)


def _parallel(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(abs(abs(a @ b) - np.linalg.norm(a) * np.linalg.norm(b)) < 1e-12)


class HtmlPanel:
    """One HTML block whose content is rebuilt from the analysis on every refresh and sent to the
    page only when the text changed (a drag often leaves the checks' text as it was)."""

    def __init__(self, gui, render, order: float):
        self.render = render
        self.handle = gui.add_html("", order=order)
        self._shown = ""  # the content on the page

    def update(self, analysis: Analysis) -> None:
        content = self.render(analysis)
        if content != self._shown:
            set_gui_prop(self.handle, "content", content)
            self._shown = content


def set_gui_prop(handle, name: str, value) -> None:
    """``handle.<name> = value`` as viser's setter does it (store it, queue one ``GuiUpdateMessage``) for
    a value already of the prop's type (a string, a tuple of fresh float64 arrays), without the
    setter's type-hint cast: 17 us of an HTML panel's ~27, 55-76 of a plot's 67-89. Unlike the
    setter it sends an unchanged value again: callers send changes only. Falls back to the setter where viser's
    internals are not the ones expected, and on a removed handle (the setter raises, as it should)."""
    impl = getattr(handle, "_impl", None)
    props = getattr(impl, "props", None)
    queue = getattr(handle, "_queue_update", None)
    hook = getattr(handle, "_on_prop_assigned", None)
    if queue is None or hook is None or not hasattr(props, name) or getattr(impl, "removed", True):
        setattr(handle, name, value)
        return
    setattr(props, name, value)
    queue(name, value)
    hook(name)
