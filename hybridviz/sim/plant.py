"""The plant: a pymunk world built from a scene, and :class:`Simulation`, the controller driving it.

Links are bodies on pivot joints driven by joint torques; contacts are real (a one-sided foot, a
slider in a hole, a welded grasp) with a signed wrench sensor. ``Plant.step`` is the plain step,
``Plant.step_values`` the lean one, bit for bit the same (docs/design.md, "The simulation").
"""

from __future__ import annotations

import math
from collections import deque
from functools import partial
from itertools import chain
from operator import itemgetter, sub

import numpy as np
import pinocchio as pin
import pymunk

try:  # pymunk's own cffi bindings (pymunk is pinned): the lean plant step calls chipmunk directly
    from pymunk._chipmunk_cffi import ffi as _ffi, lib as _cp
except ImportError:  # pragma: no cover - another pymunk build: the lean step uses the public API
    _ffi = _cp = None

from hybridviz.analysis import POSITION_AXES, Settings, column_names
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import PLANAR_ROWS, Mechanism
from hybridviz.scene import Scene
from hybridviz.sim import batch, compiled
from hybridviz.sim.control import Controller, check_mode
from hybridviz.sim.records import _CONTACT_LOST, StepRecord, _flat_of, _record_layout, _record_of

FOOT_RADIUS = 0.005  # radius of the contact circle at the jig hand's foot [m]
SLIDER_MASS_RATIO = 0.02  # hole slider mass as a share of the peg link's mass
COLLISION_SLOP = 1e-4  # [m]
_ATTACHMENT_BOX = 0.01  # attachments are small boxes in the Pinocchio model [m]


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
        # Chipmunk's iterative solver: a contact loop takes about 30 iterations to read its forces to a
        # per mille; two on one chain (a braced arm holding a peg) need about twice that (at 30 their
        # readings were noisy enough to drive the force loop unstable), so 30 a contact by default
        # (hybridviz.gains.ITERATIONS_PER_CONTACT; a scene's control.iterations wins).
        space.iterations = mechanism.gains["iterations"]
        space.collision_slop = COLLISION_SLOP
        self.space = space
        self._host = None  # the shared space this plant steps in (hybridviz.sim.shared_space), if any
        # Everything the plant adds to its space, in order (bodies, constraints, shapes): what moves to
        # a shared space and back, the constraints in the order chipmunk's solver takes them.
        self.objects: tuple[list, list, list] = ([], [], [])
        self.shareable = True  # whether a shared space may step it (shared_space.can_share)
        # The plant's own static body (not the space's): it moves with the plant.
        self.static = pymunk.Body(body_type=pymunk.Body.STATIC)
        self._add(self.static)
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
                    joint = pymunk.PivotJoint(self.static, body, robot.base, (0.0, 0.0))
                else:
                    joint = pymunk.PivotJoint(self.bodies[prev], body, (self._lengths[prev], 0.0),
                                              (0.0, 0.0))
                joint.collide_bodies = False
                self.bodies.append(body)
                self.parent.append(prev)
                self.base_angle.append(robot.base_angle)
                self._body_of[(robot.name, link.name)] = i
                self._add(body, joint)
                prev = i
                i += 1
        self.n_robot = i
        self.set_state(q0[:i], np.zeros(i))

        self.model = mechanism.model.copy()
        self.model.gravity = pin.Motion(np.array([scene.gravity[0], scene.gravity[1], 0.0, 0.0, 0.0, 0.0]))
        self.data = self.model.createData()
        self._q_full = q0.copy()
        self._v_full, self._a_full = np.zeros(self.model.nv), np.zeros(self.model.nv)  # for the lean step
        self.sensors = []  # per contact: ("surface", body, foot, normal) | ("dynamics", contact index)
        for ci, contact in enumerate(scene.contacts):
            self._add_contact(ci, contact, mechanism)
        self._prepare_dynamics(mechanism)
        self._prepare_compiled()
        self.reset_measurements()
        self._prepare_lean()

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
            # The normal points from the surface toward the robot: the task's force presses the robot onto
            # the surface (robot on environment, so against the normal); without a normal force, the
            # side of the leg's top (or the link's joint), which is ambiguous for a link along the line.
            force = np.array(self.scene.task.force[3 * ci:3 * ci + 2])
            inside = np.array(body_a.local_to_world(leg.start if leg else (0.0, 0.0))) - np.array(p_a)
            side = -float(force @ normal) if abs(float(force @ normal)) > 1e-9 else float(inside @ normal)
            if side < 0:
                normal = -normal
            surface = self.static
            if any(feature.velocity):
                surface = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                surface.velocity = feature.velocity
                self._add(surface)
            elif self.parent[self._body_of[(contact.at.robot, contact.at.link)]] < 0:
                # A base link is pinned to the plant's static body, whose pivot does not collide with it:
                # its foot meets the surface on a static body of its own.
                surface = pymunk.Body(body_type=pymunk.Body.STATIC)
                self._add(surface)
                self.shareable = False
            # The circle starts sunk by the collision slop, where a resting contact settles anyway.
            base = np.array(feature.point) - (FOOT_RADIUS - COLLISION_SLOP) * normal
            seg = pymunk.Segment(surface, tuple(base - feature.length * d), tuple(base + feature.length * d), 0.0)
            foot = pymunk.Circle(body_a, FOOT_RADIUS, contact.at.point)
            seg.friction = foot.friction = math.sqrt(feature.friction) if feature.friction > 0 else 0.0
            self._add(seg, foot)
            self.sensors.append(("surface", body_a, foot, normal))
            return
        if contact.type == "hole":
            feature = self.scene.feature(contact.feature)
            d = np.array(feature.direction)
            mass = SLIDER_MASS_RATIO * body_a.mass
            slider = pymunk.Body(mass, math.inf)
            slider.position = p_a
            ground = self.static
            if any(feature.velocity):
                ground = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                ground.velocity = feature.velocity
                self._add(ground)
            mouth = np.array(feature.point)
            groove = pymunk.GrooveJoint(ground, slider, tuple(mouth - 0.5 * feature.depth * d),
                                        tuple(mouth + feature.depth * d), (0.0, 0.0))
            pivot = pymunk.PivotJoint(slider, body_a, (0.0, 0.0), contact.at.point)
            gear = pymunk.GearJoint(slider, body_a, body_a.angle - slider.angle, 1.0)
            for c in (groove, pivot, gear):
                c.collide_bodies = False
            self._add(slider, groove, pivot, gear)
            self.slider = slider
            self.sensors.append(("dynamics", ci))
            return
        body_b = self.bodies[self._body_of[(contact.other.robot, contact.other.link)]]
        pivot = pymunk.PivotJoint(body_a, body_b, contact.at.point, contact.other.point)
        gear = pymunk.GearJoint(body_a, body_b, body_b.angle - body_a.angle, 1.0)
        pivot.collide_bodies = gear.collide_bodies = False
        self._add(pivot, gear)
        self.sensors.append(("dynamics", ci))

    def _prepare_dynamics(self, mechanism: Mechanism) -> None:
        """Set up the inverse-dynamics wrench sensor of every hole and grasp contact, all at once.

        With J_c = J_a - J_b (robot columns) and w_c the wrench branch a exerts on branch b, the robots'
        equations of motion read ``J_c^T w = tau - (M qdd + b)`` (n_robot rows): one least-squares
        problem for the wrenches of every such contact, after the surface contacts' arbiter readings are
        moved to the right-hand side (two contacts on one robot: the table's force is not the peg's).
        Each unknown wrench is three components where the robots' joints determine them, else only the
        components the contact can carry (those that load none of its virtual joints: a hole's wrench has
        no axial force); a reading still not determined is refused here in one line.
        """
        self._dynamic = [sensor[1] for sensor in self.sensors if sensor[0] == "dynamics"]
        self._surface_rows = [ci for ci, sensor in enumerate(self.sensors) if sensor[0] == "surface"]
        self._frames = [(self.model.getFrameId(f"{c.name}/a"), self.model.getFrameId(f"{c.name}/b"))
                        for c in self.scene.contacts]
        self._wrench_basis = None
        if not self._dynamic:
            return
        nr = self.n_robot
        _, J_c = mechanism.jacobians(mechanism.q_start)
        A = np.hstack([J_c[3 * ci:3 * ci + 3, :nr].T for ci in self._dynamic])
        if np.linalg.matrix_rank(A, tol=1e-9) == A.shape[1]:
            return
        virtual = np.array([j.virtual for j in mechanism.joints])
        blocks = []
        for ci in self._dynamic:
            owned = virtual & np.array([j.owner == self.scene.contacts[ci].name for j in mechanism.joints])
            J_v = J_c[3 * ci:3 * ci + 3][:, owned]
            if J_v.shape[1]:
                U, sv, _ = np.linalg.svd(J_v)
                blocks.append(U[:, int(np.count_nonzero(sv > 1e-10)):])
            else:
                blocks.append(np.eye(3))
        W = np.zeros((3 * len(self._dynamic), sum(b.shape[1] for b in blocks)))
        r = c = 0
        for b in blocks:
            W[r:r + 3, c:c + b.shape[1]] = b
            r, c = r + 3, c + b.shape[1]
        if np.linalg.matrix_rank(A @ W, tol=1e-9) < W.shape[1]:
            names = ", ".join(self.scene.contacts[ci].name for ci in self._dynamic)
            raise HybridvizError(
                f"scene {self.scene.id!r}: the robots' {nr} joint torques cannot tell the contact wrenches "
                f"of {names} apart (their force sensor is the robots' inverse dynamics): give the robots "
                "more joints or fewer contacts")
        self._wrench_basis = W

    def _prepare_compiled(self) -> None:
        """Set up the compiled step and sensor (``hybridviz/sim/_plant.c``), where it is built and applies.

        The closed form needs what the planar chain's inverse dynamics assumes of the Pinocchio model:
        robot joints revolute about z (columns 0..n_robot-1, parents first, as the plant's bodies),
        placements in the plane, and nothing else hanging below a robot joint (the contacts' virtual
        joints hang from the world). Otherwise ``self._compiled`` stays None and the reference runs.
        """
        self._compiled = self._structure = None
        kernel = compiled.plant
        model, nr, k = self.model, self.n_robot, len(self.sensors)
        if kernel is None or nr > 32 or k > 8:
            return
        joints = np.zeros((nr, 8))
        for j in range(nr):
            jid = j + 1
            placement = model.jointPlacements[jid]
            R, t = placement.rotation, placement.translation
            if (model.joints[jid].shortname() != "JointModelRZ" or model.idx_vs[jid] != j
                    or model.parents[jid] - 1 != self.parent[j] or abs(R[2, 2] - 1.0) > 1e-12 or t[2] != 0.0):
                return
            inertia = model.inertias[jid]
            lever = inertia.lever
            joints[j] = (self.parent[j], t[0], t[1], math.atan2(R[1, 0], R[0, 0]), inertia.mass, lever[0], lever[1],
                         inertia.inertia[2, 2])
        for jid in range(nr + 1, model.njoints):
            up = model.parents[jid]
            while up > 0:
                if up <= nr:
                    return
                up = model.parents[up]
        frames = np.zeros((k, 2, 3))
        for ci, pair in enumerate(self._frames):
            for side, fid in enumerate(pair):
                frame = model.frames[fid]
                jid = frame.parentJoint
                frames[ci, side] = (jid - 1 if 1 <= jid <= nr else -1, *frame.placement.translation[:2])
        kinds = np.array([0 if sensor[0] == "surface" else 1 for sensor in self.sensors], dtype=np.int64)
        W = self._wrench_basis if self._wrench_basis is not None else np.eye(3 * len(self._dynamic))
        if W.shape[1] > nr:
            return
        W, gravity = np.ascontiguousarray(W, dtype=float), np.array(model.gravity.linear[:2], dtype=float)
        self._compiled = kernel.build(joints, frames, kinds, W, gravity, nr, k, W.shape[1])
        # What the sensor's arithmetic depends on: plants equal in it share one compiled sensor.
        self._structure = (joints.tobytes(), frames.tobytes(), kinds.tobytes(), W.shape, W.tobytes(), gravity.tobytes())

    def _dynamic_wrenches(self, theta, theta_dot, theta_dot_after, tau, wrench: list) -> None:
        """Fill the hole and grasp entries of `wrench` (3k list) from the robots' inverse dynamics.

        theta, theta_dot: (n_robot,) the state before the step; theta_dot_after: the rates after it;
        tau: (n_robot,) the applied torques; `wrench` holds the surface readings already (see
        :meth:`_prepare_dynamics`). The compiled closed form where it is set up and its solve is well
        conditioned, else :meth:`_reference_wrenches` (Pinocchio and numpy).
        """
        nr = self.n_robot
        if self._compiled is not None:
            out = np.array(wrench, dtype=float)
            if compiled.plant.wrenches(self._compiled, np.asarray(theta, dtype=float)[:nr],
                                       np.asarray(theta_dot, dtype=float)[:nr],
                                       np.asarray(theta_dot_after, dtype=float)[:nr],
                                       np.asarray(tau, dtype=float)[:nr], out, self.dt):
                wrench[:] = out.tolist()
                return
        self._reference_wrenches(theta, theta_dot, theta_dot_after, tau, wrench)

    def _reference_wrenches(self, theta, theta_dot, theta_dot_after, tau, wrench: list) -> None:
        """:meth:`_dynamic_wrenches` by Pinocchio's rnea and frame Jacobians and numpy's solve or lstsq."""
        model, data, nr = self.model, self.data, self.n_robot
        q = self._q_full
        q[:nr] = theta
        qdd = [(w1 - w0) / self.dt for w1, w0 in zip(theta_dot_after, theta_dot)]
        v, a = self._v_full, self._a_full  # virtual entries stay 0
        v[:nr] = theta_dot
        a[:nr] = qdd
        rhs = np.asarray(tau, dtype=float)[:nr] - pin.rnea(model, data, q, v, a)[:nr]
        pin.computeJointJacobians(model, data, q)
        rows = PLANAR_ROWS

        def J_c(ci):
            fa, fb = self._frames[ci]
            return (pin.getFrameJacobian(model, data, fa, pin.LOCAL_WORLD_ALIGNED)
                    - pin.getFrameJacobian(model, data, fb, pin.LOCAL_WORLD_ALIGNED))[rows, :nr]

        for ci in self._surface_rows:
            rhs = rhs - J_c(ci).T @ np.array(wrench[3 * ci:3 * ci + 3])
        A = np.hstack([J_c(ci).T for ci in self._dynamic])
        W = self._wrench_basis
        if W is None and A.shape[0] == A.shape[1]:
            w = np.linalg.solve(A, rhs)
        elif W is None:
            w = np.linalg.lstsq(A, rhs, rcond=None)[0]
        else:
            w = W @ np.linalg.lstsq(A @ W, rhs, rcond=None)[0]
        for i, ci in enumerate(self._dynamic):
            wrench[3 * ci:3 * ci + 3] = w[3 * i:3 * i + 3].tolist()

    def _add(self, *objects) -> None:
        """Add `objects` to the plant's space, each in order (pymunk adds a call's bodies first)."""
        bodies, constraints, shapes = self.objects
        for obj in objects:
            (bodies if isinstance(obj, pymunk.Body) else
             constraints if isinstance(obj, pymunk.Constraint) else shapes).append(obj)
            self.space.add(obj)

    def _leave_host(self, keep_contact: bool = True) -> None:
        """Back to the plant's own space (from a shared one) before anything but a shared step;
        `keep_contact` False for a plant that will not step again (``SharedSpace.release``)."""
        if self._host is not None:
            self._host.release(self, keep_contact)

    # ------------------------------------------------------------------------------------ state
    def set_state(self, theta: np.ndarray, theta_dot: np.ndarray) -> None:
        """Put the robots at joint angles theta (n_robot,) [rad] and rates theta_dot [rad/s]."""
        self._leave_host()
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
        self._state = None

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
        self._wrench = [0.0] * k3
        self.in_contact = True
        self._state = None

    @property
    def wrench(self) -> np.ndarray:
        """The last contact wrench reading (3k,), robot on environment [N, N, N m]."""
        return np.array(self._wrench)

    @wrench.setter
    def wrench(self, value) -> None:
        self._wrench = np.asarray(value, dtype=float).tolist()

    # ------------------------------------------------------------------------------------- step
    def step(self, tau: np.ndarray) -> None:
        """Apply joint torques tau (n_robot,) [N m] for one step dt and update the wrench sensor."""
        self._leave_host()
        self._state = None
        wrench = np.zeros(3 * len(self.scene.contacts))
        bodies, parent = self.bodies, self.parent
        for i, t in enumerate(tau):
            t = float(t)
            if t:
                bodies[i].torque += t
                if parent[i] >= 0:
                    bodies[parent[i]].torque -= t
        if self._dynamic:
            theta0, theta_dot0 = self.joint_state()
        self.space.step(self.dt)
        contact = True
        for ci, sensor in enumerate(self.sensors):
            w = wrench[3 * ci:3 * ci + 3]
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
        wrench = wrench.tolist()
        if self._dynamic:
            self._dynamic_wrenches(theta0, theta_dot0, self.joint_state()[1], tau, wrench)
        self._wrench = wrench
        self.in_contact = contact

    # -------------------------------------------------------------------------------- lean step
    def _prepare_lean(self) -> None:
        """Set up :meth:`step_values`: chipmunk handles, net-torque layout, sensor callbacks."""
        self._lean = _cp is not None and all(hasattr(b, "_body") for b in self.bodies)
        n = self.n_robot
        child = [-1] * n
        for i, p in enumerate(self.parent):
            if p >= 0:
                if child[p] >= 0:
                    self._lean = False  # a link with two children: keep the += order of Plant.step
                child[p] = i
        self._child = child
        self._compiled_step, self._checked = None, False
        if not self._lean:
            return
        self._ptr = [b._body for b in self.bodies]
        before = tuple(p if p >= 0 else n + i for i, p in enumerate(self.parent))  # see _read_state
        self._pick_before = itemgetter(*before) if n > 1 else (lambda a: [a[i] for i in before])
        self._zeros = [0.0] * n
        self._step_space = self._first_step  # pymunk's Space.step once (it checks the bodies)
        self._lean_sensors = []
        for ci, sensor in enumerate(self.sensors):
            if sensor[0] == "surface":
                _, body, foot, normal = sensor
                acc = [0.0, 0.0, 0]
                foot_ptr = foot._shape
                single = len(body.shapes) == 1  # then every arbiter of the body is the foot's
                shape_a, shape_b = _ffi.new("cpShape **"), _ffi.new("cpShape **")

                def read(_body, arbiter, _data, acc=acc, single=single, foot_ptr=foot_ptr,
                         impulse=_cp.cpArbiterTotalImpulse, shapes=_cp.cpArbiterGetShapes,
                         shape_a=shape_a, shape_b=shape_b):
                    if not single:
                        shapes(arbiter, shape_a, shape_b)
                        if shape_a[0] != foot_ptr and shape_b[0] != foot_ptr:
                            return
                    v = impulse(arbiter)
                    acc[0] += v.x
                    acc[1] += v.y
                    acc[2] += 1

                callback = _ffi.callback("void(cpBody *, cpArbiter *, void *)", read)
                self._lean_sensors.append((ci, True, (body._body, callback, acc, float(normal[0]),
                                                      float(normal[1]), foot_ptr, single)))
        if self._compiled is not None:  # the whole lean step in one call (hybridviz/sim/_plant.c)
            pointer = partial(_ffi.cast, "uintptr_t")
            surfaces = np.array([[ci, int(pointer(d[0])), int(pointer(d[5])), d[6]] for ci, _, d in self._lean_sensors],
                                dtype=np.uint64).reshape(-1, 4)
            normals = np.array([d[3:5] for _, _, d in self._lean_sensors], dtype=float).reshape(-1, 2)
            compiled.plant.set_lean(self._compiled, int(pointer(self.space._space)),
                                    np.array([int(pointer(p)) for p in self._ptr], dtype=np.uint64),
                                    np.array(child, dtype=np.int64), np.array(self.base_angle, dtype=float),
                                    surfaces, normals, self.dt, _CHIPMUNK_STEP)
            self._compiled_step = partial(compiled.plant.step, self._compiled)

    def _row_step(self):
        """The compiled plant (``_plant.c``'s capsule) for the lock-step's whole-call loop
        (``batch._Group._run_compiled``, which steps it through ``_plant.STEP_ROW`` and sets ``_state``,
        ``_wrench`` and ``in_contact`` as :meth:`step_values` does), or None where :meth:`step_values` must
        run: a plant in a shared space, without the compiled step, or whose step_values is replaced."""
        if (self._host is not None or self._compiled_step is None or "step_values" in self.__dict__
                or type(self).step_values is not Plant.step_values):
            return None
        if not self._checked:  # pymunk's checks of the bodies, once (as step_values)
            self.space.step(0.0)
            self._checked = True
        return self._compiled

    def read_state(self) -> tuple[list, list]:
        """Return the robot joint angles and rates as lists (cached from the last lean step)."""
        if self._state is not None:
            return self._state
        if not self._lean:
            theta, theta_dot = self.joint_state()
            return theta.tolist(), theta_dot.tolist()
        return self._read_state()

    def _read_state(self) -> tuple[list, list]:
        """Joint angle = body angle - parent's (the base angle at a base); rate likewise (0 at a base)."""
        ptr, pick = self._ptr, self._pick_before
        a = list(map(_cp.cpBodyGetAngle, ptr))
        w = list(map(_cp.cpBodyGetAngularVelocity, ptr))
        # Entry n + i of the extended lists: body i's base (its angle; rate 0).
        return list(map(sub, a, pick(a + self.base_angle))), list(map(sub, w, pick(w + self._zeros)))

    def _first_step(self, dt: float) -> None:
        """The first lean step through pymunk's ``Space.step`` (it checks every body's mass and moment);
        later ones call chipmunk's ``cpSpaceStep`` itself: the plant adds and removes nothing and has no
        collision or post-step callbacks, which is all the rest of ``Space.step`` handles."""
        self.space.step(dt)
        self._step_space = partial(_cp.cpSpaceStep, self.space._space)

    def step_values(self, tau: list, theta: list, theta_dot: list) -> None:
        """:meth:`step` on floats: tau (n_robot,) list, theta and theta_dot the state before the step.

        Each body gets its net joint torque ``tau_i - tau_child`` in one call (the same numbers as
        ``+=`` in :meth:`step`, which starts from the zero torque pymunk leaves after every step). Where
        ``hybridviz/sim/_plant.c`` is built the whole step is one compiled call (torques, chipmunk's
        step, the state, every sensor); else chipmunk through cffi and the Pinocchio sensor.
        """
        if self._host is not None:  # _leave_host, inline: this is the loose plants' hot path
            self._host.release(self)
        if not self._lean:
            self.step(np.array(tau[:self.n_robot]))
            return
        if self._compiled_step is not None:
            if not self._checked:  # pymunk's checks of the bodies, once (chipmunk steps nothing at dt 0)
                self.space.step(0.0)
                self._checked = True
            theta_1, theta_dot_1, wrench, self.in_contact, solved = self._compiled_step(tau, theta, theta_dot)
            self._state = (theta_1, theta_dot_1)
            if not solved:  # an ill-conditioned solve: the reference reads this step
                self._reference_wrenches(theta, theta_dot, theta_dot_1, tau, wrench)
            self._wrench = wrench
            return
        child, set_torque = self._child, _cp.cpBodySetTorque
        for ptr, c, t in zip(self._ptr, child, tau):
            set_torque(ptr, t - tau[c] if c >= 0 else t)
        self._step_space(self.dt)
        state = self._state = self._read_state()
        dt = self.dt
        wrench = self._wrench = [0.0] * (3 * len(self.sensors))
        contact = True
        for ci, _, data in self._lean_sensors:
            body, callback, acc, nx, ny, _, _ = data
            acc[0] = acc[1] = 0.0
            acc[2] = 0
            _cp.cpBodyEachArbiter(body, callback, _ffi.NULL)
            fx, fy = acc[0] / dt, acc[1] / dt
            # The moment about the foot (FOOT_RADIUS times the friction force) is ignored: Plant.step.
            wrench[3 * ci] = -fx
            wrench[3 * ci + 1] = -fy
            if not acc[2] or fx * nx + fy * ny <= 0.0:
                contact = False
        if self._dynamic:
            self._dynamic_wrenches(theta, theta_dot, state[1], tau, wrench)
        self.in_contact = contact


