"""Follow the paper's first-order motions along the constraint, re-linearised in small steps.

The analysis (``dr''= J_t F_p J_t^+ dr``) is first order: it is exact for an infinitesimal ``dr``, and a
finite drag moved along ``dtheta''`` in one step drifts off the essential target and, closed again,
can flip an arm through the floor. Here a finite motion is a path: at each step the filters are
evaluated at the current configuration, the step is kept small, the loop is closed again, and the
environment is checked. Two motions, one per ghost of the view:

- :func:`follow_filtered` (Apply, the ``dtheta''`` ghost): ``dtheta = F_p J_t^+ e`` with ``e`` the
  remaining end-effector error, until the essential coordinates reach the requested ones (first order,
  the essential part of each step is exactly the essential part of ``e``: eq. (25)).
- :func:`follow_allowable` (the ``dtheta'`` ghost): ``dq/ds = P_ap J_t^+ dr`` for s from 0 to 1, the
  P_ap projection of the same request integrated along the constraint; its essential coordinates
  generally miss the request (the point of the paper's Figures 5 and 6).

Each stops, and says why in a sentence, at a singular configuration, a loop that cannot close, the end
of a surface, a hole's bottom or mouth, or a body crossing the environment. The environment's solids
(:func:`environment_solids`) are those the view draws. Conventions: DESIGN.md (twists ``(v_x, v_y,
w_z)`` in world axes, SI units).
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass

import numpy as np

from hybridviz import linalg, method
from hybridviz.analysis import mass_matrix
from hybridviz.errors import ConfigurationError
from hybridviz.mechanism import Mechanism, wrap_angle

STEP_TRANSLATION = 0.02  # [m] largest predicted end-effector translation of one step
STEP_ROTATION = 0.05  # [rad] largest predicted end-effector rotation of one step
STEP_JOINT = 0.1  # [rad or m] largest joint motion of one step
REACHED = 1e-9  # [m or rad] essential coordinates within this of the request count as reached
MIN_GAIN = 0.01  # [m/rad] smallest essential motion per unit of allowable joint motion (singular below)
# for an arm of 1 m reach or more; a smaller arm's gains are smaller in proportion (size_factor)
SIZE_RANGE = (1.0, 10.0)  # [m] robot reaches for which the lengths above hold as written
MAX_STEPS = 400
BISECTIONS = 8  # halvings of a step that would cross a limit: it stops within 2^-8 of a step (0.08 mm) of it
SURFACE_DEPTH = 1.0  # [m] the solid under a surface line, as deep as a figure needs
HOLE_SIDE = 0.25  # [m] width of the material on each side of a hole (as drawn)
HOLE_BOTTOM = 0.03  # [m] thickness of a hole's bottom (as drawn)
_CROSSING = 1e-7  # [m] penetration into a solid tolerated (a body resting on a surface touches it)


@dataclass(frozen=True)
class Motion:
    """Where a finite motion along the constraint ends, and why there."""

    q: np.ndarray  # (n,) the closed configuration at the end
    reached: bool  # the motion went the whole way (filtered: essential coordinates within REACHED)
    reason: str  # why it stopped short, a sentence for a student ("" when reached)
    moved: np.ndarray  # (3,) end-effector pose at the end minus at the start (angle wrapped) [m, m, rad]
    essential_error: np.ndarray  # (alpha,) essential coordinates still missing, Q^T (target - x) [m or rad]
    steps: int  # linearisations taken


def longest_reach(scene) -> float:
    """Return the longest robot reach of `scene` [m]: the largest sum of one robot's link lengths."""
    return max(sum(link.length for link in robot.links) for robot in scene.robots)


def size_factor(mechanism: Mechanism) -> float:
    """Return how much larger than the lengths above a scene's own lengths are: 1 for a longest
    robot reach (the sum of its links) within SIZE_RANGE (every shipped scene), else the reach over
    the nearer end of it. A 5 mm arm moves 5 mm per radian, far below MIN_GAIN everywhere: every
    drag of it stopped at "a singular configuration". Kinematics has no scale of its own."""
    reach = longest_reach(mechanism.scene)
    low, high = SIZE_RANGE
    return reach / low if reach < low else (reach / high if reach > high else 1.0)


def pose_error(mechanism: Mechanism, q: np.ndarray, target: tuple[np.ndarray, float]) -> np.ndarray:
    """Return target minus the end-effector pose at `q` as a planar twist (3,), the angle wrapped."""
    p, angle = mechanism.end_effector_pose(q)
    return np.array([target[0][0] - p[0], target[0][1] - p[1], wrap_angle(target[1] - angle)])


