"""One pure function from (mechanism, configuration, dr, settings) to every matrix, vector and check.

The UI, the snapshot export and the command line all read an :class:`Analysis`; none of them computes.
Symbols follow West & Asada (1985); conventions are in DESIGN.md: planar twists ``(v_x, v_y, w_z)``,
planar wrenches ``(f_x, f_y, m_z)`` per contact, the force the robot exerts on the environment.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from hybridviz import linalg, method
from hybridviz.errors import ConfigurationError, SettingsError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import FORCE_AXES, POSITION_AXES, Scene

INVERSES = ("moore_penrose", "one_two")


@dataclass(frozen=True)
class Settings:
    """What the student chose: essential variables (as columns), the inverse, the requested force."""

    essential_position: tuple[tuple[float, ...], ...]  # columns of E_p, each (3,)
    essential_force: tuple[tuple[float, ...], ...]  # columns of E_f, each (3k,)
    contact_force: tuple[float, ...]  # requested contact wrench f_c, (3k,) [N, N, N m]
    inverse: str = "moore_penrose"

    @staticmethod
    def from_scene(scene: Scene) -> "Settings":
        """Return the scene's default settings."""
        return Settings(
            essential_position=position_columns(scene.essential_position),
            essential_force=force_columns(scene, scene.essential_force),
            contact_force=tuple(scene.contact_force),
            inverse="moore_penrose",
        )

    def with_names(self, scene: Scene, position: tuple[str, ...] | None = None,
                   force: tuple[str, ...] | None = None) -> "Settings":
        """Return a copy with essential variables given by axis names."""
        new = self
        if position is not None:
            new = replace(new, essential_position=position_columns(position))
        if force is not None:
            new = replace(new, essential_force=force_columns(scene, force))
        return new


def position_columns(names) -> tuple[tuple[float, ...], ...]:
    """Return the columns of E_p for essential position axis names from ``x y phi``."""
    columns = []
    for name in names:
        if name not in POSITION_AXES:
            raise SettingsError(f"unknown essential position {name!r}: use names from x, y, phi")
        columns.append(tuple(float(i == POSITION_AXES.index(name)) for i in range(3)))
    return tuple(columns)


def force_columns(scene: Scene, names) -> tuple[tuple[float, ...], ...]:
    """Return the columns of E_f for essential force axis names (``fx fy mz``, ``CONTACT.fx``...)."""
    axes = scene.force_axis_names()
    columns = []
    for name in names:
        if name not in axes:
            raise SettingsError(f"unknown essential force {name!r}: use names from {', '.join(axes)}")
        columns.append(tuple(float(i == axes.index(name)) for i in range(len(axes))))
    return tuple(columns)


