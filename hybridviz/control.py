"""The hybrid position/force controller of West & Asada (1985), Figure 7, as reconstructed in joint space.

The controller reads only what a real one could: the robot joint angles ``theta`` and rates, and the
contact force sensor (the wrench the robot exerts on the environment, world axes, one step old). It
computes the virtual joints of the contacts from the joint angles and the known geometry, so every
matrix below has the mechanism's n columns (conventions: DESIGN.md), and it writes torques on the
active joints only. With ``v_r`` the reference end-effector twist and ``f_c`` the target contact wrench:

    theta_d <- theta + F (theta_d - theta)                          re-close the reference on the constraint
    theta_d' = F J_t^+ v_r + J_c^+ v_c                              trajectory filter, FFA
    theta_d <- theta_d + theta_d' dt
    tau_f    = J_c^T f_c                                            desired joint force
    tau      = K_p F (theta_d - theta) + K_d F (theta_d' - theta')  position loop
             + F_f [tau_f + K_f (tau_f - tau_m) + K_i int (tau_f - tau_m) dt]   force loop, tau_m = J_c^T f_m
             + g(theta)                                             FFB (gravity, Pinocchio)
             + A [K_a J_t^+ (x_r - x) + D_a (J_t^+ v_r - theta')]   arbitrary directions, held loosely

applied on the active joints only, clipped at each link's torque limit. ``F`` is the motion filter of
the mode: ``F_p = P_ap (jP_ep P_ap)^g jP_ep`` (eq. (29)) for ``west_asada`` and ``no_force``, ``P_ap``
alone (eq. (11)) for ``p_ap``, and Raibert and Craig's ``J_t^+ (I - S) J_t`` for ``selection``, whose
force filter is ``J_t^T S (J_t^T)^+`` in place of ``F_f = P_af (jP_ef P_af)^g jP_ef`` (eq. (30)).
``no_force`` switches the force loop off (no ``tau_f`` at all). ``E_p`` and ``E_f`` are the
essential variables of an :class:`~hybridviz.analysis.Settings` (the scene's by default; a student's
choice via ``Controller(..., settings=...)`` or ``set_settings`` mid-run, refused with the analysis's
reason by :func:`check_settings` when the task is impossible); ``f_c`` is always the task's force,
regulated along the chosen essential force directions. The integral term and the re-closing of
the reference are what ``notes/control.md`` found necessary for robustness; gains are per scene.

Arbitrary directions. West & Asada's arbitrary position variables "do not have to be controlled
exactly, but [...] can vary over some range". With fewer essential motions than allowable degrees of
freedom (the jig hand with only ``x`` essential: alpha = 1, dim null(J_c) = 2) ``F_p`` has rank alpha
and the allowable motions it filters out get neither stiffness nor damping: the arm turns freely about
its foot and the foot lifts off. ``A = (I - F_p) P_ap`` is the projector onto those arbitrary allowable
motions (idempotent since ``P_ap F_p = F_p`` and ``F_p^2 = F_p``; ``A F_p = 0``; and
``E_p^T J_t A = 0``: an arbitrary motion moves no essential variable). The re-closed reference carries
nothing along them (``A (theta_d - theta) = A F_p (...) = 0``), so a ``K_a A (theta_d - theta)`` term would
be damping only; the arbitrary variables are instead pulled toward the task path itself, ``x_r`` (the
start pose plus the waypoint path and offset, all three coordinates, angle wrapped), through the joint
displacement ``J_t^+ (x_r - x)`` that would reach it to first order, projected by ``A``. The gains are
``K_a = ARBITRARY_STIFFNESS K_p`` (0.05: 20 times softer than the essential loop, so the arbitrary
variables wander by millimetres where the essential ones are held to tenths) and
``D_a = sqrt(ARBITRARY_STIFFNESS) K_d``, which keeps the loop's damping ratio that of the essential
loop (zeta ~ D / sqrt(K M)). When the essential motions use every allowable degree of freedom (every
scene's default) ``A = 0`` exactly: the term is not evaluated at all, so those runs are unchanged bit for
bit. The term runs on the reference path (the fast path hands such choices to it anyway).

Closed forms (no pinv per step): with N an orthonormal basis of null(J_c) and ``B = E_p^T J_t N``
square, ``F_p = N B^-1 E_p^T J_t``; with T an orthonormal basis of the active allowable torques and
``B_f = E_f^T (J_c^T)^+ T`` square, ``F_f J_c^T w = T B_f^-1 E_f^T w``. Other shapes fall back to the
literal formulas of :mod:`hybridviz.method`.

Two paths compute the same step. The reference path (``Controller(..., fast=False)``, and whenever
``filters`` is overridden on an instance) is the one above: Pinocchio kinematics, SVDs and QR in numpy.
The fast path (the default, what ``Simulation.step`` runs) evaluates the same equations on Python floats,
because at these sizes numpy's per-call overhead, not arithmetic, is the whole cost
(``notes/control.md``, "Cost of one control step"):

- planar kinematics of the mechanism's own Pinocchio model (joint placements, RZ/PX joints, frames) on
  floats; gravity from Pinocchio;
- the structure is constant and precomputed: the virtual joints' contact-Jacobian columns ``J_cv`` do
  not depend on q (a slide along a fixed line, a pivot at the contact point), so with ``Q`` an
  orthonormal basis of ``range(J_cv)^perp`` (the wrenches that load no passive joint),
  ``null(J_c) = {y : Q^T J_cr y_r = 0, y_v = -J_cv^+ J_cr y_r}``. Then ``F_p`` (eq. (29) in its closed
  form) is ``K^-1 [0; E_p^T J_t]`` on the robot joints with the square ``K = [Q^T J_cr; E_p^T J_t]``
  (n_robot x n_robot: 3 x 3 for the jig hand), and ``F_f J_c^T w = J_c^T Q (E_f^T Q)^-1 E_f^T w``
  with the constant k3 x k3 matrix ``Q (E_f^T Q)^-1 E_f^T`` (for the jig hand: push along ``J_c^T e_y``);
- each small inverse is guarded by its 1-norm condition number (``FAST_COND_LIMIT``); past it, or for a
  mechanism, mode or choice of essential variables the closed forms do not cover (``K`` not square,
  as with one essential motion on the jig hand; ``E_f^T Q`` not square outside the grasp; essential
  directions that are not unit axes), the step runs the reference path instead.
``tests/test_control.py`` checks that both paths give the same runs on every scene and mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import mul, sub

import numpy as np
import pinocchio as pin

from hybridviz import method
from hybridviz.analysis import Settings, analyze, selection_matrix
from hybridviz.errors import HybridvizError, SettingsError
from hybridviz.mechanism import PLANAR_ROWS, Mechanism, wrap_angle

MODES = ("west_asada", "p_ap", "selection", "no_force")
DEFAULT_GAINS = {"kp": 1500.0, "kd": 30.0, "kf": 0.5, "ki": 200.0}
FAST_COND_LIMIT = 1e6
ARBITRARY_STIFFNESS = 0.05
"""K_a / K_p of the loose hold on the arbitrary allowable directions (D_a / K_d is its square root)."""
"""The fast path's closed forms run while the 1-norm condition number of each small matrix they invert
(``K``, or a Gram ``J J^T``) stays below this; beyond it the step takes the reference path (SVD, rank
tolerance). At 1e6 the two agree to about 1e-10 relative (``notes/numerics.md``)."""


@dataclass(frozen=True)
class ControlOutput:
    """One control step. n: mechanism joints, k: contacts, alpha: essential position axes."""

    tau: np.ndarray  # (n,) joint torques [N m], zeros on passive joints, after clipping
    q: np.ndarray  # (n,) measured configuration, virtual joints computed from the joint angles
    qd: np.ndarray  # (n,) measured rates, virtual rates from J_c qd = 0 (least squares)
    ee_position: np.ndarray  # (2,) [m]
    ee_angle: float  # [rad]
    ee_target: np.ndarray  # (3,) (x, y, phi) target [m, m, rad]
    essential_error: np.ndarray  # (alpha,) E_p^T (target - actual), angle wrapped
    force_target: np.ndarray  # (3k,) target contact wrench, robot on environment [N, N, N m]
    closure_residual: np.ndarray  # (3k,) (p_a - p_b, angle_a - angle_b) at the measured state
    saturated: tuple[str, ...]  # names of the joints whose torque hit the limit


def check_mode(mechanism: Mechanism, mode: str) -> None:
    """Raise HybridvizError unless `mode` is known and applies to the mechanism's scene."""
    if mode not in MODES:
        raise HybridvizError(f"unknown controller mode {mode!r}: choose one of {', '.join(MODES)}")
    if mode == "selection" and selection_matrix(mechanism, mechanism.q_start) is None:
        raise HybridvizError(
            f"mode 'selection' (Raibert-Craig) needs the constraint at the end effector (a peg in a hole "
            f"held by the end-effector link, as in scene peg_in_hole); scene {mechanism.scene.id!r} is "
            "not such a scene: use west_asada, p_ap or no_force")