def essential_basis(E_p) -> np.ndarray:
    """Return orthonormal columns (3, alpha) spanning the essential directions, the columns of E_p."""
    E = np.asarray(E_p, dtype=float).reshape(3, -1)
    if E.shape[1] == 0:
        return E
    Q, _ = np.linalg.qr(E)
    return Q


def essential_gain(J_t: np.ndarray, J_c: np.ndarray, Q: np.ndarray) -> tuple[int, float]:
    """Return (rank, smallest singular value) of Q^T J_t N, N an orthonormal basis of null(J_c).

    The essential end-effector motion per unit of allowable joint motion: the task is feasible when
    the rank is alpha (Q's columns), and the arm is near a singular configuration when the smallest of
    those alpha singular values is small [m/rad for translations].
    """
    return _essential_map(J_t, J_c, Q)[:2]


def _essential_map(J_t: np.ndarray, J_c: np.ndarray, Q: np.ndarray):
    """(rank, smallest singular value, N, A = Q^T J_t N, A^+) for essential_gain and the filtered step.

    One SVD of A gives its rank (linalg's tolerance), its smallest singular value and its
    Moore-Penrose inverse (exactly ``linalg.pinv(A)``): a step costs two SVDs here, not four.
    """
    alpha = Q.shape[1]
    N = linalg.null_space_basis(J_c) if J_c.shape[0] else np.eye(J_t.shape[1])
    A = Q.T @ J_t @ N
    if alpha == 0:
        return 0, math.inf, N, A, A.T
    if N.shape[1] == 0:
        return 0, 0.0, N, A, A.T
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    r = int(np.count_nonzero(s > max(linalg.ATOL, linalg.RTOL * float(s[0]))))
    A_pinv = (Vt[:r].T / s[:r]) @ U[:, :r].T
    return r, float(s[alpha - 1]) if len(s) >= alpha else 0.0, N, A, A_pinv


def follow_filtered(mechanism: Mechanism, q: np.ndarray, dr, E_p, inverse: str = "moore_penrose",
                    start: np.ndarray | None = None) -> Motion:
    """Move from `q` (n,) toward the essential coordinates of ``x(q) + dr`` along ``F_p J_t^+ e``.

    dr: (3,) requested end-effector motion [m, m, rad]; E_p: (3, alpha) the essential directions as
    columns (alpha = 0: nothing is essential, nothing moves); inverse: as in the analysis (it changes the path when the essential variables are
    fewer than the allowable motions, never the essential end point). Each step's predicted
    end-effector motion is at most STEP_TRANSLATION / STEP_ROTATION and its joint motion STEP_JOINT.
    start: a closed configuration to step from instead of `q` (a warm start from the end of the
    motion to a nearby request, as while a drag moves); the target and ``moved`` stay relative to `q`.
    West & Asada (1985), eqs. (27)-(29), applied at every step.
    """
    q = np.array(q, dtype=float)
    Q = essential_basis(E_p)
    x0 = mechanism.end_effector_pose(q)
    if start is not None:
        q = np.array(start, dtype=float)
    target = (x0[0] + np.asarray(dr[:2], float), x0[1] + float(dr[2]))
    env = _environment(mechanism)
    steps, reason = 0, ""
    while True:
        e = pose_error(mechanism, q, target)
        missing = Q.T @ e
        if missing.size == 0 or float(np.max(np.abs(missing))) < REACHED:
            return _motion(mechanism, q, x0, Q, e, True, "", steps)
        if steps >= MAX_STEPS:
            reason = (f"the essential coordinates were not reached in {MAX_STEPS} steps "
                      f"({_lengths(missing)} still missing); try a smaller drag")
            break
        J_t, J_c = mechanism.jacobians(q)
        rank, gain, N, A, A_pinv = _essential_map(J_t, J_c, Q)
        if rank < Q.shape[1]:
            reason = ("the task is infeasible here: the constraint does not allow every essential "
                      "motion (see Checks); untick an essential position")
            break
        if gain < MIN_GAIN * min(1.0, env.size):
            reason = ("the mechanism is at a singular configuration: the essential coordinates "
                      "cannot move further this way while the contacts hold")
            break
        if inverse == "moore_penrose" and linalg.rank(J_t) == 3:
            # (29) with the Moore-Penrose inverse, written in a basis N of null(J_c) = range(P_ap):
            # F_p J_t^+ e = N (Q^T J_t N)^+ Q^T e when J_t has full row rank and the task is
            # feasible (checked above); small SVDs instead of the filter's (test_motion checks it
            # against the analysis's dtheta'' by finite differences).
            dtheta = N @ (A_pinv @ (Q.T @ e))
        else:
            # the analysis's filter: the paper's joint-space form, or the workspace form where the
            # structure has fewer than 3 end-effector motions (method.motion_filter)
            P_ap, _ = method.allowable_projectors(J_c, inverse)
            f = method.motion_filter(J_t, P_ap, Q @ Q.T, inverse,
                                     workspace=mechanism.structural_ranks["J_t"] < 3)
            dtheta = f.F_p @ f.J_t_request @ e
        q, reason = _advance(env, q, dtheta * _step_scale(J_t @ dtheta, dtheta, env.size))
        steps += 1
        if reason:
            break
    return _motion(mechanism, q, x0, Q, pose_error(mechanism, q, target), False, reason, steps)


