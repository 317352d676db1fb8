"""Whether a scene's time step and gains can hold its task: the discrete closed loops, checked at load.

The controller (``sim.control``) is explicit: each step reads the state, then the plant integrates one
step of semi-implicit Euler under that torque. Along an allowable motion of modal mass ``m`` (the
generalised eigenvalues of the joints' inertia on the allowable motions, at the start) the position loop
``m s^2 + kd s + kp`` becomes, with ``a = kp dt^2 / m`` and ``b = kd dt / m``,
``z^2 - (2 - a - b) z + (1 - b)``: stable (Jury) only while ``b < 2`` and ``a + 2 b < 4``. The force loop
(rigid contact, one-step-old reading, P+I) is stable only while ``kf < 1`` and ``ki dt < 2 (1 - kf)``
(notes/control.md). Outside either bound a run diverges: loading refuses it. Inside, the notes say what
will degrade and why (a loop near its bound, a mode barely damped, too few solver iterations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hybridviz import linalg
from hybridviz.scene import CONTROL_RANGES

DEFAULT_GAINS = {"kp": 1500.0, "kd": 30.0, "kf": 0.5, "ki": 200.0}
"""The simulation's default gains (``sim.control.DEFAULT_GAINS``; a test keeps the two equal)."""
KD_STEP_LIMIT = 1.0
"""The simulation scales its default kp, kd down so that ``kd dt / m <= KD_STEP_LIMIT`` on the lightest
mode (``sim.control.KD_STEP_LIMIT``; a test keeps the two equal)."""
ITERATIONS_PER_CONTACT = 30  # sim.plant.ITERATIONS_PER_CONTACT (a test keeps the two equal)
MIN_ITERATIONS_PER_CONTACT = 5
"""Below this many chipmunk iterations per contact the solver does not converge to the contact force
within a step: the force reading, and so the force loop, is wrong (the sweep: 1-2 per contact lose it)."""
STIFF_STEP = 1.0
"""Beyond ``kp dt^2 / m = STIFF_STEP`` on the lightest mode a run in contact rings and may lose it even
inside the explicit step's bound (the contact's own compliance adds lag; the sweep: jig_hand at kp = 1e5,
``kp dt^2 / m`` = 1.8, lost contact at once; at 0.55 it held): a note."""
FORCE_MARGIN = 0.75
"""Beyond this fraction of the force loop's bound the force rings (the sweep: jig_hand and
two_robot_grasp held to 0.6 in 3.5 s runs; two_robot_grasp lost its force at the bound): a note."""
HOLE_FORCE_MARGIN = 0.25
"""The same for a force loop through a hole: with zero lateral force asked, the peg floats in its
clearance and the loop closes through the arm's motion, not a rigid wall, so it rings sooner (the sweep:
peg_in_hole held at 0.24 and lost its force at 0.3, a 34 N error; at 0.4, 1.6 kN and saturated joints).
Measured, not derived: the rigid-contact bound above does not model it."""
KF_RINGING = 0.99
"""From this kf the force loop's pole (-kf) rings (the sweep: two_robot_grasp at kf = 0.999, ki = 0: a
force error of 12 times the target; at 0.9 every shipped scene held)."""
MIN_DAMPING = 0.02
"""A position mode damped less than this (zeta = kd / (2 sqrt(kp m))) rings through the whole task (the
sweep: kd = 1 lost jig_hand at zeta = 0.012; zeta = 0.025 held)."""
MIN_SPEED = 10.0
"""The slowest allowable motion's closed-loop frequency ``sqrt(kp / m)`` times the task's duration below
which the arm lags its path past the 2 mm bound (the sweep: the 7-joint arm at 4, 13 mm RMS; the 30 m arm
at 1.3, 185 mm; jig_hand at kp = 100, 28, 1.1 mm; at its defaults 107, 0.1 mm)."""


