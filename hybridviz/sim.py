"""The plant: a pymunk world built from a scene, driven by the hybrid controller of :mod:`control`.

SI units, gravity from the scene, a fixed step ``scene.dt``. Each robot link is one body carrying the
link's mass and inertia plus its attachments' (as in the Pinocchio model), on pivot joints; joint
torques are the only input. The contacts are real:

- surface (jig hand): a small circle on the link at the foot against a static segment offset by the
  circle's radius, a one-sided contact that can lift off, friction from the feature. The force is read
  from the arbiter (``total_impulse / dt``, signed).
- hole (peg): a slider body (moment locked: the walls hold the peg's angle) on a ``GrooveJoint`` along
  the hole axis anchored at its centre of mass, welded to the peg tip by a ``PivotJoint`` and a
  ``GearJoint`` (never a groove on an articulated link: ``notes/pymunk.md``).
- grasp (two robots): the right hand welded to the object by a ``PivotJoint`` and a ``GearJoint``.

pymunk reports constraint impulses as unsigned magnitudes, so for the hole and the grasp the wrench
sensor is the inverse dynamics of one branch: with joint accelerations from the velocity change over
the step, ``J^T w = M qdd + b(q, qd) - tau`` on that robot (Pinocchio RNEA), solved for the planar
wrench w at the contact frame. Wrench convention (DESIGN.md): the force the robot exerts on the
environment in world axes at the contact point; for a grasp, the force branch a exerts on branch b.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pymunk

from hybridviz.control import Controller, check_mode
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import PLANAR_ROWS, Mechanism
from hybridviz.scene import Scene

FOOT_RADIUS = 0.005  # radius of the contact circle at the jig hand's foot [m]
SLIDER_MASS_RATIO = 0.02  # hole slider mass as a share of the peg link's mass
COLLISION_SLOP = 1e-4  # [m]
_ATTACHMENT_BOX = 0.01  # attachments are small boxes in the Pinocchio model [m]


@dataclass(frozen=True)
class StepRecord:
    """One control step. n joints (mechanism column order), k contacts, alpha essential axes."""

    t: float  # [s]
    q: np.ndarray  # (n,) [rad or m], virtual joints computed from the plant state
    qd: np.ndarray  # (n,) [rad/s or m/s]
    contact_force: np.ndarray  # (3k,) measured wrench, robot on environment [N, N, N m]
    force_target: np.ndarray  # (3k,)
    ee_position: np.ndarray  # (2,) [m]
    ee_angle: float  # [rad]
    ee_target: np.ndarray  # (3,) (x, y, phi)
    essential_error: np.ndarray  # (alpha,) target - actual along the essential axes
    tau: np.ndarray  # (n,) applied joint torques [N m], zeros on passive joints
    in_contact: bool
    torque_saturated: bool
    warnings: tuple[str, ...]


def _link_body_parameters(scene: Scene, robot, link) -> tuple[float, tuple[float, float], float]:
    """Return mass [kg], centre of mass (link frame) [m] and moment about it [kg m^2], attachments in."""
    parts = [(link.mass, np.array([link.length / 2.0, 0.0]), link.inertia)]
    for att in scene.attachments:
        if att.robot == robot.name and att.link == link.name and att.mass > 0:
            com = (np.add(att.start, att.end) / 2.0 if att.shape == "segment" else np.array(att.center))
            parts.append((att.mass, com, att.mass * 2.0 * _ATTACHMENT_BOX**2 / 12.0))
    mass = sum(m for m, _, _ in parts)
    com = sum(m * c for m, c, _ in parts) / mass
    moment = sum(I + m * float((c - com) @ (c - com)) for m, c, I in parts)
    return mass, (float(com[0]), float(com[1])), moment


class Plant:
    """The pymunk world of a scene. Inputs: robot joint torques. Outputs: joint state, contact wrench."""

    def __init__(self, scene: Scene, mechanism: Mechanism):
        self.scene = scene
        self.dt = scene.dt
        space = pymunk.Space()
        space.gravity = scene.gravity
        space.iterations = int(scene.control.get("iterations", 30))
        space.collision_slop = COLLISION_SLOP
        self.space = space
        self.bodies: list[pymunk.Body] = []
        self.parent: list[int] = []  # index of the previous link's body, -1 at a base
        self.base_angle: list[float] = []
        self._body_of: dict[tuple[str, str], int] = {}
        self._lengths = [link.length for robot in scene.robots for link in robot.links]
        q0 = mechanism.q_start
        i = 0
        for robot in scene.robots:
            prev = -1
            for link in robot.links:
                mass, com, moment = _link_body_parameters(scene, robot, link)
                body = pymunk.Body(mass, moment)
                body.center_of_gravity = com
                if prev < 0:
                    joint = pymunk.PivotJoint(space.static_body, body, robot.base, (0.0, 0.0))
                else:
                    joint = pymunk.PivotJoint(self.bodies[prev], body, (self._lengths[prev], 0.0),
                                              (0.0, 0.0))
                joint.collide_bodies = False
                self.bodies.append(body)
                self.parent.append(prev)
                self.base_angle.append(robot.base_angle)
                self._body_of[(robot.name, link.name)] = i
                space.add(body, joint)
                prev = i
                i += 1
        self.n_robot = i
        self.set_state(q0[:i], np.zeros(i))

        self.model = mechanism.model.copy()
        self.model.gravity = pin.Motion(np.array([scene.gravity[0], scene.gravity[1], 0.0, 0.0, 0.0, 0.0]))
        self.data = self.model.createData()
        self._q_full = q0.copy()
        self.sensors = []  # per contact: ("surface", shape, normal) | ("dynamics", columns, frame, sign)
        for ci, contact in enumerate(scene.contacts):
            self._add_contact(ci, contact, mechanism)
        self.reset_measurements()

    def _add_contact(self, ci, contact, mechanism: Mechanism) -> None:
        space = self.space
        body_a = self.bodies[self._body_of[(contact.at.robot, contact.at.link)]]
        p_a = body_a.local_to_world(contact.at.point)
        if contact.type == "surface":
            feature = self.scene.feature(contact.feature)
            d = np.array(feature.direction)
            normal = np.array([-d[1], d[0]])
            leg = next((a for a in self.scene.attachments
                        if a.robot == contact.at.robot and a.link == contact.at.link and a.role == "leg"), None)
            inside = np.array(body_a.local_to_world(leg.start if leg else (0.0, 0.0))) - np.array(p_a)
            if inside @ normal < 0:
                normal = -normal  # the normal points from the surface toward the robot
            surface = space.static_body
            if any(feature.velocity):
                surface = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                surface.velocity = feature.velocity
                space.add(surface)
            # The circle starts sunk by the collision slop, where a resting contact settles anyway.
            base = np.array(feature.point) - (FOOT_RADIUS - COLLISION_SLOP) * normal
            seg = pymunk.Segment(surface, tuple(base - feature.length * d), tuple(base + feature.length * d), 0.0)
            foot = pymunk.Circle(body_a, FOOT_RADIUS, contact.at.point)
            seg.friction = foot.friction = math.sqrt(feature.friction) if feature.friction > 0 else 0.0
            space.add(seg, foot)
            self.sensors.append(("surface", body_a, foot, normal))
            return
        if contact.type == "hole":
            feature = self.scene.feature(contact.feature)
            d = np.array(feature.direction)
            mass = SLIDER_MASS_RATIO * body_a.mass
            slider = pymunk.Body(mass, math.inf)
            slider.position = p_a
            ground = space.static_body
            if any(feature.velocity):
                ground = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                ground.velocity = feature.velocity
                space.add(ground)
            mouth = np.array(feature.point)
            groove = pymunk.GrooveJoint(ground, slider, tuple(mouth - 0.5 * feature.depth * d),
                                        tuple(mouth + feature.depth * d), (0.0, 0.0))
            pivot = pymunk.PivotJoint(slider, body_a, (0.0, 0.0), contact.at.point)
            gear = pymunk.GearJoint(slider, body_a, body_a.angle - slider.angle, 1.0)
            for c in (groove, pivot, gear):
                c.collide_bodies = False
            space.add(slider, groove, pivot, gear)
            self.slider = slider
            frame = self.model.getFrameId(f"{contact.name}/a")
            cols = self._robot_columns(contact.at.robot)
            self.sensors.append(("dynamics", cols, frame, -1.0))
            return
        body_b = self.bodies[self._body_of[(contact.other.robot, contact.other.link)]]
        pivot = pymunk.PivotJoint(body_a, body_b, contact.at.point, contact.other.point)
        gear = pymunk.GearJoint(body_a, body_b, body_b.angle - body_a.angle, 1.0)
        pivot.collide_bodies = gear.collide_bodies = False
        space.add(pivot, gear)
        frame = self.model.getFrameId(f"{contact.name}/b")
        self.sensors.append(("dynamics", self._robot_columns(contact.other.robot), frame, 1.0))

    def _robot_columns(self, robot_name: str) -> np.ndarray:
        cols, k = [], 0
        for robot in self.scene.robots:
            for _ in robot.links:
                if robot.name == robot_name:
                    cols.append(k)
                k += 1
        return np.array(cols)

    # ------------------------------------------------------------------------------------ state
    def set_state(self, theta: np.ndarray, theta_dot: np.ndarray) -> None:
        """Put the robots at joint angles theta (n_robot,) [rad] and rates theta_dot [rad/s]."""
        angle = w = 0.0
        origin = v_origin = None
        for i, body in enumerate(self.bodies):
            if self.parent[i] < 0:
                robot = self._robot_of(i)
                angle, w = self.base_angle[i], 0.0
                origin, v_origin = np.array(robot.base, dtype=float), np.zeros(2)
            else:
                L = self._lengths[self.parent[i]]
                prev = self.bodies[self.parent[i]]
                r = np.array([math.cos(prev.angle), math.sin(prev.angle)]) * L
                origin = origin + r
                v_origin = v_origin + w * np.array([-r[1], r[0]])
            angle += float(theta[i])
            w += float(theta_dot[i])
            body.angle = angle
            body.position = tuple(origin)
            c = np.array(body.center_of_gravity)
            rc = np.array([math.cos(angle) * c[0] - math.sin(angle) * c[1],
                           math.sin(angle) * c[0] + math.cos(angle) * c[1]])
            body.velocity = tuple(v_origin + w * np.array([-rc[1], rc[0]]))
            body.angular_velocity = w
        for shape in self.space.shapes:
            if shape.body is not None and shape.body.body_type == pymunk.Body.DYNAMIC:
                self.space.reindex_shapes_for_body(shape.body)

    def _robot_of(self, index: int):
        k = 0
        for robot in self.scene.robots:
            if index < k + len(robot.links):
                return robot
            k += len(robot.links)
        raise IndexError(index)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the robot joint angles (n_robot,) [rad] and rates (n_robot,) [rad/s]."""
        theta = np.empty(self.n_robot)
        theta_dot = np.empty(self.n_robot)
        for i, body in enumerate(self.bodies):
            p = self.parent[i]
            if p < 0:
                theta[i] = body.angle - self.base_angle[i]
                theta_dot[i] = body.angular_velocity
            else:
                parent = self.bodies[p]
                theta[i] = body.angle - parent.angle
                theta_dot[i] = body.angular_velocity - parent.angular_velocity
        return theta, theta_dot

    def reset_measurements(self) -> None:
        k3 = 3 * len(self.scene.contacts)
        self.wrench = np.zeros(k3)
        self.in_contact = True

    # ------------------------------------------------------------------------------------- step
    def step(self, tau: np.ndarray) -> None:
        """Apply joint torques tau (n_robot,) [N m] for one step dt and update the wrench sensor."""
        bodies, parent = self.bodies, self.parent
        for i, t in enumerate(tau):
            t = float(t)
            if t:
                bodies[i].torque += t
                if parent[i] >= 0:
                    bodies[parent[i]].torque -= t
        needs_dynamics = any(s[0] == "dynamics" for s in self.sensors)
        if needs_dynamics:
            theta0, theta_dot0 = self.joint_state()
        self.space.step(self.dt)
        if needs_dynamics:
            _, theta_dot1 = self.joint_state()
            qdd = (theta_dot1 - theta_dot0) / self.dt
            q = self._q_full
            q[:self.n_robot] = theta0
            v = np.zeros(self.model.nv)
            a = np.zeros(self.model.nv)
            v[:self.n_robot] = theta_dot0
            a[:self.n_robot] = qdd
            inverse = pin.rnea(self.model, self.data, q, v, a)
            pin.computeJointJacobians(self.model, self.data, q)
        contact = True
        for ci, sensor in enumerate(self.sensors):
            w = self.wrench[3 * ci:3 * ci + 3]
            if sensor[0] == "surface":
                _, body, foot, normal = sensor
                total = np.zeros(2)
                touching = []

                def read(arbiter, total=total, touching=touching):
                    if foot in arbiter.shapes:
                        imp = arbiter.total_impulse
                        touching.append(True)
                        total[0] += imp.x
                        total[1] += imp.y

                body.each_arbiter(read)
                force_on_link = total / self.dt
                # The force acts on the circle's rim below the foot point: its moment about the foot is
                # zero without friction and FOOT_RADIUS times the friction force otherwise (ignored).
                w[0], w[1], w[2] = -force_on_link[0], -force_on_link[1], 0.0
                if not touching or float(force_on_link @ normal) <= 0.0:
                    contact = False
            else:
                _, cols, frame, sign = sensor
                J = pin.getFrameJacobian(self.model, self.data, frame, pin.LOCAL_WORLD_ALIGNED)
                J = J[list(PLANAR_ROWS)][:, cols]
                rhs = inverse[cols] - np.asarray(tau, dtype=float)[cols]
                w[:] = sign * np.linalg.solve(J.T, rhs)
        self.in_contact = contact