class InfeasibleTaskError(SettingsError):
    """The chosen essential variables ask for a motion or a force the constraint does not allow."""


def check_settings(mechanism: Mechanism, settings: Settings, q: np.ndarray | None = None) -> None:
    """Raise InfeasibleTaskError, with the analysis's plain-words reason, unless the task is feasible.

    The essential variables of `settings` are checked at configuration `q` (n,) (default: the scene's
    start) by :func:`~hybridviz.analysis.analyze`, West & Asada (1985), eqs. (25)-(28); a malformed
    setting raises its own SettingsError there.
    """
    q = mechanism.q_start if q is None else np.asarray(q, dtype=float)
    checks = analyze(mechanism, q, np.zeros(3), settings).checks
    parts = []
    if not checks.position_feasible:
        parts.append("Position task impossible: " + checks.position_reason)
    if not checks.force_feasible:
        parts.append("Force task impossible: " + checks.force_reason)
    if parts:
        raise InfeasibleTaskError(" ".join(parts))


def _unit_axes(E: np.ndarray) -> list[int] | None:
    """Return the row index of each column of E when every column is a unit axis, else None."""
    axes = []
    for col in E.T:
        hits = np.flatnonzero(col != 0.0)
        if len(hits) != 1 or col[hits[0]] != 1.0:
            return None
        axes.append(int(hits[0]))
    return axes


def _projector(E: np.ndarray) -> np.ndarray:
    """Return the orthogonal projector onto the columns of E: E E^T for unit axes (exactly)."""
    return E @ E.T if _unit_axes(E) is not None else method.essential_projector(E)


