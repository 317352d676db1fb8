"""The controller's fast path: the step of :mod:`hybridviz.sim.control` on Python floats, built per structure.

:class:`FastPath` precomputes a mechanism's planar kinematics and constant virtual columns and builds
each mode's step as a closure (unrolled for a three-joint arm in one contact); a step past its guard or
outside its closed forms runs on the reference path (docs/design.md).
"""

from __future__ import annotations

import math
from operator import mul, sub
from typing import Any, Callable

import numpy as np
import pinocchio as pin

from hybridviz.mechanism import wrap_angle
from hybridviz.sim.planar_floats import (NotPlanar, PlanarMechanism, block_h, combine, gram_inverse, inverse,
                                         inverse3, matvec, tmatvec)

Controller = Any
"""A :class:`hybridviz.sim.control.Controller` (not imported: that module imports this one)."""

FAST_COND_LIMIT = 1e6
"""The fast path's closed forms run while the 1-norm condition number of each small matrix they invert
(``K``, or a Gram ``J J^T``) stays below this; beyond it the step takes the reference path (SVD, rank
tolerance). At 1e6 the two agree to about 1e-10 relative (``notes/numerics.md``)."""


class NotCovered(Exception):
    """The fast path's closed forms do not cover this mechanism or mode (the reference path runs)."""


def reference_pose_floats(waypoints: list, duration: float, t: float) -> tuple[list, list]:
    """:func:`hybridviz.sim.control.reference_pose` on lists of floats (the same operations, so the same
    numbers): the displacement (3,) and twist (3,) of the task path at time t [s]."""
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


