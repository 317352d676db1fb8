"""The hybrid position/force controller of West & Asada (1985), Figure 7, reconstructed in joint space.

:class:`Controller` reads the joint angles, rates and contact force sensor and writes the active joints'
torques, in the modes ``west_asada``, ``p_ap``, ``selection`` and ``no_force``; this module is the
reference path (the lock-step, :mod:`hybridviz.sim.batch`, is the fast one). The control law,
"Arbitrary directions" (held loosely), "Contact lost" (feedback on every joint) and the closed forms are
in docs/design.md, "The simulation".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hybridviz import linalg, method
from hybridviz.analysis import Settings, analyze, selection_matrix
from hybridviz.errors import HybridvizError, SettingsError
from hybridviz.gains import DEFAULT_GAINS
from hybridviz.mechanism import PLANAR_ROWS, Mechanism, wrap_angle

MODES = ("west_asada", "p_ap", "selection", "no_force")
ARBITRARY_STIFFNESS = 0.05
"""K_a / K_p of the loose hold on the arbitrary allowable directions (D_a / K_d is its square root)."""
FAST_COND_LIMIT = 1e6
"""The fast path's closed forms (the lock-step, :mod:`hybridviz.sim.batch`) run while the 1-norm condition
number of each small matrix they invert (``K``, or a Gram ``J J^T``) stays below this; beyond it the step
takes the reference path here (SVD, rank tolerance). At 1e6 the two agree to about 1e-10 relative
(``notes/numerics.md``)."""
__all__ = ["ARBITRARY_STIFFNESS", "DEFAULT_GAINS", "FAST_COND_LIMIT", "MODES", "ControlOutput", "Controller",
           "InfeasibleTaskError", "check_mode", "check_settings", "reference_pose"]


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


class Controller:
    """The hybrid controller of one mechanism; holds the reference and the force integral.

    Not thread-safe (its own Pinocchio data). `update` is the only per-step call: the reference step.
    ``fast`` is accepted and ignored (every step here is the reference one; the fast path is the
    lock-step's). Overriding ``filters`` on an instance changes the reference step, and the lock-step
    then leaves the simulation to it (``batch.alone_reason``).
    """

    # A student's drag moves the task target a little every frame (about 30 a second). The applied
    # offset follows the requested one to first order: each step covers OFFSET_RATE dt of the distance
    # still to go, at most OFFSET_SPEED dt, and a distance within OFFSET_SNAP at once (then it stops
    # exactly). Stepping at full speed until each frame's target is reached instead turns every frame
    # into a pulse of reference velocity whose kicks through the damping term lift the jig hand's foot
    # off its surface (any drag with a y part did, at 0.5 m/s; tests/test_control.py has the drag).
    OFFSET_SPEED = 0.1  # [m/s, rad/s]
    OFFSET_RATE = 8.0  # [1/s]
    OFFSET_SNAP = 1e-9  # [m, rad]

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
        gains = mechanism.gains  # the defaults, lowered for a light arm, then the scene's (hybridviz.gains)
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
        self._moving = []  # (pinocchio slide joint id, line point, velocity, line angle) of moving features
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
            if np.any(v):
                self._moving.append((self.model.getJointId(f"{contact.name}_slide"), np.array(feature.point), v,
                                     math.atan2(d[1], d[0])))
            if contact.type == "surface":  # a frictionless surface moves the foot only along its normal
                normal = np.array([-d[1], d[0]])
                v = normal * float(normal @ v)
            self._v_c[3 * ci:3 * ci + 2] = v
        self._virtual_cols = np.flatnonzero(self.passive & np.array([j.virtual for j in mechanism.joints]))
        self._robot_cols = np.arange(self.n_robot)
        self._planar = list(PLANAR_ROWS)
        ee = scene.end_effector
        # Raibert and Craig's force command is the task's contact wrench carried to the end effector; at
        # a single contact at the end effector's own point that map is the identity (the peg).
        self._selection_at_ee = (len(scene.contacts) == 1 and scene.contacts[0].type != "grasp" and (
            scene.contacts[0].at.robot, scene.contacts[0].at.link, scene.contacts[0].at.point)
            == (ee.robot, ee.link, ee.point))
        # The end effector's chain has as many joints as J_t's structural rank allows: with fewer than
        # three the trajectory is filtered in workspace coordinates (:meth:`_trajectory_rate`).
        J_t0, _ = mechanism.jacobians(mechanism.q_start)
        self.task_rank = linalg.rank(J_t0)
        self._waypoints = np.array(scene.task.waypoints, dtype=float)
        self._force = np.array(scene.task.force, dtype=float)
        self.reset()

    def _set_essential(self, settings: Settings) -> None:
        """Take the essential variables of `settings`: E_p (3, alpha), E_f (3k, beta) and what follows."""
        k3 = 3 * self.mechanism.n_contacts
        self.settings = settings
        self.E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
        self.E_f = np.array(settings.essential_force, dtype=float).reshape(-1, k3).T
        self._wP_ep, self._wP_ef = _projector(self.E_p), _projector(self.E_f)
        self._I_minus_S = selection_matrix(self.mechanism, self.mechanism.q_start, self.E_p)
        # Unit axes: the essential errors are those rows of the pose error (E_p^T for general directions).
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
        """The part of the target offset already applied (3,) (it follows to first order, at most
        OFFSET_SPEED)."""
        return np.array(self._applied)

    def set_mode(self, mode: str) -> None:
        """Switch the controller mode (raises HybridvizError where it does not apply)."""
        check_mode(self.mechanism, mode)
        self.mode = mode

    def set_target_offset(self, offset) -> None:
        """Set an extra end-effector displacement (3,) (dx, dy, dphi) added to the task target."""
        offset = np.asarray(offset, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise HybridvizError(f"a target offset must be 3 finite numbers (dx, dy, dphi), got {offset!r}")
        self._offset = offset.tolist()

    # ------------------------------------------------------------------------------- kinematics
    def measure(self, theta: np.ndarray, theta_dot: np.ndarray, t: float = 0.0):
        """Return (q, qd, J_t, J_c) at the measured robot joint state (n_robot,) each, at time t [s].

        A moving feature (its ``velocity``) is where it is at t: the controller's model moves its line
        (the slide joint's placement), so the virtual joints, J_c and the closure residual follow it.
        """
        model, data = self.model, self.data
        q = self.theta_d
        q[:self.n_robot] = theta
        for jid, point, v, line_angle in self._moving:
            x, y = point + v * t
            c, s_ = math.cos(line_angle), math.sin(line_angle)
            model.jointPlacements[jid] = pin.SE3(np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]),
                                                 np.array([x, y, 0.0]))
        if self._virtual:
            pin.framesForwardKinematics(model, data, q)
            for ci, slide, pivot, point, d, line_angle in self._virtual:
                M = data.oMf[self._fa[ci]]
                p = M.translation
                if self._moving:
                    point = self._feature_point(ci, point, t)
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

    def _feature_point(self, ci: int, point: np.ndarray, t: float) -> np.ndarray:
        """The line point (2,) of contact ci's feature at time t (it moves with the feature's velocity)."""
        v = self.scene.feature(self.scene.contacts[ci].feature).velocity
        return point + np.array(v) * t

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
        # Fewer joints than task coordinates: J_t J_t^T is singular for every pose, so the rank-tolerant
        # pseudo-inverse (and the workspace-coordinate filter below) instead of the closed form.
        J_t_pinv = J_t.T @ np.linalg.inv(J_t @ J_t.T) if self.task_rank == 3 else linalg.pinv(J_t)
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
            elif self.task_rank < 3:  # workspace coordinates (see _trajectory_rate)
                F = method.motion_filter(J_t, N @ N.T, self._wP_ep).F_p
            else:
                P_ap = N @ N.T
                F = method.filter_matrix(P_ap, method.joint_essential_motion(J_t, self._wP_ep))
        if mode == "no_force":
            return F, J_t_pinv, J_c_pinv, None
        if mode == "selection":
            S = np.eye(3) - self._I_minus_S
            return F, J_t_pinv, J_c_pinv, J_t.T @ S @ self._wrench_to_ee()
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

    def _trajectory_rate(self, J_t, J_c, F, J_t_pinv, v_r) -> np.ndarray:
        """Return the filtered joint rate (n,) for the reference twist v_r (3,): ``F J_t^+ v_r``.

        With fewer joints than task coordinates (rank J_t < 3) ``J_t J_t^+ v_r`` is not ``v_r``, so the
        joint-space form would keep the essential part of the wrong twist; the paper then works in
        workspace coordinates: :func:`hybridviz.method.motion_filter`'s request map in place of J_t^+
        (the allowable joint rate whose essential motion is the requested one, ``E_p^T J_t F r =
        E_p^T v_r``; the same as ``F_p J_t^+ v_r`` whenever J_t has full rank). Other modes keep J_t^+.
        """
        if self.task_rank == 3 or self.mode not in ("west_asada", "no_force"):
            return F @ (J_t_pinv @ v_r)
        N = linalg.null_space_basis(J_c)
        return F @ (method.motion_filter(J_t, N @ N.T, self._wP_ep).J_t_request @ v_r)

    def _wrench_to_ee(self) -> np.ndarray:
        """Return the map (3, 3k) from the contact wrenches to one wrench at the end effector's point.

        Each contact's force moves to the end effector with its moment about it,
        ``m_ee = m_c + (p_c - p_ee) x f_c`` (positions at the last :meth:`measure`); exactly the identity
        for a single contact at the end effector (Raibert and Craig's own case).
        """
        k = len(self._fa)
        if self._selection_at_ee:
            return np.eye(3)
        p_ee = self.data.oMf[self._ee].translation
        T = np.zeros((3, 3 * k))
        for i, fa in enumerate(self._fa):
            r = self.data.oMf[fa].translation - p_ee
            T[:, 3 * i:3 * i + 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-r[1], r[0], 1.0]]
        return T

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
        return self._update_reference(t, theta, theta_dot, f_measured, in_contact)

    def _update_reference(self, t, theta, theta_dot, f_measured, in_contact) -> ControlOutput:
        """The reference step: Pinocchio kinematics, :meth:`filters` (SVD, QR), numpy throughout."""
        dt = self.dt
        q, qd, J_t, J_c = self.measure(theta, theta_dot, t)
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
        d = self.offset - applied
        lim = self.OFFSET_SPEED * dt
        step = np.where(np.abs(d) <= self.OFFSET_SNAP, d, np.clip(self.OFFSET_RATE * dt * d, -lim, lim))
        applied = applied + step
        self._applied = applied.tolist()
        v_r = v_r + step / dt
        target = np.array(self._x0) + disp + applied

        # Reference: re-close on the constraint, then integrate the filtered trajectory (FFA).
        theta_d = q + F @ (self.theta_d - q)
        theta_d_dot = self._trajectory_rate(J_t, J_c, F, J_t_pinv, v_r)
        if np.any(self._v_c):  # FFA, with no essential part: the moving constraint drags no essential variable
            theta_d_dot = theta_d_dot + J_c_pinv @ self._v_c - F @ (J_c_pinv @ self._v_c)
        theta_d = theta_d + theta_d_dot * dt
        self._theta_d = theta_d.tolist()

        if in_contact:
            tau = self.kp * (F @ (theta_d - q)) + self.kd * (F @ (theta_d_dot - qd))
        else:  # contact lost: feedback on every joint (module docstring, "Contact lost")
            tau = self.kp * (theta_d - q) + self.kd * (theta_d_dot - qd)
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

    def step_values(self, t: float, theta: list, theta_dot: list, f_measured: list, in_contact: bool):
        """:meth:`update` on lists: (tau, q, qd, ee_x, ee_y, ee_angle, ee_target, essential_error,
        force_target, closure_residual, saturated), lists of floats but for the floats and the tuple of
        names. theta, theta_dot: (n_robot,); f_measured: (3k,)."""
        out = self._update_reference(t, np.array(theta, dtype=float), np.array(theta_dot, dtype=float),
                                     np.array(f_measured, dtype=float), in_contact)
        return (out.tau.tolist(), out.q.tolist(), out.qd.tolist(), float(out.ee_position[0]),
                float(out.ee_position[1]), out.ee_angle, out.ee_target.tolist(), out.essential_error.tolist(),
                out.force_target.tolist(), out.closure_residual.tolist(), out.saturated)