def reference_pose(waypoints: np.ndarray, duration: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the displacement (3,) and twist (3,) of the task path at time t [s].

    The path visits the waypoints (w, 3) in order, each segment a minimum-jerk blend
    ``s = 10 u^3 - 15 u^4 + 6 u^5`` over an equal share of `duration`, then holds the last one.

    >>> d, v = reference_pose(np.array([[0.3, 0.0, 0.0]]), 3.0, 1.5)
    >>> print(np.round(d, 6) + 0.0, np.round(v, 6) + 0.0)
    [0.15 0.   0.  ] [0.1875 0.     0.    ]
    """
    w = len(waypoints)
    T = duration / w
    if t >= duration:
        return waypoints[-1].copy(), np.zeros(3)
    i = int(t // T)
    u = (t - i * T) / T
    start = waypoints[i - 1] if i > 0 else np.zeros(3)
    delta = waypoints[i] - start
    s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    ds = 30.0 * u * u * (1.0 - u) ** 2 / T
    return start + s * delta, ds * delta


def _reference_pose_floats(waypoints: list, duration: float, t: float) -> tuple[list, list]:
    """:func:`reference_pose` on lists of floats (the same operations, so the same numbers)."""
    w = len(waypoints)
    T = duration / w
    if t >= duration:
        return list(waypoints[-1]), [0.0, 0.0, 0.0]
    i = int(t // T)
    u = (t - i * T) / T
    start = waypoints[i - 1] if i > 0 else (0.0, 0.0, 0.0)
    end = waypoints[i]
    s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    ds = 30.0 * u * u * (1.0 - u) ** 2 / T
    delta = [end[0] - start[0], end[1] - start[1], end[2] - start[2]]
    return ([start[0] + s * delta[0], start[1] + s * delta[1], start[2] + s * delta[2]],
            [ds * delta[0], ds * delta[1], ds * delta[2]])


# ------------------------------------------------------------------------- small algebra on floats
def _inverse(A: list) -> tuple[list | None, float]:
    """Return (A^-1, 1-norm condition number) of a small square matrix given as a list of rows.

    Closed forms up to 3 x 3, Gauss-Jordan with partial pivoting above; (None, inf) when singular.
    """
    n = len(A)
    if n == 1:
        a = A[0][0]
        return ([[1.0 / a]], 1.0) if a != 0.0 else (None, math.inf)
    if n == 2:
        (a, b), (c, d) = A
        det = a * d - b * c
        if det == 0.0:
            return None, math.inf
        X = [[d / det, -b / det], [-c / det, a / det]]
        cond = (max(abs(a) + abs(c), abs(b) + abs(d)) * max(abs(d) + abs(c), abs(b) + abs(a)) / abs(det))
        return X, (cond if cond == cond else math.inf)
    if n == 3:
        (a, b, c), (d, e, f), (g, h, i) = A
        c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * c0 + b * c1 + c * c2
        if det == 0.0:
            return None, math.inf
        r = 1.0 / det
        X = [[c0 * r, (c * h - b * i) * r, (b * f - c * e) * r],
             [c1 * r, (a * i - c * g) * r, (c * d - a * f) * r],
             [c2 * r, (b * g - a * h) * r, (a * e - b * d) * r]]
        (u, v, w), (x, y, z), (o, p, s) = X
        cond = (max(abs(a) + abs(d) + abs(g), abs(b) + abs(e) + abs(h), abs(c) + abs(f) + abs(i))
                * max(abs(u) + abs(x) + abs(o), abs(v) + abs(y) + abs(p), abs(w) + abs(z) + abs(s)))
        return X, (cond if cond == cond else math.inf)
    W = [list(row) + [1.0 if j == k else 0.0 for j in range(n)] for k, row in enumerate(A)]
    for k in range(n):
        p, best = k, abs(W[k][k])
        for r in range(k + 1, n):
            v = abs(W[r][k])
            if v > best:
                p, best = r, v
        if best == 0.0:
            return None, math.inf
        W[k], W[p] = W[p], W[k]
        inv = 1.0 / W[k][k]
        pivot = [v * inv for v in W[k][k:]]  # columns before k are zero in the pivot row
        W[k][k:] = pivot
        for r in range(n):
            if r != k:
                row = W[r]
                m = row[k]
                if m != 0.0:
                    row[k:] = [v - m * pv for v, pv in zip(row[k:], pivot)]
    X = [row[n:] for row in W]
    cond = max(sum(map(abs, col)) for col in zip(*A)) * max(sum(map(abs, col)) for col in zip(*X))
    return X, (cond if cond == cond else math.inf)


def _gram_inverse(J: list) -> tuple[list | None, float]:
    """Return ((J J^T)^-1, its condition number) for J given as a list of rows."""
    return _inverse([[sum(map(mul, ri, rj)) for rj in J] for ri in J])


def _matvec(A: list, x: list) -> list:
    return [sum(map(mul, row, x)) for row in A]


def _combine(coefficients, rows: list) -> list:
    """Return sum_k c_k rows[k] (rows of equal length) for (k, c_k) pairs, or coefficient lists."""
    out = None
    for k, c in coefficients:
        r = rows[k]
        out = [c * v for v in r] if out is None else [o + c * v for o, v in zip(out, r)]
    return out if out is not None else [0.0] * len(rows[0])


def _tmatvec(A: list, x: list, n: int) -> list:
    """Return A^T x for A given as rows of length n."""
    out = [0.0] * n
    for row, xi in zip(A, x):
        if xi != 0.0:
            out = [o + a * xi for o, a in zip(out, row)]
    return out


def _se2_of(M: pin.SE3) -> tuple[float, float, float, float]:
    """Return (x, y, cos, sin) of a planar placement; raise _NotCovered for any other."""
    t, R = M.translation, M.rotation
    if abs(t[2]) > 1e-12 or abs(R[2, 2] - 1.0) > 1e-12 or max(abs(R[0, 2]), abs(R[1, 2]), abs(R[2, 0]),
                                                            abs(R[2, 1])) > 1e-12:
        raise _NotCovered("a placement is not planar")
    return float(t[0]), float(t[1]), float(R[0, 0]), float(R[1, 0])


def _split_h(K: list, EJ: list, ee_cols: list, rest: list) -> list | None:
    """Return H = the last alpha columns of [K; EJ]^-1 by blocks (see ``Controller._split_for``), or None
    when a block is singular or [K; EJ] is past FAST_COND_LIMIT (1-norm condition, from the blocks)."""
    C_inv, _ = _inverse([[row[k] for k in ee_cols] for row in EJ])
    R_inv, _ = _inverse([[row[k] for k in rest] for row in K])
    if C_inv is None or R_inv is None:
        return None
    C_cols = list(zip(*C_inv))
    AC = [[sum(map(mul, [row[k] for k in ee_cols], col)) for col in C_cols] for row in K]  # A_e C^-1
    AC_cols = list(zip(*AC))
    lower = [[-sum(map(mul, r, col)) for col in AC_cols] for r in R_inv]  # -A_r^-1 A_e C^-1
    # 1-norm condition of [K; EJ] (EJ is zero off ee_cols) from its blocks and those of its inverse.
    norm = max([sum([abs(row[j]) for row in K]) for j in rest]
               + [sum([abs(row[j]) for row in K]) + sum([abs(row[j]) for row in EJ]) for j in ee_cols])
    norm_inv = max([sum(map(abs, col)) for col in zip(*R_inv)]
                   + [sum(map(abs, c)) + sum(map(abs, l)) for c, l in zip(C_cols, zip(*lower))])
    if norm * norm_inv > FAST_COND_LIMIT:
        return None
    H = [None] * (len(ee_cols) + len(rest))
    for k, row in zip(ee_cols, C_inv):
        H[k] = row
    for k, row in zip(rest, lower):
        H[k] = row
    return H


class _NotCovered(Exception):
    """The fast path's closed forms do not cover this mechanism or mode (the reference path runs)."""


class _PlanarKinematics:
    """Forward kinematics and frame Jacobians of a planar Pinocchio model (RZ and PX joints) on floats.

    Joint j's world pose is (x, y, cos, sin) after its motion; an RZ column at point p is
    ``(-(p_y - y_j), p_x - x_j, 1)``, a PX column its world axis ``(cos, sin, 0)``: Pinocchio's
    ``LOCAL_WORLD_ALIGNED`` rows [0, 1, 5].
    """

    def __init__(self, model: pin.Model):
        self.joints = []  # (parent index or -1, x, y, cos, sin, revolute)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            kind = jm.shortname()
            if kind not in ("JointModelRZ", "JointModelPX") or jm.idx_q != j - 1 or jm.idx_v != j - 1:
                raise _NotCovered(f"joint {model.names[j]} is not a planar RZ/PX joint in column order")
            self.joints.append((model.parents[j] - 1, *_se2_of(model.jointPlacements[j]),
                                kind == "JointModelRZ"))
        self.model = model
    def frame(self, fid: int) -> tuple[int, tuple[float, float, float, float], list[int]]:
        """Return (parent joint index, placement (x, y, cos, sin), support joints from the root)."""
        f = self.model.frames[fid]
        j = f.parentJoint - 1
        chain = []
        k = j
        while k >= 0:
            chain.append(k)
            k = self.joints[k][0]
        return j, _se2_of(f.placement), chain[::-1]

    def poses(self, q: list, lo: int, hi: int, out: list) -> None:
        """Fill out[j] = (x, y, cos, sin) for joints lo <= j < hi (parents already done)."""
        joints = self.joints
        cos, sin = math.cos, math.sin
        for j in range(lo, hi):
            p, px, py, pc, ps, revolute = joints[j]
            if p < 0:
                x, y, c, s = px, py, pc, ps
            else:
                X, Y, C, S = out[p]
                x, y = X + C * px - S * py, Y + S * px + C * py
                c, s = C * pc - S * ps, S * pc + C * ps
            v = q[j]
            if revolute:
                cq, sq = cos(v), sin(v)
                c, s = c * cq - s * sq, s * cq + c * sq
            else:
                x, y = x + v * c, y + v * s
            out[j] = (x, y, c, s)


class Controller:
    """The hybrid controller of one mechanism; holds the reference and the force integral.

    Not thread-safe (its own Pinocchio data). `update` is the only per-step call. ``fast=False`` keeps
    every step on the reference path (see the module docstring); so does overriding ``filters`` on an
    instance, since only the reference path calls it.
    """

    OFFSET_SPEED = 0.5  # a student's target drag is followed at most this fast [m/s or rad/s]

    def __init__(self, mechanism: Mechanism, mode: str = "west_asada", *, settings: Settings | None = None,
                 fast: bool = True):
        check_mode(mechanism, mode)
        if settings is not None:
            check_settings(mechanism, settings)
        scene = mechanism.scene
        self.mechanism = mechanism
        self.scene = scene
        self.mode = mode
        self.dt = scene.dt
        gains = {**DEFAULT_GAINS, **{k: v for k, v in scene.control.items() if k in DEFAULT_GAINS}}
        self.kp, self.kd, self.kf, self.ki = gains["kp"], gains["kd"], gains["kf"], gains["ki"]
        self.model = mechanism.model.copy()
        self.model.gravity = pin.Motion(np.array([scene.gravity[0], scene.gravity[1], 0.0, 0.0, 0.0, 0.0]))
        self.data = self.model.createData()
        n, k3 = mechanism.n, 3 * mechanism.n_contacts
        self.n = n
        self.active = mechanism.active.copy()
        self.passive = ~self.active
        self.limits = np.full(n, np.inf)
        names = [j.name for j in mechanism.joints]
        self.joint_names = names
        i = 0
        for robot in scene.robots:
            for link in robot.links:
                self.limits[i] = link.torque_limit
                i += 1
        self.n_robot = i  # robot joints come first in column order
        # Allowable degrees of freedom: dim null(J_c) at the start (constant off singularities).
        _, J_c0 = mechanism.jacobians(mechanism.q_start)
        sv = np.linalg.svd(J_c0, compute_uv=False)
        self.n_allowable = n - int(np.count_nonzero(sv > 1e-10 * max(sv[0], 1.0)))
        self._set_essential(settings if settings is not None else Settings.from_scene(scene))
        self._ee = self.model.getFrameId("end_effector")
        self._fa = [self.model.getFrameId(f"{c.name}/a") for c in scene.contacts]
        self._fb = [self.model.getFrameId(f"{c.name}/b") for c in scene.contacts]
        # Virtual joints per contact: (contact index, slide column, pivot column or None, line point,
        # direction, line angle).
        self._virtual = []
        col = {name: c for c, name in enumerate(names)}
        self._v_c = np.zeros(k3)
        for ci, contact in enumerate(scene.contacts):
            if contact.type == "grasp":
                continue
            feature = scene.feature(contact.feature)
            d = np.array(feature.direction)
            pivot = col.get(f"{contact.name}_pivot")
            self._virtual.append((ci, col[f"{contact.name}_slide"], pivot, np.array(feature.point), d,
                                  math.atan2(d[1], d[0])))
            v = np.array(feature.velocity)
            if contact.type == "surface":  # a frictionless surface moves the foot only along its normal
                normal = np.array([-d[1], d[0]])
                v = normal * float(normal @ v)
            self._v_c[3 * ci:3 * ci + 2] = v
        self._virtual_cols = np.flatnonzero(self.passive & np.array([j.virtual for j in mechanism.joints]))
        self._robot_cols = np.arange(self.n_robot)
        self._planar = list(PLANAR_ROWS)
        self._I_minus_S = selection_matrix(mechanism, mechanism.q_start)
        self._waypoints = np.array(scene.task.waypoints, dtype=float)
        self._force = np.array(scene.task.force, dtype=float)
        self.fast = fast
        self._fast = None  # the fast path's precomputed structure, or None
        self.fast_note = "fast path off (fast=False)"
        if fast:
            try:
                self._fast = self._prepare_fast()
                self.fast_note = "fast path on"
            except _NotCovered as why:
                self._fast = None
                self.fast_note = f"reference path: {why}"
        self._fast_mode = self._fast_mode_for(mode)
        self.reset()

    def _set_essential(self, settings: Settings) -> None:
        """Take the essential variables of `settings`: E_p (3, alpha), E_f (3k, beta) and what follows."""
        k3 = 3 * self.mechanism.n_contacts
        self.settings = settings
        self.E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
        self.E_f = np.array(settings.essential_force, dtype=float).reshape(-1, k3).T
        self._wP_ep, self._wP_ef = _projector(self.E_p), _projector(self.E_f)
        # Unit axes: the fast path picks rows; general directions take the reference path (E_p^T).
        self.essential_axes = _unit_axes(self.E_p)

    def set_settings(self, settings: Settings, q: np.ndarray | None = None) -> None:
        """Build the filters from the essential variables of `settings` from the next step on.

        The task force stays the scene's; it is regulated along the new essential force directions.
        Raises InfeasibleTaskError (the analysis's reason, checked at configuration `q` (n,), default
        the start) or SettingsError, and then nothing changes. The reference, the force integral and
        the target offset carry over.
        """
        check_settings(self.mechanism, settings, q)
        self._set_essential(settings)
        if self._fast is not None:
            self._fast.update(self._fast_force(self._fast["Q"], self._fast["nv"]))
        self._fast_mode = self._fast_mode_for(self.mode)

    # ------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """Return the reference, the force integral and the target offset to the start."""
        q0 = self.mechanism.q_start
        self._theta_d = q0.tolist()
        self._integral = [0.0] * (3 * self.mechanism.n_contacts)
        self._offset = [0.0, 0.0, 0.0]
        self._applied = [0.0, 0.0, 0.0]
        self._x0 = None
        self._first = True

    @property
    def theta_d(self) -> np.ndarray:
        """The reference configuration (n,)."""
        return np.array(self._theta_d)

    @property
    def integral(self) -> np.ndarray:
        """The force error integral (3k,) [N s, N s, N m s]."""
        return np.array(self._integral)

    @property
    def offset(self) -> np.ndarray:
        """The requested target offset (3,)."""
        return np.array(self._offset)

    @property
    def applied_offset(self) -> np.ndarray:
        """The part of the target offset already applied (3,) (it follows at most OFFSET_SPEED)."""
        return np.array(self._applied)

    def set_mode(self, mode: str) -> None:
        """Switch the controller mode (raises HybridvizError where it does not apply)."""
        check_mode(self.mechanism, mode)
        self.mode = mode
        self._fast_mode = self._fast_mode_for(mode)

    def set_target_offset(self, offset) -> None:
        """Set an extra end-effector displacement (3,) (dx, dy, dphi) added to the task target."""
        offset = np.asarray(offset, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise HybridvizError(f"a target offset must be 3 finite numbers (dx, dy, dphi), got {offset!r}")
        self._offset = offset.tolist()

    # ------------------------------------------------------------------------------- kinematics
    def measure(self, theta: np.ndarray, theta_dot: np.ndarray):
        """Return (q, qd, J_t, J_c) at the measured robot joint state (n_robot,) each."""
        model, data = self.model, self.data
        q = self.theta_d
        q[:self.n_robot] = theta
        if self._virtual:
            pin.framesForwardKinematics(model, data, q)
            for ci, slide, pivot, point, d, line_angle in self._virtual:
                M = data.oMf[self._fa[ci]]
                p = M.translation
                q[slide] = (p[0] - point[0]) * d[0] + (p[1] - point[1]) * d[1]
                if pivot is not None:
                    q[pivot] = wrap_angle(math.atan2(M.rotation[1, 0], M.rotation[0, 0]) - line_angle)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        P = self._planar
        J_t = pin.getFrameJacobian(model, data, self._ee, pin.LOCAL_WORLD_ALIGNED)[P]
        k3 = 3 * len(self._fa)
        J_c = np.empty((k3, self.n))
        for i, (fa, fb) in enumerate(zip(self._fa, self._fb)):
            J_c[3 * i:3 * i + 3] = (pin.getFrameJacobian(model, data, fa, pin.LOCAL_WORLD_ALIGNED)
                                    - pin.getFrameJacobian(model, data, fb, pin.LOCAL_WORLD_ALIGNED))[P]
        qd = np.zeros(self.n)
        qd[:self.n_robot] = theta_dot
        if len(self._virtual_cols):
            Jv = J_c[:, self._virtual_cols]
            rhs = -J_c[:, :self.n_robot] @ theta_dot
            qd[self._virtual_cols] = np.linalg.solve(Jv.T @ Jv, Jv.T @ rhs)
        return q, qd, J_t, J_c

    def _residual(self) -> np.ndarray:
        data = self.data
        out = np.empty(3 * len(self._fa))
        for i, (fa, fb) in enumerate(zip(self._fa, self._fb)):
            Ma, Mb = data.oMf[fa], data.oMf[fb]
            out[3 * i:3 * i + 2] = Ma.translation[:2] - Mb.translation[:2]
            out[3 * i + 2] = wrap_angle(math.atan2(Ma.rotation[1, 0], Ma.rotation[0, 0])
                                        - math.atan2(Mb.rotation[1, 0], Mb.rotation[0, 0]))
        return out

    # ---------------------------------------------------------------------------------- filters
    def filters(self, J_t: np.ndarray, J_c: np.ndarray):
        """Return (F, J_t^+, J_c^+, force_map) for the mode at one configuration.

        F: (n, n) motion filter; J_t^+: (n, 3); J_c^+: (n, 3k); force_map: (n, 3k) the matrix that
        takes a commanded contact wrench w to the filtered torque (F_f J_c^T w), or None (no_force).
        """
        U, s, Vt = np.linalg.svd(J_c)
        r = int(np.count_nonzero(s > 1e-10 * max(s[0], 1.0)))
        N = Vt[r:].T  # (n, n - r) orthonormal basis of null(J_c)
        J_c_pinv = (Vt[:r].T / s[:r]) @ U[:, :r].T
        J_t_pinv = J_t.T @ np.linalg.inv(J_t @ J_t.T)
        mode = self.mode
        if mode == "p_ap":
            F = N @ N.T
        elif mode == "selection":
            F = J_t_pinv @ self._I_minus_S @ J_t
        else:
            EJ = self.E_p.T @ J_t
            B = EJ @ N
            if B.shape[0] == B.shape[1]:
                F = N @ np.linalg.solve(B, EJ)
            else:
                P_ap = N @ N.T
                F = method.filter_matrix(P_ap, method.joint_essential_motion(J_t, self._wP_ep))
        if mode == "no_force":
            return F, J_t_pinv, J_c_pinv, None
        if mode == "selection":
            S = np.eye(3) - self._I_minus_S
            return F, J_t_pinv, J_c_pinv, J_t.T @ S
        C = J_c.T  # (n, 3k)
        if np.any(self.passive):
            _, sp, Vtp = np.linalg.svd(C[self.passive])
            rp = int(np.count_nonzero(sp > 1e-10 * max(sp[0], 1.0)))
            W = Vtp[rp:].T  # wrenches that load no passive joint
        else:
            W = np.eye(C.shape[1])
        T, _ = np.linalg.qr(C @ W)
        C_pinv = J_c_pinv.T  # (3k, n)
        B_f = self.E_f.T @ C_pinv @ T
        if B_f.shape[0] == B_f.shape[1]:
            force_map = T @ np.linalg.solve(B_f, self.E_f.T)
        else:
            P_af_active = T @ T.T
            jP_ef = C @ self._wP_ef @ C_pinv
            force_map = method.filter_matrix(P_af_active, jP_ef) @ C
        return F, J_t_pinv, J_c_pinv, force_map

    def arbitrary_filter(self, J_c: np.ndarray, F: np.ndarray) -> np.ndarray | None:
        """Return A = (I - F_p) P_ap (n, n), the projector onto the arbitrary allowable motions, or None.

        None (nothing to hold) unless the mode filters with F_p (west_asada, no_force) and the
        essential motions are fewer than the allowable degrees of freedom; then A = 0 exactly and the
        term is skipped, so the default runs are untouched. F is the mode's F_p at this configuration.
        """
        if self.mode not in ("west_asada", "no_force") or self.E_p.shape[1] >= self.n_allowable:
            return None
        _, s, Vt = np.linalg.svd(J_c)
        r = int(np.count_nonzero(s > 1e-10 * max(s[0], 1.0)))
        N = Vt[r:].T
        P_ap = N @ N.T
        return P_ap - F @ P_ap

    # ------------------------------------------------------------------------------------- step
    def update(self, t: float, theta: np.ndarray, theta_dot: np.ndarray, f_measured: np.ndarray,
               in_contact: bool) -> ControlOutput:
        """Return the torques for the measured state at time t [s].

        theta, theta_dot: (n_robot,) robot joint angles [rad] and rates [rad/s]. f_measured: (3k,)
        the contact wrench sensor (robot on environment). in_contact: False once the sensor says the
        contact has lifted off (the force integral is then frozen).
        """
        if self._fast_mode is None or "filters" in self.__dict__:
            return self._update_reference(t, theta, theta_dot, f_measured, in_contact)
        (tau, q, qd, ee_x, ee_y, ee_a, target, err, f_target, residual,
         saturated) = self.step_values(t, np.asarray(theta, dtype=float).tolist(),
                                       np.asarray(theta_dot, dtype=float).tolist(),
                                       np.asarray(f_measured, dtype=float).tolist(), in_contact)
        return ControlOutput(
            tau=np.array(tau), q=np.array(q), qd=np.array(qd), ee_position=np.array([ee_x, ee_y]),
            ee_angle=ee_a, ee_target=np.array(target), essential_error=np.array(err),
            force_target=np.array(f_target), closure_residual=np.array(residual), saturated=saturated)

    def _update_reference(self, t, theta, theta_dot, f_measured, in_contact) -> ControlOutput:
        """The reference step: Pinocchio kinematics, :meth:`filters` (SVD, QR), numpy throughout."""
        dt = self.dt
        q, qd, J_t, J_c = self.measure(theta, theta_dot)
        data = self.data
        M_ee = data.oMf[self._ee]
        ee_p = M_ee.translation[:2].copy()
        ee_a = math.atan2(M_ee.rotation[1, 0], M_ee.rotation[0, 0])
        residual = self._residual()
        if self._x0 is None:
            self._x0 = [float(ee_p[0]), float(ee_p[1]), ee_a]

        F, J_t_pinv, J_c_pinv, force_map = self.filters(J_t, J_c)
        disp, v_r = reference_pose(self._waypoints, self.scene.task.duration, t)
        applied = self.applied_offset
        step = np.clip(self.offset - applied, -self.OFFSET_SPEED * dt, self.OFFSET_SPEED * dt)
        applied = applied + step
        self._applied = applied.tolist()
        v_r = v_r + step / dt
        target = np.array(self._x0) + disp + applied

        # Reference: re-close on the constraint, then integrate the filtered trajectory (FFA).
        theta_d = q + F @ (self.theta_d - q)
        theta_d_dot = F @ (J_t_pinv @ v_r)
        if np.any(self._v_c):
            theta_d_dot = theta_d_dot + J_c_pinv @ self._v_c
        theta_d = theta_d + theta_d_dot * dt
        self._theta_d = theta_d.tolist()

        tau = self.kp * (F @ (theta_d - q)) + self.kd * (F @ (theta_d_dot - qd))
        A = self.arbitrary_filter(J_c, F)
        if A is not None:  # hold the arbitrary allowable directions loosely near the task path
            error_pose = target - np.array([ee_p[0], ee_p[1], ee_a])
            error_pose[2] = wrap_angle(error_pose[2])
            k_a = ARBITRARY_STIFFNESS * self.kp
            d_a = math.sqrt(ARBITRARY_STIFFNESS) * self.kd
            tau = tau + A @ (k_a * (J_t_pinv @ error_pose) + d_a * (J_t_pinv @ v_r - qd))
        f_target = self._force.copy()
        if force_map is not None:
            if self._first:
                f_measured = f_target  # no reading yet: start from the target, not from a transient
            error = f_target - f_measured
            integral = self.integral
            if in_contact:
                integral = integral + error * dt
                self._integral = integral.tolist()
            tau = tau + force_map @ (f_target + self.kf * error + self.ki * integral)
        self._first = False
        tau = tau + pin.computeGeneralizedGravity(self.model, data, q)
        tau[self.passive] = 0.0
        clipped = np.clip(tau, -self.limits, self.limits)
        saturated = tuple(self.joint_names[i] for i in np.flatnonzero(clipped != tau))

        error_pose = target - np.array([ee_p[0], ee_p[1], ee_a])
        error_pose[2] = wrap_angle(error_pose[2])
        axes = self.essential_axes
        return ControlOutput(
            tau=clipped, q=q, qd=qd, ee_position=ee_p, ee_angle=ee_a, ee_target=target,
            essential_error=error_pose[axes] if axes is not None else self.E_p.T @ error_pose,
            force_target=f_target,
            closure_residual=residual, saturated=saturated,
        )

    # -------------------------------------------------------------------------------- fast path
    def _prepare_fast(self) -> dict:
        """Precompute what the fast path needs; raise _NotCovered where its closed forms do not apply."""
        mech = self.mechanism
        nr, n, k3 = self.n_robot, self.n, 3 * mech.n_contacts
        virtual = [j.virtual for j in mech.joints]
        if any(virtual[:nr]) or not all(virtual[nr:]):
            raise _NotCovered("robot joints do not come first")
        if not np.array_equal(self.passive, np.array(virtual)):
            raise _NotCovered("a robot joint is passive")
        kin = _PlanarKinematics(self.model)
        ee = kin.frame(self._ee)
        fa = [kin.frame(f) for f in self._fa]
        fb = [kin.frame(f) for f in self._fb]
        for j, _, chain in [ee, *fa]:
            if j >= nr or any(k >= nr for k in chain):
                raise _NotCovered("a robot frame hangs on a virtual joint")
        for j, (x, y, _, _), chain in fb:
            if j < nr:
                if any(k >= nr for k in chain):
                    raise _NotCovered("a grasp frame hangs on a virtual joint")
                continue
            # A virtual chain: a slide on a fixed line from the universe, optionally a pivot at its
            # origin, the contact frame at the last joint's origin. Then J_cv does not depend on q.
            revolute = [kin.joints[k][5] for k in chain]
            placements_ok = all(kin.joints[k][1] == 0.0 and kin.joints[k][2] == 0.0 for k in chain[1:])
            if (any(k < nr for k in chain) or revolute[0] or not all(revolute[1:]) or len(chain) > 2
                    or not placements_ok or (x, y) != (0.0, 0.0) or kin.joints[chain[0]][0] != -1):
                raise _NotCovered("a virtual chain is not a slide with an optional pivot")
        nv = n - nr
        # Constant J_cv (k3, nv) and its pseudo-inverse; Q: orthonormal basis of range(J_cv)^perp.
        q0 = mech.q_start.tolist()
        poses = [None] * n
        kin.poses(q0, 0, n, poses)
        J_cv = np.zeros((k3, nv))
        for i, (j, _, chain) in enumerate(fb):
            if j < nr:
                continue
            for k in chain:
                x, y, c, s = poses[k]
                J_cv[3 * i:3 * i + 3, k - nr] = (0.0, 0.0, -1.0) if kin.joints[k][5] else (-c, -s, 0.0)
        if nv:
            U, sv, _ = np.linalg.svd(J_cv)
            if int(np.count_nonzero(sv > 1e-10 * max(sv[0], 1.0))) != nv:
                raise _NotCovered("the virtual joints are not independent")
            Q = U[:, nv:]
            L_v = np.linalg.solve(J_cv.T @ J_cv, J_cv.T)
        else:
            Q = np.eye(k3)
            L_v = np.zeros((0, k3))
        m = Q.shape[1]

        def sparse_rows(A):
            return [[(k, float(v)) for k, v in enumerate(row) if v != 0.0] for row in A]

        def spec(frame):
            """(joint, x, y, cos, sin, robot chain): chain None when it is every robot joint, all RZ."""
            j, placement, chain = frame
            robot = [(k, kin.joints[k][5]) for k in chain if k < nr]
            if [k for k, _ in robot] == list(range(nr)) and all(r for _, r in robot):
                robot = None
            return (j, *placement, robot)

        fast = {
            "kin": kin, "ee": ee, "fa": fa, "fb": fb, "nv": nv, "m": m, "k3": k3,
            "ee_spec": spec(ee), "fa_specs": [spec(f) for f in fa], "fb_specs": [spec(f) for f in fb],
            "virtual_specs": [(ci, slide, pivot, float(p[0]), float(p[1]), float(d[0]), float(d[1]),
                               math.cos(angle), math.sin(angle))
                              for ci, slide, pivot, p, d, angle in self._virtual],
            "Q_rows": sparse_rows(Q.T), "L_v": L_v.tolist(), "L_v_rows": sparse_rows(L_v),
            "L_v_pick": ([row[0] for row in sparse_rows(L_v)]
                         if nv and all(len(row) == 1 for row in sparse_rows(L_v)) else None),
            "J_cv": J_cv.tolist(), "Q": Q,
            **self._fast_force(Q, nv), "limits": self.limits.tolist(),
            "lowest_limit": float(np.min(self.limits[:nr])),
            "waypoints": [tuple(map(float, w)) for w in self._waypoints], "force": self._force.tolist(),
            "v_c": self._v_c.tolist() if np.any(self._v_c) else None,
            "virtual": [(ci, slide, pivot, float(p[0]), float(p[1]), float(d[0]), float(d[1]), angle)
                        for ci, slide, pivot, p, d, angle in self._virtual],
            "I_minus_S": None if self._I_minus_S is None else self._I_minus_S.tolist(),
        }
        # Self-check against Pinocchio at the start configuration.
        self._fast = fast
        J_t_ref, J_c_ref = mech.jacobians(mech.q_start)
        Jt, Jc, *_ = self._kinematics(list(q0))
        full_c = [rc + rv for rc, rv in zip(Jc, fast["J_cv"])]
        if (not np.allclose(np.array(Jt), J_t_ref[:, :nr], atol=1e-9)
                or not np.allclose(np.array(full_c).reshape(k3, n), J_c_ref, atol=1e-9)):
            raise _NotCovered("the planar kinematics do not reproduce Pinocchio's Jacobians")
        return fast

    def _fast_force(self, Q: np.ndarray, nv: int) -> dict:
        """Return the fast path's force filter for the current E_f (Q: basis of range(J_cv)^perp).

        Square B_f = E_f^T Q: F_f J_c^T w = J_c^T M_f w with the constant M_f = Q B_f^-1 E_f^T (no
        essential force: M_f = 0). No passive joints and fewer essential forces than contact rows (the
        grasp): eq. (30) reduces to F_f J_c^T w = J_c^T G^-1 E_f (E_f^T G^-1 E_f)^-1 E_f^T w, G = J_c J_c^T
        (per step). Anything else: M_f None and not force_gram (the reference path).
        """
        k3 = Q.shape[0]
        M_f, force_gram = None, False
        B = self.E_f.T @ Q
        if B.shape[0] == 0:
            M_f = [[] for _ in range(k3)]
        elif B.shape[0] == B.shape[1] and np.linalg.cond(B) < FAST_COND_LIMIT:
            M_f = [[(k, float(v)) for k, v in enumerate(row) if v != 0.0]
                   for row in Q @ np.linalg.solve(B, self.E_f.T)]
        elif (nv == 0 and 0 < B.shape[0] < B.shape[1]
              and np.allclose(self.E_f.T @ self.E_f, np.eye(B.shape[0]))):
            force_gram = True
        return {"M_f": M_f, "M_f_nonzero": [(k, row) for k, row in enumerate(M_f or []) if row],
                "force_gram": force_gram, "E_f_cols": self.E_f.T.tolist()}

    def _fast_mode_for(self, mode: str) -> str | None:
        """Return `mode` if the fast path covers it for this mechanism, else None (and set the split)."""
        self._k_split = self._split_for()
        return self._fast_mode_for_(mode)

    def _split_for(self) -> tuple | None:
        """Return (ee columns, other columns) when K = [Q^T J_cr; E_p^T J_t] is block-triangular, else None.

        E_p^T J_t has non-zero columns only on the end effector's chain (robot a in a grasp). When that
        chain has alpha joints and the others number m, K with its columns so ordered is
        [[A_e, A_r], [C, 0]] with square C (alpha x alpha) and A_r (m x m), and the columns of K^-1 that
        F_p needs are H = [C^-1; -A_r^-1 A_e C^-1]: two 3 x 3 inverses instead of a 6 x 6 one.
        """
        fast = self._fast
        if fast is None or self.essential_axes is None:
            return None
        chain = fast["ee_spec"][5]
        if chain is None:
            return None
        ee_cols = sorted(k for k, _ in chain)
        rest = [k for k in range(self.n_robot) if k not in ee_cols]
        if len(ee_cols) != len(self.essential_axes) or len(rest) != fast["m"] or len(rest) > 3 or len(ee_cols) > 3:
            return None
        return ee_cols, rest

    def _fast_mode_for_(self, mode: str) -> str | None:
        fast = self._fast
        if fast is None or self.essential_axes is None:
            return None
        if mode in ("west_asada", "no_force") and fast["m"] + len(self.essential_axes) != self.n_robot:
            return None
        if mode in ("west_asada", "p_ap") and fast["M_f"] is None and not fast["force_gram"]:
            return None
        if mode == "selection" and fast["I_minus_S"] is None:
            return None
        return mode

    def _kinematics(self, q: list):
        """Fill the virtual joints of q (n,) from the robot joints; return (J_t, J_c, ee, residual).

        J_t (3 rows of n_robot) and J_c (3k rows of n_robot) are the robot columns (J_t has no other
        non-zero ones; J_c's virtual columns are the constant J_cv); ee = (x, y, cos, sin).
        """
        fast = self._fast
        nr, n = self.n_robot, self.n
        poses = [None] * n
        poses_of = fast["kin"].poses
        poses_of(q, 0, nr, poses)

        def jacobian(chain, px, py):
            """Robot columns (3 rows of n_robot) of a frame's Jacobian at its origin (px, py)."""
            if chain is None:  # every robot joint, all revolute
                return ([poses[k][1] - py for k in range(nr)], [px - poses[k][0] for k in range(nr)],
                        [1.0] * nr)
            jx, jy, jw = [0.0] * nr, [0.0] * nr, [0.0] * nr
            for k, revolute in chain:
                x, y, c, s = poses[k]
                if revolute:
                    jx[k], jy[k], jw[k] = y - py, px - x, 1.0
                else:
                    jx[k], jy[k] = c, s
            return jx, jy, jw

        pa = []
        for j, fx, fy, fc, fs, _ in fast["fa_specs"]:
            x, y, c, s = poses[j]
            pa.append((x + c * fx - s * fy, y + s * fx + c * fy, c * fc - s * fs, s * fc + c * fs))
        for ci, slide, pivot, lx, ly, dx, dy, cl, sl in fast["virtual_specs"]:
            x, y, c, s = pa[ci]
            q[slide] = (x - lx) * dx + (y - ly) * dy
            if pivot is not None:  # wrap(angle_a - line angle)
                q[pivot] = math.atan2(s * cl - c * sl, c * cl + s * sl)
        if n > nr:
            poses_of(q, nr, n, poses)
        j, fx, fy, fc, fs, chain = fast["ee_spec"]
        x, y, c, s = poses[j]
        ee = (x + c * fx - s * fy, y + s * fx + c * fy, c * fc - s * fs, s * fc + c * fs)
        J_t = list(jacobian(chain, ee[0], ee[1]))
        J_c = []
        residual = []
        for (_, _, _, _, _, chain_a), (j, fx, fy, fc, fs, chain_b), p_a in zip(fast["fa_specs"],
                                                                            fast["fb_specs"], pa):
            x, y, c, s = poses[j]
            xb, yb, cb, sb = x + c * fx - s * fy, y + s * fx + c * fy, c * fc - s * fs, s * fc + c * fs
            xa, ya, ca, sa = p_a
            ja = jacobian(chain_a, xa, ya)
            if j < nr:  # a grasp: branch b is the other robot
                jb = jacobian(chain_b, xb, yb)
                ja = [[u - v for u, v in zip(ra, rb)] for ra, rb in zip(ja, jb)]
            J_c.extend(ja)
            residual += [xa - xb, ya - yb, math.atan2(sa * cb - ca * sb, ca * cb + sa * sb)]
        return J_t, J_c, ee, residual

    def step_values(self, t: float, theta: list, theta_dot: list, f_measured: list, in_contact: bool):
        """One control step on floats: what :meth:`update` returns, as lists and floats.

        Returns (tau, q, qd, ee_x, ee_y, ee_angle, ee_target, essential_error, force_target,
        closure_residual, saturated). Runs the reference path where the fast one does not apply (a
        mode or mechanism it does not cover, an ill-conditioned configuration).
        """
        mode = self._fast_mode
        if mode is None or "filters" in self.__dict__:
            return self._values_of(self._update_reference(t, np.array(theta), np.array(theta_dot),
                                                          np.array(f_measured), in_contact))
        fast = self._fast
        nr, n, dt = self.n_robot, self.n, self.dt
        nv, k3 = fast["nv"], fast["k3"]
        q = self._theta_d[:]
        q[:nr] = theta
        J_t, J_c, ee, residual = self._kinematics(q)
        J_cv = fast["J_cv"]

        # Filters, as small matrices on the robot columns (guarded; else the reference path).
        # F_rows: the robot rows of F on the columns it acts on (nr for all but p_ap: n).
        if mode in ("west_asada", "no_force"):
            K = [_combine(row, J_c) for row in fast["Q_rows"]]
            EJ = [J_t[a] for a in self.essential_axes]
            split = self._k_split
            if split is None:
                K_inv, cond = _inverse(K + EJ)
                if K_inv is None or cond > FAST_COND_LIMIT:
                    return self._fallback(t, theta, theta_dot, f_measured, in_contact)
                m = fast["m"]
                H = [row[m:] for row in K_inv]  # F = H E_p^T J_t on the robot joints
            else:
                H = _split_h(K, EJ, *split)
                if H is None:
                    return self._fallback(t, theta, theta_dot, f_measured, in_contact)
            F_r = None  # applied as H (E_p^T J_t x)
        elif mode == "p_ap":
            J_full = [rc + rv for rc, rv in zip(J_c, J_cv)]
            G_inv, cond = _gram_inverse(J_full)
            Gt_inv, cond_t = _gram_inverse(J_t)
            if G_inv is None or Gt_inv is None or max(cond, cond_t) > FAST_COND_LIMIT:
                return self._fallback(t, theta, theta_dot, f_measured, in_contact)
            GJ = [[sum(g * J_full[k][j] for k, g in enumerate(grow)) for j in range(n)] for grow in G_inv]
            # F = I - J_c^T (J_c J_c^T)^-1 J_c, all n rows and columns.
            F_all = [[(1.0 if i == j else 0.0) - sum(J_full[k][i] * GJ[k][j] for k in range(k3))
                      for j in range(n)] for i in range(n)]
            F_r = F_all[:nr]
        else:  # selection
            Gt_inv, cond_t = _gram_inverse(J_t)
            if Gt_inv is None or cond_t > FAST_COND_LIMIT:
                return self._fallback(t, theta, theta_dot, f_measured, in_contact)
            J_t_pinv = [[sum(J_t[k][i] * Gt_inv[k][l] for k in range(3)) for l in range(3)] for i in range(nr)]
            IS = fast["I_minus_S"]
            ISJ = [[sum(IS[a][b] * J_t[b][j] for b in range(3)) for j in range(nr)] for a in range(3)]
            F_r = [[sum(p * r[j] for p, r in zip(prow, ISJ)) for j in range(nr)] for prow in J_t_pinv]

        J_full = G_inv = None
        if mode in ("west_asada", "p_ap") and fast["force_gram"] or fast["v_c"] is not None:
            J_full = [rc + rv for rc, rv in zip(J_c, J_cv)]
            G_inv, cond = _gram_inverse(J_full)
            if G_inv is None or cond > FAST_COND_LIMIT:
                return self._fallback(t, theta, theta_dot, f_measured, in_contact)
        M_step = None
        if mode in ("west_asada", "p_ap") and fast["force_gram"]:
            # M = G^-1 E (E^T G^-1 E)^-1 E^T, (k3, k3)
            E_cols = fast["E_f_cols"]
            GE = [_matvec(G_inv, e) for e in E_cols]  # columns G^-1 e
            S_inv, cond = _inverse([[sum(a * b for a, b in zip(e, ge)) for ge in GE] for e in E_cols])
            if S_inv is None or cond > FAST_COND_LIMIT:
                return self._fallback(t, theta, theta_dot, f_measured, in_contact)
            M_step = (GE, S_inv, E_cols)  # applied to w below without forming the k3 x k3 product

        # State updates from here on (no fallback below).
        ee_x, ee_y, ee_c, ee_s = ee
        ee_a = math.atan2(ee_s, ee_c)
        if self._x0 is None:
            self._x0 = [ee_x, ee_y, ee_a]
        disp, v_r = _reference_pose_floats(fast["waypoints"], self.scene.task.duration, t)
        applied = self._applied
        if self._offset != applied:  # a drag still being followed (else every step below is 0)
            lim = self.OFFSET_SPEED * dt
            for i in range(3):
                d = self._offset[i] - applied[i]
                step = -lim if d < -lim else (lim if d > lim else d)
                applied[i] = applied[i] + step
                v_r[i] = v_r[i] + step / dt
        x0 = self._x0
        target = [x0[0] + disp[0] + applied[0], x0[1] + disp[1] + applied[1], x0[2] + disp[2] + applied[2]]

        # qd: virtual rates from J_c qd = 0 (least squares, constant J_cv).
        qd = theta_dot[:]
        L_v_rows, L_v_pick = fast["L_v_rows"], fast["L_v_pick"]
        if L_v_pick is not None:  # each virtual rate is one contact row: c_k (-J_cr[k] theta_dot)
            qd += [c * -sum(map(mul, J_c[k], theta_dot)) for k, c in L_v_pick]
        elif nv:
            rhs = [-sum(map(mul, row, theta_dot)) for row in J_c]
            qd += [sum([c * rhs[k] for k, c in row]) for row in L_v_rows]

        def filt(x):
            """F x for a full x (n,): all n entries."""
            if mode == "p_ap":
                return _matvec(F_all, x)
            y = [sum(map(mul, row, x)) for row in F_r]
            if nv:
                if mode == "selection":  # F = J_t^+ (I - S) J_t has no virtual rows
                    y += [0.0] * nv
                else:  # y_v = -J_cv^+ J_cr y_r, so that J_c y = 0
                    Jy = [sum(map(mul, row, y)) for row in J_c]
                    y += [-sum([c * Jy[k] for k, c in row]) for row in L_v_rows]
            return y

        kp, kd = self.kp, self.kd
        if F_r is None and fast["v_c"] is None:
            # west_asada / no_force: F x = H (E_p^T J_t x) on the robot rows, y_v = -J_cv^+ J_cr y_r.
            # Re-close the reference on the constraint, then integrate the filtered trajectory (FFA).
            theta_d_old = self._theta_d
            s = [sum(map(mul, e, map(sub, theta_d_old, q))) for e in EJ]
            y = [sum(map(mul, h, s)) for h in H]
            ev = [v_r[a] for a in self.essential_axes]
            theta_d_dot = [sum(map(mul, h, ev)) for h in H]  # F J_t^+ v_r = H E_p^T v_r
            theta_d = [(a + b) + c * dt for a, b, c in zip(q, y, theta_d_dot)]
            if nv:
                z = [b + c * dt for b, c in zip(y, theta_d_dot)]
                if L_v_pick is not None:
                    theta_d += [q[nr + i] - c * sum(map(mul, J_c[k], z)) for i, (k, c) in enumerate(L_v_pick)]
                else:
                    Jz = [sum(map(mul, row, z)) for row in J_c]
                    theta_d += [q[nr + i] - sum([c * Jz[k] for k, c in row])
                                for i, row in enumerate(L_v_rows)]
            self._theta_d = theta_d
            r = [kp * sum(map(mul, e, map(sub, theta_d, q))) + kd * sum(map(mul, e, map(sub, theta_d_dot, qd)))
                 for e in EJ]
            tau = [sum(map(mul, h, r)) for h in H]
        else:
            if F_r is None:  # west_asada / no_force with a moving feature: F_r explicitly
                F_r = [_combine(enumerate(hrow), EJ) for hrow in H]
            # Reference: re-close on the constraint, then integrate the filtered trajectory (FFA).
            theta_d = [a + b for a, b in zip(q, filt([a - b for a, b in zip(self._theta_d, q)]))]
            if mode == "p_ap":
                theta_d_dot = _matvec(F_all, _tmatvec(J_t, _matvec(Gt_inv, v_r), nr) + [0.0] * nv)
            elif mode == "selection":
                theta_d_dot = filt(_matvec(J_t_pinv, v_r) + [0.0] * nv)
            else:
                ev = [v_r[a] for a in self.essential_axes]
                y = [sum(map(mul, hrow, ev)) for hrow in H]
                if nv:
                    Jy = [sum(map(mul, row, y)) for row in J_c]
                    y += [-sum([c * Jy[k] for k, c in row]) for row in L_v_rows]
                theta_d_dot = y
            if fast["v_c"] is not None:  # + J_c^+ v_c = J_c^T (J_c J_c^T)^-1 v_c
                theta_d_dot = [a + b for a, b in
                               zip(theta_d_dot, _tmatvec(J_full, _matvec(G_inv, fast["v_c"]), n))]
            theta_d = [a + b * dt for a, b in zip(theta_d, theta_d_dot)]
            self._theta_d = theta_d

            a = [x - y for x, y in zip(theta_d, q)]
            b = [x - y for x, y in zip(theta_d_dot, qd)]
            tau = [kp * sum(map(mul, row, a)) + kd * sum(map(mul, row, b)) for row in F_r]
        f_target = fast["force"]  # shared, never modified
        if mode != "no_force":
            if self._first:
                f_measured = f_target  # no reading yet: start from the target, not from a transient
            kf, ki = self.kf, self.ki
            integral = self._integral
            w = []
            if in_contact:
                for k, (x, y) in enumerate(zip(f_target, f_measured)):
                    e = x - y
                    integral[k] = i = integral[k] + e * dt
                    w.append(x + kf * e + ki * i)
            else:
                w = [x + kf * (x - y) + ki * i for x, y, i in zip(f_target, f_measured, integral)]
            if mode == "selection":  # force_map = J_t^T S
                IS = fast["I_minus_S"]
                u = [w[r] - sum(IS[r][c] * w[c] for c in range(3)) for r in range(3)]
                tau = [x + y for x, y in zip(tau, _tmatvec(J_t, u, nr))]
            elif M_step is not None:  # the grasp: F_f J_c^T w = J_c^T G^-1 E_f (E_f^T G^-1 E_f)^-1 E_f^T w
                GE, S_inv, E_cols = M_step
                z = _matvec(S_inv, [sum(map(mul, e, w)) for e in E_cols])  # (E^T G^-1 E)^-1 E^T w
                y = _combine(enumerate(z), GE)  # G^-1 E z
                tau = [x + y for x, y in zip(tau, _tmatvec(J_c, y, nr))]
            else:  # F_f J_c^T w = J_c^T Q (E_f^T Q)^-1 E_f^T w
                for k, row in fast["M_f_nonzero"]:
                    u = sum([c * w[j] for j, c in row])
                    tau = [x + u * y for x, y in zip(tau, J_c[k])]
        self._first = False
        # Gravity from Pinocchio (about 1 us with the conversions, faster than on floats here).
        gravity = pin.computeGeneralizedGravity(self.model, self.data, np.array(q)).tolist()
        out = [x + g for x, g in zip(tau, gravity)]
        saturated = ()
        if max(map(abs, out)) > fast["lowest_limit"]:  # else no joint can be at its limit
            limits, names = fast["limits"], self.joint_names
            for i in range(nr):
                x, lim = out[i], limits[i]
                if x > lim or x < -lim:
                    out[i] = lim if x > lim else -lim
                    saturated += (names[i],)
        out += [0.0] * nv

        error_pose = [target[0] - ee_x, target[1] - ee_y, wrap_angle(target[2] - ee_a)]
        err = [error_pose[a] for a in self.essential_axes]
        return out, q, qd, ee_x, ee_y, ee_a, target, err, f_target, residual, saturated

    def _fallback(self, t, theta, theta_dot, f_measured, in_contact):
        return self._values_of(self._update_reference(t, np.array(theta), np.array(theta_dot),
                                                      np.array(f_measured), in_contact))

    @staticmethod
    def _values_of(out: ControlOutput):
        return (out.tau.tolist(), out.q.tolist(), out.qd.tolist(), float(out.ee_position[0]),
                float(out.ee_position[1]), out.ee_angle, out.ee_target.tolist(), out.essential_error.tolist(),
                out.force_target.tolist(), out.closure_residual.tolist(), out.saturated)