@dataclass(frozen=True)
class GainCheck:
    """The verdict on a scene's dt and gains. `refusal`: (field, message) when a loop must diverge."""

    gains: dict
    masses: tuple[float, ...]  # modal masses of the allowable motions at the start [kg m^2]
    position_bound: float  # max over modes of max(b / 2, (a + 2 b) / 4): stable below 1
    force_bound: float | None  # ki dt / (2 (1 - kf)) (None: no force loop): stable below 1
    damping: float  # the least damping ratio over the modes
    refusal: tuple[str, str] | None
    notes: tuple[str, ...]


def modal_masses(mechanism) -> np.ndarray:
    """Return the modal masses of the allowable motions at the start (robot joints), ascending.

    With N an orthonormal basis of the robot-joint part of null(J_c), the generalised eigenvalues of
    ``(N^T M N, N^T N)``: the inertia a unit joint-space motion along each mode meets.
    """
    scene = mechanism.scene
    nr = sum(len(r.links) for r in scene.robots)
    M = pin.crba(mechanism.model, mechanism.data, mechanism.q_start)[:nr, :nr]
    _, J_c = mechanism.jacobians(mechanism.q_start)
    N = linalg.null_space_basis(J_c)[:nr]
    if N.shape[1] == 0:
        return np.zeros(0)
    inverse = np.linalg.eigvals(np.linalg.solve(N.T @ M @ N, N.T @ N)).real
    inverse = inverse[inverse > 1e-12]
    return np.sort(1.0 / inverse)


def position_loop_bound(kp: float, kd: float, m: float, dt: float) -> float:
    """Return how far the explicit step of ``m x'' = -kp x - kd x'`` is towards instability: stable below 1.

    One step: the controller reads (x, v), the plant integrates semi-implicit Euler,
    ``v += dt (-kp x - kd v) / m; x += dt v``; its characteristic polynomial
    ``z^2 - (2 - a - b) z + (1 - b)`` (``a = kp dt^2 / m``, ``b = kd dt / m``) has both roots inside the
    unit circle (Jury) iff ``b < 2`` and ``a + 2 b < 4`` (and a, b > 0).
    """
    a, b = kp * dt**2 / m, kd * dt / m
    return max(b / 2.0, (a + 2.0 * b) / 4.0)


def force_loop_bound(kf: float, ki: float, dt: float) -> float:
    """Return how far the P+I force loop on a rigid contact is towards instability: stable below 1.

    Each step the integral takes the error, the controller asks ``f_t + kf e + ki I`` and the rigid
    contact returns it at the next reading: ``z^2 - (1 - kf - ki dt) z - kf``, stable (Jury) iff
    ``|kf| < 1`` and ``0 < ki dt < 2 (1 - kf)`` (notes/control.md).
    """
    return ki * dt / (2.0 * (1.0 - kf))


def effective_gains(scene, masses: np.ndarray) -> dict:
    """Return the gains a run uses: the defaults (scaled down for a light arm, as the simulation does),
    then the scene's own ``[control]`` values."""
    gains = dict(DEFAULT_GAINS)
    if masses.size:
        ratio = DEFAULT_GAINS["kd"] * scene.dt / masses[0] / KD_STEP_LIMIT
        if ratio > 1.0:
            gains["kp"], gains["kd"] = DEFAULT_GAINS["kp"] / ratio, DEFAULT_GAINS["kd"] / ratio
    gains.update({k: float(v) for k, v in scene.control.items() if k in DEFAULT_GAINS})
    gains["iterations"] = int(scene.control.get("iterations", ITERATIONS_PER_CONTACT * max(1, len(scene.contacts))))
    return gains