def column_names(columns, axes: tuple[str, ...]) -> tuple[str, ...]:
    """Name each unit column by its axis, or describe a general direction by its numbers."""
    names = []
    for col in columns:
        col = np.asarray(col, dtype=float)
        hits = np.flatnonzero(np.abs(col) > 1e-12)
        if len(hits) == 1 and abs(col[hits[0]] - 1.0) < 1e-12:
            names.append(axes[hits[0]])
        else:
            names.append("(" + ", ".join(f"{v:.3g}" for v in col) + ")")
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
    singular: bool  # J_t or J_c lost rank at this configuration
    warnings: tuple[str, ...] = ()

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
    wF_p: np.ndarray  # (3, 3) J_t F_p J_t^+: the filter seen at the end effector
    selection_I_minus_S: np.ndarray | None  # Raibert-Craig I - S in world axes, when it applies
    dr: np.ndarray  # (3,) requested end-effector motion
    dr_allowable: np.ndarray  # (3,) dr' = J_t P_ap J_t^+ dr
    dr_filtered: np.ndarray  # (3,) dr'' = J_t F_p J_t^+ dr
    dtheta_requested: np.ndarray  # (n,) J_t^+ dr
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
    """
    dr = np.asarray(dr, dtype=float)
    if dr.shape != (3,) or not np.all(np.isfinite(dr)):
        raise SettingsError(f"dr must be 3 finite numbers (dx, dy, dphi), got {dr.tolist()!r}")
    if settings.inverse not in INVERSES:
        raise SettingsError(f"unknown inverse {settings.inverse!r}: use moore_penrose or one_two")
    scene = mechanism.scene
    k3 = 3 * mechanism.n_contacts
    f_c = np.asarray(settings.contact_force, dtype=float)
    if f_c.shape != (k3,) or not np.all(np.isfinite(f_c)):
        raise SettingsError(f"the contact force must be {k3} finite numbers, got {f_c.tolist()!r}")
    E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
    E_f = np.array(settings.essential_force, dtype=float).reshape(-1, k3).T
    inverse = settings.inverse
    q = np.asarray(q, dtype=float)

    J_t, J_c = mechanism.jacobians(q)
    J_t_pinv = linalg.pinv(J_t)
    P_ap, P_af = method.allowable_projectors(J_c, inverse=inverse)
    P_af_active = method.active_force_projector(P_af, mechanism.active)
    wP_ep = method.essential_projector(E_p)
    jP_ep = method.joint_essential_motion(J_t, wP_ep)
    F_p = method.filter_matrix(P_ap, jP_ep, inverse=inverse)
    wP_ef = method.essential_projector(E_f)
    jP_ef = method.joint_essential_force(J_c, wP_ef)
    F_f = method.filter_matrix(P_af_active, jP_ef, inverse=inverse)
    wP_ap = method.work_allowable_motion(J_t, P_ap)
    wP_af = method.work_allowable_force(J_c, P_af)
    wF_p = J_t @ F_p @ J_t_pinv

    dtheta_r = J_t_pinv @ dr
    dtheta_a = P_ap @ dtheta_r
    dtheta_f = F_p @ dtheta_r
    dr_a = J_t @ dtheta_a
    dr_f = J_t @ dtheta_f
    tau_r = J_c.T @ f_c
    tau_f = F_f @ tau_r

    position_names = column_names(settings.essential_position, POSITION_AXES)
    force_names = column_names(settings.essential_force, scene.force_axis_names())
    ranks = {
        "J_t": linalg.rank(J_t),
        "J_c": linalg.rank(J_c),
        "P_ap": linalg.rank(P_ap),
        "P_af": linalg.rank(P_af),
        "P_af_active": linalg.rank(P_af_active),
        "J_t P_ap": linalg.rank(J_t @ P_ap),
        "jP_ep": linalg.rank(jP_ep),
        "jP_ep P_ap": linalg.rank(jP_ep @ P_ap),
        "jP_ef": linalg.rank(jP_ef),
        "jP_ef P_af_active": linalg.rank(jP_ef @ P_af_active),
    }
    position = method.motion_feasibility(jP_ep, P_ap, ranks["J_t P_ap"], position_names)
    force = method.force_feasibility(jP_ef, P_af_active, ranks["P_af_active"], force_names)
    warnings = []
    singular = ranks["J_t"] < 3 or ranks["J_c"] < k3
    if ranks["J_t"] < 3:
        warnings.append(f"The arm is at a singular configuration: J_t has rank {ranks['J_t']} < 3, "
                        "so some end-effector motions cannot be requested at all.")
    if ranks["J_c"] < k3:
        warnings.append(f"The contact Jacobian lost rank ({ranks['J_c']} < {k3}): the constraint is "
                        "at a singular configuration.")
    checks = Checks(
        position_feasible=position.feasible,
        force_feasible=force.feasible,
        position_reason=position.reason,
        force_reason=force.reason,
        idempotence={name: method.idempotence_error(P)
                     for name, P in (("P_ap", P_ap), ("P_af", P_af), ("F_p", F_p), ("F_f", F_f))},
        J_c_P_ap=_max_abs(J_c @ P_ap),
        P_af_T_P_ap=_max_abs(P_af.T @ P_ap),
        residuals_position=method.filter_residuals(F_p, P_ap, jP_ep, dtheta_r),
        residuals_force=method.filter_residuals(F_f, P_af_active, jP_ef, tau_r),
        work=float(tau_f @ dtheta_f),
        ranks=ranks,
        singular=bool(singular),
        warnings=tuple(warnings),
    )
    essential_error = {
        "dr_allowable": float(np.linalg.norm(wP_ep @ (dr_a - dr))),
        "dr_filtered": float(np.linalg.norm(wP_ep @ (dr_f - dr))),
    }
    result = Analysis(
        scene_id=scene.id, settings=settings, q=q.copy(), joint_names=tuple(j.name for j in mechanism.joints),
        active=mechanism.active.copy(), position_names=position_names, force_names=force_names,
        T_world_ee=mechanism.end_effector_pose(q), J_t=J_t, J_c=J_c, J_t_pinv=J_t_pinv,
        P_ap=P_ap, P_af=P_af, P_af_active=P_af_active, E_p=E_p, E_f=E_f, wP_ep=wP_ep, jP_ep=jP_ep,
        F_p=F_p, wP_ef=wP_ef, jP_ef=jP_ef, F_f=F_f, wP_ap=wP_ap, wP_af=wP_af, wF_p=wF_p,
        selection_I_minus_S=selection_matrix(mechanism, q),
        dr=dr.copy(), dr_allowable=dr_a, dr_filtered=dr_f, dtheta_requested=dtheta_r,
        dtheta_allowable=dtheta_a, dtheta_filtered=dtheta_f, contact_force=f_c.copy(),
        tau_requested=tau_r, tau_filtered=tau_f, essential_error=essential_error, checks=checks,
    )
    for name, value in vars(result).items():
        if isinstance(value, np.ndarray):
            if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                raise ConfigurationError(f"{name} is not finite at this configuration; "
                                         "move away from the singularity or reset")
            value.setflags(write=False)
    return result


def selection_matrix(mechanism: Mechanism, q: np.ndarray) -> np.ndarray | None:
    """Return Raibert and Craig's ``I - S`` (free directions) in world axes, where it applies.

    It applies when the only contact is a hole on the end effector's link: in the hole's frame the
    peg may translate along the axis only, so ``I - S = diag(1, 0, 0)`` there (eq. (1)-(3) in the plane).
    """
    scene = mechanism.scene
    ee = scene.end_effector
    if len(scene.contacts) != 1:
        return None
    contact = scene.contacts[0]
    if contact.type != "hole" or (contact.at.robot, contact.at.link) != (ee.robot, ee.link):
        return None
    axis = np.array(scene.feature(contact.feature).direction)
    free = np.array([axis[0], axis[1], 0.0])
    return np.outer(free, free)


def _max_abs(A: np.ndarray) -> float:
    return float(np.max(np.abs(A))) if A.size else 0.0