# ------------------------------------------------------------------------- the constant structure
class FastPath:
    """What the float step of one controller needs that does not change with q; raises NotCovered.

    Built from the controller's mechanism (robot joints first, virtual chains a slide with an optional
    pivot) and checked against Pinocchio's Jacobians at the start configuration. The force filter
    follows the essential force variables (:meth:`set_force`); :meth:`step_for` builds the step.
    """

    def __init__(self, controller: Controller):
        mech = controller.mechanism
        nr, n, k3 = controller.n_robot, controller.n, 3 * mech.n_contacts
        virtual = [j.virtual for j in mech.joints]
        if any(virtual[:nr]) or not all(virtual[nr:]):
            raise NotCovered("robot joints do not come first")
        if not np.array_equal(controller.passive, np.array(virtual)):
            raise NotCovered("a robot joint is passive")
        try:
            planar = PlanarMechanism(controller.model, nr, controller._ee, controller._fa, controller._fb,
                                     controller._virtual, mech.q_start.tolist())
        except NotPlanar as why:
            raise NotCovered(str(why)) from None
        nv = n - nr
        # J_cv's pseudo-inverse; Q: orthonormal basis of range(J_cv)^perp.
        J_cv = np.array(planar.J_cv).reshape(k3, nv)
        if nv:
            U, sv, _ = np.linalg.svd(J_cv)
            if int(np.count_nonzero(sv > 1e-10 * max(sv[0], 1.0))) != nv:
                raise NotCovered("the virtual joints are not independent")
            Q = U[:, nv:]
            L_v = np.linalg.solve(J_cv.T @ J_cv, J_cv.T)
        else:
            Q = np.eye(k3)
            L_v = np.zeros((0, k3))
        self.kinematics = planar.kinematics
        self.kin, self.ee_spec, self.fa_specs, self.fb_specs = planar.kin, planar.ee, planar.fa, planar.fb
        self.virtual_specs, self.J_cv = planar.virtual, planar.J_cv
        self.n_robot, self.n, self.nv, self.m, self.k3 = nr, n, nv, Q.shape[1], k3
        self.Q, self.Q_rows = Q, [[(k, float(v)) for k, v in enumerate(row) if v != 0.0] for row in Q.T]
        self.L_v = L_v.tolist()  # J_cv^+ (nv, k3)
        self.limits = controller.limits.tolist()
        self.lowest_limit = float(np.min(controller.limits[:nr]))
        self.waypoints = [tuple(map(float, w)) for w in controller._waypoints]
        self.force = controller._force.tolist()  # shared with every step's output, never modified
        self.v_c = controller._v_c.tolist() if np.any(controller._v_c) else None
        self.I_minus_S = None if controller._I_minus_S is None else controller._I_minus_S.tolist()
        self.set_force(controller.E_f)
        # Self-check against Pinocchio at the start configuration.
        J_t_ref, J_c_ref = mech.jacobians(mech.q_start)
        Jt, Jc, *_ = self.kinematics(mech.q_start.tolist())
        full_c = [rc + rv for rc, rv in zip(Jc, self.J_cv)]
        if (not np.allclose(np.array(Jt), J_t_ref[:, :nr], atol=1e-9)
                or not np.allclose(np.array(full_c).reshape(k3, n), J_c_ref, atol=1e-9)):
            raise NotCovered("the planar kinematics do not reproduce Pinocchio's Jacobians")

    def set_force(self, E_f: np.ndarray) -> None:
        """Take the force filter of the essential force directions E_f (3k, beta).

        Square B_f = E_f^T Q: F_f J_c^T w = J_c^T M_f w with the constant M_f = Q B_f^-1 E_f^T (no
        essential force: M_f = 0). No passive joints and fewer essential forces than contact rows (the
        grasp): eq. (30) reduces to F_f J_c^T w = J_c^T G^-1 E_f (E_f^T G^-1 E_f)^-1 E_f^T w, G = J_c J_c^T
        (per step). Anything else: M_f None and not force_gram (the reference path).
        """
        k3 = self.k3
        M_f, force_gram = None, False
        B = E_f.T @ self.Q
        if B.shape[0] == 0:
            M_f = np.zeros((k3, k3))
        elif B.shape[0] == B.shape[1] and np.linalg.cond(B) < FAST_COND_LIMIT:
            M_f = self.Q @ np.linalg.solve(B, E_f.T)
        elif (self.nv == 0 and 0 < B.shape[0] < B.shape[1]
              and np.allclose(E_f.T @ E_f, np.eye(B.shape[0]))):
            force_gram = True
        self.M_f = None if M_f is None else M_f.tolist()
        self.M_f_nonzero = [] if M_f is None else [
            (k, [(j, float(v)) for j, v in enumerate(row) if v != 0.0]) for k, row in enumerate(M_f)
            if np.any(row != 0.0)]
        self.force_gram = force_gram
        self.E_f_cols = E_f.T.tolist()

    def mode_for(self, controller: Controller, mode: str) -> str | None:
        """Return `mode` if the closed forms cover it with the controller's essential variables, else None."""
        axes = controller.essential_axes
        if axes is None:
            return None
        if mode in ("west_asada", "no_force") and self.m + len(axes) != self.n_robot:
            return None
        if mode in ("west_asada", "p_ap") and self.M_f is None and not self.force_gram:
            return None
        if mode == "selection" and self.I_minus_S is None:
            return None
        return mode

    def split_for(self, axes: list[int] | None) -> tuple | None:
        """Return (ee columns, other columns) when K = [Q^T J_cr; E_p^T J_t] is block-triangular, else None.

        E_p^T J_t has non-zero columns only on the end effector's chain (robot a in a grasp). When that
        chain has alpha joints and the others number m, K with its columns so ordered is
        [[A_e, A_r], [C, 0]] with square C (alpha x alpha) and A_r (m x m), and the columns of K^-1 that
        F_p needs are H = [C^-1; -A_r^-1 A_e C^-1] (:func:`~hybridviz.sim.planar_floats.block_h`): two 3 x 3
        inverses instead of a 6 x 6 one.
        """
        chain = self.ee_spec[5]
        if axes is None or chain is None:
            return None
        ee_cols = sorted(k for k, _ in chain)
        rest = [k for k in range(self.n_robot) if k not in ee_cols]
        if len(ee_cols) != len(axes) or len(rest) != self.m or len(rest) > 3 or len(ee_cols) > 3:
            return None
        return ee_cols, rest

    def step_for(self, controller: Controller) -> Callable | None:
        """Return the float step for the controller's mode and essential variables, or None (reference).

        The step takes (t, theta, theta_dot, f_measured, in_contact) as :meth:`Controller.step_values`
        and returns its values, or None, before any state changes, when a matrix is ill-conditioned.
        """
        mode = self.mode_for(controller, controller.mode)
        if mode is None:
            return None
        if mode in ("west_asada", "no_force") and _arm3_covers(self):
            return _arm3_step(controller, self)
        return _general_step(controller, self, mode)