class Simulation:
    """The plant, the controller and the mechanism of one scene, stepped together.

    ``step`` advances the plant by whole control steps (one control step per plant step, ``scene.dt``)
    and keeps the last ``record_seconds`` of :class:`StepRecord`; ``summary`` covers the whole run.
    Not thread-safe: each session owns its Simulation.
    """

    def __init__(self, scene: Scene, mode: str = "west_asada", record_seconds: float = 20.0):
        self.scene = scene
        self.mechanism = Mechanism(scene)
        check_mode(self.mechanism, mode)
        self.mode = mode
        self.dt = scene.dt
        self._record_len = max(1, int(round(record_seconds / scene.dt)))
        self._offset = np.zeros(3)
        self.reset()

    # ------------------------------------------------------------------------------- controls
    def reset(self) -> None:
        """Go back to t = 0, the start configuration at rest, an empty history."""
        self._plant = Plant(self.scene, self.mechanism)
        self._controller = Controller(self.mechanism, self.mode)
        self._controller.set_target_offset(self._offset)
        self._steps = 0
        self._q = self.mechanism.q_start.copy()
        self._records: deque[StepRecord] = deque(maxlen=self._record_len)
        self._acc = {"sq_err": 0.0, "sq_err_axes": np.zeros(len(self.scene.essential_position)), "n": 0,
                     "sq_force": 0.0, "max_force": 0.0, "max_rel": 0.0, "n_force": 0,
                     "no_contact": 0, "violation": 0.0, "saturated": 0, "lost_at": None}

    def set_mode(self, mode: str) -> None:
        """Switch the controller mode mid-run; raises HybridvizError where the mode does not apply."""
        self._controller.set_mode(mode)
        self.mode = mode

    def set_target_offset(self, offset) -> None:
        """Add an end-effector displacement (3,) (dx, dy, dphi) [m, m, rad] to the task target."""
        self._controller.set_target_offset(offset)
        self._offset = np.asarray(offset, dtype=float).copy()

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self._steps * self.dt

    @property
    def q(self) -> np.ndarray:
        """The current configuration (n,) in the mechanism's column order, virtual joints included."""
        return self._q.copy()

    @property
    def records(self) -> list[StepRecord]:
        """The most recent step records (at most ``record_seconds`` of them), oldest first."""
        return list(self._records)

    # ------------------------------------------------------------------------------------- step
    def step(self, n: int = 1) -> StepRecord:
        """Advance n control steps (each one plant step of dt) and return the last record."""
        if n < 1:
            raise HybridvizError(f"step needs n >= 1, got {n}")
        plant, controller = self._plant, self._controller
        e_axes = self._controller.E_f
        settle = self.scene.task.settle
        acc = self._acc
        record = None
        for _ in range(n):
            t = self._steps * self.dt
            theta, theta_dot = plant.joint_state()
            measured = plant.wrench.copy()
            in_contact = plant.in_contact
            out = controller.update(t, theta, theta_dot, measured, in_contact)
            plant.step(out.tau[:plant.n_robot])
            self._steps += 1
            self._q = out.q
            warnings = []
            if not in_contact:
                warnings.append("contact lost: the jig hand has lifted off the surface")
                acc["no_contact"] += 1
                if acc["lost_at"] is None:
                    acc["lost_at"] = t
            if out.saturated:
                warnings.append("torque limit hit on " + ", ".join(out.saturated))
                acc["saturated"] += 1
            err = out.essential_error
            acc["sq_err"] += float(err @ err)
            acc["sq_err_axes"] += err * err
            acc["n"] += 1
            acc["violation"] = max(acc["violation"], float(np.max(np.abs(out.closure_residual))))
            if t >= settle and self._steps > 1:
                fe = e_axes.T @ (measured - out.force_target)
                target = float(np.linalg.norm(e_axes.T @ out.force_target))
                acc["sq_force"] += float(fe @ fe)
                acc["max_force"] = max(acc["max_force"], float(np.max(np.abs(fe))))
                if target > 0:
                    acc["max_rel"] = max(acc["max_rel"], float(np.max(np.abs(fe))) / target)
                acc["n_force"] += 1
            record = StepRecord(
                t=t, q=out.q, qd=out.qd, contact_force=measured, force_target=out.force_target,
                ee_position=out.ee_position, ee_angle=out.ee_angle, ee_target=out.ee_target,
                essential_error=err, tau=out.tau, in_contact=in_contact,
                torque_saturated=bool(out.saturated), warnings=tuple(warnings),
            )
            self._records.append(record)
        return record

    def summary(self) -> dict:
        """Return the run's figures: RMS essential error, force error after settling, contact time, ...

        Keys: ``essential_error_rms`` [m or rad, norm over the essential axes], ``essential_error_rms_axes``
        (per axis), ``force_error_rms`` and ``force_error_max`` [N or N m, essential force components,
        after ``task.settle``], ``force_error_max_relative`` (to the essential target, None if it is 0),
        ``time_without_contact`` [s], ``first_contact_loss`` [s or None], ``max_constraint_violation``
        [m or rad], ``torque_limit_hits`` (steps), ``steps``, ``t`` [s].
        """
        acc = self._acc
        n = max(acc["n"], 1)
        nf = max(acc["n_force"], 1)
        target = float(np.linalg.norm(self._controller.E_f.T @ self._controller._force))
        return {
            "mode": self.mode,
            "t": self.t,
            "steps": self._steps,
            "essential_error_rms": math.sqrt(acc["sq_err"] / n),
            "essential_error_rms_axes": dict(zip(self.scene.essential_position,
                                                 (math.sqrt(v / n) for v in acc["sq_err_axes"]))),
            "force_error_rms": math.sqrt(acc["sq_force"] / nf),
            "force_error_max": acc["max_force"],
            "force_error_max_relative": acc["max_rel"] if target > 0 else None,
            "time_without_contact": acc["no_contact"] * self.dt,
            "first_contact_loss": acc["lost_at"],
            "max_constraint_violation": acc["violation"],
            "torque_limit_hits": acc["saturated"],
        }