def check_gains(mechanism) -> GainCheck:
    """Return the verdict on the mechanism's scene: refusal where a loop diverges, notes where it degrades."""
    scene = mechanism.scene
    dt = scene.dt
    masses = modal_masses(mechanism)
    g = effective_gains(scene, masses)
    kp, kd, kf, ki = g["kp"], g["kd"], g["kf"], g["ki"]
    own = scene.control
    notes: list[str] = []
    refusal = None

    position_bound, damping = 0.0, math.inf
    if masses.size:
        m = masses[0]  # the lightest mode is the fastest: it bounds the step
        a, b = kp * dt**2 / m, kd * dt / m
        position_bound = position_loop_bound(kp, kd, m, dt)
        damping = float(np.min(kd / (2.0 * np.sqrt(np.maximum(kp, 1e-300) * masses)))) if kp > 0 else math.inf
        if position_bound >= 1.0:
            # A value that works: the one the scene set scaled to half its bound, the others kept.
            field = "control.kd" if "kd" in own and b >= 1.0 else ("control.kp" if "kp" in own else
                                                                  ("control.kd" if "kd" in own else "dt"))
            if field == "control.kd":
                value = 0.5 * min(2.0, (4.0 - a) / 2.0) * m / dt if a < 4.0 else 0.0
                fix = f"control.kd = {_round_down(value):g}" if value > 0 else "lower control.kp first"
            elif field == "control.kp":  # half the stiffness the sweep found to ring (STIFF_STEP)
                value = min(0.5 * STIFF_STEP, 0.5 * max(4.0 - 2.0 * b, 0.0)) * m / dt**2
                fix = f"control.kp = {_round_down(value):g}" if value > 0 else "lower control.kd first"
            else:
                fix = f"dt = {_round_down(_position_dt(kp, kd, m) * 0.5):g}"
            refusal = (field, f"the position loop diverges at dt = {dt:g} s: its fastest allowable motion "
                              f"(modal inertia {m:.3g} kg m^2) has kp dt^2 / m = {a:.3g}, kd dt / m = {b:.3g}, "
                              f"and an explicit step is stable only while kd dt / m < 2 and "
                              f"kp dt^2 / m + 2 kd dt / m < 4; try {fix}")
        elif a > STIFF_STEP:
            notes.append(f"kp = {kp:.4g} is stiff for dt = {dt:g} s: kp dt^2 / m = {a:.3g} on the lightest allowable "
                         f"motion (inertia {m:.3g} kg m^2), and beyond {STIFF_STEP:g} a run in contact rings and may "
                         f"lose it; control.kp = {_round_down(0.5 * STIFF_STEP * m / dt**2):g} or a smaller dt holds")
        if refusal is None and kp > 0:
            speed = math.sqrt(kp / masses[-1]) * scene.task.duration
            if damping < MIN_DAMPING:
                kd_fix = _round_down(min(math.sqrt(kp * masses[-1]), KD_STEP_LIMIT * masses[0] / dt,
                                         CONTROL_RANGES["kd"][1]))
                notes.append(f"a position mode is damped only zeta = {damping:.2g} (kd = {kd:.4g}, kp = {kp:.4g}, "
                             f"zeta = kd / (2 sqrt(kp m))): it rings through the task; control.kd = {kd_fix:g} "
                             "damps it")
            if speed < MIN_SPEED:
                need = (MIN_SPEED / scene.task.duration) ** 2 * masses[-1]
                cap = min(0.5 * STIFF_STEP * masses[0] / dt**2, CONTROL_RANGES["kp"][1])
                fix = (f"control.kp = {_round_down(min(2.0 * need, cap)):g} tracks it" if cap >= need else
                       f"no kp suits both its heaviest and its lightest motion at dt = {dt:g} s: a smaller dt, "
                       "then a larger kp, tracks it")
                notes.append(f"kp = {kp:.4g} is soft for this arm: its heaviest allowable motion (inertia "
                             f"{masses[-1]:.3g} kg m^2) answers at sqrt(kp / m) = {speed / scene.task.duration:.3g} "
                             f"rad/s, too slow for a {scene.task.duration:g} s task, so the arm lags its path; "
                             + fix)

    force_bound = None
    if scene.essential_force:
        force_bound = force_loop_bound(kf, ki, dt)
        holes = any(c.type == "hole" for c in scene.contacts)
        margin = HOLE_FORCE_MARGIN if holes else FORCE_MARGIN
        if force_bound > 1.0 + 1e-9 and refusal is None:
            field = "control.ki" if "ki" in own else ("control.kf" if "kf" in own else "dt")
            ki_fix = _round_down(margin * 2.0 * (1.0 - kf) / dt)  # quiet: no note either
            fix = (f"control.ki = {ki_fix:g}" if field != "dt"
                   else f"dt = {_round_down(margin * 2.0 * (1.0 - kf) / ki):g} or control.ki = {ki_fix:g}")
            refusal = (field, f"the force loop diverges: ki dt = {ki * dt:.3g} with kf = {kf:g}, and a P+I force "
                              f"loop on a rigid contact is stable only while ki dt < 2 (1 - kf) = "
                              f"{2 * (1 - kf):.3g}; try {fix}")
        if refusal is None and force_bound > margin:
            notes.append(f"the force loop is at {force_bound:.0%} of its stability bound (ki dt = {ki * dt:.3g}, "
                         f"kf = {kf:g}; stable while ki dt < 2 (1 - kf)): the force rings and the contact may "
                         "lift off; lower ki or dt" + (" (a hole's force loop closes through the peg's clearance and "
                                                      "rings sooner than a rigid contact's)" if holes else ""))
        elif kf >= KF_RINGING and refusal is None:
            notes.append(f"kf = {kf:g} puts the force loop's pole at -{kf:g}, near -1: the force alternates step to "
                         "step and settles slowly (kf = 0.5 settles in a few steps)")
    n_holes = sum(c.type == "hole" for c in scene.contacts)
    need = max(MIN_ITERATIONS_PER_CONTACT * max(1, len(scene.contacts)), ITERATIONS_PER_CONTACT * n_holes)
    if g["iterations"] < need and n_holes and g["iterations"] >= MIN_ITERATIONS_PER_CONTACT * len(scene.contacts):
        notes.append(f"{g['iterations']} solver iterations are too few for a hole: chipmunk solves the peg against "
                     "both walls each step and, short of its default 30 per hole, leaves the peg pressing one "
                     f"wall, so the joints saturate; use at least {need}")
    elif g["iterations"] < need:
        contacts = f"{len(scene.contacts)} contact" + ("s" if len(scene.contacts) > 1 else "")
        notes.append(f"{g['iterations']} solver iteration{'s' if g['iterations'] > 1 else ''} for {contacts} is too few for "
                     "chipmunk to converge on the contact force each step: the force reading is wrong, the force "
                     f"loop follows it and the contact may be lost; use at least {need}")
    notes.extend(_moving_surface_notes(mechanism))
    return GainCheck(gains=g, masses=tuple(float(x) for x in masses), position_bound=position_bound,
                     force_bound=force_bound, damping=damping, refusal=refusal, notes=tuple(notes))