# ------------------------------------------------------------------------------------ the steps
def _follow_offset(c: Controller, v_r: list) -> list:
    """Move the applied target offset toward the requested one as ``Controller._update_reference``
    does (first order, OFFSET_RATE dt of the distance, at most OFFSET_SPEED dt, within OFFSET_SNAP at
    once); add the step's rate to v_r (3,) in place; return the applied offset (3,)."""
    applied, offset, dt = c._applied, c._offset, c.dt
    if offset != applied:  # a drag still being followed (else every step below is 0)
        lim, gain, snap = c.OFFSET_SPEED * dt, c.OFFSET_RATE * dt, c.OFFSET_SNAP
        for i in range(3):
            d = offset[i] - applied[i]
            if d > snap or d < -snap:
                step = gain * d
                step = -lim if step < -lim else (lim if step > lim else step)
            else:
                step = d
            applied[i] = applied[i] + step
            v_r[i] = v_r[i] + step / dt
    return applied


def _virtual(L_v: list, J_c: list, x: list) -> list:
    """Return J_cv^+ J_cr x (nv,) for robot-joint values x (n_robot,): minus the virtual part that keeps
    J_c (x, x_v) = 0."""
    Jx = [sum(map(mul, row, x)) for row in J_c]
    return [sum(map(mul, row, Jx)) for row in L_v]


