"""Planar kinematics batched over many configurations, for :mod:`hybridviz.sim.batch`.

Frame Jacobians, the virtual joints and gravity of a mechanism's own Pinocchio model for B
configurations at once: all affine in the joints' cosines and sines, so one matrix product gives them
(docs/design.md).
"""

from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from hybridviz.mechanism import Mechanism

if TYPE_CHECKING:
    from hybridviz.sim.control import Controller


# ------------------------------------------------------------------------------- kinematics
class PlanarTree:
    """Poses and frame Jacobians of one planar tree of RZ/PX joints, batched over B configurations.

    Nodes: 0 the universe, 1..m the joints (topological order), then the frames. A node's pose is
    (x, y, phi) after its joint's motion: ``phi`` is linear in q, and the positions are linear in
    ``(cos phi, sin phi)`` of the joints and ``q (cos phi, sin phi)`` of the prismatic ones. An RZ column of
    a node's Jacobian at its origin p is ``(y_k - p_y, p_x - x_k, 1)``, a PX column
    ``(cos phi_k, sin phi_k, 0)``: Pinocchio's ``LOCAL_WORLD_ALIGNED`` rows [0, 1, 5].
    """

    def __init__(self, joints: list[tuple], frames: list[tuple]):
        """joints: m tuples (parent joint or -1, x, y, angle, revolute); frames: (parent joint, x, y, angle),
        placements in the parent joint's frame [m, m, rad]."""
        m = len(joints)
        nodes = [(p, x, y, a) for p, x, y, a, _ in joints] + list(frames)
        N = len(nodes) + 1
        self.m = m
        self.revolute = np.array([r for *_, r in joints], dtype=bool)
        self.prismatic = ~self.revolute
        support = np.zeros((m, N), dtype=bool)  # support[k, v]: joint k moves node v
        phi0 = np.zeros(N)
        KX, KY = np.zeros((m + 1, N)), np.zeros((m + 1, N))
        for v, (p, x, y, a) in enumerate(nodes, start=1):
            if p >= 0:
                support[:, v] = support[:, p + 1]
                KX[:, v], KY[:, v] = KX[:, p + 1], KY[:, p + 1]
            if v <= m:
                support[v - 1, v] = True
            phi0[v] = (phi0[p + 1] if p >= 0 else 0.0) + a
            KX[p + 1, v] += x
            KY[p + 1, v] += y
        self.support = support
        self.phi0 = phi0
        self.A_rev = (support * self.revolute[:, None]).astype(float)  # phi = q A_rev + phi0
        self.KX, self.KY = KX, KY
        self.A_prism = (support * self.prismatic[:, None]).astype(float)

    def phi(self, q: np.ndarray) -> np.ndarray:
        """Return the angle [rad] of every node (B, N) for q (B, m)."""
        return q @ self.A_rev + self.phi0

    def positions(self, c: np.ndarray, s: np.ndarray, qc: np.ndarray, qs: np.ndarray):
        """Return x, y [m] of every node (B, N) from cos and sin of the joints' angles (B, m) and their
        products with the prismatic joints' values qc = q cos phi, qs = q sin phi (B, m)."""
        KX, KY = self.KX, self.KY
        x = KX[0] + c @ KX[1:] - s @ KY[1:] + (qc * self.prismatic) @ self.A_prism
        y = KY[0] + s @ KX[1:] + c @ KY[1:] + (qs * self.prismatic) @ self.A_prism
        return x, y

    def poses(self, q: np.ndarray):
        """Return x, y, cos phi, sin phi of every node, each (B, N), for q (B, m) [rad or m]."""
        phi = self.phi(q)
        c, s = np.cos(phi), np.sin(phi)
        cj, sj = c[:, 1:self.m + 1], s[:, 1:self.m + 1]
        x, y = self.positions(cj, sj, q * cj, q * sj)
        return x, y, c, s

    def jacobians(self, x, y, c, s, nodes: list[int]) -> np.ndarray:
        """Return the planar Jacobians (B, len(nodes), 3, m) of the nodes at their origins, from the node
        positions x, y (B, N) and the joints' cos, sin (B, m)."""
        m = self.m
        sup = self.support[:, nodes].T  # (ns, m)
        rev, pri = sup * self.revolute, sup * self.prismatic
        xn, yn = x[:, nodes, None], y[:, nodes, None]
        xj, yj = x[:, None, 1:m + 1], y[:, None, 1:m + 1]
        jx = rev * (yj - yn) + pri * c[:, None, :]
        jy = rev * (xn - xj) + pri * s[:, None, :]
        jw = np.broadcast_to(rev.astype(float), jx.shape)
        return np.stack((jx, jy, jw), axis=2)