_CHIPMUNK_STEP = (() if _cp is None else
                  tuple(int(_ffi.cast("uintptr_t", _ffi.addressof(_cp, name)))
                        for name in ("cpBodySetTorque", "cpSpaceStep", "cpBodyGetAngle", "cpBodyGetAngularVelocity",
                                     "cpBodyEachArbiter", "cpArbiterTotalImpulse", "cpArbiterGetShapes")))
"""The addresses of the chipmunk functions the compiled plant step calls (pymunk's own library)."""


class SimulationDivergedError(HybridvizError):
    """The run blew up (a state that is no longer finite); only ``Simulation.reset`` recovers."""


def _diverged(t: float, why: str) -> str:
    return (f"the simulation diverged by t = {t:.3f} s ({why}): the controller lost the arm, "
            f"e.g. past a singular configuration or its torque limits; press Reset to start again")


class Simulation:
    """The plant, the controller and the mechanism of one scene, stepped together.

    ``step`` advances the plant by whole control steps (one control step per plant step, ``scene.dt``)
    and keeps a history of :class:`StepRecord` over the last ``record_seconds``: every
    ``record_every``-th step (the steps whose index is a multiple of it: t = 0, 10 dt, 20 dt, ... by
    default) plus always the latest one, so ``records`` holds at most
    ``ceil(record_seconds / dt / record_every) + 1`` records. The default 10 keeps 2000 points of a
    20 s window, several times what a plot shows, at a tenth of the memory of every step (about 1.7
    instead of 17 MiB a tab, 3 instead of 30 once ``records`` was read); ``record_every=1`` keeps every
    step (``python app.py simulate`` writes the full time series that way). ``summary`` covers every
    step of the run whatever the history keeps (running sums and maxima). Not thread-safe: each session owns its Simulation. ``fast=False`` runs the
    straightforward reference path (same results to rounding, several times slower). ``settings``
    (an :class:`~hybridviz.analysis.Settings`, None for the scene's) gives the essential variables the
    controller's filters are built from; an impossible task raises
    :class:`~hybridviz.sim.control.InfeasibleTaskError` with the analysis's reason.
    """

    RECORD_EVERY = 10  # the default decimation of the history

    def __init__(self, scene: Scene, mode: str = "west_asada", record_seconds: float = 20.0, *,
                 settings: Settings | None = None, fast: bool = True, record_every: int | None = None):
        self.scene = scene
        self.mechanism = Mechanism(scene)
        check_mode(self.mechanism, mode)
        self.mode = mode
        self.dt = scene.dt
        self.fast = fast
        self._settings = settings  # None: the scene's essential variables (never checked, as always)
        every = self.RECORD_EVERY if record_every is None else record_every
        if int(every) != every or every < 1:
            raise HybridvizError(f"record_every must be a whole number >= 1, got {record_every!r}")
        self.record_every = int(every)
        self._record_len = max(1, int(round(record_seconds / scene.dt)))
        self._history_len = -(-self._record_len // self.record_every)  # ceil
        self._offset = np.zeros(3)
        self.reset()

    # ------------------------------------------------------------------------------- controls
    def reset(self) -> None:
        """Go back to t = 0, the start configuration at rest, an empty history (the settings stay)."""
        if hasattr(self, "_plant"):
            self._plant._leave_host(keep_contact=False)  # a shared space steps only plants in use
        self._plant = Plant(self.scene, self.mechanism)
        self._controller = Controller(self.mechanism, self.mode, settings=self._settings, fast=self.fast)
        self._controller.set_target_offset(self._offset)
        self._steps = 0
        self._q = self.mechanism.q_start.tolist()
        # The decimated history (every record_every-th step). Entries are StepRecords or, from the fast
        # loop, the flat tuples they are built from on demand; _latest is the last step's StepRecord.
        self._records: deque = deque(maxlen=self._history_len)
        self._latest: StepRecord | None = None
        self._pending = False  # whether the history may hold tuples not built yet
        self._group = None  # the lock-step group of its last call, kept for the next (batch._cached)
        self._acc = {"sq_err": 0.0, "sq_err_axes": [], "n": 0,
                     "sq_force": 0.0, "max_force": 0.0, "max_rel": 0.0, "n_force": 0,
                     "no_contact": 0, "violation": 0.0, "saturated": 0, "lost_at": None}
        self._axes_done: dict[str, list] = {}  # essential axis -> [sum of squared errors, steps] before
        self._axes_from = 0  # the step from which the current essential axes apply
        self._configure()

    def _configure(self) -> None:
        """Set what depends on the essential variables: the essential axes' names and the record layout."""
        controller = self._controller
        self._axis_names = column_names(controller.settings.essential_position, POSITION_AXES)
        n_axes = len(self._axis_names)
        self._acc["sq_err_axes"] = [0.0] * n_axes
        self._layout = _record_layout(self.mechanism.n, 3 * self.mechanism.n_contacts, n_axes)

    @property
    def settings(self) -> Settings:
        """The settings whose essential variables the controller uses (the scene's by default)."""
        return self._controller.settings

    def set_settings(self, settings: Settings) -> None:
        """Rebuild the controller's filters from the essential variables of `settings`, mid-run.

        From the next step on, F_p and F_f come from its E_p and E_f, the tracking error is measured
        along its essential directions and the task force is regulated along its essential force
        directions; the state, the reference and the force integral carry over (``reset`` keeps the
        settings). Raises InfeasibleTaskError (a HybridvizError) with the analysis's reason when the task
        is impossible at the current configuration, and then nothing changes.
        """
        self._controller.set_settings(settings, q=np.array(self._q))
        count = self._acc["n"] - self._axes_from
        for name, v in zip(self._axis_names, self._acc["sq_err_axes"]):
            done = self._axes_done.setdefault(name, [0.0, 0])
            done[0] += v
            done[1] += count
        self._axes_from = self._acc["n"]
        self._settings = settings
        self._configure()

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
        return np.array(self._q)

    @property
    def records(self) -> list[StepRecord]:
        """The kept step records, oldest first: every ``record_every``-th step of the last
        ``record_seconds``, then the latest step (every step when ``record_every`` is 1)."""
        built = self._build_records()
        latest = self._latest
        if latest is not None and (not built or built[-1] is not latest):
            built.append(latest)
        return built

    @property
    def last_record(self) -> StepRecord | None:
        """The record of the last step (None before the first), without building the others."""
        return self._latest

    def series(self) -> dict[str, np.ndarray]:
        """Return the kept history (:attr:`records`) as arrays, one row a record, without building them.

        Keys and shapes (T records): ``t`` (T,), ``q`` and ``qd`` (T, n), ``contact_force`` and
        ``force_target`` (T, 3k), ``ee_actual`` (T, 3) (x, y, angle), ``ee_target`` (T, 3),
        ``essential_error`` (T, alpha), ``tau`` (T, n), ``in_contact`` and ``torque_saturated`` (T,)
        booleans. A history whose essential axes changed mid-run (rows of different widths) comes from
        the built records, zero-padded to the widest.
        """
        rows = list(self._records)
        latest = self._latest
        if latest is not None and (not rows or rows[-1] is not latest):
            rows.append(latest)
        flat = [r if type(r) is not StepRecord else _flat_of(r) for r in rows]
        n, k3 = self.mechanism.n, 3 * self.mechanism.n_contacts
        width = max(map(len, flat), default=_record_layout(n, k3, len(self._axis_names))[-1] + 1)
        layout = _record_layout(n, k3, width - (_record_layout(n, k3, 0)[-1] + 1))
        s_q, s_qd, s_f, s_ft, s_ee, s_tg, s_err, s_tau, i_contact, i_sat = layout
        if all(len(r) == width for r in flat):
            # One pass over the rows' leading floats (half the time of an array of sliced rows).
            values = np.fromiter(chain.from_iterable(r[:i_contact] for r in flat), float,
                                 len(flat) * i_contact).reshape(len(flat), i_contact)
        else:  # padded: the essential errors of the narrower rows, then zeros
            values = np.zeros((len(flat), i_contact))
            for row, r in zip(values, flat):
                lay = _record_layout(n, k3, len(r) - (_record_layout(n, k3, 0)[-1] + 1))
                row[:lay[6].start] = r[:lay[6].start]
                row[s_err.start:s_err.start + lay[6].stop - lay[6].start] = r[lay[6]]
                row[s_tau] = r[lay[7]]
        return {"t": values[:, 0], "q": values[:, s_q], "qd": values[:, s_qd], "contact_force": values[:, s_f],
                "force_target": values[:, s_ft], "ee_actual": values[:, s_ee], "ee_target": values[:, s_tg],
                "essential_error": values[:, s_err], "tau": values[:, s_tau],
                "in_contact": np.array([bool(r[-2]) for r in flat], dtype=bool),
                "torque_saturated": np.array([bool(r[-1]) for r in flat], dtype=bool)}

    def _build_records(self) -> list[StepRecord]:
        """Turn every flat tuple of the history into its StepRecord, in place; return them all."""
        records = self._records
        if self._pending:  # step(n > 1) may have left tuples (a step(1) turns its own at once)
            self._pending = False
            n, k3 = self.mechanism.n, 3 * self.mechanism.n_contacts
            # A layout by a tuple's length, which says its number of essential errors (beyond the length
            # with none): tuples from before a change of settings keep theirs (set_settings builds none).
            no_errors = _record_layout(n, k3, 0)[-1] + 1
            layouts: dict[int, tuple] = {}
            built = []
            for r in records:
                if type(r) is not StepRecord:
                    length = len(r)
                    if length not in layouts:
                        layouts[length] = _record_layout(n, k3, length - no_errors)
                    r = _record_of(r, layouts[length])
                built.append(r)
            records.clear()  # the same deque: the fast loop holds it
            records.extend(built)
            return built
        return list(records)

    # ------------------------------------------------------------------------------------- step
    def step(self, n: int = 1) -> StepRecord:
        """Advance n control steps (each one plant step of dt) and return the last record.

        The steps run on the lock-step (:func:`hybridviz.sim.batch.step_many` of this simulation alone:
        its group kept from the last call, the call's steps in one C loop) where it covers the simulation
        (:attr:`path` says which), else on the reference loop (``Controller.update``, the paper's
        equations): the same run to rounding.

        Raises SimulationDivergedError (a HybridvizError) when the run has blown up: the joint state
        is no longer finite, or a decomposition failed on it. The simulation then stays where it
        was left (every later step raises too) until ``reset``.
        """
        if n < 1:
            raise HybridvizError(f"step needs n >= 1, got {n}")
        if compiled.lockstep is None:
            return self._step_alone(n)
        record = batch.step_many([self], [n])[0]  # it steps what it does not cover alone (alone_reason)
        if isinstance(record, Exception):
            raise record
        if not all(map(math.isfinite, self._q)):
            raise SimulationDivergedError(_diverged(self.t, "the joint state is no longer finite"))
        return record

    def _lockstep_reason(self) -> str | None:
        """Why :meth:`step` takes the reference loop, in a few words, or None (the lock-step covers it)."""
        return batch.alone_reason(self)

    @property
    def path(self) -> str:
        """Which loop :meth:`step` runs: "lock-step, compiled" or "reference: <why>" (for reports)."""
        why = self._lockstep_reason()
        return "lock-step, compiled" if why is None else f"reference: {why}"

    def _step_alone(self, n: int) -> StepRecord:
        """:meth:`step` of this simulation by itself, not in a lock-step (what the lock-step falls back on):
        the reference loop."""
        if n < 1:
            raise HybridvizError(f"step needs n >= 1, got {n}")
        t = self.t
        try:
            record = self._step_reference(n)
        except np.linalg.LinAlgError as exc:
            raise SimulationDivergedError(_diverged(self.t if self.t > t else t, str(exc))) from exc
        if not all(map(math.isfinite, self._q)):
            raise SimulationDivergedError(_diverged(self.t, "the joint state is no longer finite"))
        return record

    def _step_reference(self, n: int) -> StepRecord:
        """The reference loop: ``Controller.update`` (the paper's equations), the plant's lean step
        (``Plant.step_values``, bit for bit ``Plant.step``)."""
        plant, controller = self._plant, self._controller
        nr = plant.n_robot
        e_axes = self._controller.E_f
        settle = self.scene.task.settle
        acc = self._acc
        record = None
        every = self.record_every
        for _ in range(n):
            t = self._steps * self.dt
            kept = self._steps % every == 0
            theta, theta_dot = plant.read_state()
            measured = plant.wrench
            in_contact = plant.in_contact
            out = controller.update(t, np.array(theta), np.array(theta_dot), measured, in_contact)
            plant.step_values(out.tau[:nr].tolist(), theta, theta_dot)
            self._steps += 1
            self._q = out.q.tolist()
            warnings = []
            if not in_contact:
                warnings.append(_CONTACT_LOST)
                acc["no_contact"] += 1
                if acc["lost_at"] is None:
                    acc["lost_at"] = t
            if out.saturated:
                warnings.append("torque limit hit on " + ", ".join(out.saturated))
                acc["saturated"] += 1
            err = out.essential_error
            acc["sq_err"] += float(err @ err)
            acc["sq_err_axes"][:] = [a + float(e * e) for a, e in zip(acc["sq_err_axes"], err)]
            acc["n"] += 1
            acc["violation"] = max(acc["violation"], float(np.max(np.abs(out.closure_residual))))
            if t >= settle and self._steps > 1:
                fe = e_axes.T @ (measured - out.force_target)
                target = float(np.linalg.norm(e_axes.T @ out.force_target))
                if fe.size:  # else no essential force to regulate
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
            if kept:
                self._records.append(record)
            self._latest = record
        return record

    def summary(self) -> dict:
        """Return the run's figures: RMS essential error, force error after settling, contact time, ...

        Every figure covers every control step of the run (not only the recorded ones). Keys:
        ``essential_error_rms`` [m or rad, norm over the essential axes in use at each step],
        ``essential_error_rms_axes`` (per axis, over the steps it was essential), ``force_error_rms``
        and ``force_error_max`` [N or N m, the essential force components in use, after ``task.settle``],
        ``force_error_max_relative`` (to the essential target, None if it is 0),
        ``time_without_contact`` [s], ``first_contact_loss`` [s or None], ``max_constraint_violation``
        [m or rad], ``torque_limit_hits`` (steps), ``steps``, ``t`` [s].
        """
        acc = self._acc
        n = max(acc["n"], 1)
        nf = max(acc["n_force"], 1)
        axes = {name: list(v) for name, v in self._axes_done.items()}
        for name, v in zip(self._axis_names, acc["sq_err_axes"]):
            done = axes.setdefault(name, [0.0, 0])
            done[0] += v
            done[1] += acc["n"] - self._axes_from
        target = float(np.linalg.norm(self._controller.E_f.T @ self._controller._force))
        return {
            "mode": self.mode,
            "t": self.t,
            "steps": self._steps,
            "essential_error_rms": math.sqrt(acc["sq_err"] / n),
            "essential_error_rms_axes": {name: math.sqrt(v / max(c, 1)) for name, (v, c) in axes.items()},
            "force_error_rms": math.sqrt(acc["sq_force"] / nf),
            "force_error_max": acc["max_force"],
            "force_error_max_relative": acc["max_rel"] if target > 0 else None,
            "time_without_contact": acc["no_contact"] * self.dt,
            "first_contact_loss": acc["lost_at"],
            "max_constraint_violation": acc["violation"],
            "torque_limit_hits": acc["saturated"],
            "notes": self._notes(),
        }

    def _notes(self) -> list[str]:
        """Plain-words notes on the run, in the paper's terms: where it is outside the paper's model,
        why a mode cannot do the task, what the scene's dt and gains degrade (``Mechanism.gain_notes``) and
        when the contact was lost."""
        acc, scene, controller = self._acc, self.scene, self._controller
        notes = list(self.mechanism.gain_notes)
        series = None
        for ci, contact in enumerate(scene.contacts):
            feature = scene.feature(contact.feature) if contact.feature else None
            if feature is None or feature.friction <= 0:
                continue
            note = (f"contact {contact.name!r} has friction {feature.friction:g}, outside the paper's "
                    "frictionless model: the tangential force is a disturbance the filters do not model (the "
                    "allowable motion slides along the surface; only the position loop resists it)")
            if contact.type == "surface":
                series = self.series() if series is None else series
                d = np.array(feature.direction)
                f = series["contact_force"][series["in_contact"], 3 * ci:3 * ci + 2]
                normal = np.abs(f @ np.array([-d[1], d[0]]))
                ratio = np.abs(f @ d)[normal > 0] / normal[normal > 0]
                if ratio.size:
                    note += (f"; the recorded tangential force reached {float(ratio.max()):.2g} of the normal "
                             f"force" + (" (the friction cone's edge: the foot sticks, then slips)"
                                         if ratio.max() >= 0.95 * feature.friction else ""))
            notes.append(note)
        if self.mode == "selection":
            if not controller._selection_at_ee:
                ee = scene.end_effector
                names = ", ".join(repr(c.name) for c in scene.contacts
                                  if c.type == "grasp" or (c.at.robot, c.at.link, c.at.point)
                                  != (ee.robot, ee.link, ee.point))
                notes.append(
                    f"Raibert and Craig's selection matrix S is chosen by inspection at the end effector, but "
                    f"the constraint is at contact {names}, not at the end effector: there the allowed "
                    "end-effector motions depend on the configuration and couple the task axes, so no "
                    "constant S separates position from force (West & Asada 1985, Introduction); the "
                    "position loop drives motions the constraint forbids and the force loop pushes along "
                    "directions the constraint does not take up")
            if controller.task_rank < 3:
                notes.append(
                    f"the end effector has {controller.task_rank} independent joint motions for 3 task "
                    "coordinates: J_t^+ (I - S) J_t cannot give the motion (I - S) asks for, which "
                    "West & Asada's filter in workspace coordinates does")
        if self.mode == "no_force" and np.any(controller._force):
            notes.append("no_force: the force loop is off, so nothing holds the contact force the task asks "
                         "for (the paper's force filter F_f is what does)")
        if acc["lost_at"] is not None:
            notes.append(f"the contact was lost at t = {acc['lost_at']:.3f} s ({acc['no_contact'] * self.dt:.3g} s "
                         "without contact in all); the paper's controller assumes that the contact holds")
        return notes
