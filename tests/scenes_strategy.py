"""Hypothesis strategies that write random valid scene files: 1-2 robots of 2-6 joints, random bases,
inclined surfaces, holes and grasps, 1-2 contacts, each loop closed at the start by construction; on
request (``moving``, ``passive``) features that move and a passive robot joint.

Independent of the code under test: the forward kinematics, the Jacobians (central differences) and the
choice of feasible default essential variables are computed here with numpy alone, so a test can use
them as expectations. Reusable by any test (the simulation's included):

    from tests.scenes_strategy import scene_cases, scene_file
    @given(case=scene_cases())
    def test_x(case):
        with tempfile.TemporaryDirectory() as d:
            scene = load_scene(scene_file(case, d))  # case.text: the TOML; case.expected: J_t, J_c, q...
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from hypothesis import assume
from hypothesis import strategies as st

WORLD_POSITION = ("x", "y", "phi")
WORLD_FORCE = ("fx", "fy", "mz")


@dataclass
class RobotSpec:
    name: str
    base: tuple[float, float]
    base_angle: float
    lengths: list[float]
    masses: list[float]
    q: list[float]
    passive: set[int] = field(default_factory=set)  # the links whose joint is passive (active = false)

    def link_poses(self, q: np.ndarray) -> list[tuple[np.ndarray, float]]:
        """World (origin, angle) of each link frame (origin at its joint, x along the link)."""
        p, angle, out = np.array(self.base, dtype=float), self.base_angle, []
        for length, qi in zip(self.lengths, q):
            angle += qi
            out.append((p.copy(), angle))
            p = p + length * np.array([math.cos(angle), math.sin(angle)])
        return out


@dataclass
class ContactSpec:
    name: str
    type: str  # surface | hole | grasp
    robot: int
    link: int
    point: tuple[float, float]
    angle: float = 0.0
    feature: dict | None = None  # name, type, point, direction (+ depth for holes)
    other: tuple[int, int, tuple[float, float]] | None = None  # robot, link, point (grasp)


@dataclass
class SceneCase:
    """A generated scene: its TOML text and what an independent computation expects of it."""

    text: str
    robots: list[RobotSpec]
    contacts: list[ContactSpec]
    essential_position: tuple[str, ...]
    essential_force: tuple[str, ...]
    dof: int  # dimension of the allowable joint motions (null space of J_c)
    expected: dict = field(default_factory=dict)


def _frame(robots, q_robots, robot: int, link: int, point, angle=0.0):
    origin, a = robots[robot].link_poses(q_robots[robot])[link]
    c, s = math.cos(a), math.sin(a)
    return origin + np.array([c * point[0] - s * point[1], s * point[0] + c * point[1]]), a + angle


def _kinematics(robots, contacts, ee, x: np.ndarray):
    """Return (end-effector pose (3,), closure residual (3k,)) at joint vector x (robots, then virtual)."""
    q_robots, i = [], 0
    for r in robots:
        q_robots.append(x[i:i + len(r.lengths)])
        i += len(r.lengths)
    p, a = _frame(robots, q_robots, *ee)
    residual = []
    for c in contacts:
        pa, aa = _frame(robots, q_robots, c.robot, c.link, c.point, c.angle)
        if c.type == "grasp":
            pb, ab = _frame(robots, q_robots, *c.other)
        else:
            d = np.array(c.feature["direction"])
            line_angle = math.atan2(d[1], d[0])
            pb = np.array(c.feature["point"]) + x[i] * d
            ab = line_angle + (x[i + 1] if c.type == "surface" else 0.0)
            i += 2 if c.type == "surface" else 1
        wrapped = math.remainder(aa - ab, 2 * math.pi)
        residual.extend([*(pa - pb), wrapped])
    return np.array([*p, a]), np.array(residual)


def _jacobians(robots, contacts, ee, x, eps=1e-6):
    cols_t, cols_c = [], []
    for j in range(len(x)):
        dx = np.zeros_like(x)
        dx[j] = eps
        (tp, cp), (tm, cm) = _kinematics(robots, contacts, ee, x + dx), _kinematics(robots, contacts, ee, x - dx)
        cols_t.append((tp - tm) / (2 * eps))
        cols_c.append((cp - cm) / (2 * eps))
    return np.stack(cols_t, axis=1), np.stack(cols_c, axis=1)


def _null(A, tol=1e-8):
    _, s, Vt = np.linalg.svd(A)
    return Vt[int(np.sum(s > tol)):].T


def _well_posed(M: np.ndarray, count: int) -> bool:
    """True when M (count x d) has full row rank with margin (no near-singular defaults)."""
    if count == 0:
        return True
    s = np.linalg.svd(M, compute_uv=False)
    return len(s) >= count and s[count - 1] > 0.05


def _fmt(v) -> str:
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v + '"'
    return repr(float(v))


def _links(draw, count: int, prefix: str):
    lengths = [draw(st.floats(0.3, 0.9)) for _ in range(count)]
    masses = [draw(st.floats(0.5, 2.5)) for _ in range(count)]
    q = [draw(st.floats(-math.pi, math.pi))]
    for _ in range(count - 1):
        q.append(draw(st.sampled_from((-1.0, 1.0))) * draw(st.floats(0.4, 2.2)))
    return lengths, masses, q


@st.composite
def scene_cases(draw, robots=(1, 2), joints=(2, 6), contacts=(1, 2), moving: bool = False,
                passive: bool = False) -> SceneCase:
    """Return a random valid scene (see the module docstring) with feasible default essentials.

    moving: each surface or hole may move (a drawn ``velocity`` up to 3 cm/s); passive: one robot joint
    may be passive (its column of J_c then changes the wrenches the active joints can exert, so the
    defaults are chosen with it, as the analysis does)."""
    n_contacts = draw(st.integers(*contacts))
    kinds = draw(st.lists(st.sampled_from(("surface", "hole", "grasp")), min_size=n_contacts,
                          max_size=n_contacts).filter(lambda k: k.count("grasp") <= 1 and k.count("hole") <= 1))
    kinds = sorted(kinds, key=lambda k: k != "grasp")  # a grasp places the second robot's base first
    n_robots = 2 if "grasp" in kinds else draw(st.integers(*robots))
    specs = []
    for r in range(n_robots):
        count = draw(st.integers(*joints))
        lengths, masses, q = _links(draw, count, f"r{r}")
        base = (draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5)))
        specs.append(RobotSpec(f"arm{r}", base, draw(st.floats(-math.pi, math.pi)), lengths, masses, q))
    q_robots = [np.array(r.q) for r in specs]
    ee = (0, len(specs[0].lengths) - 1, (specs[0].lengths[-1], 0.0))
    contact_specs: list[ContactSpec] = []
    attachments: list[str] = []
    for i, kind in enumerate(kinds):
        name = f"c{i}"
        if kind == "grasp":
            link = draw(st.integers(0, len(specs[0].lengths) - 1))
            point = (draw(st.floats(0.2, 1.0)) * specs[0].lengths[link], 0.0)
            p_at, a_at = _frame(specs, q_robots, 0, link, point, math.pi)
            other = specs[1]
            tip, a_rel = RobotSpec("", (0.0, 0.0), 0.0, other.lengths, other.masses, other.q).link_poses(
                np.array(other.q))[-1]
            tip = tip + other.lengths[-1] * np.array([math.cos(a_rel), math.sin(a_rel)])
            beta = a_at - a_rel
            c, s = math.cos(beta), math.sin(beta)
            other.base = tuple(p_at - np.array([c * tip[0] - s * tip[1], s * tip[0] + c * tip[1]]))
            other.base_angle = math.remainder(beta, 2 * math.pi)
            contact_specs.append(ContactSpec(name, kind, 0, link, point, math.pi,
                                             other=(1, len(other.lengths) - 1, (other.lengths[-1], 0.0))))
            continue
        robot = draw(st.integers(0, n_robots - 1)) if kind == "surface" else 0
        links = specs[robot].lengths
        if kind == "hole":
            link = len(links) - 1 if draw(st.booleans()) else draw(st.integers(0, len(links) - 1))
            peg = draw(st.floats(0.05, 0.2))
            point = (links[link] + peg, 0.0)
            p, a = _frame(specs, q_robots, robot, link, point)
            depth = draw(st.floats(0.1, 0.3))
            inside = draw(st.floats(0.0, 0.8)) * depth
            d = np.array([math.cos(a), math.sin(a)])
            feature = {"name": f"hole{i}", "type": "hole", "point": tuple(p - inside * d), "direction": tuple(d),
                       "depth": depth}
            attachments.append(f'[[attachments]]\nname = "peg{i}"\nrole = "peg"\nrobot = "{specs[robot].name}"\n'
                               f'link = "{specs[robot].name}_j{link}"\nshape = "segment"\n'
                               f'start = {_fmt((links[link], 0.0))}\nend = {_fmt(point)}\n')
            if robot == 0 and link == len(links) - 1:
                ee = (0, link, point)
        else:
            link = draw(st.integers(0, len(links) - 1))
            leg = draw(st.floats(0.0, 0.3))
            along = draw(st.floats(0.3, 1.0)) * links[link]
            point = (along, -leg)
            p, a = _frame(specs, q_robots, robot, link, point)
            if leg > 0:  # the surface faces the leg: its normal points from the foot to the leg's top
                top, _ = _frame(specs, q_robots, robot, link, (along, 0.0))
                normal_angle = math.atan2(*(top - p)[::-1]) + draw(st.floats(-0.3, 0.3))
                attachments.append(f'[[attachments]]\nname = "leg{i}"\nrole = "leg"\n'
                                   f'robot = "{specs[robot].name}"\nlink = "{specs[robot].name}_j{link}"\n'
                                   f'shape = "segment"\nstart = {_fmt((along, 0.0))}\nend = {_fmt(point)}\n')
            else:
                normal_angle = a + math.pi / 2 + draw(st.floats(-0.3, 0.3))
            d = (math.sin(normal_angle), -math.cos(normal_angle))  # normal = (-d_y, d_x)
            feature = {"name": f"surface{i}", "type": "line", "point": tuple(p), "direction": d}
        if moving and draw(st.booleans()):
            feature["velocity"] = (draw(st.floats(-0.03, 0.03)), draw(st.floats(-0.03, 0.03)))
        contact_specs.append(ContactSpec(name, kind, robot, link, point, feature=feature))
    if passive and draw(st.booleans()):
        r = draw(st.integers(0, n_robots - 1))
        specs[r].passive.add(draw(st.integers(0, len(specs[r].lengths) - 1)))

    # The start is closed by construction; find the allowable motions and feasible defaults here.
    x = [v for r in specs for v in r.q]
    for c in contact_specs:
        if c.type != "grasp":
            d = np.array(c.feature["direction"])
            p, a = _frame(specs, q_robots, c.robot, c.link, c.point)
            x.append(float((p - np.array(c.feature["point"])) @ d))
            if c.type == "surface":
                x.append(math.remainder(a - math.atan2(d[1], d[0]), 2 * math.pi))
    x = np.array(x)
    _, residual = _kinematics(specs, contact_specs, ee, x)
    assert np.abs(residual).max() < 1e-9, residual
    J_t, J_c = _jacobians(specs, contact_specs, ee, x)
    N = _null(J_c)
    assume(N.shape[1] >= 1)  # something can move
    assume(_well_posed(J_c, J_c.shape[0]))  # no redundant closure rows (e.g. a hole on a first link)
    n_robot_joints = sum(len(r.lengths) for r in specs)
    active = np.arange(len(x)) < n_robot_joints
    columns = [(r, j) for r in specs for j in range(len(r.lengths))]  # the robot joints in column order
    active[[i for i, (r, j) in enumerate(columns) if j in r.passive]] = False
    n_active = int(active.sum())
    B = _null(J_c[:, ~active].T) if (~active).any() else np.eye(J_c.shape[0])  # no passive-joint torque
    # Candidate essential directions: the world axes and the features' own axes (task frames), in an
    # order drawn here, so that defaults name either.
    k3 = 3 * len(contact_specs)
    prefix = len(contact_specs) > 1
    position_dirs = {a: np.eye(3)[i] for i, a in enumerate(WORLD_POSITION)}
    force_dirs = {(f"{c.name}.{a}" if prefix else a): np.eye(k3)[3 * i + j]
                  for i, c in enumerate(contact_specs) for j, a in enumerate(WORLD_FORCE)}
    for i, c in enumerate(contact_specs):
        if c.feature is None:
            continue
        dx, dy = c.feature["direction"]
        first, second = ("tangent", "normal") if c.feature["type"] == "line" else ("axis", "lateral")
        for axis, (ex, ey) in ((first, (dx, dy)), (second, (-dy, dx))):
            position_dirs[f"{c.feature['name']}.{axis}"] = np.array([ex, ey, 0.0])
            column = np.zeros(k3)
            column[3 * i:3 * i + 2] = ex, ey
            force_dirs[f"{c.name}.{axis}" if prefix else axis] = column
    frames_first = draw(st.booleans())
    order = sorted(position_dirs, key=lambda a: (a in WORLD_POSITION) == frames_first)
    position = _best_subset(order, position_dirs, lambda E: E.T @ J_t @ N, n_active)
    order = sorted(force_dirs, key=lambda a: (a in WORLD_FORCE or a.split(".")[-1] in WORLD_FORCE) == frames_first)
    force = _best_subset(order, force_dirs, lambda E: E.T @ B, n_active - len(position))
    contact_force = []
    for c in contact_specs:
        if c.type == "surface":
            d = c.feature["direction"]
            contact_force.extend([10.0 * d[1], -10.0 * d[0], 0.0])  # press along -normal
        else:
            contact_force.extend([0.0, 0.0, 0.0])
    waypoint = [0.02 if "x" in position else 0.0, 0.02 if "y" in position and "x" not in position else 0.0, 0.0]
    text = _write(specs, contact_specs, ee, attachments, position, force, contact_force, waypoint)
    return SceneCase(text=text, robots=specs, contacts=contact_specs, essential_position=position,
                     essential_force=force, dof=N.shape[1],
                     expected={"n": len(x), "J_t": J_t, "J_c": J_c, "q": x, "active": active})


def scene_file(case: SceneCase, directory, name: str = "generated") -> Path:
    """Write `case` as `directory`/`name`.toml (UTF-8) and return the path; load it by id or by path."""
    path = Path(directory) / f"{name}.toml"
    path.write_text(case.text, encoding="utf-8")
    return path


def _best_subset(names, directions, reach, budget: int) -> tuple[str, ...]:
    """Return the first largest subset of `names` (at most `budget`) whose columns E give a well-posed
    essential map reach(E) (full row rank with margin, so independent columns too)."""
    for size in range(min(len(names), budget), 0, -1):
        for subset in itertools.combinations(names, size):
            E = np.stack([directions[a] for a in subset], axis=1)
            if _well_posed(reach(E), size):
                return subset
    return ()


def _write(specs, contacts, ee, attachments, position, force, contact_force, waypoint) -> str:
    out = ['title = "Generated scene"', 'description = "A random valid scene (tests/scenes_strategy.py)."', ""]
    for r in specs:
        out += ["[[robots]]", f'name = "{r.name}"', f"base = {_fmt(r.base)}", f"base_angle = {_fmt(r.base_angle)}",
                "links = ["]
        # A passive joint's weight is held through the contacts, which can take far more torque of the
        # active joints than the default limit (500 N m): loading refuses a robot that cannot hold itself.
        limit = ", torque_limit = 1e5" if r.passive else ""
        for j, (length, mass, q) in enumerate(zip(r.lengths, r.masses, r.q)):
            out.append(f'    {{ name = "{r.name}_j{j}", length = {_fmt(length)}, mass = {_fmt(mass)}{limit}, '
                       f'q = {_fmt(q)}{", active = false" if j in r.passive else ""} }},')
        out += ["]", ""]
    robot, link, point = ee
    out += ["[end_effector]", f'robot = "{specs[robot].name}"', f'link = "{specs[robot].name}_j{link}"',
            f"point = {_fmt(point)}", ""]
    for c in contacts:
        if c.feature is not None:
            f = c.feature
            out += ["[[features]]", f'name = "{f["name"]}"', f'type = "{f["type"]}"', f"point = {_fmt(f['point'])}",
                    f"direction = {_fmt(f['direction'])}"]
            if f["type"] == "hole":
                out.append(f"depth = {_fmt(f['depth'])}")
            else:
                out.append("length = 0.6")
            if "velocity" in f:
                out.append(f"velocity = {_fmt(f['velocity'])}")
            out.append("")
    out += attachments
    for c in contacts:
        at = (f'{{ robot = "{specs[c.robot].name}", link = "{specs[c.robot].name}_j{c.link}", '
              f"point = {_fmt(c.point)}, angle = {_fmt(c.angle)} }}")
        out += ["[[contacts]]", f'name = "{c.name}"', f'type = "{c.type}"', f"at = {at}"]
        if c.type == "grasp":
            r, lk, p = c.other
            out.append(f'other = {{ robot = "{specs[r].name}", link = "{specs[r].name}_j{lk}", point = {_fmt(p)} }}')
        else:
            out.append(f'feature = "{c.feature["name"]}"')
        out.append("")
    out += ["[defaults]", f"essential_position = {_fmt(list(position))}", f"essential_force = {_fmt(list(force))}",
            f"contact_force = {_fmt(contact_force)}", "dr = [0.02, 0.01, 0.0]", "",
            "[task]", "duration = 2.0", f"waypoints = [{_fmt(waypoint)}]", f"force = {_fmt(contact_force)}",
            "settle = 0.5", ""]
    return "\n".join(out)