class MechanismKinematics:
    """Configuration, J_t, J_c, closure residual and gravity torques of a mechanism, batched over B.

    The robot joints (the first n_robot columns) form one tree; the contacts' virtual joints form
    another rooted at the ground, whose values follow from the branch-a frame and the feature line (as
    in ``Controller.measure``) and whose Jacobian columns must be constant (a slide along a fixed line,
    a pivot at the contact point). Then everything but the angles is affine in
    ``z = (cos phi_k, sin phi_k, q_k cos phi_k, q_k sin phi_k)`` of the robot joints: one product
    ``z L + b`` gives the end effector's position, J_t, J_c, the gravity torques ``g(q)`` (Pinocchio's
    ``computeGeneralizedGravity``: ``-sum_b m_b J_b^T g`` over the bodies' centres of mass), the slide
    values, the closure residual's positions and the contacts' points (branch a). Raises ValueError for a model it does not cover.
    """

    def __init__(self, mechanism: Mechanism, controller: Controller):
        model = mechanism.model  # the placements at t = 0 (the controller's model moves a moving feature's line)
        n, nr = controller.n, controller.n_robot
        k = mechanism.n_contacts
        self.n, self.nr, self.k = n, nr, k
        joints = []
        for j in range(1, model.njoints):
            jm = model.joints[j]
            kind = jm.shortname()
            if kind not in ("JointModelRZ", "JointModelPX") or jm.idx_q != j - 1 or jm.idx_v != j - 1:
                raise ValueError(f"joint {model.names[j]} is not a planar RZ/PX joint in column order")
            joints.append((model.parents[j] - 1, *_planar(model.jointPlacements[j]), kind == "JointModelRZ"))
        if len(joints) != n:
            raise ValueError("the model's joints are not the mechanism's columns")
        for j, (p, *_rest) in enumerate(joints):
            if p >= 0 and (p < nr) != (j < nr):
                raise ValueError("a virtual joint hangs on a robot joint or the reverse")
        frames = {"R": [], "V": []}
        where = {}
        for fid in [controller._ee, *controller._fa, *controller._fb]:
            f = model.frames[fid]
            j = f.parentJoint - 1
            side = "R" if j < nr else "V"
            if fid not in where:
                where[fid] = (side, len(frames[side]))
                frames[side].append((j if side == "R" else j - nr, *_planar(f.placement)))
        if where[controller._ee][0] != "R" or any(where[f][0] != "R" for f in controller._fa):
            raise ValueError("the end effector or a contact's branch a is not on a robot")
        com, masses = [], []  # the robot bodies' centres of mass (Pinocchio's inertia j is on joint j)
        for j in range(1, nr + 1):
            lever = model.inertias[j].lever
            com.append((j - 1, float(lever[0]), float(lever[1]), 0.0))
            masses.append(model.inertias[j].mass)
        robot = PlanarTree(joints[:nr], frames["R"] + com)
        virtual = PlanarTree([(p - nr if p >= 0 else -1, x, y, a, r) for p, x, y, a, r in joints[nr:]],
                             frames["V"])
        self.robot = robot
        node = {fid: (side, (robot.m if side == "R" else virtual.m) + 1 + i)
                for fid, (side, i) in where.items()}
        fa = [node[f][1] for f in controller._fa]
        fb = [node[f] for f in controller._fb]
        ee = node[controller._ee][1]
        first_com = nr + 1 + len(frames["R"])
        self.com = list(range(first_com, first_com + nr))
        self.com_weights = robot.support[:, self.com] * np.array(masses)  # (nr, nr): joint k, body b
        gravity = controller.model.gravity.linear  # the scene's (the mechanism's model keeps Pinocchio's)
        self.gravity = (float(gravity[0]), float(gravity[1]))
        # The joints that move the end effector (J_t's nonzero columns): J_t's columns' form of J_t^+ where
        # they are fewer than the task coordinates (_lockstep.c's jt_pinv).
        self.task_columns = [j for j in range(nr) if robot.support[j, ee]]

        # The virtual tree: constant Jacobians at the branch-b frames, positions affine in the slides.
        self.slides, self.pivots = [], []  # (contact, column); (contact, column, line angle)
        for ci, slide, pivot, _p, _d, angle in controller._virtual:
            self.slides.append((ci, slide))
            if pivot is not None:
                self.pivots.append((ci, pivot, angle))
        filled = sorted([c for _, c in self.slides] + [c for _, c, _ in self.pivots])
        if filled != list(range(nr, n)):
            raise ValueError("the virtual joints are not each a contact's slide or pivot")
        self._virtual = [(ci, float(p[0]), float(p[1]), float(d[0]), float(d[1]))
                         for ci, _, _, p, d, _ in controller._virtual]
        scene = mechanism.scene  # each contact's feature velocity (its line moves, Controller.measure)
        self._velocity = [np.array(scene.feature(c.feature).velocity, dtype=float) if c.type != "grasp"
                          else np.zeros(2) for c in scene.contacts]
        v_nodes = [b for side, b in fb if side == "V"]
        J_V = np.zeros((len(v_nodes), 3, n - nr))
        self._x_b0 = np.zeros((len(v_nodes), 2))
        if v_nodes:
            rng = np.random.default_rng(0)
            samples = [np.zeros((1, n - nr)), rng.uniform(-2.0, 2.0, (3, n - nr))]
            for q_v in samples:
                x, y, c, s = virtual.poses(q_v)
                J = virtual.jacobians(x, y, c[:, 1:virtual.m + 1], s[:, 1:virtual.m + 1], v_nodes)
                if q_v.shape[0] == 1:
                    J_V = J[0]
                    self._x_b0 = np.stack((x[0, v_nodes], y[0, v_nodes]), axis=1)
                elif np.max(np.abs(J - J_V), initial=0.0) > 1e-12:
                    raise ValueError("a virtual chain's Jacobian depends on its configuration")
        pivot_cols = [c - nr for _, c, _ in self.pivots]
        if np.any(J_V[:, :2, pivot_cols] != 0.0):
            raise ValueError("a contact frame does not sit on its pivot")
        self._J_V = J_V
        self._v_index = {b: i for i, b in enumerate(v_nodes)}
        self._fa, self._fb, self._ee = fa, fb, ee
        self._pivot_of = [[c for ci2, c, _ in self.pivots if ci2 == ci and virtual.support[c - nr, fb[ci][1]]]
                          for ci in range(k)]

        # Angles: every robot joint, then the end effector, (branch a - line) per pivot, and the
        # residual angle of each contact (its linear part: branch a minus the pivot-free branch b).
        cols = [robot.A_rev[:, 1:nr + 1], robot.A_rev[:, [ee]]]
        offsets = [robot.phi0[1:nr + 1], robot.phi0[[ee]]]
        for ci, _, angle in self.pivots:
            cols.append(robot.A_rev[:, [fa[ci]]])
            offsets.append(robot.phi0[[fa[ci]]] - angle)
        for ci, (side, b) in enumerate(fb):
            a_col = robot.A_rev[:, [fa[ci]]]
            if side == "R":
                cols.append(a_col - robot.A_rev[:, [b]])
                offsets.append(robot.phi0[[fa[ci]]] - robot.phi0[[b]])
            else:
                cols.append(a_col)
                offsets.append(robot.phi0[[fa[ci]]] - virtual.phi0[b])
        A_phi, phi0 = np.hstack(cols), np.concatenate(offsets)
        self.P = P = A_phi.shape[1]
        # cos x = sin(x + pi/2): one call gives both (rounding, as sin and cos themselves).
        self.A_sc, self.phi_sc = np.hstack((A_phi, A_phi)), np.concatenate((phi0 + math.pi / 2, phi0))
        self.prismatic = robot.prismatic
        Z = 2 * P + (2 * nr if self.prismatic.any() else 0)
        basis = np.vstack((np.zeros((1, Z)), np.eye(Z)))
        out = self._affine(basis)
        self.L, self.b = out[1:] - out[0], out[0]
        # A moving feature: the slides and the closure residual are affine in t as well, out = z L + b + t drift.
        moving = any(np.any(v) for v in self._velocity)
        self.drift = self._affine(basis[:1], t=1.0)[0] - self.b if moving else None
        sizes = [2, 3 * n, nr, len(self.slides), 2 * k, 2 * k, 3 * k * n]
        bounds = np.concatenate(([0], np.cumsum(sizes)))
        self._slices = [slice(int(a), int(e)) for a, e in zip(bounds[:-1], bounds[1:])]
        self.J_c_start = int(bounds[-2])  # J_c comes last: (J_c, E_p^T J_t) is one block for the group
        slide_cols, pivot_cols = [c for _, c in self.slides], [c for _, c, _ in self.pivots]
        self._in_order = slide_cols + pivot_cols == list(range(nr, n))
        self._slide_cols, self._pivot_cols = slide_cols, pivot_cols
        self._unpivoted = [ci for ci in range(k) if not self._pivot_of[ci]]  # residual angles to measure
        self.constants: dict = {}  # the groups' constants per (mode, E_p, E_f), see _Group

    def path(self, waypoints: np.ndarray, duration: float, dt: float) -> np.ndarray:
        """The scene's task path at every step (:func:`path_table`), computed once per mechanism."""
        key = (waypoints.tobytes(), duration, dt)
        if getattr(self, "_path_key", None) != key:
            self._path_key, self._path = key, path_table(waypoints, duration, dt)
        return self._path

    def _affine(self, z: np.ndarray, t: float = 0.0) -> np.ndarray:
        """The affine outputs (ee x, y; J_t; g; slide values; closure x, y; contact points x, y; J_c) as one
        row per z, at time t [s] (a moving feature's line at its point + velocity t)."""
        robot, nr, n, k, P = self.robot, self.nr, self.n, self.k, self.P
        c, s = z[:, :nr], z[:, P:P + nr]
        qc, qs = (z[:, 2 * P:2 * P + nr], z[:, 2 * P + nr:]) if z.shape[1] > 2 * P else (0.0 * c, 0.0 * s)
        B = z.shape[0]
        x, y = robot.positions(c, s, qc, qs)
        nodes = [self._ee, *self._fa, *[b for side, b in self._fb if side == "R"]]
        J = robot.jacobians(x, y, c, s, nodes)  # (B, nodes, 3, nr)
        J_t = np.zeros((B, 3, n))
        J_t[:, :, :nr] = J[:, 0]
        J_c = np.zeros((B, k, 3, n))
        slide = np.zeros((B, len(self.slides)))
        res = np.zeros((B, k, 2))
        xa = np.stack((x[:, self._fa], y[:, self._fa]), axis=2)  # (B, k, 2)
        for i, (ci, _col) in enumerate(self.slides):
            _, lx, ly, dx, dy = self._virtual[i]
            lx, ly = lx + self._velocity[ci][0] * t, ly + self._velocity[ci][1] * t
            slide[:, i] = (xa[:, ci, 0] - lx) * dx + (xa[:, ci, 1] - ly) * dy
        r = 1 + k
        for ci, (side, b) in enumerate(self._fb):
            J_c[:, ci, :, :nr] = J[:, 1 + ci]
            if side == "R":
                J_c[:, ci, :, :nr] -= J[:, r]
                res[:, ci] = xa[:, ci] - np.stack((x[:, b], y[:, b]), axis=1)
                r += 1
            else:
                v = self._v_index[b]
                J_c[:, ci, :, nr:] = -self._J_V[v]
                q_v = np.zeros((B, n - nr))
                for i, (_, col) in enumerate(self.slides):
                    q_v[:, col - nr] = slide[:, i]
                res[:, ci] = xa[:, ci] - (self._x_b0[v] + self._velocity[ci] * t + q_v @ self._J_V[v, :2].T)
        xj, yj = x[:, 1:nr + 1], y[:, 1:nr + 1]
        gx, gy = self.gravity
        total = self.com_weights.sum(axis=1)
        moment = ((gx * yj - gy * xj) * total
                  + (gy * x[:, self.com] - gx * y[:, self.com]) @ self.com_weights.T)
        g = -moment * robot.revolute - (gx * c + gy * s) * total * robot.prismatic
        ee = np.stack((x[:, self._ee], y[:, self._ee]), axis=1)
        return np.hstack((ee, J_t.reshape(B, -1), g, slide, res.reshape(B, -1), xa.reshape(B, -1),
                          J_c.reshape(B, -1)))

    def features(self, theta: np.ndarray) -> np.ndarray:
        """Return z (B, Z) at theta (B, n_robot): cos, then sin of the angle columns (the robot joints,
        the end effector, the pivots' and residuals' angles), then q cos, q sin of prismatic joints."""
        sc = np.sin(theta @ self.A_sc + self.phi_sc)
        if self.prismatic.any():
            nr, P = self.nr, self.P
            return np.concatenate((sc, theta * sc[:, :nr], theta * sc[:, P:P + nr]), axis=1)
        return sc

    def evaluate(self, theta: np.ndarray):
        """Return (q (B, n), end-effector pose (x, y, angle) (B, 3), J_t (B, 3, n), J_c (B, 3k, n),
        closure residual's largest magnitude (B,), gravity torques (B, n_robot)) at robot joint angles
        theta (B, n_robot) [rad]."""
        z = self.features(theta)
        return self.unpack(theta, z @ self.L + self.b, z)

    def unpack(self, theta, out, z):
        """Split ``out = z L + b`` and the angle columns of z into the quantities of :meth:`evaluate`.

        A pivot's contact angle closes by construction (the pivot is computed from it): its residual is
        zero to rounding and taken as 0; the others are ``wrap(angle_a - angle_b)``.
        """
        B, n, nr, P = theta.shape[0], self.n, self.nr, self.P
        s_ee, s_t, s_g, s_slide, s_res, _s_a, s_c = self._slices
        angles = np.arctan2(z[:, P + nr:2 * P], z[:, nr:P])  # ee, pivots, residuals: wrapped
        pose = np.concatenate((out[:, s_ee], angles[:, :1]), axis=1)
        m = len(self.pivots)
        slide = out[:, s_slide]
        if self._in_order:
            q = np.concatenate((theta, slide, angles[:, 1:1 + m]), axis=1)
        else:
            q = np.empty((B, n))
            q[:, :nr] = theta
            q[:, self._slide_cols] = slide
            q[:, self._pivot_cols] = angles[:, 1:1 + m]
        violation = None
        if self.k:
            free = angles[:, 1 + m:][:, self._unpivoted]
            residual = np.concatenate((out[:, s_res], free), axis=1) if free.shape[1] else out[:, s_res]
            violation = np.abs(residual).max(axis=1)
        J_t, J_c = out[:, s_t].reshape(B, 3, n), out[:, s_c].reshape(B, 3 * self.k, n)
        return q, pose, J_t, J_c, violation, out[:, s_g]