def _moving_surface_notes(mechanism) -> list[str]:
    """Say when a moving surface carries its segment (2 ``length`` long about its ``point``, as the plant
    builds it) out from under a contact before the run ends: a frictionless foot stays where the arm
    holds it while the surface slides on, so it runs off the end at ``t = (length -+ s0) / |v_t|``."""
    scene = mechanism.scene
    run = scene.task.duration + scene.task.settle
    points = mechanism.contact_points(mechanism.q_start)
    out = []
    for ci, (contact, point) in enumerate(zip(scene.contacts, points)):
        if contact.type != "surface":
            continue
        feature = scene.feature(contact.feature)
        d = np.array(feature.direction, dtype=float)
        normal_note = _normal_speed_note(mechanism, ci, contact, feature)
        if normal_note:
            out.append(normal_note)
        v_t = float(np.dot(feature.velocity, d))
        if v_t == 0.0:
            continue
        s0 = float(np.dot(point - np.array(feature.point), d))  # the foot along the surface, from its point
        t_off = (feature.length + s0) / v_t if v_t > 0 else (feature.length - s0) / -v_t
        if t_off < run:
            out.append(f"surface {feature.name!r} slides at {abs(v_t):g} m/s along itself and is "
                       f"{2 * feature.length:g} m long: contact {contact.name!r} runs off its end at about "
                       f"t = {t_off:.2g} s of the {run:g} s run (the foot stays with the arm, the surface slides "
                       "on); a slower surface or a longer one (length) keeps it")
    return out


