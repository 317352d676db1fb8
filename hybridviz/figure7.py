"""Figure 7 alive: the hybrid controller's block diagram as SVG text, each signal with its live value.

The paper's Figure 7 was lost with the scan; this is the reconstruction of the reading notes
(docs/design.md, "control"): the position filter F_p (29) shapes the joint trajectory from the
essential part of the task's error, a position loop regulates the joints about it, the force filter
F_f (30) does the same for the joint forces, gravity enters as the feedforward FFB, and the plant's
sensors (joint encoders, the contact force sensor) close both loops. Text only, no math: the values
are a simulation record's numbers, formatted. No I/O; the UI puts the text in an HTML element.
"""

from __future__ import annotations

import math
from html import escape

SIGNALS = ("x_r", "x", "e", "theta", "f_c", "f_m", "tau", "contact", "t")
"""The signals shown with a value, by name: task reference and pose, essential error, joint angles,
contact force target and measured wrench, applied torques, contact, time. The joint reference theta_d
and the joint forces tau_f, tau_m are labelled without a value (a record does not carry them)."""
NO_VALUE = "—"
VALUE_ROWS = (("x_r", "task reference x_r"), ("x", "end effector x"), ("e", "essential error e"),
              ("theta", "joint angles θ"), ("f_c", "force target f_c"), ("f_m", "measured wrench f_m"),
              ("tau", "joint torques τ"))
DIAGRAM_HEIGHT, ROW = 318, 16  # [px] the diagram's height above the values, a value row's height
WIDTH, HEIGHT = 460, DIAGRAM_HEIGHT + 16 + len(VALUE_ROWS) * ROW + 8  # the viewBox [px]; scaled to the panel

# name: (x, y, w, h, title, equation or subtitle)
BLOCKS = {
    "reference": (6, 18, 62, 40, "task", "x_r(t)"),
    "selection": (104, 18, 74, 40, "select E_pᵀ", "essential vars"),
    "F_p": (206, 10, 130, 56, "F_p  eq. (29)", "P_ap (jP_ep P_ap)⁺ jP_ep"),
    "position_loop": (364, 18, 90, 40, "K_p, K_d", "F_p (θ_d − θ)"),
    "plant": (250, 134, 110, 48, "plant", "arm + contact"),
    "sensors": (96, 134, 110, 48, "sensors", "encoders, force"),
    "force_target": (6, 250, 62, 40, "task", "f_c"),
    "J_cT": (104, 250, 60, 40, "J_cᵀ", "f → τ"),
    "F_f": (196, 242, 150, 56, "F_f  eq. (30)", "P_af (jP_ef P_af)⁺ jP_ef"),
    "gravity": (372, 196, 82, 32, "FFB", "g(θ)"),
}
SUMS = {"position_sum": (86, 38), "force_sum": (180, 270), "torque_sum": (410, 158)}


