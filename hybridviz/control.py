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

applied on the active joints only, clipped at each link's torque limit. ``F`` is the motion filter of
the mode: ``F_p = P_ap (jP_ep P_ap)^g jP_ep`` (eq. (29)) for ``west_asada`` and ``no_force``, ``P_ap``
alone (eq. (11)) for ``p_ap``, and Raibert and Craig's ``J_t^+ (I - S) J_t`` for ``selection``, whose
force filter is ``J_t^T S (J_t^T)^+`` in place of ``F_f = P_af (jP_ef P_af)^g jP_ef`` (eq. (30)).
``no_force`` switches the force loop off (no ``tau_f`` at all). The integral term and the re-closing of
the reference are what ``notes/control.md`` found necessary for robustness; gains are per scene.

Closed forms (no pinv per step): with N an orthonormal basis of null(J_c) and ``B = E_p^T J_t N``
square, ``F_p = N B^-1 E_p^T J_t``; with T an orthonormal basis of the active allowable torques and
``B_f = E_f^T (J_c^T)^+ T`` square, ``F_f J_c^T w = T B_f^-1 E_f^T w``. Other shapes fall back to the
literal formulas of :mod:`hybridviz.method`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hybridviz import method
from hybridviz.analysis import force_columns, position_columns, selection_matrix
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import PLANAR_ROWS, Mechanism, wrap_angle

MODES = ("west_asada", "p_ap", "selection", "no_force")
DEFAULT_GAINS = {"kp": 1500.0, "kd": 30.0, "kf": 0.5, "ki": 200.0}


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

    Not thread-safe (its own Pinocchio data). `update` is the only per-step call.
    """

    OFFSET_SPEED = 0.5  # a student's target drag is followed at most this fast [m/s or rad/s]

    def __init__(self, mechanism: Mechanism, mode: str = "west_asada"):
        check_mode(mechanism, mode)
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
        self.E_p = np.array(position_columns(scene.essential_position), dtype=float).reshape(-1, 3).T
        self.E_f = np.array(force_columns(scene, scene.essential_force), dtype=float).reshape(-1, k3).T
        self.essential_axes = [("x", "y", "phi").index(a) for a in scene.essential_position]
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
        self.reset()

    # ------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """Return the reference, the force integral and the target offset to the start."""
        q0 = self.mechanism.q_start
        self.theta_d = q0.copy()
        self.integral = np.zeros(3 * self.mechanism.n_contacts)
        self.offset = np.zeros(3)
        self.applied_offset = np.zeros(3)
        self._x0 = None
        self._first = True

    def set_mode(self, mode: str) -> None:
        """Switch the controller mode (raises HybridvizError where it does not apply)."""
        check_mode(self.mechanism, mode)
        self.mode = mode

    def set_target_offset(self, offset) -> None:
        """Set an extra end-effector displacement (3,) (dx, dy, dphi) added to the task target."""
        offset = np.asarray(offset, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise HybridvizError(f"a target offset must be 3 finite numbers (dx, dy, dphi), got {offset!r}")
        self.offset = offset.copy()

    # ------------------------------------------------------------------------------- kinematics
    def measure(self, theta: np.ndarray, theta_dot: np.ndarray):
        """Return (q, qd, J_t, J_c) at the measured robot joint state (n_robot,) each."""
        model, data = self.model, self.data
        q = self.theta_d.copy()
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
                F = method.filter_matrix(P_ap, method.joint_essential_motion(J_t, self.E_p @ self.E_p.T))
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
            jP_ef = C @ self.E_f @ self.E_f.T @ C_pinv
            force_map = method.filter_matrix(P_af_active, jP_ef) @ C
        return F, J_t_pinv, J_c_pinv, force_map

    # ------------------------------------------------------------------------------------- step
    def update(self, t: float, theta: np.ndarray, theta_dot: np.ndarray, f_measured: np.ndarray,
               in_contact: bool) -> ControlOutput:
        """Return the torques for the measured state at time t [s].

        theta, theta_dot: (n_robot,) robot joint angles [rad] and rates [rad/s]. f_measured: (3k,)
        the contact wrench sensor (robot on environment). in_contact: False once the sensor says the
        contact has lifted off (the force integral is then frozen).
        """
        dt = self.dt
        q, qd, J_t, J_c = self.measure(theta, theta_dot)
        data = self.data
        M_ee = data.oMf[self._ee]
        ee_p = M_ee.translation[:2].copy()
        ee_a = math.atan2(M_ee.rotation[1, 0], M_ee.rotation[0, 0])
        residual = self._residual()
        if self._x0 is None:
            self._x0 = np.array([ee_p[0], ee_p[1], ee_a])

        F, J_t_pinv, J_c_pinv, force_map = self.filters(J_t, J_c)
        disp, v_r = reference_pose(self._waypoints, self.scene.task.duration, t)
        step = np.clip(self.offset - self.applied_offset, -self.OFFSET_SPEED * dt, self.OFFSET_SPEED * dt)
        self.applied_offset = self.applied_offset + step
        v_r = v_r + step / dt
        target = self._x0 + disp + self.applied_offset

        # Reference: re-close on the constraint, then integrate the filtered trajectory (FFA).
        theta_d = q + F @ (self.theta_d - q)
        theta_d_dot = F @ (J_t_pinv @ v_r)
        if np.any(self._v_c):
            theta_d_dot = theta_d_dot + J_c_pinv @ self._v_c
        theta_d = theta_d + theta_d_dot * dt
        self.theta_d = theta_d

        tau = self.kp * (F @ (theta_d - q)) + self.kd * (F @ (theta_d_dot - qd))
        f_target = self._force.copy()
        if force_map is not None:
            if self._first:
                f_measured = f_target  # no reading yet: start from the target, not from a transient
            error = f_target - f_measured
            if in_contact:
                self.integral = self.integral + error * dt
            tau = tau + force_map @ (f_target + self.kf * error + self.ki * self.integral)
        self._first = False
        tau = tau + pin.computeGeneralizedGravity(self.model, data, q)
        tau[self.passive] = 0.0
        clipped = np.clip(tau, -self.limits, self.limits)
        saturated = tuple(self.joint_names[i] for i in np.flatnonzero(clipped != tau))

        error_pose = target - np.array([ee_p[0], ee_p[1], ee_a])
        error_pose[2] = wrap_angle(error_pose[2])
        return ControlOutput(
            tau=clipped, q=q, qd=qd, ee_position=ee_p, ee_angle=ee_a, ee_target=target,
            essential_error=error_pose[self.essential_axes], force_target=f_target,
            closure_residual=residual, saturated=saturated,
        )
