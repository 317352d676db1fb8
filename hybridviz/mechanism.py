"""The mechanism: a scene's robots and contacts as one Pinocchio tree, with its loops closed.

Closure is 3 planar rows per contact and ``J_c = J_a - J_b`` (Pinocchio ``LOCAL_WORLD_ALIGNED`` rows
``[0, 1, 5]``); the branches, joint order and conventions are in docs/design.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hybridviz import gains, linalg, method
from hybridviz.errors import ConfigurationError, SceneError
from hybridviz.scene import Contact, LinkFrame, Scene

PLANAR_ROWS = (0, 1, 5)
CLOSURE_TOL = 1e-11  # closure residual counted as closed [m, rad]
HOLE_TOL = 1e-3  # how far a peg may start outside its hole's mouth or past its bottom (rounding) [m]
_VIRTUAL_REVOLUTE_INERTIA = 1e-6  # keeps the mass matrix regular; the virtual pivot has no body


@dataclass(frozen=True)
class Joint:
    """One column of the Jacobians."""

    name: str
    type: str  # "revolute" | "prismatic"
    active: bool
    virtual: bool
    owner: str  # robot name, or contact name for virtual joints
    axis: tuple[float, float] | None = None  # world slide direction (prismatic only)


def _se2(x: float, y: float, angle: float) -> pin.SE3:
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pin.SE3(R, np.array([x, y, 0.0]))


def _rod_inertia(mass: float, length: float, inertia_zz: float) -> pin.Inertia:
    I = np.diag([inertia_zz * 1e-3, inertia_zz, inertia_zz])
    return pin.Inertia(mass, np.array([length / 2.0, 0.0, 0.0]), I)


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


class Mechanism:
    """The kinematic model of a scene (immutable after construction; holds Pinocchio scratch data).

    Construction checks the scene against its kinematics and refuses, with a SceneError naming the file
    and the field, a start it does not describe (``_check_start``) or a default task the structure or
    the start cannot do (``_check_defaults``), or a dt and gains under which a loop of the run must
    diverge (:mod:`hybridviz.gains`; ``gain_notes`` say what they will degrade). Not thread-safe: each
    session owns its own Mechanism.
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        model = pin.Model()
        joints: list[Joint] = []
        self._link_joint: dict[tuple[str, str], int] = {}  # (robot, link) -> pinocchio joint id
        q0: list[float] = []
        for robot in scene.robots:
            parent = 0
            placement = _se2(*robot.base, robot.base_angle)
            for link in robot.links:
                jid = model.addJoint(parent, pin.JointModelRZ(), placement, link.name)
                model.appendBodyToJoint(jid, _rod_inertia(link.mass, link.length, link.inertia),
                                        pin.SE3.Identity())
                self._link_joint[(robot.name, link.name)] = jid
                joints.append(Joint(link.name, "revolute", link.active, False, robot.name))
                q0.append(link.q)
                parent, placement = jid, _se2(link.length, 0.0, 0.0)
        for att in scene.attachments:
            if att.mass > 0:
                jid = self._link_joint[(att.robot, att.link)]
                com = (np.add(att.start, att.end) / 2.0 if att.shape == "segment" else np.array(att.center))
                model.appendBodyToJoint(jid, pin.Inertia.FromBox(att.mass, 0.01, 0.01, 0.01),
                                        pin.SE3(np.eye(3), np.array([com[0], com[1], 0.0])))

        self._frames_a: list[int] = []
        self._frames_b: list[int] = []
        self._virtual_ids: list[list[int]] = []
        for contact in scene.contacts:
            self._frames_a.append(self._add_link_frame(model, f"{contact.name}/a", contact.at))
            if contact.type == "grasp":
                assert contact.other is not None
                self._frames_b.append(self._add_link_frame(model, f"{contact.name}/b", contact.other))
                self._virtual_ids.append([])
                continue
            feature = scene.feature(contact.feature)
            line_angle = math.atan2(feature.direction[1], feature.direction[0])
            slide = model.addJoint(0, pin.JointModelPX(), _se2(*feature.point, line_angle),
                                   f"{contact.name}_slide")
            model.appendBodyToJoint(slide, pin.Inertia(contact.virtual_mass, np.zeros(3),
                                                       np.eye(3) * 1e-4), pin.SE3.Identity())
            joints.append(Joint(f"{contact.name}_slide", "prismatic", False, True, contact.name,
                                axis=feature.direction))
            q0.append(0.0)
            ids = [slide]
            tip = slide
            if contact.type == "surface":
                pivot = model.addJoint(slide, pin.JointModelRZ(), pin.SE3.Identity(), f"{contact.name}_pivot")
                model.appendBodyToJoint(pivot, pin.Inertia(1e-6, np.zeros(3),
                                                           np.eye(3) * _VIRTUAL_REVOLUTE_INERTIA),
                                        pin.SE3.Identity())
                joints.append(Joint(f"{contact.name}_pivot", "revolute", False, True, contact.name))
                q0.append(0.0)
                ids.append(pivot)
                tip = pivot
            fid = model.addFrame(pin.Frame(f"{contact.name}/b", tip, pin.SE3.Identity(),
                                           pin.FrameType.OP_FRAME))
            self._frames_b.append(fid)
            self._virtual_ids.append(ids)

        self._ee_frame = self._add_link_frame(model, "end_effector", scene.end_effector)
        self.model = model
        self.data = model.createData()
        self.joints: tuple[Joint, ...] = tuple(joints)
        self.n = len(joints)
        self.n_contacts = len(scene.contacts)
        self.active = np.array([j.active for j in joints])
        # One constant selection of the planar rows: (3, 6).
        self._planar = np.zeros((3, 6))
        self._planar[[0, 1, 2], list(PLANAR_ROWS)] = 1.0
        q_seeded = self._seed_virtual_joints(np.array(q0, dtype=float))
        try:
            self.q_start = self.close(q_seeded)
        except ConfigurationError:
            worst = int(np.argmax(np.abs(self.closure_residual(q_seeded)))) // 3
            raise _refuse(scene, f"contacts[{worst}]",
                          f"cannot close the loop at contact {scene.contacts[worst].name!r}: the arm cannot reach "
                          f"it from the file's joint angles ({self._mismatch(q_seeded)}); move the feature or "
                          "change the joint angles") from None
        self._check_start(q_seeded)
        self.structural_ranks = self._structural_ranks()
        self._check_defaults()
        self._check_weight()
        check = gains.check_gains(self)
        if check.refusal is not None:
            raise _refuse(scene, *check.refusal)
        self.gain_notes: tuple[str, ...] = check.notes
        """What the scene's dt and gains will degrade in a run, and why (hybridviz.gains); () if nothing."""
        self.gains: dict = check.gains
        """The gains a run uses (kp, kd, kf, ki, iterations): :func:`hybridviz.gains.effective_gains`."""

    # ---------------------------------------------------------------------------------------- build
    def _add_link_frame(self, model: pin.Model, name: str, frame: LinkFrame) -> int:
        jid = self._link_joint[(frame.robot, frame.link)]
        return model.addFrame(pin.Frame(name, jid, _se2(*frame.point, frame.angle), pin.FrameType.OP_FRAME))

    def _seed_virtual_joints(self, q: np.ndarray) -> np.ndarray:
        """Put each virtual joint where branch a's contact frame is, so closure starts nearly met."""
        q = q.copy()
        pin.framesForwardKinematics(self.model, self.data, q)
        for contact, fa, ids in zip(self.scene.contacts, self._frames_a, self._virtual_ids):
            if not ids:
                continue
            feature = self.scene.feature(contact.feature)
            p_a = self.data.oMf[fa].translation[:2]
            angle_a = _angle(self.data.oMf[fa].rotation)
            line_angle = math.atan2(feature.direction[1], feature.direction[0])
            idx_slide = self.model.joints[ids[0]].idx_q
            q[idx_slide] = float(np.dot(p_a - np.array(feature.point), feature.direction))
            if len(ids) > 1:
                q[self.model.joints[ids[1]].idx_q] = wrap_angle(angle_a - line_angle)
        return q

    def _check_start(self, q_seeded: np.ndarray) -> None:
        """Refuse a start the file does not describe: joints turned past closure_limit, a peg outside.

        Closing the loops at load corrects a file's rounded angles. A turn of more than the scene's
        ``closure_limit`` [rad] means a contact is not where the file puts it (a hole whose axis does not
        match was once "closed" by turning the wrist 121 degrees). A peg must start at or inside its
        hole's mouth and within its depth, and a surface contact on its surface as the plant simulates
        it (a segment of twice the feature's length: a foot beyond it rests on nothing).
        """
        scene = self.scene
        m = sum(len(r.links) for r in scene.robots)
        turn = np.array([wrap_angle(a) for a in self.q_start[:m] - q_seeded[:m]])
        worst = int(np.argmax(np.abs(turn))) if m else 0
        if m and abs(turn[worst]) > scene.closure_limit:
            r, j = _robot_link_index(scene, worst)
            name = scene.robots[r].links[j].name
            raise _refuse(scene, f"robots[{r}].links[{j}].q",
                          f"closing the loops turns joint {name!r} by {turn[worst]:.3g} rad "
                          f"({math.degrees(turn[worst]):.0f} degrees) from the file's value, more than "
                          f"closure_limit = {scene.closure_limit:g} rad: {self._mismatch(q_seeded)}; put the "
                          "joints where the contacts close (or raise closure_limit)")
        for i, (contact, ids) in enumerate(zip(scene.contacts, self._virtual_ids)):
            if contact.type == "surface":
                feature = scene.feature(contact.feature)
                along = float(self.q_start[self.model.joints[ids[0]].idx_q])
                # The plant's segment runs `length` either way of the point (the drawing half that): beyond
                # it the simulated foot rests on nothing.
                if abs(along) > feature.length + HOLE_TOL:
                    raise _refuse(scene, f"contacts[{i}].at",
                                  f"the contact starts {abs(along):.3g} m from the middle of surface "
                                  f"{feature.name!r} (its point), beyond its end even in the simulation (the surface is "
                                  f"{feature.length:g} m long, simulated {feature.length:g} m either way); move the "
                                  "surface's point under the contact or make it longer")
                continue
            if contact.type != "hole":
                continue
            feature = scene.feature(contact.feature)
            depth_in = float(self.q_start[self.model.joints[ids[0]].idx_q])
            if depth_in < -HOLE_TOL:
                where = f"{-depth_in:.3g} m outside the mouth of hole {feature.name!r}"
            elif depth_in > feature.depth + HOLE_TOL:
                where = f"{depth_in:.3g} m along the axis of hole {feature.name!r}, below its bottom"
            else:
                continue
            raise _refuse(scene, f"contacts[{i}].at",
                          f"the peg's point starts {where}; it must start at or inside the mouth, 0 to "
                          f"{feature.depth:g} m (the depth) along the axis: move the arm or the hole")

    def _mismatch(self, q_seeded: np.ndarray) -> str:
        """Describe the contact farthest from closed at the file's joint angles."""
        residual = self.closure_residual(q_seeded).reshape(-1, 3)
        i = int(np.argmax(np.abs(residual).max(axis=1)))
        contact = self.scene.contacts[i]
        gap, off = float(np.hypot(*residual[i, :2])), abs(math.degrees(residual[i, 2]))
        what = {"hole": "the hole's axis", "grasp": "the grasp frame", "surface": "the surface"}[contact.type]
        return (f"at the file's angles contact {contact.name!r} is {gap:.3g} m from {what}"
                + (f" and turned {off:.0f} degrees from it" if contact.type != "surface" else ""))

    def _check_defaults(self) -> None:
        """Refuse default essential variables the structure cannot have or the start cannot reach.

        The paper's count: one actuator per essential variable, and no more essential motions than
        the end effector has independent motions (J_t's structural rank). Then the default task must
        be feasible at the start: West & Asada (1985), eqs. (25)-(30), with ``method``'s functions.
        """
        scene = self.scene
        alpha, beta = len(scene.essential_position), len(scene.essential_force)
        rank_t, active = self.structural_ranks["J_t"], int(self.active.sum())
        if alpha > rank_t:
            raise _refuse(scene, "defaults.essential_position",
                          f"{_count(alpha, 'essential motion')} ({', '.join(scene.essential_position)}), "
                          "but the joints "
                          f"between the base and the end effector give it only {rank_t} independent "
                          f"motions (J_t has rank {rank_t}); choose at most {rank_t}")
        if alpha + beta > active:
            raise _refuse(scene, "defaults.essential_force",
                          f"{_count(alpha, 'essential motion')} and {_count(beta, 'essential force')} need "
                          f"{alpha + beta} actuators "
                          f"(one per essential variable), but the scene has {active} active joints")
        directions_p = scene.position_directions()
        E_p = np.array([directions_p[a] for a in scene.essential_position], dtype=float).reshape(-1, 3).T
        E_f = self._default_E_f()
        q = self.q_start
        J_t, J_c = self.jacobians(q)
        P_ap, P_af = method.allowable_projectors(J_c)
        workspace = rank_t < 3
        wP_ep = method.essential_projector(E_p)
        jP_ep = method.essential_motion_request(J_t, wP_ep, workspace=workspace)[0]
        per_p = (method.essential_motion_request(J_t, method.essential_projector(e[:, None]),
                                                 workspace=workspace)[0] for e in E_p.T)  # for a reason only
        ranks = (alpha, linalg.rank(jP_ep @ P_ap)) if workspace else None
        motion = method.motion_feasibility(jP_ep, P_ap, linalg.rank(J_t @ P_ap), scene.essential_position,
                                           per_p, ranks=ranks)
        if not motion.feasible:
            raise _refuse(scene, "defaults.essential_position",
                          f"the default task is impossible at the start: {motion.reason}")
        P_af_active = method.active_force_projector(P_af, self.active)
        jP_ef = method.joint_essential_force(J_c, method.essential_projector(E_f))
        per_f = (method.joint_essential_force(J_c, method.essential_projector(e[:, None])) for e in E_f.T)
        force = method.force_feasibility(jP_ef, P_af_active, linalg.rank(P_af_active), scene.essential_force,
                                         per_f)
        if not force.feasible:
            raise _refuse(scene, "defaults.essential_force",
                          f"the default task is impossible at the start: {force.reason}")

    def _default_E_f(self) -> np.ndarray:
        """E_f (3k, beta) of the scene's default essential forces, by their directions' names."""
        directions = self.scene.force_directions()
        return np.array([directions[a] for a in self.scene.essential_force],
                        dtype=float).reshape(-1, 3 * self.n_contacts).T

    def gravity_torques(self, q: np.ndarray) -> np.ndarray:
        """Return g(q) (n,): the generalized forces of the scene's gravity on every joint (the
        derivative of the potential energy), from Pinocchio (its model's gravity left as it was)."""
        saved = self.model.gravity
        try:
            gx, gy = self.scene.gravity
            self.model.gravity = pin.Motion(np.array([gx, gy, 0.0, 0.0, 0.0, 0.0]))
            return np.array(pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, dtype=float)))
        finally:
            self.model.gravity = saved

    def _check_weight(self) -> None:
        """Refuse a start where the joints cannot hold the robots' weight, or press the default or the
        task's essential contact force, within their torque limits.

        Statics at the start: ``tau = g(q) + J_c^T f`` with no torque on a passive joint, for any
        contact wrench f (either sign: more than the contacts can give) whose essential components
        ``E_f^T f`` are the ones asked for (none, for the weight alone). The least-squares f
        minimises ``|tau_a / limit|_2``; when even that exceeds ``sqrt(active joints)``, some joint
        needs more than its limit whatever the free components are (|x|_inf >= |x|_2 / sqrt(n)), and
        every run would saturate. A bound that can only refuse what no controller can do; the joint
        named is the one most over its limit at that f.
        """
        scene = self.scene
        active = np.flatnonzero(self.active)
        if not active.size:
            return
        E_f = self._default_E_f()
        fix = ("the robots cannot hold their own weight at the start",
               "raise torque_limit (at most 1e5 N m), make the links lighter or shorter, or set gravity = [0, 0]")
        statics = (active, self.gravity_torques(self.q_start), self.jacobians(self.q_start)[1].T,
                   np.array([scene.robots[r].links[i].torque_limit
                             for r, i in (_robot_link_index(scene, int(c)) for c in active)]))
        over = self._torque_over_limits(statics, E_f[:, :0], np.zeros(0))
        if over is None:
            for field_name, wrench in (("defaults.contact_force", scene.contact_force), ("task.force", scene.task.force)):
                over = self._torque_over_limits(statics, E_f, E_f.T @ np.asarray(wrench, dtype=float))
                if over is not None:
                    fix = ("the joints cannot press this essential contact force at the start",
                           "ask for a smaller force, or raise the joints' torque_limit (at most 1e5 N m)")
                    break
            else:
                return
        else:
            field_name = None
        column, needed = over
        r, i = _robot_link_index(scene, column)
        link = scene.robots[r].links[i]
        raise _refuse(scene, field_name or f"robots[{r}].links[{i}].torque_limit",
                      f"{fix[0]}: however the contacts share the rest, a joint needs more than its torque limit "
                      f"(joint {link.name!r} about {needed:.3g} N m against {link.torque_limit:g}); {fix[1]}")

    def _torque_over_limits(self, statics, E: np.ndarray, b: np.ndarray):
        """For :meth:`_check_weight`: None when some wrench f with ``E^T f = b`` may keep every active
        torque of ``g + J_c^T f`` within its limit, else (joint column, its torque [N m]) at the
        least-squares f. statics: (active columns, g (n,), J_c^T (n, 3k), their limits)."""
        active, g, B, limits = statics
        passive = ~self.active
        f = linalg.pinv(E.T) @ b if E.shape[1] else np.zeros(B.shape[1])
        N = linalg.null_space_basis(E.T) if E.shape[1] else np.eye(B.shape[1])
        if passive.any() and N.shape[1]:  # no torque on a passive joint: B_p (f + N z) = -g_p
            z = linalg.pinv(B[passive] @ N) @ (-g[passive] - B[passive] @ f)
            f = f + N @ z
            N = N @ linalg.null_space_basis(B[passive] @ N)
        if N.shape[1]:
            D = B[active] / limits[:, None]
            f = f + N @ np.linalg.lstsq(D @ N, -(g[active] / limits) - D @ f, rcond=None)[0]
        tau = g[active] + B[active] @ f
        ratio = tau / limits
        if float(np.linalg.norm(ratio)) <= math.sqrt(active.size):
            return None
        worst = int(np.argmax(np.abs(ratio)))
        return int(active[worst]), float(abs(tau[worst]))

    def _structural_ranks(self) -> dict[str, int]:
        """Return the ranks J_t and J_c have at almost every closed configuration (the structure's).

        A 2-joint arm's J_t has rank 2 everywhere: that is its structure, not a singular configuration.
        The structural rank is the largest rank seen at the start and at two configurations near it
        (a rank can only drop at special configurations; closing the loops first would cost more and
        change nothing for the mechanisms a scene can describe).
        """
        rng = np.random.default_rng(0)
        configurations = [self.q_start] + [self.q_start + 0.05 * rng.standard_normal(self.n) for _ in range(2)]
        ranks = [tuple(linalg.rank(J) for J in self.jacobians(q)) for q in configurations]
        return {"J_t": max(r[0] for r in ranks), "J_c": max(r[1] for r in ranks)}

    # ----------------------------------------------------------------------------------- kinematics
    def frame_pose(self, q: np.ndarray, frame_id: int) -> tuple[np.ndarray, float]:
        pin.framesForwardKinematics(self.model, self.data, q)
        M = self.data.oMf[frame_id]
        return M.translation[:2].copy(), _angle(M.rotation)

    def end_effector_pose(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        """Return the end effector's world position (2,) [m] and angle [rad]."""
        return self.frame_pose(q, self._ee_frame)

    def contact_points(self, q: np.ndarray) -> np.ndarray:
        """Return each contact's branch-a point in world coordinates, shape (k, 2) [m]."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return np.array([self.data.oMf[f].translation[:2] for f in self._frames_a]).reshape(-1, 2)

    def closure_residual(self, q: np.ndarray) -> np.ndarray:
        """Return the loop-closure residual ``(p_a - p_b, angle_a - angle_b)`` per contact, (3k,)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self._residual()

    def _residual(self) -> np.ndarray:
        out = np.empty(3 * self.n_contacts)
        for i, (fa, fb) in enumerate(zip(self._frames_a, self._frames_b)):
            Ma, Mb = self.data.oMf[fa], self.data.oMf[fb]
            out[3 * i:3 * i + 2] = Ma.translation[:2] - Mb.translation[:2]
            out[3 * i + 2] = wrap_angle(_angle(Ma.rotation) - _angle(Mb.rotation))
        return out

    def jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the task Jacobian J_t (3, n) and the contact Jacobian J_c (3k, n) at `q`.

        Rows are planar twists ``(v_x, v_y, w_z)`` of the frame origins in world axes.
        """
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        P = self._planar
        J_t = P @ pin.getFrameJacobian(model, data, self._ee_frame, pin.LOCAL_WORLD_ALIGNED)
        J_c = np.empty((3 * self.n_contacts, self.n))
        for i, (fa, fb) in enumerate(zip(self._frames_a, self._frames_b)):
            J_a = pin.getFrameJacobian(model, data, fa, pin.LOCAL_WORLD_ALIGNED)
            J_b = pin.getFrameJacobian(model, data, fb, pin.LOCAL_WORLD_ALIGNED)
            J_c[3 * i:3 * i + 3] = P @ (J_a - J_b)
        return J_t, J_c

    def joint_positions(self, q: np.ndarray) -> np.ndarray:
        """Return the world position of every joint, in column order, shape (n, 2) [m]."""
        pin.forwardKinematics(self.model, self.data, q)
        return np.array([self.data.oMi[j + 1].translation[:2] for j in range(self.n)])

    def link_poses(self, q: np.ndarray) -> dict[tuple[str, str], tuple[np.ndarray, float]]:
        """Return the world pose (origin (2,), angle) of every robot link frame (origin at its joint)."""
        pin.forwardKinematics(self.model, self.data, q)
        return {key: (self.data.oMi[jid].translation[:2].copy(), _angle(self.data.oMi[jid].rotation))
                for key, jid in self._link_joint.items()}

    def chain(self, robot: str, link: str) -> tuple[str, ...]:
        """Return the names of the joints from the ground to `link` of `robot`, base first."""
        jid = self._link_joint[(robot, link)]
        names = []
        while jid > 0:
            names.append(self.model.names[jid])
            jid = self.model.parents[jid]
        return tuple(reversed(names))

    def branches(self, contact_index: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """Return the joint names of branch a and branch b of a contact, each from the ground."""
        contact: Contact = self.scene.contacts[contact_index]
        a = self.chain(contact.at.robot, contact.at.link)
        if contact.type == "grasp":
            return a, self.chain(contact.other.robot, contact.other.link)
        return a, tuple(self.model.names[j] for j in self._virtual_ids[contact_index])

    # ------------------------------------------------------------------------------------- closure
    def close(self, q: np.ndarray, max_iterations: int = 50) -> np.ndarray:
        """Return the closed configuration nearest `q` (Newton with minimum-norm steps on the residual).

        Raises ConfigurationError when the loop cannot be closed from `q`.
        """
        q = np.array(q, dtype=float)
        if q.shape != (self.n,) or not np.all(np.isfinite(q)):
            raise ConfigurationError(f"a configuration must be {self.n} finite joint values, got {q!r}")
        if self.n_contacts == 0:
            return q
        residual = self.closure_residual(q)
        for _ in range(max_iterations):
            if np.max(np.abs(residual)) < CLOSURE_TOL:
                return q
            _, J_c = self.jacobians(q)
            step = linalg.pinv(J_c) @ residual
            q = q - step
            residual = self.closure_residual(q)
        worst = int(np.argmax(np.abs(residual)))
        contact = self.scene.contacts[worst // 3].name
        raise ConfigurationError(
            f"cannot close the loop at contact {contact!r}: the closure residual is still "
            f"{np.max(np.abs(residual)):.3g} after {max_iterations} Newton steps; the arm cannot reach "
            "the contact from this configuration (move back or reset)"
        )

    def move(self, q: np.ndarray, dtheta: np.ndarray, substeps: int = 1) -> np.ndarray:
        """Return the closed configuration reached by moving from `q` along `dtheta` (n,)."""
        dtheta = np.asarray(dtheta, dtype=float)
        if not np.all(np.isfinite(dtheta)):
            raise ConfigurationError("the joint motion is not finite; nothing was moved")
        for _ in range(substeps):
            q = self.close(q + dtheta / substeps)
        return q


def _count(k: int, noun: str) -> str:
    return f"{k} {noun}" + ("" if k == 1 else "s")


def _refuse(scene: Scene, field_name: str, message: str) -> SceneError:
    """Return the one-line SceneError that names the scene's file and the field."""
    return SceneError(f"{scene.source or scene.id}: field '{field_name}': {message}")


def _robot_link_index(scene: Scene, column: int) -> tuple[int, int]:
    """Return (robot index, link index) of a robot joint column."""
    for r, robot in enumerate(scene.robots):
        if column < len(robot.links):
            return r, column
        column -= len(robot.links)
    raise IndexError(column)


def _angle(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])