def follow_allowable(mechanism: Mechanism, q: np.ndarray, dr, inverse: str = "moore_penrose",
                     origin: np.ndarray | None = None, metric: str = "identity", E_p=None) -> Motion:
    """Integrate ``dq/ds = P_ap(q) J_t^+(q) dr`` from `q` (n,) for s from 0 to 1, closing the loop.

    The P_ap projection (11) of the request dr (3,) followed along the constraint: where ``dtheta'``
    leads. ``essential_error`` is empty (this motion does not aim at the essential coordinates).
    origin: the configuration ``moved`` is measured from (default `q`): a warm start continues the
    motion of an earlier request from its end, with dr the change of the request.
    metric: "identity" (the paper's P_ap) or "mass" (the mass-weighted one, as the analysis's Settings).
    E_p: (3, alpha) the essential directions, read only where the end effector has fewer than 3
    independent motions: the request is then the analysis's workspace form (J_t_request), not J_t^+.
    """
    q = np.array(q, dtype=float)
    dr = np.asarray(dr, dtype=float)
    x0 = mechanism.end_effector_pose(q if origin is None else np.asarray(origin, dtype=float))
    env = _environment(mechanism)
    r = mechanism.structural_ranks["J_t"]  # an arm of fewer joints has fewer motions everywhere
    wP_ep = None
    if r < 3 and E_p is not None:
        Q = essential_basis(E_p)
        wP_ep = Q @ Q.T
    s, steps, reason = 0.0, 0, ""
    while s < 1.0 - 1e-12:
        if steps >= MAX_STEPS:
            reason = f"the motion was not finished in {MAX_STEPS} steps"
            break
        J_t, J_c = mechanism.jacobians(q)
        U, sv, Vt = np.linalg.svd(J_t, full_matrices=False)
        if sv[r - 1] < MIN_GAIN * min(1.0, env.size):
            reason = "the arm is at a singular configuration (stretched out or folded)"
            break
        J_t_pinv = (Vt[:r].T / sv[:r]) @ U[:, :r].T  # linalg.pinv(J_t): its r singular values > the gain
        if wP_ep is not None:
            J_t_pinv = method.essential_motion_request(J_t, wP_ep, J_t_pinv, workspace=True)[1]
        if metric == "mass":
            P_ap, _ = method.weighted_allowable_projectors(J_c, mass_matrix(mechanism, q))
            rate = P_ap @ J_t_pinv @ dr  # joint motion per unit of s
        elif inverse == "moore_penrose" and J_c.shape[0]:
            N = linalg.null_space_basis(J_c)  # P_ap = I - J_c^+ J_c = N N^T, one SVD
            rate = N @ (N.T @ (J_t_pinv @ dr))  # joint motion per unit of s
        else:
            P_ap, _ = method.allowable_projectors(J_c, inverse)
            rate = P_ap @ J_t_pinv @ dr  # joint motion per unit of s
        h = min(1.0 - s, _step_scale(J_t @ rate, rate, env.size))
        q_next, reason = _advance(env, q, rate * h)
        steps += 1
        if reason:
            q = q_next
            break
        q, s = q_next, s + h
    return _motion(mechanism, q, x0, np.zeros((3, 0)), np.zeros(3), not reason, reason, steps)