def _general_step(c: Controller, fp: FastPath, mode: str) -> Callable:
    """Return the float step of any covered structure and mode (loops over the joints and contacts)."""
    nr, n, nv, k3, m = fp.n_robot, fp.n, fp.nv, fp.k3, fp.m
    axes = c.essential_axes
    split = fp.split_for(axes) if mode in ("west_asada", "no_force") else None
    J_cv, Q_rows, L_v, v_c = fp.J_cv, fp.Q_rows, fp.L_v, fp.v_c
    Q_is_identity = Q_rows == [[(k, 1.0)] for k in range(k3)]  # no virtual joints: K's rows are J_c's
    IS, limits, names, lowest = fp.I_minus_S, fp.limits, c.joint_names, fp.lowest_limit
    force_gram = mode in ("west_asada", "p_ap") and fp.force_gram
    E_cols, M_f_nonzero, f_target = fp.E_f_cols, fp.M_f_nonzero, fp.force
    waypoints, duration, kinematics = fp.waypoints, c.scene.task.duration, fp.kinematics
    model, data = c.model, c.data

    def step(t: float, theta: list, theta_dot: list, f_measured: list, in_contact: bool):
        dt = c.dt
        q = c._theta_d[:]
        q[:nr] = theta
        J_t, J_c, ee, residual = kinematics(q)

        # Filters, as small matrices on the robot columns (guarded; else the reference path).
        # F_r: the robot rows of F on the columns it acts on (nr for all but p_ap: n).
        if mode in ("west_asada", "no_force"):
            K = J_c if Q_is_identity else [combine(row, J_c) for row in Q_rows]
            EJ = [J_t[a] for a in axes]
            if split is None:
                K_inv, cond = inverse(K + EJ)
                if K_inv is None or cond > FAST_COND_LIMIT:
                    return None
                H = [row[m:] for row in K_inv]  # F = H E_p^T J_t on the robot joints
            else:
                H, cond = block_h(K, EJ, *split)
                if H is None or cond > FAST_COND_LIMIT:
                    return None
            F_r = None  # applied as H (E_p^T J_t x)
        elif mode == "p_ap":
            J_full = [rc + rv for rc, rv in zip(J_c, J_cv)] if nv else J_c
            G_inv, cond = gram_inverse(J_full)
            Gt_inv, cond_t = gram_inverse(J_t)
            if G_inv is None or Gt_inv is None or max(cond, cond_t) > FAST_COND_LIMIT:
                return None
            GJ = [[sum(g * J_full[k][j] for k, g in enumerate(grow)) for j in range(n)] for grow in G_inv]
            # F = I - J_c^T (J_c J_c^T)^-1 J_c, all n rows and columns.
            F_all = [[(1.0 if i == j else 0.0) - sum(J_full[k][i] * GJ[k][j] for k in range(k3))
                      for j in range(n)] for i in range(n)]
            F_r = F_all[:nr]
        else:  # selection
            Gt_inv, cond_t = gram_inverse(J_t)
            if Gt_inv is None or cond_t > FAST_COND_LIMIT:
                return None
            J_t_pinv = [[sum(J_t[k][i] * Gt_inv[k][l] for k in range(3)) for l in range(3)] for i in range(nr)]
            ISJ = [[sum(IS[a][b] * J_t[b][j] for b in range(3)) for j in range(nr)] for a in range(3)]
            F_r = [[sum(p * r[j] for p, r in zip(prow, ISJ)) for j in range(nr)] for prow in J_t_pinv]

        J_full = G_inv = None
        if force_gram or v_c is not None:
            J_full = [rc + rv for rc, rv in zip(J_c, J_cv)] if nv else J_c
            G_inv, cond = gram_inverse(J_full)
            if G_inv is None or cond > FAST_COND_LIMIT:
                return None
        M_step = None
        if force_gram:
            # M = G^-1 E (E^T G^-1 E)^-1 E^T, (k3, k3)
            GE = [matvec(G_inv, e) for e in E_cols]  # columns G^-1 e
            S_inv, cond = inverse([[sum(a * b for a, b in zip(e, ge)) for ge in GE] for e in E_cols])
            if S_inv is None or cond > FAST_COND_LIMIT:
                return None
            M_step = (GE, S_inv)  # applied to w below without forming the k3 x k3 product

        # State updates from here on (no fallback below).
        ee_x, ee_y, ee_c, ee_s = ee
        ee_a = math.atan2(ee_s, ee_c)
        if c._x0 is None:
            c._x0 = [ee_x, ee_y, ee_a]
        disp, v_r = reference_pose_floats(waypoints, duration, t)
        applied = _follow_offset(c, v_r)
        x0 = c._x0
        target = [x0[0] + disp[0] + applied[0], x0[1] + disp[1] + applied[1], x0[2] + disp[2] + applied[2]]

        # qd: virtual rates from J_c qd = 0 (least squares, constant J_cv).
        qd = theta_dot + [-v for v in _virtual(L_v, J_c, theta_dot)] if nv else theta_dot[:]

        def filt(x):
            """F x for a full x (n,): all n entries."""
            if mode == "p_ap":
                return matvec(F_all, x)
            y = [sum(map(mul, row, x)) for row in F_r]
            if nv:
                if mode == "selection":  # F = J_t^+ (I - S) J_t has no virtual rows
                    y += [0.0] * nv
                else:  # y_v = -J_cv^+ J_cr y_r, so that J_c y = 0
                    y += [-v for v in _virtual(L_v, J_c, y)]
            return y

        kp, kd = c.kp, c.kd
        if F_r is None and v_c is None:
            # west_asada / no_force: F x = H (E_p^T J_t x) on the robot rows, y_v = -J_cv^+ J_cr y_r.
            # Re-close the reference on the constraint, then integrate the filtered trajectory (FFA).
            theta_d_old = c._theta_d
            s = [sum(map(mul, e, map(sub, theta_d_old, q))) for e in EJ]
            y = [sum(map(mul, h, s)) for h in H]
            ev = [v_r[a] for a in axes]
            theta_d_dot = [sum(map(mul, h, ev)) for h in H]  # F J_t^+ v_r = H E_p^T v_r
            theta_d = [(a + b) + ck * dt for a, b, ck in zip(q, y, theta_d_dot)]
            if nv:
                z = [b + ck * dt for b, ck in zip(y, theta_d_dot)]
                theta_d += [qv - v for qv, v in zip(q[nr:], _virtual(L_v, J_c, z))]
            c._theta_d = theta_d
            r = [kp * sum(map(mul, e, map(sub, theta_d, q))) + kd * sum(map(mul, e, map(sub, theta_d_dot, qd)))
                 for e in EJ]
            tau = [sum(map(mul, h, r)) for h in H]
        else:
            if F_r is None:  # west_asada / no_force with a moving feature: F_r explicitly
                F_r = [combine(enumerate(hrow), EJ) for hrow in H]
            # Reference: re-close on the constraint, then integrate the filtered trajectory (FFA).
            theta_d = [a + b for a, b in zip(q, filt([a - b for a, b in zip(c._theta_d, q)]))]
            if mode == "p_ap":
                theta_d_dot = matvec(F_all, tmatvec(J_t, matvec(Gt_inv, v_r), nr) + [0.0] * nv)
            elif mode == "selection":
                theta_d_dot = filt(matvec(J_t_pinv, v_r) + [0.0] * nv)
            else:
                ev = [v_r[a] for a in axes]
                y = [sum(map(mul, hrow, ev)) for hrow in H]
                if nv:
                    y += [-v for v in _virtual(L_v, J_c, y)]
                theta_d_dot = y
            if v_c is not None:  # + J_c^+ v_c = J_c^T (J_c J_c^T)^-1 v_c
                theta_d_dot = [a + b for a, b in zip(theta_d_dot, tmatvec(J_full, matvec(G_inv, v_c), n))]
            theta_d = [a + b * dt for a, b in zip(theta_d, theta_d_dot)]
            c._theta_d = theta_d

            a = [x - y for x, y in zip(theta_d, q)]
            b = [x - y for x, y in zip(theta_d_dot, qd)]
            tau = [kp * sum(map(mul, row, a)) + kd * sum(map(mul, row, b)) for row in F_r]
        if mode != "no_force":
            if c._first:
                f_measured = f_target  # no reading yet: start from the target, not from a transient
            kf, ki = c.kf, c.ki
            integral = c._integral
            w = []
            if in_contact:
                for k, (x, y) in enumerate(zip(f_target, f_measured)):
                    e = x - y
                    integral[k] = i = integral[k] + e * dt
                    w.append(x + kf * e + ki * i)
            else:
                w = [x + kf * (x - y) + ki * i for x, y, i in zip(f_target, f_measured, integral)]
            if mode == "selection":  # force_map = J_t^T S
                u = [w[r] - sum(IS[r][col] * w[col] for col in range(3)) for r in range(3)]
                tau = [x + y for x, y in zip(tau, tmatvec(J_t, u, nr))]
            elif M_step is not None:  # the grasp: F_f J_c^T w = J_c^T G^-1 E_f (E_f^T G^-1 E_f)^-1 E_f^T w
                GE, S_inv = M_step
                z = matvec(S_inv, [sum(map(mul, e, w)) for e in E_cols])  # (E^T G^-1 E)^-1 E^T w
                y = combine(enumerate(z), GE)  # G^-1 E z
                tau = [x + y for x, y in zip(tau, tmatvec(J_c, y, nr))]
            else:  # F_f J_c^T w = J_c^T Q (E_f^T Q)^-1 E_f^T w
                for k, row in M_f_nonzero:
                    u = sum([ck * w[j] for j, ck in row])
                    tau = [x + u * y for x, y in zip(tau, J_c[k])]
        c._first = False
        # Gravity from Pinocchio (about 1 us with the conversions, faster than on floats here).
        gravity = pin.computeGeneralizedGravity(model, data, np.array(q)).tolist()
        out = [x + g for x, g in zip(tau, gravity)]
        saturated = ()
        if max(map(abs, out)) > lowest:  # else no joint can be at its limit
            for i in range(nr):
                x, lim = out[i], limits[i]
                if x > lim or x < -lim:
                    out[i] = lim if x > lim else -lim
                    saturated += (names[i],)
        out += [0.0] * nv

        error_pose = [target[0] - ee_x, target[1] - ee_y, wrap_angle(target[2] - ee_a)]
        err = [error_pose[a] for a in axes]
        return out, q, qd, ee_x, ee_y, ee_a, target, err, f_target, residual, saturated

    return step



