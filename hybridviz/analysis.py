"""One pure function from (mechanism, configuration, dr, settings) to every matrix, vector and check.

The UI, the snapshot export and the command line all read an :class:`Analysis`; none of them computes.
Symbols follow West & Asada (1985); conventions and the memo that makes a drag cheap: docs/design.md.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from hybridviz import linalg, method
from hybridviz.errors import ConfigurationError, SettingsError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import POSITION_AXES, Scene

INVERSES = ("moore_penrose", "one_two")
METRICS = method.METRICS
METRIC_NOTE = ("The metric chooses which allowable motion is nearest the request: it changes P_ap (11) and so "
               "dr', and the non-essential part of dr'' where the essential variables leave freedoms over; "
               "the essential part of dr'' is the request's with either metric.")


@dataclass(frozen=True)
class Settings:
    """What the student chose: essential variables (as columns), the inverse, the requested force."""

    essential_position: tuple[tuple[float, ...], ...]  # columns of E_p, each (3,)
    essential_force: tuple[tuple[float, ...], ...]  # columns of E_f, each (3k,)
    contact_force: tuple[float, ...]  # requested contact wrench f_c, (3k,) [N, N, N m]
    inverse: str = "moore_penrose"
    metric: str = "identity"  # joint-space metric of P_ap, P_af: "identity" (the paper) or "mass" (MR 11.6)

    @staticmethod
    def from_scene(scene: Scene) -> "Settings":
        """Return the scene's default settings."""
        return Settings(
            essential_position=position_columns(scene.essential_position, scene),
            essential_force=force_columns(scene, scene.essential_force),
            contact_force=tuple(scene.contact_force),
            inverse="moore_penrose",
            metric="identity",
        )

    def with_names(self, scene: Scene, position: tuple[str, ...] | None = None,
                   force: tuple[str, ...] | None = None) -> "Settings":
        """Return a copy with essential variables given by axis names."""
        new = self
        if position is not None:
            new = replace(new, essential_position=position_columns(position, scene))
        if force is not None:
            new = replace(new, essential_force=force_columns(scene, force))
        return new


def position_columns(names, scene: Scene | None = None) -> tuple[tuple[float, ...], ...]:
    """Return the columns of E_p for essential position names: ``x y phi``, and with `scene` its
    features' own axes (``hole.axis``, ``surface.normal``...: ``Scene.position_directions``)."""
    directions = (scene.position_directions() if scene is not None
                  else {a: tuple(float(i == j) for i in range(3)) for j, a in enumerate(POSITION_AXES)})
    columns = []
    for name in names:
        if name not in directions:
            raise SettingsError(f"unknown essential position {name!r}: use names from {', '.join(directions)}")
        columns.append(directions[name])
    return tuple(columns)


def force_columns(scene: Scene, names) -> tuple[tuple[float, ...], ...]:
    """Return the columns of E_f for essential force names (``fx fy mz``, ``CONTACT.fx``..., and the
    contact features' own axes such as ``normal`` or ``CONTACT.axis``: ``Scene.force_directions``)."""
    directions = scene.force_directions()
    columns = []
    for name in names:
        if name not in directions:
            raise SettingsError(f"unknown essential force {name!r}: use names from {', '.join(directions)}")
        columns.append(directions[name])
    return tuple(columns)


def column_names(columns, axes) -> tuple[str, ...]:
    """Name each column: by its axis (`axes`, a tuple of unit-axis names or a mapping name -> direction),
    or describe a general direction by its numbers."""
    if not isinstance(axes, dict):
        axes = {a: tuple(float(i == j) for i in range(len(axes))) for j, a in enumerate(axes)}
    named = [(name, np.asarray(d, dtype=float)) for name, d in axes.items()]
    names = []
    for col in columns:
        col = np.asarray(col, dtype=float)
        match = next((name for name, d in named if d.shape == col.shape and np.abs(d - col).max() < 1e-12), None)
        names.append(match if match is not None else "(" + ", ".join(f"{v:.3g}" for v in col) + ")")
    return tuple(names)