def environment_crossing(mechanism: Mechanism, q: np.ndarray) -> str:
    """Return why configuration `q` (n,) is not allowed by the environment, or "" when it is.

    A surface contact's foot must stay on its surface (|slide| <= length / 2), a peg's tip between a
    hole's mouth and its bottom, and no body (link, leg, peg, held object) may enter a solid of
    :func:`environment_solids` (touching is allowed) that it did not lie in at the scene's start
    (:func:`start_overlaps`).
    """
    return _environment(mechanism).crossing(q)


def start_overlaps(mechanism: Mechanism) -> tuple[str, ...]:
    """Say which bodies already lie in a solid of the environment at the scene's start configuration.

    Those pairs do not stop a motion (:func:`environment_crossing` counts only a body entering a solid);
    the note tells the scene's author how to part them.
    """
    env = _environment(mechanism)
    return tuple(f"At the start, the {env.body_names[i]} lies inside the {env.solid_names[j]} (the solid "
                 f"under a surface line is {SURFACE_DEPTH:g} m deep): motions here do not stop for it. Move "
                 "the robot's base or the feature in the scene file to part them."
                 for i, j in np.argwhere(env.overlap))


def environment_solids(scene) -> list[tuple[str, np.ndarray]]:
    """Return the environment's solids as (name, convex polygon (m, 2) counter-clockwise) [m].

    A surface line is the top of a solid SURFACE_DEPTH deep on the right of its direction (below a
    line along +x); a hole is two walls of its depth, HOLE_SIDE wide, and a bottom HOLE_BOTTOM thick.
    """
    out = []
    for feature in scene.features:
        p, d = np.asarray(feature.point, float), np.asarray(feature.direction, float)
        n = np.array([-d[1], d[0]])  # the free side: left of the direction
        if feature.type == "line":
            a, b = p - d * feature.length / 2.0, p + d * feature.length / 2.0
            out.append((f"surface {feature.name!r}", np.array([a - n * SURFACE_DEPTH, b - n * SURFACE_DEPTH, b, a])))
            continue
        w, depth = feature.width / 2.0, feature.depth

        def box(u0, u1, v0, v1):  # along the axis u (into the hole), across it v (along n)
            corners = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
            poly = np.array([p + d * u + n * v for u, v in corners])
            return poly if _area(poly) > 0 else poly[::-1]

        out.append((f"wall of the hole {feature.name!r}", box(0.0, depth, w, w + HOLE_SIDE)))
        out.append((f"wall of the hole {feature.name!r}", box(0.0, depth, -w - HOLE_SIDE, -w)))
        out.append((f"bottom of the hole {feature.name!r}",
                    box(depth, depth + HOLE_BOTTOM, -w - HOLE_SIDE, w + HOLE_SIDE)))
    return out