def _arm3_covers(fp: FastPath) -> bool:
    """Whether :func:`_arm3_step` applies: one arm of three revolute joints (the end effector and the
    contact frame on its last link) and one contact on a fixed feature."""
    if not (fp.n_robot == 3 and len(fp.fa_specs) == 1 and len(fp.virtual_specs) == 1
            and fp.ee_spec[5] is None and fp.fa_specs[0][5] is None and fp.v_c is None):
        return False
    _, slide, pivot, *_ = fp.virtual_specs[0]
    return fp.fb_specs[0][0] == (slide if pivot is None else pivot)  # branch b on the chain's last joint


def _arm3_step(c: Controller, fp: FastPath) -> Callable:
    """Return the west_asada / no_force step of one three-joint revolute arm in one contact, unrolled.

    The rows of the arm's Jacobian at a point p are ``(y_j - p_y)``, ``(p_x - x_j)`` and ``1`` for the
    joint positions (x_j, y_j), so row i of ``K = [Q^T J_c; E_p^T J_t]`` (3 x 3: the contact rows
    combined by Q, then the essential rows of J_t) is ``A_i y_j - B_i x_j + G_i``, A_i and B_i constant
    and G_i affine in the contact point and the end effector. ``F_p x = H E_p^T J_t x``, H the essential
    columns of K^-1, is applied as ``K^-1 (w * K x)`` with w the 0/1 mask of the essential rows, and
    the virtual rows through the dense ``J_cv^+``: the masked and zero terms add exact zeros, so the
    numbers are those of :func:`_general_step`, bit for bit where Q^T picks contact rows (features along
    the world axes, as in every shipped scene) and to rounding otherwise.
    """
    mode, axes, m = c.mode, c.essential_axes, fp.m
    (_, px0, py0, pc0, ps0, _), (_, px1, py1, pc1, ps1, _), (_, px2, py2, pc2, ps2, _) = fp.kin.joints[:3]
    _, ex, ey, ec, es, _ = fp.ee_spec
    _, ax, ay, ac, as_, _ = fp.fa_specs[0]
    _, slide, pivot, lx, ly, dx, dy, cl, sl = fp.virtual_specs[0]
    _, sx, sy, sc, ss, _ = fp.kin.joints[slide]
    pc_v, ps_v = fp.kin.joints[pivot][3:5] if pivot is not None else (1.0, 0.0)
    _, _, _, bc, bs, _ = fp.fb_specs[0]
    rows = []  # row i of K: (A_i, B_i, C_i, a_i0, a_i1, e_i0, e_i1), a on the contact rows, e on J_t's
    for i in range(3):
        a, e = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        if i < m:
            for k, v in fp.Q_rows[i]:
                a[k] = v
        else:
            e[axes[i - m]] = 1.0
        rows.append((a[0] + e[0], a[1] + e[1], a[2] + e[2], a[0], a[1], e[0], e[1]))
    (A0, B0, C0, a00, a01, e00, e01), (A1, B1, C1, a10, a11, e10, e11), (A2, B2, C2, a20, a21, e20, e21) = (
        rows)
    w0, w1, w2 = [0.0 if i < m else 1.0 for i in range(3)]  # the essential rows of K
    i0, i1, i2 = [0 if i < m else axes[i - m] for i in range(3)]
    L_v, zeros, f_target, force = fp.L_v, [0.0] * fp.nv, fp.force, mode != "no_force"
    (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = fp.M_f if force else [[0.0] * 3] * 3
    limits, names, lowest = fp.limits, c.joint_names, fp.lowest_limit
    waypoints, duration = fp.waypoints, c.scene.task.duration
    model, data, gravity, array = c.model, c.data, pin.computeGeneralizedGravity, np.array
    cos, sin, atan2 = math.cos, math.sin, math.atan2

    def step(t: float, theta: list, theta_dot: list, f_measured: list, in_contact: bool):
        dt = c.dt
        t0, t1, t2 = theta
        v0, v1, v2 = theta_dot
        # Forward kinematics: joint j at (x_j, y_j), its link along (c_j, s_j); the two frames.
        cq, sq = cos(t0), sin(t0)
        x0, y0, c0, s0 = px0, py0, pc0 * cq - ps0 * sq, ps0 * cq + pc0 * sq
        x1, y1 = x0 + c0 * px1 - s0 * py1, y0 + s0 * px1 + c0 * py1
        C, S = c0 * pc1 - s0 * ps1, s0 * pc1 + c0 * ps1
        cq, sq = cos(t1), sin(t1)
        c1, s1 = C * cq - S * sq, S * cq + C * sq
        x2, y2 = x1 + c1 * px2 - s1 * py2, y1 + s1 * px2 + c1 * py2
        C, S = c1 * pc2 - s1 * ps2, s1 * pc2 + c1 * ps2
        cq, sq = cos(t2), sin(t2)
        c2, s2 = C * cq - S * sq, S * cq + C * sq
        xa, ya = x2 + c2 * ax - s2 * ay, y2 + s2 * ax + c2 * ay  # the contact frame on the arm
        ca, sa = c2 * ac - s2 * as_, s2 * ac + c2 * as_
        ee_x, ee_y = x2 + c2 * ex - s2 * ey, y2 + s2 * ex + c2 * ey
        ee_a = atan2(s2 * ec + c2 * es, c2 * ec - s2 * es)
        # The virtual joints from the contact frame, then the feature's frame at them (branch b).
        q = c._theta_d[:]
        q[0], q[1], q[2] = t0, t1, t2
        q_s = q[slide] = (xa - lx) * dx + (ya - ly) * dy
        xb, yb, C, S = sx + q_s * sc, sy + q_s * ss, sc, ss
        if pivot is not None:
            q_p = q[pivot] = atan2(sa * cl - ca * sl, ca * cl + sa * sl)
            C, S = C * pc_v - S * ps_v, S * pc_v + C * ps_v
            cq, sq = cos(q_p), sin(q_p)
            C, S = C * cq - S * sq, S * cq + C * sq
        cb, sb = C * bc - S * bs, S * bc + C * bs
        residual = [xa - xb, ya - yb, atan2(sa * cb - ca * sb, ca * cb + sa * sb)]
        # J_c's first two rows on the robot joints (the third is 1, 1, 1), then K and its inverse.
        j00, j01, j02 = y0 - ya, y1 - ya, y2 - ya
        j10, j11, j12 = xa - x0, xa - x1, xa - x2
        g0 = C0 - a00 * ya + a01 * xa - e00 * ee_y + e01 * ee_x
        g1 = C1 - a10 * ya + a11 * xa - e10 * ee_y + e11 * ee_x
        g2 = C2 - a20 * ya + a21 * xa - e20 * ee_y + e21 * ee_x
        k00, k01, k02 = A0 * y0 - B0 * x0 + g0, A0 * y1 - B0 * x1 + g0, A0 * y2 - B0 * x2 + g0
        k10, k11, k12 = A1 * y0 - B1 * x0 + g1, A1 * y1 - B1 * x1 + g1, A1 * y2 - B1 * x2 + g1
        k20, k21, k22 = A2 * y0 - B2 * x0 + g2, A2 * y1 - B2 * x1 + g2, A2 * y2 - B2 * x2 + g2
        K_inv, cond = inverse3(k00, k01, k02, k10, k11, k12, k20, k21, k22)
        if K_inv is None or cond > FAST_COND_LIMIT:
            return None
        h00, h01, h02, h10, h11, h12, h20, h21, h22 = K_inv

        # State updates from here on (no fallback below).
        if c._x0 is None:
            c._x0 = [ee_x, ee_y, ee_a]
        disp, v_r = reference_pose_floats(waypoints, duration, t)
        applied = _follow_offset(c, v_r)
        x_0, y_0, a_0 = c._x0
        target = [x_0 + disp[0] + applied[0], y_0 + disp[1] + applied[1], a_0 + disp[2] + applied[2]]
        # qd: the virtual rates J_cv^+ (-J_cr theta_dot).
        n0, n1, n2 = -(j00 * v0 + j01 * v1 + j02 * v2), -(j10 * v0 + j11 * v1 + j12 * v2), -(v0 + v1 + v2)
        qd = [v0, v1, v2] + [l0 * n0 + l1 * n1 + l2 * n2 for l0, l1, l2 in L_v]

        # Re-close the reference on the constraint (y = F_p (theta_d - theta)), then integrate the
        # filtered trajectory (FFA, theta_d' = F_p J_t^+ v_r = H E_p^T v_r).
        theta_d_old = c._theta_d
        d0, d1, d2 = theta_d_old[0] - t0, theta_d_old[1] - t1, theta_d_old[2] - t2
        s0_, s1_, s2_ = (w0 * (k00 * d0 + k01 * d1 + k02 * d2), w1 * (k10 * d0 + k11 * d1 + k12 * d2),
                         w2 * (k20 * d0 + k21 * d1 + k22 * d2))
        y_0, y_1, y_2 = (h00 * s0_ + h01 * s1_ + h02 * s2_, h10 * s0_ + h11 * s1_ + h12 * s2_,
                         h20 * s0_ + h21 * s1_ + h22 * s2_)
        u0, u1, u2 = w0 * v_r[i0], w1 * v_r[i1], w2 * v_r[i2]
        r0, r1, r2 = (h00 * u0 + h01 * u1 + h02 * u2, h10 * u0 + h11 * u1 + h12 * u2,
                      h20 * u0 + h21 * u1 + h22 * u2)
        z0, z1, z2 = y_0 + r0 * dt, y_1 + r1 * dt, y_2 + r2 * dt
        n0, n1, n2 = j00 * z0 + j01 * z1 + j02 * z2, j10 * z0 + j11 * z1 + j12 * z2, z0 + z1 + z2
        theta_d = [(t0 + y_0) + r0 * dt, (t1 + y_1) + r1 * dt, (t2 + y_2) + r2 * dt]
        theta_d += [qv - (l0 * n0 + l1 * n1 + l2 * n2) for qv, (l0, l1, l2) in zip(q[3:], L_v)]
        c._theta_d = theta_d

        # Position loop: tau = F_p [K_p (theta_d - theta) + K_d (theta_d' - theta')].
        kp, kd = c.kp, c.kd
        d0, d1, d2 = theta_d[0] - t0, theta_d[1] - t1, theta_d[2] - t2
        e0, e1, e2 = r0 - v0, r1 - v1, r2 - v2
        s0_ = w0 * (kp * (k00 * d0 + k01 * d1 + k02 * d2) + kd * (k00 * e0 + k01 * e1 + k02 * e2))
        s1_ = w1 * (kp * (k10 * d0 + k11 * d1 + k12 * d2) + kd * (k10 * e0 + k11 * e1 + k12 * e2))
        s2_ = w2 * (kp * (k20 * d0 + k21 * d1 + k22 * d2) + kd * (k20 * e0 + k21 * e1 + k22 * e2))
        tau0, tau1, tau2 = (h00 * s0_ + h01 * s1_ + h02 * s2_, h10 * s0_ + h11 * s1_ + h12 * s2_,
                            h20 * s0_ + h21 * s1_ + h22 * s2_)
        if force:  # F_f J_c^T w = J_c^T M_f w, w = f_c + K_f (f_c - f_m) + K_i int (f_c - f_m) dt
            ft0, ft1, ft2 = f_target
            fm0, fm1, fm2 = f_target if c._first else f_measured  # no reading yet: start from the target
            kf, ki = c.kf, c.ki
            integral = c._integral
            e0, e1, e2 = ft0 - fm0, ft1 - fm1, ft2 - fm2
            if in_contact:
                integral[0] = i0_ = integral[0] + e0 * dt
                integral[1] = i1_ = integral[1] + e1 * dt
                integral[2] = i2_ = integral[2] + e2 * dt
            else:
                i0_, i1_, i2_ = integral
            W0, W1, W2 = ft0 + kf * e0 + ki * i0_, ft1 + kf * e1 + ki * i1_, ft2 + kf * e2 + ki * i2_
            u0, u1, u2 = (f00 * W0 + f01 * W1 + f02 * W2, f10 * W0 + f11 * W1 + f12 * W2,
                          f20 * W0 + f21 * W1 + f22 * W2)
            tau0 = tau0 + u0 * j00 + u1 * j10 + u2
            tau1 = tau1 + u0 * j01 + u1 * j11 + u2
            tau2 = tau2 + u0 * j02 + u1 * j12 + u2
        c._first = False
        g0, g1, g2 = gravity(model, data, array(q)).tolist()[:3]
        out = [tau0 + g0, tau1 + g1, tau2 + g2]
        saturated = ()
        if max(abs(out[0]), abs(out[1]), abs(out[2])) > lowest:  # else no joint can be at its limit
            for i in range(3):
                x, lim = out[i], limits[i]
                if x > lim or x < -lim:
                    out[i] = lim if x > lim else -lim
                    saturated += (names[i],)
        out += zeros
        error_pose = (target[0] - ee_x, target[1] - ee_y, wrap_angle(target[2] - ee_a))
        err = [error_pose[a] for a in axes]
        return out, q, qd, ee_x, ee_y, ee_a, target, err, f_target, residual, saturated

    return step
