"""The mechanism: a scene's robots and contacts as one Pinocchio tree, with its loops closed.

Closure is 3 planar rows per contact and ``J_c = J_a - J_b`` (Pinocchio ``LOCAL_WORLD_ALIGNED`` rows
``[0, 1, 5]``); the branches, joint order and conventions are in docs/design.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hybridviz import linalg
from hybridviz.errors import ConfigurationError
from hybridviz.scene import Contact, LinkFrame, Scene

PLANAR_ROWS = (0, 1, 5)
CLOSURE_TOL = 1e-11  # closure residual counted as closed [m, rad]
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

    Not thread-safe: each session owns its own Mechanism.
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
        q_start = np.array(q0, dtype=float)
        q_start = self._seed_virtual_joints(q_start)
        self.q_start = self.close(q_start)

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


def _angle(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])