@dataclass(frozen=True)
class Checks:
    """The paper's identities, evaluated: every entry should be ~0 (or True) for a sound result."""

    position_feasible: bool
    force_feasible: bool
    position_reason: str
    force_reason: str
    idempotence: dict[str, float]  # ||P P - P||_max for P_ap, P_af, F_p, F_f
    J_c_P_ap: float  # ||J_c P_ap||_max, eq. (6)-(7)
    P_af_T_P_ap: float  # ||P_af^T P_ap||_max, eq. (10) as read
    residuals_position: dict[str, float]  # eq22..eq25 for F_p
    residuals_force: dict[str, float]  # the force analogue for F_f
    work: float  # tau_filtered . dtheta_filtered: allowable force does no work on allowable motion
    ranks: dict[str, int]
    singular: bool  # J_t or J_c has less than its structural rank here (Mechanism.structural_ranks)
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()  # facts worth showing beside the verdict that are not problems


    @property
    def verdict(self) -> str:
        """A plain-words verdict for the panel."""
        if self.position_feasible and self.force_feasible:
            text = "The task is feasible: dr'' keeps every essential motion and the force filter keeps every essential force."
        else:
            parts = []
            if not self.position_feasible:
                parts.append("Position task impossible: " + self.position_reason)
            if not self.force_feasible:
                parts.append("Force task impossible: " + self.force_reason)
            text = " ".join(parts)
        if self.warnings:
            text += " " + " ".join(self.warnings)
        return text


@dataclass(frozen=True)
class Analysis:
    """Everything shown about one state. Arrays are read-only; shapes: n joints, k contacts."""

    scene_id: str
    settings: Settings
    q: np.ndarray  # (n,)
    joint_names: tuple[str, ...]
    active: np.ndarray  # (n,) bool
    position_names: tuple[str, ...]  # names of the essential position columns
    force_names: tuple[str, ...]
    T_world_ee: tuple[np.ndarray, float]  # end-effector position (2,) and angle
    J_t: np.ndarray  # (3, n)
    J_c: np.ndarray  # (3k, n)
    J_t_pinv: np.ndarray  # (n, 3)
    J_t_request: np.ndarray  # (n, 3) dtheta_r = J_t_request dr: J_t^+, or the workspace form (method)
    P_ap: np.ndarray  # (n, n) eq. (11)
    P_af: np.ndarray  # (n, n) eq. (12)
    P_af_active: np.ndarray  # (n, n) onto span(A) ∩ range(P_af): forces the active joints can make
    E_p: np.ndarray  # (3, alpha)
    E_f: np.ndarray  # (3k, beta)
    wP_ep: np.ndarray  # (3, 3) eq. (15)
    jP_ep: np.ndarray  # (n, n) eq. (19)
    F_p: np.ndarray  # (n, n) eq. (29)
    wP_ef: np.ndarray  # (3k, 3k) eq. (16)
    jP_ef: np.ndarray  # (n, n) eq. (20)
    F_f: np.ndarray  # (n, n) eq. (30) on the active force space
    wP_ap: np.ndarray  # (3, 3) eq. (17)
    wP_af: np.ndarray  # (3k, 3k) eq. (18)
    wF_p: np.ndarray  # (3, 3) J_t F_p J_t_request: the filter seen at the end effector, dr'' = wF_p dr
    allowable_twist_basis: np.ndarray  # (3, r) orthonormal basis of range(J_t P_ap): allowable ee motions
    essential_twist_basis: np.ndarray  # (3, alpha) orthonormal basis of range(E_p)
    selection_I_minus_S: np.ndarray | None  # Raibert-Craig I - S in world axes, when it applies
    dr: np.ndarray  # (3,) requested end-effector motion
    dr_allowable: np.ndarray  # (3,) dr' = J_t P_ap dtheta_r
    dr_filtered: np.ndarray  # (3,) dr'' = J_t F_p dtheta_r
    dtheta_requested: np.ndarray  # (n,) J_t_request dr (J_t^+ dr when J_t has full row rank)
    dtheta_allowable: np.ndarray  # (n,) P_ap dtheta_r
    dtheta_filtered: np.ndarray  # (n,) F_p dtheta_r
    contact_force: np.ndarray  # (3k,) requested contact wrench f_c
    tau_requested: np.ndarray  # (n,) J_c^T f_c
    tau_filtered: np.ndarray  # (n,) F_f J_c^T f_c
    essential_error: dict[str, float]  # ||wP_ep (x - dr)|| for x = dr', dr''
    checks: Checks = field(repr=False)