IMPACT_RATIO = 6.0
"""A surface moving into a resting foot at ``v_n`` strikes it: the first reading is about the impulse
``m v_n / dt`` (m: the arm's effective mass at the foot along the normal). Beyond this many times the
target force the force loop's answer to that spike pulls the foot off (the sweep, jig_hand: 4.6 held,
9.2 lost contact in 6 ms). Measured, not derived."""


def _normal_speed_note(mechanism, ci: int, contact, feature) -> str | None:
    """Say when a surface moving along its normal must lose the foot at the start: receding faster than
    the pressing force can accelerate the arm in one step (``f dt / m``), or striking it (IMPACT_RATIO)."""
    scene = mechanism.scene
    d = np.array(feature.direction, dtype=float)
    n = np.array([-d[1], d[0]])
    pressed = -float(np.dot(scene.task.force[3 * ci:3 * ci + 2], n))  # the robot presses along -n: > 0
    if pressed == 0.0:
        return None
    n = n * math.copysign(1.0, pressed)  # now from the surface towards the foot
    push = abs(pressed)
    v_n = float(np.dot(feature.velocity, n))  # > 0: the surface moves into the foot
    if v_n == 0.0:
        return None
    nr = sum(len(r.links) for r in scene.robots)
    q = mechanism.q_start
    M = pin.crba(mechanism.model, mechanism.data, q)[:nr, :nr]
    J = pin.computeFrameJacobian(mechanism.model, mechanism.data, q, mechanism._frames_a[ci],
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:2, :nr]
    m_eff = 1.0 / float(n @ J @ np.linalg.solve(M, J.T) @ n)
    towards = v_n > 0
    dt = scene.dt
    if not towards and abs(v_n) > push * dt / m_eff:
        return (f"surface {feature.name!r} moves away from contact {contact.name!r} at {abs(v_n):g} m/s from the "
                f"start, faster than the {push:g} N push can bring the arm (effective mass {m_eff:.3g} kg at the "
                f"foot) in one step ({push * dt / m_eff:.2g} m/s): the foot lifts off at once")
    ratio = m_eff * abs(v_n) / (dt * push)
    if towards and ratio > IMPACT_RATIO:
        return (f"surface {feature.name!r} strikes contact {contact.name!r} at {abs(v_n):g} m/s from the start: "
                f"the first reading is about {m_eff * abs(v_n) / dt:.3g} N, {ratio:.2g} times the {push:g} N asked, "
                f"and the force loop's answer pulls the foot off; below about "
                f"{_round_down(IMPACT_RATIO * dt * push / m_eff):g} m/s it holds")
    return None


def _position_dt(kp: float, kd: float, m: float) -> float:
    """Return the largest dt with kd dt / m < 2 and kp dt^2 / m + 2 kd dt / m < 4."""
    limit = 2.0 * m / kd if kd > 0 else math.inf
    if kp > 0:  # kp x^2 + 2 kd x - 4 m = 0
        limit = min(limit, (-2.0 * kd + math.sqrt(4.0 * kd * kd + 16.0 * kp * m)) / (2.0 * kp))
    return limit


def _round_down(x: float) -> float:
    """Return x rounded down to two significant figures (a value to type into a file)."""
    if x <= 0 or not math.isfinite(x):
        return x
    e = math.floor(math.log10(x)) - 1
    return math.floor(x / 10**e) * 10**e