def _planar(M: pin.SE3) -> tuple[float, float, float]:
    """Return (x, y, angle) of a planar placement; raise ValueError for any other."""
    t, R = M.translation, M.rotation
    if abs(t[2]) > 1e-12 or abs(R[2, 2] - 1.0) > 1e-12 or max(abs(R[0, 2]), abs(R[1, 2]), abs(R[2, 0]),
                                                            abs(R[2, 1])) > 1e-12:
        raise ValueError("a placement is not planar")
    return float(t[0]), float(t[1]), math.atan2(R[1, 0], R[0, 0])


_REMEMBERED: "weakref.WeakKeyDictionary[Mechanism, MechanismKinematics | None]" = weakref.WeakKeyDictionary()
# id(scene) -> (a weak reference to the scene, its kinematics), while the scene object lives
_OF_SCENE: dict[int, tuple[weakref.ref, MechanismKinematics | None]] = {}


def kinematics_of(mechanism: Mechanism, controller: Controller) -> MechanismKinematics | None:
    """Return the mechanism's batched kinematics, None if not covered.

    Remembered with the mechanism and with its scene object: every mechanism built from one Scene
    object has the same model, so they share one (and its groups' constants). A worker builds a new
    Simulation, so a new mechanism, at each rebuild of a tab's simulation (a class pressing Reset
    rebuilds 30 in a second); making the kinematics again took ~1 ms of each.
    """
    try:
        return _REMEMBERED[mechanism]
    except KeyError:
        pass
    scene = mechanism.scene
    known = _OF_SCENE.get(id(scene))
    if known is not None and known[0]() is scene:
        kin = known[1]
    else:
        try:
            kin = MechanismKinematics(mechanism, controller)
        except ValueError:
            kin = None
        key = id(scene)
        _OF_SCENE[key] = (weakref.ref(scene, lambda _ref, key=key: _OF_SCENE.pop(key, None)), kin)
    _REMEMBERED[mechanism] = kin
    return kin


def path_table(waypoints: np.ndarray, duration: float, dt: float) -> np.ndarray:
    """Return :func:`~hybridviz.sim.control.reference_pose` at t = k dt, k = 0..K: (K + 1, 2, 3) displacement
    and twist, K the first step at which the path holds (entry K is the hold, for every later step).

    The same operations as :func:`~hybridviz.sim.control.reference_pose`, on all steps at once.
    """
    K = int(math.ceil(duration / dt))
    while K > 0 and (K - 1) * dt >= duration:
        K -= 1
    while K * dt < duration:
        K += 1
    t = np.arange(K) * dt
    w = len(waypoints)
    T = duration / w
    i = np.minimum(t // T, w - 1).astype(int)
    u = (t - i * T) / T
    s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    ds = 30.0 * u * u * (1.0 - u) ** 2 / T
    starts = np.vstack((np.zeros((1, 3)), waypoints[:-1]))
    delta = waypoints[i] - starts[i]
    table = np.zeros((K + 1, 2, 3))
    table[:K, 0] = starts[i] + s[:, None] * delta
    table[:K, 1] = ds[:, None] * delta
    table[K, 0] = waypoints[-1]
    return table