def analyze(mechanism: Mechanism, q: np.ndarray, dr, settings: Settings) -> Analysis:
    """Compute every matrix, vector and check for configuration `q` (n,) and requested motion `dr` (3,).

    Raises SettingsError for a bad setting (non-finite dr, dependent essential columns, unknown
    inverse) and ConfigurationError if the configuration produces non-finite results.

    Everything that does not depend on ``dr`` is computed once per (mechanism, q, settings) and kept in
    a small per-mechanism memo (see ``_Memo``): a drag update, which changes only ``dr``, costs a few
    matrix-vector products. The memo changes no number: a result is the same with or without it.
    """
    dr = np.array(dr, dtype=float)
    if dr.shape != (3,) or not np.all(np.isfinite(dr)):
        raise SettingsError(f"dr must be 3 finite numbers (dx, dy, dphi), got {dr.tolist()!r}")
    q = np.array(q, dtype=float)
    part = _memo(mechanism).lookup(mechanism, q, settings)

    # One product gives every dr-dependent vector: rows of part.W are documented in _with_settings.
    n = mechanism.n
    v = part.W @ dr
    if not np.all(np.isfinite(v)):
        raise ConfigurationError("dr'' is not finite at this configuration; "
                                 "move away from the singularity or reset")
    v.setflags(write=False)
    dr.setflags(write=False)
    q.setflags(write=False)
    dtheta_r, dtheta_a, dtheta_f = v[:n], v[n:2 * n], v[2 * n:3 * n]
    dr_a, dr_f = v[3 * n:3 * n + 3], v[3 * n + 3:3 * n + 6]
    eq22, eq23 = v[3 * n + 6:4 * n + 6], v[4 * n + 6:5 * n + 6]
    err_a, err_f = v[5 * n + 6:5 * n + 9], v[5 * n + 9:5 * n + 12]
    c = part.checks
    checks = Checks(
        position_feasible=c.position_feasible, force_feasible=c.force_feasible,
        position_reason=c.position_reason, force_reason=c.force_reason,
        idempotence=dict(c.idempotence), J_c_P_ap=c.J_c_P_ap, P_af_T_P_ap=c.P_af_T_P_ap,
        residuals_position={"eq22": _norm(eq22), "eq23": _norm(eq23), **c.residuals_position},
        residuals_force=dict(c.residuals_force), work=float(part.tau_f @ dtheta_f),
        ranks=dict(c.ranks), singular=c.singular, warnings=c.warnings, notes=c.notes,
    )
    p_ee, angle_ee = part.T_world_ee
    return Analysis(
        scene_id=part.scene_id, settings=settings, q=q, joint_names=part.joint_names,
        active=part.active, position_names=part.position_names, force_names=part.force_names,
        T_world_ee=(p_ee.copy(), angle_ee), dr=dr, dr_allowable=dr_a, dr_filtered=dr_f,
        dtheta_requested=dtheta_r, dtheta_allowable=dtheta_a, dtheta_filtered=dtheta_f,
        essential_error={"dr_allowable": _norm(err_a), "dr_filtered": _norm(err_f)},
        checks=checks, **part.matrices,
    )

# --------------------------------------------------------------------------------------------------
# The dr-independent part, computed once per (q, settings) and remembered.
#
# Reuse, not shortcuts: one SVD of J_t gives J_t^+ and rank(J_t); one SVD of J_c gives J_c^+,
# (J_c^T)^+ = (J_c^+)^T, rank(J_c) and the orthogonal projector onto range(P_af) = range(J_c^T) that
# (A7) needs; one stacked SVD gives the inverses in (29) and (30) with the ranks that decide
# feasibility; one stacked SVD gives every other rank. Every rank decision uses linalg's one tolerance.

_MEMO_SIZE = 8  # configurations (and settings per configuration) remembered per mechanism