def body_segments(mechanism: Mechanism, q: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Return every moving body as (name, segment (2, 2) [m]): link centre lines, legs and pegs, and
    the four edges of each held box, at configuration `q` (n,)."""
    return [(name, segment) for name, segment, _ in _bodies(mechanism, mechanism.link_poses(q))]


def _bodies(mechanism: Mechanism, poses: dict):
    """(name, segment (2, 2), (robot, link) carrying it) of every body, its link frames at `poses`."""
    for robot in mechanism.scene.robots:
        for link in robot.links:
            origin, angle = poses[(robot.name, link.name)]
            yield f"link {link.name!r}", np.array([origin, origin + link.length * _unit(angle)]), (robot.name, link.name)
    for att in mechanism.scene.attachments:
        key = (att.robot, att.link)
        origin, angle = poses[key]
        R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        if att.shape == "box":
            hx, hy = att.size[0] / 2.0, att.size[1] / 2.0
            Rb = np.array([[math.cos(att.angle), -math.sin(att.angle)], [math.sin(att.angle), math.cos(att.angle)]])
            local = np.asarray(att.center) + np.array([(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]) @ Rb.T
            corners = origin + local @ R.T
            for i in range(4):
                yield f"{att.role} {att.name!r}", np.array([corners[i], corners[(i + 1) % 4]]), key
        else:
            yield f"{att.role} {att.name!r}", origin + np.array([att.start, att.end], dtype=float) @ R.T, key


# ------------------------------------------------------------------------------------------ helpers


_ENVIRONMENTS: "weakref.WeakKeyDictionary[Mechanism, _Environment]" = weakref.WeakKeyDictionary()
_ENVIRONMENTS_LOCK = threading.Lock()


def _environment(mechanism: Mechanism) -> "_Environment":
    """The limits of `mechanism`'s scene, prepared once per mechanism (a drag follows two motions
    twenty times a second, and preparing them cost more than a step)."""
    with _ENVIRONMENTS_LOCK:
        env = _ENVIRONMENTS.get(mechanism)
        if env is None:
            env = _ENVIRONMENTS[mechanism] = _Environment(mechanism)
        return env


class _Environment:
    """The limits of one mechanism's scene, read-only once built (a motion checks every step).

    The bodies of :func:`body_segments` are kept as segment ends in their links' frames, so that a
    check poses them all with one forward kinematics and a few array products.
    """

    def __init__(self, mechanism: Mechanism):
        # A proxy, not the mechanism: the cache of environments is keyed weakly by the mechanism, and
        # a value holding its key would keep every tab's mechanism alive for good.
        self.mechanism = weakref.proxy(mechanism)
        scene = mechanism.scene
        self.size = size_factor(mechanism)
        self.slides = []  # (column, contact, feature)
        for contact in scene.contacts:
            if contact.type != "grasp":
                column = next(i for i, j in enumerate(mechanism.joints)
                              if j.virtual and j.owner == contact.name and j.type == "prismatic")
                self.slides.append((column, contact, scene.feature(contact.feature)))
        solids = environment_solids(scene)
        self.solid_names = [name for name, _ in solids]
        if solids:
            polygons = np.array([poly for _, poly in solids])  # (P, 4, 2): every solid is a quadrilateral
            edges = np.roll(polygons, -1, axis=1) - polygons
            axes = np.stack([edges[..., 1], -edges[..., 0]], axis=-1)
            self.axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)  # (P, 4, 2) edge normals
            proj = np.einsum("pav,pkv->pak", self.axes, polygons)  # (P, 4 axes, 4 corners)
            self.poly_lo, self.poly_hi = proj.min(axis=-1), proj.max(axis=-1)
            self.polygons = polygons
            self.box_lo, self.box_hi = polygons.min(axis=1), polygons.max(axis=1)  # (P, 2)
        self._links = list(mechanism.link_poses(mechanism.q_start))  # (robot, link) in link_poses order
        # The bodies as body_segments lists them, at a zero pose of their links: each link frame's
        # segment ends, and the index of the link that carries it.
        names, link_of, local = [], [], []
        at_zero = {key: (np.zeros(2), 0.0) for key in self._links}
        index = {key: i for i, key in enumerate(self._links)}
        for name, segment, key in _bodies(mechanism, at_zero):
            names.append(name)
            link_of.append(index[key])
            local.append(segment)
        self.body_names = names
        self._link_of = np.array(link_of, dtype=int)
        self._local = np.array(local, dtype=float).reshape(-1, 2, 2)
        # A body that already lies in a solid at the scene's start (a robot based under its table) does
        # not enter it by moving: such pairs do not stop a motion, and start_overlaps says so once.
        self.overlap = np.zeros((len(self._local), len(self.solid_names)), dtype=bool)
        if self.solid_names and len(self._local):
            self.overlap = _segments_enter(self.segments(mechanism.q_start), self.polygons, self.axes,
                                           self.poly_lo, self.poly_hi)

    def segments(self, q: np.ndarray) -> np.ndarray:
        """Every body of :func:`body_segments` at `q` as segment ends (S, 2, 2) [m], in its order."""
        poses = self.mechanism.link_poses(q)
        origins = np.array([poses[key][0] for key in self._links])[self._link_of]  # (S, 2)
        angles = np.array([poses[key][1] for key in self._links])[self._link_of]
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
        x, y = self._local[..., 0], self._local[..., 1]
        return np.stack([origins[:, None, 0] + c * x - s * y, origins[:, None, 1] + s * x + c * y], axis=-1)

    def crossing(self, q: np.ndarray) -> str:
        for column, contact, feature in self.slides:
            s = float(q[column])
            if contact.type == "surface" and abs(s) > feature.length / 2.0 + _CROSSING:
                return f"the contact {contact.name!r} reached the end of the surface {feature.name!r}"
            if contact.type == "hole" and s > feature.depth + _CROSSING:
                return f"the peg reached the bottom of the hole {feature.name!r}"
            if contact.type == "hole" and s < -_CROSSING:
                return f"the peg would leave the hole {feature.name!r} through its mouth"
        if not self.solid_names or not len(self._local):
            return ""
        segments = self.segments(q)  # (S, 2 ends, 2)
        # Bounding boxes first: most bodies are nowhere near most solids (a tenth of the full test).
        seg_lo, seg_hi = segments.min(axis=1), segments.max(axis=1)
        near = np.all((seg_lo[:, None] < self.box_hi[None] - _CROSSING)
                      & (seg_hi[:, None] > self.box_lo[None] + _CROSSING), axis=-1)  # (S, P)
        rows = np.flatnonzero(near.any(axis=1))
        if rows.size == 0:
            return ""
        enters = (_segments_enter(segments[rows], self.polygons, self.axes, self.poly_lo, self.poly_hi)
                  & near[rows] & ~self.overlap[rows])
        if enters.any():
            i, j = np.argwhere(enters)[0]
            return f"the {self.body_names[rows[i]]} would cross the {self.solid_names[j]}"
        return ""


def _segments_enter(segments, polygons, axes, poly_lo, poly_hi) -> np.ndarray:
    """(S, P) whether each segment (S, 2, 2) enters each convex polygon (P, m, 2) deeper than
    _CROSSING, by separating axes: the polygons' edge normals (P, m, 2) and each segment's normal."""
    proj = np.einsum("pav,sev->spae", axes, segments)  # (S, P, axes, 2 ends)
    separated = ((proj.max(-1) <= poly_lo + _CROSSING) | (proj.min(-1) >= poly_hi - _CROSSING)).any(-1)
    direction = segments[:, 1] - segments[:, 0]
    normal = np.stack([-direction[:, 1], direction[:, 0]], axis=-1)
    length = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(length > 0, normal / np.where(length > 0, length, 1.0), 0.0)
    along = np.einsum("sv,pkv->spk", normal, polygons)  # (S, P, corners)
    at = np.einsum("sv,sv->s", normal, segments[:, 0])[:, None]
    degenerate = (length[:, 0] == 0)[:, None]
    separated |= ~degenerate & ((along.max(-1) <= at + _CROSSING) | (along.min(-1) >= at - _CROSSING))
    return ~separated


def _motion(mechanism, q, x0, Q, e, reached, reason, steps) -> Motion:
    p, angle = mechanism.end_effector_pose(q)
    moved = np.array([p[0] - x0[0][0], p[1] - x0[0][1], wrap_angle(angle - x0[1])])
    for a in (q, moved):
        a.setflags(write=False)
    error = Q.T @ e
    error.setflags(write=False)
    return Motion(q=q, reached=reached, reason=reason, moved=moved, essential_error=error, steps=steps)


def _step_scale(twist: np.ndarray, dtheta: np.ndarray, size: float = 1.0) -> float:
    """The fraction (<= 1) of a step that keeps its predicted twist and joint motion within the limits
    (the translation's scaled by the scene's `size`, :func:`size_factor`)."""
    limits = [1.0]
    translation = math.hypot(float(twist[0]), float(twist[1]))
    if translation > STEP_TRANSLATION * size:
        limits.append(STEP_TRANSLATION * size / translation)
    if abs(float(twist[2])) > STEP_ROTATION:
        limits.append(STEP_ROTATION / abs(float(twist[2])))
    largest = float(np.max(np.abs(dtheta))) if dtheta.size else 0.0
    if largest > STEP_JOINT:
        limits.append(STEP_JOINT / largest)
    return min(limits)


def _advance(env: _Environment, q: np.ndarray, dtheta: np.ndarray) -> tuple[np.ndarray, str]:
    """Close the loop at q + dtheta; if that is not allowed, go as far along dtheta as is (bisection).

    Returns (configuration reached, "" or why the whole step was not allowed).
    """
    q_next, why = _try(env, q + dtheta)
    if not why:
        return q_next, ""
    lo, hi, best = 0.0, 1.0, q
    for _ in range(BISECTIONS):
        mid = (lo + hi) / 2.0
        q_mid, why_mid = _try(env, q + mid * dtheta)
        if why_mid:
            hi = mid
        else:
            lo, best = mid, q_mid
    return best, why


def _try(env: _Environment, q: np.ndarray) -> tuple[np.ndarray, str]:
    try:
        q = env.mechanism.close(q)
    except ConfigurationError:
        return q, "the loop cannot be closed beyond here: the arm cannot reach the contact"
    return q, env.crossing(q)


def _area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _lengths(values: np.ndarray) -> str:
    return ", ".join(f"{v:.3g}" for v in values)
