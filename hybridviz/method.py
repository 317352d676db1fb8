"""The equations of West & Asada (1985) as small pure functions (the table in docs/design.md).

Planar twists and wrenches, ``J_t`` (3, n), ``J_c`` (3k, n), the identity joint-space metric (or the
mass matrix: ``weighted_allowable_projectors``), every rank through ``linalg``'s one tolerance. The
examples use a 2-link arm (unit links, q = (0, pi/2)) whose tip touches the line y = 1 through a
virtual slide along x and a virtual pivot: joints (q1, q2, s, psi).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from hybridviz.errors import SettingsError
from hybridviz.linalg import (
    generalized_inverse,
    intersection_projector,
    pinv,
    range_projector,
    rank,
    union_projector,
)


@dataclass(frozen=True)
class Feasibility:
    """Whether the essential directions of a task survive the constraint, with a reason in words.

    required: rank(P_e), the number of independent essential directions. achieved: rank(P_e P_a), how
    many of them the allowable space reaches. feasible: achieved == required.
    """

    feasible: bool
    required: int
    achieved: int
    reason: str


def allowable_projectors(J_c: np.ndarray, inverse: str = "moore_penrose") -> tuple[np.ndarray, np.ndarray]:
    """Return the joint-space allowable motion and force projectors (P_ap, P_af).

    P_ap = I - J_c^g J_c and P_af = (J_c^g J_c)^T, with J_c^g the inverse named by ``inverse``
    (``"moore_penrose"`` or ``"one_two"``). Both are idempotent and P_af^T P_ap = 0; they are symmetric
    only for Moore-Penrose, but range(P_ap) = null(J_c) for every choice.
    West & Asada (1985), eqs. (11), (12).

    J_c: shape (3k, n), k >= 0 (no rows gives P_ap = I, P_af = 0). Returns two arrays of shape (n, n).

    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> P_ap, P_af = allowable_projectors(J_c)
    >>> print(np.round(3 * P_ap, 6) + 0.0)
    [[ 0.  0.  0.  0.]
     [ 0.  1. -1.  1.]
     [ 0. -1.  1. -1.]
     [ 0.  1. -1.  1.]]
    >>> bool(np.allclose(P_af, np.eye(4) - P_ap))
    True
    """
    J_c = np.asarray(J_c, dtype=float)
    G = generalized_inverse(J_c, inverse) @ J_c
    return np.eye(J_c.shape[1]) - G, G.T.copy()


METRICS = ("identity", "mass")
"""Joint-space metrics: the paper's identity (in SI units) and the mass matrix (Modern Robotics 11.6)."""