class _Memo:
    """Per-mechanism memo of the dr-independent part of ``analyze``, least recently used first out."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.per_q: OrderedDict = OrderedDict()  # (q bytes, inverse) -> _PerQ
        self.per_settings: OrderedDict = OrderedDict()  # Settings -> _PerSettings
        self.parts: OrderedDict = OrderedDict()  # (q bytes, Settings) -> _Part

    def lookup(self, mechanism: Mechanism, q: np.ndarray, settings: Settings) -> "_Part":
        key = (q.tobytes(), settings)
        try:
            hash(key)
        except TypeError:  # settings built with lists: correct, just not remembered
            s = _with_scene_settings(mechanism, settings)
            return _with_settings(mechanism, _with_configuration(mechanism, q, settings.inverse, settings.metric), s)
        with self.lock:
            part = self.parts.get(key)
            if part is not None:
                self.parts.move_to_end(key)
                return part
        # Computed outside the lock: another thread may compute the same part; both are equal.
        s = self._get(self.per_settings, settings, lambda: _with_scene_settings(mechanism, settings))
        per_q = self._get(self.per_q, (key[0], settings.inverse, settings.metric),
                          lambda: _with_configuration(mechanism, q, settings.inverse, settings.metric))
        part = _with_settings(mechanism, per_q, s)
        self._put(self.parts, key, part)
        return part

    def _get(self, table: OrderedDict, key, compute):
        with self.lock:
            value = table.get(key)
            if value is not None:
                table.move_to_end(key)
                return value
        value = compute()
        self._put(table, key, value)
        return value

    def _put(self, table: OrderedDict, key, value) -> None:
        with self.lock:
            table[key] = value
            table.move_to_end(key)
            while len(table) > _MEMO_SIZE:
                table.popitem(last=False)


_MEMOS: "weakref.WeakKeyDictionary[Mechanism, _Memo]" = weakref.WeakKeyDictionary()
_MEMOS_LOCK = threading.Lock()


def _memo(mechanism: Mechanism) -> _Memo:
    """Return the memo of `mechanism` (it goes away with the mechanism)."""
    memo = _MEMOS.get(mechanism)
    if memo is None:
        with _MEMOS_LOCK:
            memo = _MEMOS.setdefault(mechanism, _Memo())
    return memo


@dataclass(frozen=True)
class _PerSettings:
    """What depends on the settings only."""

    E_p: np.ndarray
    E_f: np.ndarray
    wP_ep: np.ndarray
    wP_ef: np.ndarray
    essential_twist_basis: np.ndarray
    contact_force: np.ndarray
    position_names: tuple[str, ...]
    force_names: tuple[str, ...]
    inverse: str


@dataclass(frozen=True)
class _PerQ:
    """What depends on the configuration (and the inverse) only."""

    J_t: np.ndarray
    J_c: np.ndarray
    J_t_pinv: np.ndarray
    J_c_pinv_T: np.ndarray  # (J_c^T)^+ = (J_c^+)^T, (3k, n)
    well_conditioned: bool  # J_t and J_c of full row rank with condition number <= _COND_MAX
    P_ap: np.ndarray
    P_af: np.ndarray
    P_af_active: np.ndarray
    wP_ap: np.ndarray
    wP_af: np.ndarray
    T_world_ee: tuple[np.ndarray, float]
    selection: np.ndarray | None
    J_t_P_ap: np.ndarray
    allowable_twist_basis: np.ndarray
    ranks: dict[str, int]  # all but "J_t P_ap", which joins the SVD of the filters
    J_c_P_ap: float
    warnings: tuple[str, ...]
    singular: bool
    joint_names: tuple[str, ...]
    active: np.ndarray


@dataclass(frozen=True)
class _Part:
    """Everything of an Analysis but the dr-dependent vectors, and the matrix that gives those."""

    scene_id: str
    joint_names: tuple[str, ...]
    active: np.ndarray
    position_names: tuple[str, ...]
    force_names: tuple[str, ...]
    T_world_ee: tuple[np.ndarray, float]
    matrices: dict[str, np.ndarray]  # the Analysis fields that do not depend on dr
    W: np.ndarray  # (5n + 12, 3): every dr-dependent vector is a block of W @ dr
    tau_f: np.ndarray
    checks: Checks  # with the dr-independent residuals only, and work = 0


_COND_MAX = 1e4
"""Largest condition number of J_t (and of J_c) at which rank(jP_ep) = alpha and rank(jP_ef) = beta
are taken from the shapes: then jP_ep and jP_ef are oblique projectors (nonzero singular values >= 1)
whose rounding noise, about 1e-16 times the condition number, stays far below linalg's tolerance.
Beyond it the ranks come from an SVD like every other rank."""


def _with_scene_settings(mechanism: Mechanism, settings: Settings) -> _PerSettings:
    """Validate the settings against the scene and return their projectors, eqs. (15), (16)."""
    if settings.inverse not in INVERSES:
        raise SettingsError(f"unknown inverse {settings.inverse!r}: use moore_penrose or one_two")
    if settings.metric not in METRICS:
        raise SettingsError(f"unknown joint-space metric {settings.metric!r}: use identity or mass")
    if settings.metric == "mass" and settings.inverse != "moore_penrose":
        raise SettingsError("the mass metric gives its own generalized inverse of J_c (the mass-weighted "
                            "pseudo-inverse): choose the Moore-Penrose inverse with it")
    k3 = 3 * mechanism.n_contacts
    f_c = np.array(settings.contact_force, dtype=float)
    if f_c.shape != (k3,) or not np.all(np.isfinite(f_c)):
        raise SettingsError(f"the contact force must be {k3} finite numbers, got {f_c.tolist()!r}")
    E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
    E_f = np.array(settings.essential_force, dtype=float).reshape(-1, k3).T
    out = _PerSettings(
        E_p=E_p, E_f=E_f, wP_ep=method.essential_projector(E_p), wP_ef=method.essential_projector(E_f),
        essential_twist_basis=linalg.range_basis(E_p),
        contact_force=f_c,
        position_names=column_names(settings.essential_position, mechanism.scene.position_directions()),
        force_names=column_names(settings.essential_force, mechanism.scene.force_directions()),
        inverse=settings.inverse,
    )
    _freeze(vars(out))
    return out


def _with_configuration(mechanism: Mechanism, q: np.ndarray, inverse: str, metric: str = "identity") -> _PerQ:
    """Return the Jacobians, the allowable projectors (11), (12), (A7), (17), (18) and their ranks."""
    n, k3 = mechanism.n, 3 * mechanism.n_contacts
    J_t, J_c = mechanism.jacobians(q)
    (J_t_pinv, r_t, cond_t, _), (J_c_pinv, r_c, cond_c, V_c) = linalg.pinv_and_rank((J_t, J_c))
    if metric == "mass":
        G = np.eye(n) - method.weighted_allowable_projectors(J_c, mass_matrix(mechanism, q))[0]
    elif inverse == "moore_penrose":
        G = J_c_pinv @ J_c
    else:
        G = linalg.inverse_12(J_c) @ J_c
    P_ap = np.eye(n) - G
    P_af = G.T.copy()
    # (A7) on span(A) and range(P_af) = range(J_c^T), whose orthogonal projector is V_r V_r^T.
    V_in = linalg.intersection_basis(np.diag(mechanism.active.astype(float)), V_c @ V_c.T)
    J_c_pinv_T = J_c_pinv.T
    J_t_P_ap = J_t @ P_ap
    if inverse == "moore_penrose" and metric == "identity":
        # Orthogonal projectors: their singular values are 1 and 0 up to rounding (about 1e-15).
        r_ap, r_af = n - r_c, r_c
    else:
        r_ap, r_af = linalg.ranks(np.stack([P_ap, P_af]))
    # A rank the structure always has (a 2-joint arm's J_t: 2) is no singularity; a lost one is.
    s_t, s_c = mechanism.structural_ranks["J_t"], mechanism.structural_ranks["J_c"]
    warnings = []
    if r_t < s_t:
        warnings.append(f"The arm is at a singular configuration: J_t has rank {r_t} here, {s_t} elsewhere, "
                        "so some end-effector motions cannot be requested at all.")
    if r_c < s_c:
        warnings.append(f"The contact Jacobian lost rank ({r_c} here, {s_c} elsewhere): the constraint is "
                        "at a singular configuration.")
    out = _PerQ(
        J_t=J_t, J_c=J_c, J_t_pinv=J_t_pinv, J_c_pinv_T=J_c_pinv_T,
        well_conditioned=bool(r_t == 3 and r_c == k3 and cond_t <= _COND_MAX and cond_c <= _COND_MAX),
        P_ap=P_ap, P_af=P_af, P_af_active=V_in @ V_in.T,
        wP_ap=J_t_P_ap @ J_t_pinv, wP_af=J_c_pinv_T @ P_af @ J_c.T,
        T_world_ee=mechanism.end_effector_pose(q), selection=selection_matrix(mechanism, q),
        J_t_P_ap=J_t_P_ap, allowable_twist_basis=linalg.range_basis(J_t_P_ap),
        ranks={"J_t": r_t, "J_c": r_c, "P_ap": r_ap, "P_af": r_af, "P_af_active": V_in.shape[1]},
        J_c_P_ap=_max_abs(J_c @ P_ap), warnings=tuple(warnings), singular=bool(r_t < s_t or r_c < s_c),
        joint_names=tuple(j.name for j in mechanism.joints), active=mechanism.active.copy(),
    )
    _freeze(vars(out))
    return out


def _with_settings(mechanism: Mechanism, g: _PerQ, s: _PerSettings) -> _Part:
    """Return the filters (19), (20), (29), (30), their checks, and the matrix W of the dr part."""
    n = mechanism.n
    # The paper's choice of coordinates by the structure: joint space (19) when the end effector has 3
    # independent motions (a singular configuration of such an arm stays a warning), workspace
    # coordinates when it has fewer at every configuration (method.essential_motion_request).
    workspace = mechanism.structural_ranks["J_t"] < 3
    if not workspace:
        jP_ep, J_r = g.J_t_pinv @ s.wP_ep @ g.J_t, g.J_t_pinv  # (19), and dtheta_r = J_t^+ dr
    else:
        jP_ep, J_r, _ = method.essential_motion_request(g.J_t, s.wP_ep, g.J_t_pinv, workspace=True)
    jP_ef = g.J_c.T @ s.wP_ef @ g.J_c_pinv_T
    # One SVD call: the products inverted in (29) and (30), and J_t P_ap (padded) for its rank.
    M = np.zeros((3, n, n))
    np.matmul(jP_ep, g.P_ap, out=M[0])
    np.matmul(jP_ef, g.P_af_active, out=M[1])
    M[2, :3] = g.J_t_P_ap
    if s.inverse == "moore_penrose":
        (G_p, G_f, _), (r_pa, r_fa, r_tap) = linalg.pinv_stacked(M)
    else:
        G_p, G_f = linalg.inverse_12(M[0]), linalg.inverse_12(M[1])
        r_pa, r_fa, r_tap = linalg.ranks(M)
    if g.well_conditioned:
        r_p, r_f = s.E_p.shape[1], s.E_f.shape[1]
    else:
        r_p, r_f = linalg.ranks(np.stack([jP_ep, jP_ef]))
    # In workspace coordinates every essential motion is required, also one that J_t cannot make.
    required_p = s.E_p.shape[1] if workspace else r_p
    F_p = g.P_ap @ G_p @ jP_ep
    F_f = g.P_af_active @ G_f @ jP_ef
    wF_p = g.J_t @ F_p @ J_r
    tau_r = g.J_c.T @ s.contact_force
    tau_f = F_f @ tau_r
    ranks = {**g.ranks, "J_t P_ap": r_tap, "jP_ep": r_p, "jP_ep P_ap": r_pa, "jP_ef": r_f,
             "jP_ef P_af_active": r_fa}
    # One projector per essential direction, built only if a reason must name the blocked ones.
    position = method.motion_feasibility(
        jP_ep, g.P_ap, r_tap, s.position_names,
        (method.essential_motion_request(g.J_t, method.essential_projector(e[:, None]), g.J_t_pinv,
                                         workspace=workspace)[0]
         for e in s.E_p.T), ranks=(required_p, r_pa))
    force = method.force_feasibility(
        jP_ef, g.P_af_active, ranks["P_af_active"], s.force_names,
        (g.J_c.T @ method.essential_projector(e[:, None]) @ g.J_c_pinv_T for e in s.E_f.T), ranks=(r_f, r_fa))
    # Every matrix check in one product: max |L R - S| per slice gives the idempotence of P_ap, P_af,
    # F_p, F_f, then (24) P_a F - F and (25) P_e F - P_e for both filters, then P_af^T P_ap.
    L, R, S = np.empty((9, n, n)), np.empty((9, n, n)), np.zeros((9, n, n))
    L[0] = R[0] = S[0] = R[8] = L[4] = g.P_ap
    L[1] = R[1] = S[1] = g.P_af
    L[2] = R[2] = S[2] = R[4] = S[4] = R[6] = F_p
    L[3] = R[3] = S[3] = R[5] = S[5] = R[7] = F_f
    L[5], L[6], L[7], L[8] = g.P_af_active, jP_ep, jP_ef, g.P_af.T
    S[6], S[7] = jP_ep, jP_ef
    e = np.abs(np.matmul(L, R) - S).max(axis=(1, 2)).tolist() if n else [0.0] * 9
    t = F_f @ tau_r
    checks = Checks(
        position_feasible=position.feasible, force_feasible=force.feasible,
        position_reason=position.reason, force_reason=force.reason,
        idempotence={"P_ap": e[0], "P_af": e[1], "F_p": e[2], "F_f": e[3]},
        J_c_P_ap=g.J_c_P_ap, P_af_T_P_ap=e[8],
        residuals_position={"eq24": e[4], "eq25": e[6]},
        residuals_force={"eq22": _norm(g.P_af_active @ t - t), "eq23": _norm(jP_ef @ (t - tau_r)),
                         "eq24": e[5], "eq25": e[7]},
        work=0.0, ranks=ranks, singular=g.singular, warnings=g.warnings,
        notes=(_projector_note(g.wP_ap, r_tap) + _workspace_note(mechanism, workspace)
               + _model_notes(mechanism.scene)),
    )
    # Rows of W, each block applied to dr: dtheta_r = J_t_request dr, dtheta' = P_ap dtheta_r,
    # dtheta'' = F_p dtheta_r, dr' = J_t dtheta', dr'' = J_t dtheta'', then the residual vectors of
    # (22) (P_ap - I) dtheta'' and (23) jP_ep (dtheta'' - dtheta_r), and the essential errors
    # wP_ep (dr' - dr), wP_ep (dr'' - dr).
    dtheta_a = g.P_ap @ J_r
    dtheta_f = F_p @ J_r
    wP_ap_r = g.J_t @ dtheta_a if workspace else g.wP_ap  # dr' = J_t P_ap dtheta_r
    W = np.concatenate([J_r, dtheta_a, dtheta_f, wP_ap_r, wF_p, g.P_ap @ dtheta_f - dtheta_f,
                        jP_ep @ (dtheta_f - J_r), s.wP_ep @ wP_ap_r - s.wP_ep,
                        s.wP_ep @ wF_p - s.wP_ep])
    matrices = dict(
        J_t=g.J_t, J_c=g.J_c, J_t_pinv=g.J_t_pinv, J_t_request=J_r, P_ap=g.P_ap, P_af=g.P_af, P_af_active=g.P_af_active,
        E_p=s.E_p, E_f=s.E_f, wP_ep=s.wP_ep, jP_ep=jP_ep, F_p=F_p, wP_ef=s.wP_ef, jP_ef=jP_ef, F_f=F_f,
        wP_ap=g.wP_ap, wP_af=g.wP_af, wF_p=wF_p, selection_I_minus_S=g.selection,
        allowable_twist_basis=g.allowable_twist_basis, essential_twist_basis=s.essential_twist_basis,
        contact_force=s.contact_force, tau_requested=tau_r, tau_filtered=tau_f,
    )
    _freeze({"jP_ep": jP_ep, "J_t_request": J_r, "jP_ef": jP_ef, "F_p": F_p, "F_f": F_f, "wF_p": wF_p, "tau_r": tau_r,
             "tau_f": tau_f, "W": W})
    return _Part(
        scene_id=mechanism.scene.id, joint_names=g.joint_names, active=g.active,
        position_names=s.position_names, force_names=s.force_names, T_world_ee=g.T_world_ee,
        matrices=matrices, W=W, tau_f=tau_f, checks=checks,
    )


def mass_matrix(mechanism: Mechanism, q: np.ndarray) -> np.ndarray:
    """Return the joint-space mass matrix M(q) (n, n) of the mechanism's Pinocchio model (``crba``).

    The robots' links and attachments with their masses; each virtual joint with its contact's small
    virtual mass (a slide) or inertia (a pivot), so M is positive definite and the virtual joints, all
    but massless, move freely in the metric, as in the plant.
    """
    M = pin.crba(mechanism.model, mechanism.data, np.asarray(q, dtype=float))
    return np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle


def _projector_note(wP_ap: np.ndarray, dof: int) -> tuple[str, ...]:
    """Say so when (17) is not a projector: J_t^+ J_t != I on joints that do not move the end effector."""
    error = method.idempotence_error(wP_ap)
    if error <= 1e-9:
        return ()
    return (f"Worth noticing: eq. (17)'s wP_ap = J_t P_ap J_t+ is not a projector here (|wP_ap² − wP_ap| = "
            f"{error:.2g}), and that is expected, not an error. Some joints (the virtual joints, another "
            "robot's) do not move the end effector, so J_t+ J_t is not the identity and the joint-space "
            "projector does not carry over to the work space. The allowable end-effector motions are "
            f"range(J_t P_ap), {dof}-dimensional: the subspace the twist-space inset draws.",)


def _workspace_note(mechanism: Mechanism, workspace: bool) -> tuple[str, ...]:
    """Say so when the essential motions are taken in workspace coordinates (J_t of rank < 3)."""
    rank_t = mechanism.structural_ranks["J_t"]
    if not workspace:
        return ()
    return (f"The end effector has {rank_t} independent motions (J_t has rank {rank_t} at every "
            "configuration), fewer than its 3 coordinates, so J_t+ dr cannot keep every requested motion. "
            "As the paper does for fewer joints than task coordinates, the essential motions are requested in "
            "workspace coordinates: dtheta_r = J_t+ dr + X+ (I - J_t J_t+) dr with X = wP_ep J_t, "
            "jP_ep = X+ X, and dr'' keeps the essential part of dr.",)


def _model_notes(scene: Scene) -> tuple[str, ...]:
    """Say where a scene steps outside the paper's model: friction, and a constraint that moves."""
    notes = []
    for feature in scene.features:
        if feature.friction > 0:
            notes.append(f"Feature {feature.name!r} has friction {feature.friction:g}: the paper's model is "
                         "frictionless, so the allowable forces here leave out the tangential force friction "
                         "adds (up to the friction coefficient times the normal force).")
        if any(feature.velocity):
            notes.append(f"Feature {feature.name!r} moves at ({feature.velocity[0]:g}, {feature.velocity[1]:g}) "
                         "m/s: these matrices are those of this instant; following the constraint is the "
                         "controller's feedforward J_c+ v_c (FFA in the paper).")
    return tuple(notes)