def figure7_svg(values: dict[str, str] | None = None, running: bool = False) -> str:
    """Return the block diagram as one ``<svg>`` element: the blocks, each signal's symbol on its wire,
    and under the diagram one line a signal with ``values[name]`` (text, escaped here; a missing one
    shows as a dash), e.g. from :func:`record_values`.

    >>> svg = figure7_svg({"tau": "(1, 2)"})
    >>> svg.startswith("<svg") and 'data-signal="tau"' in svg and "(1, 2)" in svg
    True
    """
    v = {name: NO_VALUE for name in SIGNALS}
    v.update(values or {})
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" width="100%" '
             f'role="img" aria-label="Figure 7: the hybrid controller" class="hv-figure7" '
             f'data-running="{"true" if running else "false"}" font-family="sans-serif" font-size="10">',
             '<defs><marker id="hv-arrow" viewBox="0 0 8 8" refX="7" refY="4" markerWidth="7" markerHeight="7" '
             'orient="auto"><path d="M0,0 L8,4 L0,8 z" fill="#333"/></marker></defs>']
    for name, (x, y, w, h, title, sub) in BLOCKS.items():
        fill = {"F_p": "#e3f0ff", "F_f": "#ffeede", "plant": "#eeeeee"}.get(name, "#ffffff")
        parts.append(f'<g data-block="{name}"><rect x="{x}" y="{y}" width="{w}" height="{h}" rx="4" fill="{fill}" '
                     f'stroke="#333"/><text x="{x + w / 2}" y="{y + h / 2 - 4}" text-anchor="middle" '
                     f'font-weight="bold">{escape(title)}</text><text x="{x + w / 2}" y="{y + h / 2 + 10}" '
                     f'text-anchor="middle" font-size="9">{escape(sub)}</text></g>')
    for name, (cx, cy) in SUMS.items():
        parts.append(f'<g data-block="{name}"><circle cx="{cx}" cy="{cy}" r="8" fill="#fff" stroke="#333"/>'
                     f'<text x="{cx}" y="{cy + 4}" text-anchor="middle">Σ</text></g>')
    wires = [  # (path, label x, label y, label anchor, caption: the signal's symbol on its wire)
        ("M68,38 L78,38", 38, 72, "middle", "x_r"),
        ("M94,38 L104,38", 0, 0, "", ""),
        ("M178,38 L206,38", 192, 84, "middle", "e = E_pᵀ(x_r − x)"),
        ("M336,38 L364,38", 350, 84, "middle", "θ_d"),
        ("M409,58 L410,150", 0, 0, "", ""),
        ("M402,158 L360,158", 384, 150, "middle", "τ"),
        ("M250,158 L206,158", 228, 150, "middle", "θ"),
        ("M151,134 L86,46", 108, 100, "end", "x"),
        ("M250,176 L206,176", 228, 194, "middle", "f_m"),
        ("M151,182 L180,262", 150, 226, "end", "τ_m = J_cᵀ f_m"),
        ("M68,270 L104,270", 86, 262, "middle", "f_c"),
        ("M164,270 L172,270", 168, 306, "middle", "τ_f"),
        ("M188,270 L196,270", 0, 0, "", ""),
        ("M346,270 L410,270 L410,166", 0, 0, "", ""),
        ("M413,196 L412,166", 0, 0, "", ""),
    ]
    for path, lx, ly, anchor, caption in wires:
        parts.append(f'<path d="{path}" fill="none" stroke="#333" marker-end="url(#hv-arrow)"/>')
        if caption:
            parts.append(f'<text x="{lx}" y="{ly}" text-anchor="{anchor}" font-style="italic">{escape(caption)}</text>')
    # The live values, one line a signal under the diagram (on the wires they would not fit the panel).
    parts.append(f'<line x1="4" y1="{DIAGRAM_HEIGHT}" x2="{WIDTH - 4}" y2="{DIAGRAM_HEIGHT}" stroke="#bbb"/>')
    for i, (name, caption) in enumerate(VALUE_ROWS):
        y = DIAGRAM_HEIGHT + 16 + i * ROW
        parts.append(f'<text x="8" y="{y}" data-signal="{name}" font-size="11"><tspan font-style="italic">'
                     f'{escape(caption)}</tspan><tspan x="150" class="hv-value">{escape(v[name])}</tspan></text>')
    y = DIAGRAM_HEIGHT + 16 + len(VALUE_ROWS) * ROW
    parts.append(f'<text x="8" y="{y}" data-signal="t" font-size="11">t = {escape(v["t"])} s</text>'
                 f'<text x="150" y="{y}" data-signal="contact" font-size="11">contact: {escape(v["contact"])}</text>')
    parts.append('</svg>')
    return "".join(parts)


def record_values(record, position_names=(), force_names=()) -> dict[str, str]:
    """Return each signal's value as text from a simulation's step record (a
    :class:`~hybridviz.sim.plant.StepRecord`: t, q, ee_target, ee_position, ee_angle, essential_error,
    contact_force, force_target, tau, in_contact), three significant digits; the essential error and
    forces named by their axes.
    """
    x = (*record.ee_position, record.ee_angle)
    out = {
        "x_r": vector(record.ee_target),
        "x": vector(x),
        "e": named(record.essential_error, position_names),
        "theta": vector(record.q),
        "f_c": named(record.force_target, force_names),
        "f_m": named(record.contact_force, force_names),
        "tau": vector(record.tau),
        "contact": "yes" if record.in_contact else "no",
        "t": number(record.t),
    }
    return out


def number(value: float) -> str:
    """One value, three significant digits, a true minus sign: ``number(-0.01234) == '−0.0123'``."""
    value = float(value)
    if not math.isfinite(value):
        return str(value)
    if abs(value) < 5e-13:
        value = 0.0
    return f"{value:.3g}".replace("-", "−")


def vector(values) -> str:
    """``(a, b, c)`` of :func:`number`."""
    return "(" + ", ".join(number(v) for v in values) + ")"


def named(values, names) -> str:
    """``x −0.001, y 0.002`` where `names` has a name per value, else :func:`vector`."""
    values = list(values)
    if len(names) != len(values):
        return vector(values)
    return ", ".join(f"{name} {number(v)}" for name, v in zip(names, values)) or NO_VALUE