def weighted_allowable_projectors(J_c: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (P_ap, P_af) of eqs. (11), (12) with the generalized inverse of the metric W.

    P_ap = I - W^-1 J_c^T (J_c W^-1 J_c^T)^+ J_c is the W-orthogonal projector onto null(J_c): the
    allowable joint motion nearest the request in the norm dtheta^T W dtheta. With W the mass matrix
    that is the dynamically consistent projector of Modern Robotics 11.6 (the allowable motion of least
    kinetic-energy change); with W = I it is the paper's Moore-Penrose P_ap. P_af = (I - P_ap)^T, as in
    (12). P_ap is idempotent with range null(J_c) for every W, and W-self-adjoint (W P_ap = P_ap^T W);
    the essential part of dr'' does not depend on W, since (29) keeps the essential motions whatever
    allowable projector it is given. Evaluated as C^-T (I - B^+ B) C^T with W = C C^T (Cholesky) and
    B = J_c C^-T, the rank through linalg's tolerance.

    J_c: shape (3k, n). W: shape (n, n), symmetric positive definite. Raises SettingsError otherwise.

    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> P_ap, _ = weighted_allowable_projectors(J_c, np.eye(4))
    >>> bool(np.allclose(P_ap, allowable_projectors(J_c)[0]))
    True
    >>> P_ap, P_af = weighted_allowable_projectors(J_c, np.diag([2.0, 1.0, 1.0, 1.0]))
    >>> print(np.round(P_ap @ np.array([0.0, 1.0, -1.0, 1.0]), 6) + 0.0)  # still onto null(J_c)
    [ 0.  1. -1.  1.]
    """
    J_c = np.asarray(J_c, dtype=float)
    W = np.asarray(W, dtype=float)
    n = J_c.shape[1]
    if W.shape != (n, n) or not np.all(np.isfinite(W)) or np.abs(W - W.T).max(initial=0.0) > 1e-9 * (
            1.0 + np.abs(W).max(initial=0.0)):
        raise SettingsError(f"the joint-space metric must be a finite symmetric {n} x {n} matrix")
    try:
        C = np.linalg.cholesky(W)
    except np.linalg.LinAlgError:
        raise SettingsError("the joint-space metric is not positive definite (a joint without mass or "
                            "inertia?): give every body a mass, or use the identity metric") from None
    B = np.linalg.solve(C, J_c.T).T  # J_c C^-T
    R = pinv(B) @ B if J_c.shape[0] else np.zeros((n, n))
    P_ap = np.linalg.solve(C.T, (np.eye(n) - R) @ C.T)
    return P_ap, (np.eye(n) - P_ap).T.copy()


def essential_projector(E: np.ndarray, names: Sequence[str] | None = None) -> np.ndarray:
    """Return the orthogonal projector onto the essential directions, the columns of ``E``.

    Read (15)/(16) as E (E^T E)^-1 E^T (the inverse was lost in the scan); it is evaluated as Q Q^T from
    a QR factorization of E, the same matrix without squaring the condition number.
    West & Asada (1985), eqs. (15), (16).

    E: shape (d, alpha), one essential direction per column (d = 3 per twist or wrench); alpha = 0
    gives the zero matrix. names: optional label per column, used in the error message. Raises
    ``SettingsError`` when the columns are linearly dependent. Returns shape (d, d).

    >>> print(essential_projector(np.array([[1.0], [1.0], [0.0]])))
    [[0.5 0.5 0. ]
     [0.5 0.5 0. ]
     [0.  0.  0. ]]
    """
    E = np.asarray(E, dtype=float)
    d, alpha = E.shape
    if alpha == 0:
        return np.zeros((d, d))
    if rank(E) < alpha:
        j = next(j for j in range(1, alpha + 1) if rank(E[:, :j]) < j) - 1
        label = f"column {j}" + (f" ({names[j]})" if names is not None else "")
        raise SettingsError(
            f"the essential directions are linearly dependent: {label} is a combination of the "
            f"columns before it; remove one of the dependent columns"
        )
    Q, _ = np.linalg.qr(E)
    return Q @ Q.T


def filter_matrix(P_a: np.ndarray, P_e: np.ndarray, inverse: str = "moore_penrose") -> np.ndarray:
    """Return the filter F = P_a (P_e P_a)^g P_e, for motion (F_p) or force (F_f).

    F is idempotent and satisfies (24) P_a F = F; when the task is feasible, rank(P_e P_a) = rank(P_e),
    it also satisfies (25) P_e F = P_e for either inverse (Moore-Penrose gives the minimum-norm joint
    motion). West & Asada (1985), eqs. (29), (30).

    P_a: shape (n, n), allowable projector (P_ap, or the active P_af). P_e: shape (n, n), essential
    projector in joint space (jP_ep or jP_ef). Returns shape (n, n).

    >>> J_t = np.array([[-1.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> P_ap, _ = allowable_projectors(J_c)
    >>> jP_ep = joint_essential_motion(J_t, essential_projector(np.array([[1.0], [0.0], [0.0]])))
    >>> F_p = filter_matrix(P_ap, jP_ep)
    >>> dr = np.array([1.0, 1.0, -1.0])  # requested: right 1, up 1 (into the line), turn -1
    >>> print(np.round(J_t @ P_ap @ pinv(J_t) @ dr, 4) + 0.0)  # dr': part of the x is lost
    [ 0.6667  0.     -0.6667]
    >>> print(np.round(J_t @ F_p @ pinv(J_t) @ dr, 4) + 0.0)  # dr'': the essential x is kept
    [ 1.  0. -1.]
    """
    return P_a @ generalized_inverse(P_e @ P_a, inverse) @ P_e


@dataclass(frozen=True)
class MotionFilter:
    """The position filter of a task and the requested joint motion it acts on.

    ``dtheta'' = F_p J_t_request dr`` is the filtered joint motion for a requested end-effector motion
    ``dr`` (3,); ``dr'' = J_t dtheta''``. jP_ep and F_p: shape (n, n); J_t_request: shape (n, 3).
    workspace: True when the essential motions were taken in workspace coordinates (the form for an
    end effector with fewer independent motions than coordinates: ``essential_motion_request``).
    """

    jP_ep: np.ndarray
    F_p: np.ndarray
    J_t_request: np.ndarray
    workspace: bool


def essential_motion_request(J_t: np.ndarray, wP_ep: np.ndarray, J_t_pinv: np.ndarray | None = None,
                             workspace: bool | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """Return (jP_ep, J_t_request, workspace): the essential projector in joint space and the request map.

    With J_t of full row rank (3) this is the paper's joint-space form: jP_ep = J_t^+ wP_ep J_t (19) and
    the requested joint motion J_t^+ dr. With fewer independent end-effector motions than task
    coordinates (an arm of 1 or 2 joints, or a singular configuration), J_t^+ dr keeps only the part of
    dr that J_t can make, and the essential part of dr is lost before any filter: the paper then works in
    workspace coordinates ("Coordinate Transformation", nu <= 6). The equivalent joint-space form used
    here, with X = wP_ep J_t (the essential end-effector motion of a joint motion):

        jP_ep = X^+ X                               onto the joint motions that move essential variables
        J_t_request = J_t^+ + X^+ (I - J_t J_t^+)    J_t^+ dr, corrected so that X dtheta_r = wP_ep dr

    The correction is zero when J_t has full row rank, and X dtheta_r = wP_ep dr whenever rank(X) =
    alpha. Then (29) with this jP_ep keeps wP_ep J_t F_p = X, so dr'' = J_t F_p dtheta_r has the
    essential part of dr whenever the task is feasible. (With full row rank and Moore-Penrose, the F_p of
    (29) is the same with either jP_ep when the task is feasible.)

    J_t: shape (3, n). wP_ep: shape (3, 3), eq. (15). J_t_pinv: J_t^+ if the caller has it.
    workspace: which form to take; by default the workspace form exactly when J_t has rank < 3 here.
    The analysis follows the structure as the paper does (``Mechanism.structural_ranks["J_t"] < 3``),
    so a singular configuration of a 3-joint arm keeps (19); a controller should pass the same.
    """
    J_t = np.asarray(J_t, dtype=float)
    J_t_pinv = pinv(J_t) if J_t_pinv is None else J_t_pinv
    if workspace is None:
        workspace = rank(J_t) < J_t.shape[0]
    if not workspace:
        return J_t_pinv @ wP_ep @ J_t, J_t_pinv, False
    X = wP_ep @ J_t
    X_pinv = pinv(X)
    request = J_t_pinv + X_pinv @ (np.eye(J_t.shape[0]) - J_t @ J_t_pinv)
    return X_pinv @ X, request, True


def motion_filter(J_t: np.ndarray, P_ap: np.ndarray, wP_ep: np.ndarray, inverse: str = "moore_penrose",
                  workspace: bool | None = None) -> MotionFilter:
    """Return the position filter F_p (29) and the requested joint motion it acts on, for any J_t.

    ``essential_motion_request`` gives jP_ep and the request map (the paper's joint-space form when J_t
    has full row rank, the workspace form otherwise); F_p = P_ap (jP_ep P_ap)^g jP_ep. A controller's
    reference rate is ``F_p @ J_t_request @ v_r``; its joint-error filter is ``F_p``.
    West & Asada (1985), eqs. (17)-(19), (29) and "Coordinate Transformation".

    J_t: shape (3, n). P_ap: shape (n, n), eq. (11). wP_ep: shape (3, 3), eq. (15). inverse: as in
    ``filter_matrix``. workspace: as in ``essential_motion_request`` (pass
    ``mechanism.structural_ranks["J_t"] < 3`` to agree with the analysis everywhere).

    A free 2-joint arm (unit links, q = (0, pi/2); no contact, so P_ap = I) with x and y essential:
    J_t^+ dr loses half of the requested x; the filtered motion keeps all of it.

    >>> J_t = np.array([[-1.0, -1.0], [1.0, 0.0], [1.0, 1.0]])
    >>> dr = np.array([1.0, 0.0, 0.0])
    >>> print(np.round(J_t @ pinv(J_t) @ dr, 4) + 0.0)
    [ 0.5  0.  -0.5]
    >>> f = motion_filter(J_t, np.eye(2), np.diag([1.0, 1.0, 0.0]))
    >>> print(np.round(J_t @ f.F_p @ f.J_t_request @ dr, 4) + 0.0, f.workspace)
    [ 1.  0. -1.] True
    """
    jP_ep, request, workspace = essential_motion_request(J_t, wP_ep, workspace=workspace)
    return MotionFilter(jP_ep=jP_ep, F_p=filter_matrix(P_ap, jP_ep, inverse), J_t_request=request,
                        workspace=workspace)


def work_allowable_motion(J_t: np.ndarray, P_ap: np.ndarray) -> np.ndarray:
    """Return wP_ap = J_t P_ap J_t^+, the allowable motion seen at the end effector.

    West & Asada (1985), eq. (17). J_t: shape (3, n). P_ap: shape (n, n). Returns shape (3, 3), acting
    on twists (v_x, v_y, w_z).
    """
    return J_t @ P_ap @ pinv(J_t)


def work_allowable_force(J_c: np.ndarray, P_af: np.ndarray) -> np.ndarray:
    """Return wP_af = (J_c^T)^+ P_af J_c^T, the allowable force seen at the contacts.

    West & Asada (1985), eq. (18), read as the mirror of (17). J_c: shape (3k, n). P_af: shape (n, n),
    for example the active projector. Returns shape (3k, 3k), acting on wrenches (f_x, f_y, m_z) per
    contact.
    """
    return pinv(J_c.T) @ P_af @ J_c.T


def joint_essential_motion(J_t: np.ndarray, wP_ep: np.ndarray) -> np.ndarray:
    """Return jP_ep = J_t^+ wP_ep J_t, the essential motion projector in joint space.

    West & Asada (1985), eq. (19). J_t: shape (3, n). wP_ep: shape (3, 3). Returns shape (n, n).
    """
    return pinv(J_t) @ wP_ep @ J_t


def joint_essential_force(J_c: np.ndarray, wP_ef: np.ndarray) -> np.ndarray:
    """Return jP_ef = J_c^T wP_ef (J_c^T)^+, the essential force projector in joint space.

    West & Asada (1985), eq. (20), read with the essential force at the contact. J_c: shape (3k, n).
    wP_ef: shape (3k, 3k). Returns shape (n, n).
    """
    return J_c.T @ wP_ef @ pinv(J_c.T)


def active_force_projector(P_af: np.ndarray, active: Sequence[bool]) -> np.ndarray:
    """Return the orthogonal projector onto the allowable forces the active joints can exert.

    The passive joints (virtual joints always) carry no torque, so the allowable force space is
    span(A) ∩ range(P_af), A = diag(active), computed by (A7). West & Asada (1985), section 2,
    "Passive Joints", and eq. (A7).

    P_af: shape (n, n). active: n booleans, True for an actuated joint. Returns shape (n, n).

    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> _, P_af = allowable_projectors(J_c)
    >>> P = active_force_projector(P_af, [True, True, False, False])
    >>> rank(P)  # only the normal force on the line: tau = J_c^T (0, 1, 0) = (1, 0, 0, 0)
    1
    >>> print(np.round(P, 6) + 0.0)
    [[1. 0. 0. 0.]
     [0. 0. 0. 0.]
     [0. 0. 0. 0.]
     [0. 0. 0. 0.]]
    """
    return intersection_projector(np.diag(np.asarray(active, dtype=float)), P_af)


def combine_constraints(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Return (P_ap, P_af) of several constraints acting together, as orthogonal projectors.

    Allowable motions must be allowable for every constraint: the intersection (A7) of the ranges of the
    P_ap_i. Allowable forces include those of every constraint: the union (A6) of the ranges of the
    P_af_i. The result equals the Moore-Penrose projectors of the stacked Jacobian [J_c1; J_c2; ...].
    West & Asada (1985), section 2, "Extension To Multiple Constraints", eqs. (A6), (A7).

    pairs: one or more (P_ap_i, P_af_i), each of shape (n, n), from any inverse. Returns two (n, n).
    """
    pairs = list(pairs)
    if not pairs:
        raise ValueError("combine_constraints needs at least one (P_ap, P_af) pair")
    P_ap, P_af = range_projector(pairs[0][0]), range_projector(pairs[0][1])
    for P_ap_i, P_af_i in pairs[1:]:
        P_ap = intersection_projector(P_ap, P_ap_i)
        P_af = union_projector(P_af, P_af_i)
    return P_ap, P_af


def constraint_feedforward(J_c: np.ndarray, v_c: np.ndarray, inverse: str = "moore_penrose") -> np.ndarray:
    """Return the joint velocity J_c^g v_c that follows a moving constraint (the FFA term).

    West & Asada (1985), section 4, "Implementation In A Hybrid Controller". J_c: shape (3k, n). v_c:
    shape (3k,), the constraint's twist per contact [m/s, m/s, rad/s]. Returns shape (n,) [rad/s or m/s].
    """
    return generalized_inverse(J_c, inverse) @ v_c


def load_sharing_torque(P_af: np.ndarray, J_t: np.ndarray, f_t: np.ndarray) -> np.ndarray:
    """Return tau_d = P_af J_t^T f_t, the joint torques that let the constraint bear an end-effector load.

    West & Asada (1985), eq. (31). P_af: shape (n, n). J_t: shape (3, n). f_t: shape (3,), the wrench
    (f_x, f_y, m_z) of the load [N, N, N m]. Returns shape (n,) [N m or N].

    >>> J_t = np.array([[-1.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> _, P_af = allowable_projectors(J_c)
    >>> tau = load_sharing_torque(P_af, J_t, np.array([0.0, -10.0, 0.0]))  # 10 N down at the tip
    >>> print(np.round(tau, 6) + 0.0)
    [-10.   0.   0.   0.]
    """
    return P_af @ J_t.T @ f_t


def motion_feasibility(
    jP_ep: np.ndarray,
    P_ap: np.ndarray,
    allowable_dof: int,
    essential_names: Sequence[str],
    direction_projectors: Sequence[np.ndarray] | None = None,
    *,
    ranks: tuple[int, int] | None = None,
) -> Feasibility:
    """Return whether the essential motions survive the constraint: rank(jP_ep P_ap) == rank(jP_ep).

    jP_ep: shape (n, n), eq. (19). P_ap: shape (n, n), eq. (11). allowable_dof: degrees of freedom left
    at the end effector (rank(J_t P_ap)). essential_names: one label per essential direction, e.g.
    ("x", "y"). direction_projectors: optional jP_ep of each essential direction alone, in the order of
    the names; with them the reason names the directions that no allowable motion reaches.
    ranks: optional (rank(jP_ep), rank(jP_ep P_ap)) when the caller already has them from its own
    SVDs under ``linalg``'s tolerance; they are then not recomputed. West & Asada (1985), eqs. (25)-(28).

    >>> J_t = np.array([[-1.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> P_ap, _ = allowable_projectors(J_c)
    >>> jP_y = joint_essential_motion(J_t, np.diag([0.0, 1.0, 0.0]))
    >>> motion_feasibility(jP_y, P_ap, 1, ["y"], [jP_y]).reason
    'the constraint blocks the essential motion: no allowable joint motion moves the end effector along y'
    """
    return _feasibility(jP_ep, P_ap, allowable_dof, essential_names, direction_projectors, _MOTION_WORDS,
                        ranks)


def force_feasibility(
    jP_ef: np.ndarray,
    P_af_active: np.ndarray,
    allowable_dof: int,
    essential_names: Sequence[str],
    direction_projectors: Sequence[np.ndarray] | None = None,
    *,
    ranks: tuple[int, int] | None = None,
) -> Feasibility:
    """Return whether the active joints can exert the essential forces: rank(jP_ef P_af) == rank(jP_ef).

    jP_ef: shape (n, n), eq. (20). P_af_active: shape (n, n), from ``active_force_projector``.
    allowable_dof: independent contact forces the active joints control (rank(P_af_active)).
    essential_names: one label per essential force, e.g. ("f_y",). direction_projectors: optional jP_ef
    of each essential force alone, in the order of the names, to name the blocked ones. ranks:
    optional (rank(jP_ef), rank(jP_ef P_af_active)), as in ``motion_feasibility``.
    West & Asada (1985), eq. (30) and "Passive Joints".
    """
    return _feasibility(jP_ef, P_af_active, allowable_dof, essential_names, direction_projectors, _FORCE_WORDS,
                        ranks)


def filter_residuals(F: np.ndarray, P_a: np.ndarray, P_e: np.ndarray, dtheta_r: np.ndarray) -> dict[str, float]:
    """Return the residuals of the filter conditions (22)-(25) for one requested joint motion.

    With dtheta_t = F dtheta_r: "eq22" = ||P_a dtheta_t - dtheta_t||, "eq23" = ||P_e dtheta_t -
    P_e dtheta_r|| (Euclidean norms, in the joint units of dtheta_r), "eq24" = ||P_a F - F||, "eq25" =
    ||P_e F - P_e|| (largest absolute entry, dimensionless). West & Asada (1985), eqs. (22)-(25).

    F, P_a, P_e: shape (n, n). dtheta_r: shape (n,).
    """
    dtheta_t = F @ dtheta_r
    return {
        "eq22": float(np.linalg.norm(P_a @ dtheta_t - dtheta_t)),
        "eq23": float(np.linalg.norm(P_e @ dtheta_t - P_e @ dtheta_r)),
        "eq24": _max_abs(P_a @ F - F),
        "eq25": _max_abs(P_e @ F - P_e),
    }


def idempotence_error(P: np.ndarray) -> float:
    """Return ||P P - P|| as the largest absolute entry (0 for a projector, up to rounding).

    P: shape (n, n).

    >>> idempotence_error(np.array([[1.0, 1.0], [0.0, 0.0]]))
    0.0
    """
    return _max_abs(P @ P - P)


_MOTION_WORDS = {
    "noun": ("essential motion", "essential motions"),
    "too_few": "but the constraint leaves only {dof} at the end effector",
    "dof": ("degree of freedom", "degrees of freedom"),
    "blocked": "the constraint blocks the essential motion",
    "lost": "no allowable joint motion moves the end effector along {names}",
    "ok": "the allowable joint motions reach every essential motion",
}
_FORCE_WORDS = {
    "noun": ("essential force", "essential forces"),
    "too_few": "but the constraint and the passive joints leave only {dof} at the contact",
    "dof": ("controllable force direction", "controllable force directions"),
    "blocked": "the constraint and the passive joints block the essential force",
    "lost": "no allowable torque of the active joints exerts a contact force along {names}",
    "ok": "the active joints can exert every essential force",
}


def _feasibility(
    P_e: np.ndarray,
    P_a: np.ndarray,
    allowable_dof: int,
    names: Sequence[str],
    direction_projectors: Sequence[np.ndarray] | None,
    words: dict[str, object],
    ranks: tuple[int, int] | None = None,
) -> Feasibility:
    """Return the Feasibility of essential projector P_e against allowable projector P_a, in words."""
    required, achieved = (rank(P_e), rank(P_e @ P_a)) if ranks is None else ranks
    listed = f" ({', '.join(names)})" if len(names) else ""
    task = f"{_count(required, words['noun'])}{listed}"
    if achieved == required:
        return Feasibility(True, required, achieved, f"feasible: {task}; {words['ok']}")
    if required > allowable_dof:
        dof = _count(allowable_dof, words["dof"])
        return Feasibility(False, required, achieved, f"{task} {words['too_few'].format(dof=dof)}")
    lost = [
        name
        for name, P_i in zip(names, direction_projectors or ())
        if rank(P_i @ P_a) < rank(P_i)
    ]
    if lost:
        detail = words["lost"].format(names=" or ".join(lost))
    else:
        reached = _count(achieved, ("independent combination", "independent combinations"))
        detail = f"the allowable space reaches only {reached} of the {task}"
    return Feasibility(False, required, achieved, f"{words['blocked']}: {detail}")


def _count(k: int, forms: tuple[str, str]) -> str:
    """Return "1 thing" or "k things"."""
    return f"{k} {forms[0] if k == 1 else forms[1]}"


def _max_abs(M: np.ndarray) -> float:
    """Return the largest absolute entry of M (0 for an empty matrix)."""
    return float(np.max(np.abs(M), initial=0.0))