def _freeze(fields: dict) -> None:
    """Check that every float array in `fields` is finite and make every array read-only."""
    arrays = [v for v in fields.values() if isinstance(v, np.ndarray)]
    floats = [a.ravel() for a in arrays if a.dtype.kind == "f"]
    if floats and not np.isfinite(np.concatenate(floats)).all():
        name = next((k for k, v in fields.items() if isinstance(v, np.ndarray) and v.dtype.kind == "f"
                     and not np.all(np.isfinite(v))), "a result")
        raise ConfigurationError(f"{name} is not finite at this configuration; "
                                 "move away from the singularity or reset")
    for a in arrays:
        a.setflags(write=False)


def _norm(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def selection_matrix(mechanism: Mechanism, q: np.ndarray, E_p: np.ndarray | None = None) -> np.ndarray:
    """Return Raibert and Craig's ``I - S`` (position-controlled directions) at the end effector, (3, 3).

    Raibert and Craig choose S by inspection in the task frame at the end effector: position control
    along the essential motions, force control along the rest. So ``I - S`` is the orthogonal projector
    onto the columns of E_p (3, alpha) (default: the scene's essential position variables), whatever
    the contact. With the constraint at the end effector (the peg: ``y`` along the hole's axis) this is
    eqs. (1)-(3) in the plane and equals West & Asada's ``J_t F_p J_t^+``; with the constraint
    elsewhere (the jig hand) the constrained directions at the end effector depend on the
    configuration and couple the task axes (``y`` and ``phi``), so no such S describes them: the
    paper's Introduction, and what ``selection`` runs show. q (n,) is kept for the callers' symmetry.
    """
    del q
    if E_p is None:
        E_p = np.array(position_columns(mechanism.scene.essential_position, mechanism.scene),
                       dtype=float).reshape(-1, 3).T
    if E_p.shape[1] == 0:
        return np.zeros((3, 3))
    if np.all((E_p == 0.0) | (E_p == 1.0)) and np.all(E_p.sum(axis=0) == 1.0):
        return E_p @ E_p.T  # task-frame axes: exactly the 0/1 diagonal of eq. (3)
    return linalg.range_projector(E_p)


def _max_abs(A: np.ndarray) -> float:
    return float(np.abs(A).max()) if A.size else 0.0
