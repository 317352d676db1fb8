"""Scenes as data: the TOML schema, its validation and discovery of ``scenes/*.toml``.

Every problem in a file is one :class:`~hybridviz.errors.SceneError` that names the file, the field and
what was expected. The fields are annotated in ``scenes/jig_hand.toml``; conventions: docs/design.md.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

import numpy as np

from hybridviz import linalg
from hybridviz.errors import SceneError
from hybridviz.fields import FieldError, Fields

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
POSITION_AXES = ("x", "y", "phi")
FORCE_AXES = ("fx", "fy", "mz")
CONTACT_TYPES = ("surface", "hole", "grasp")
FEATURE_TYPES = ("line", "hole")

# What a scene file may hold. Far beyond any classroom scene, and small enough that no value can
# overflow a computation, stall the plant or hang a run (issue 20: length = 1e300, dt = 1e-12,
# iterations = 0 or 1e9). Each bound is named in the message that refuses a value.
MAX_FILE_BYTES = 1_000_000
MAX_COORDINATE = 100.0  # |x|, |y| of any point, base or size [m]
MAX_LENGTH = 100.0  # link, surface, hole [m]
MIN_LENGTH = 1e-3  # a link [m]
MAX_MASS = 1e4  # [kg]
MAX_INERTIA = 1e8  # [kg m^2] at least MAX_MASS * MAX_LENGTH^2 / 12, the default of a link at both bounds
MAX_FORCE = 1e5  # contact forces, torque limits [N, N m]
MAX_ANGLE = 2 * math.pi  # joint angles and frame angles [rad]: a value in degrees is refused
MAX_SPEED = 10.0  # a surface's velocity [m/s]
MAX_GRAVITY = 100.0  # [m/s^2]
MAX_DURATION = 600.0  # [s]
DT_RANGE = (1e-4, 0.02)  # the plant's and controller's step [s]
MAX_STEPS = 1_000_000  # task.duration / dt
MAX_LINKS, MAX_ROBOTS, MAX_FEATURES, MAX_ATTACHMENTS, MAX_CONTACTS = 12, 8, 32, 64, 8
CONTROL_RANGES = {  # inclusive lower bound, upper bound, upper bound strict?
    "kp": (0.0, 1e6, False), "kd": (0.0, 1e4, False), "ki": (0.0, 1e4, False),
    "kf": (0.0, 1.0, True),  # K_f >= 1 makes the force loop oscillate and lose contact (notes/control.md)
    "iterations": (1, 1000, False),
}
CLOSURE_LIMIT = 0.2
"""Default largest turn [rad] of any robot joint from its value in the file that closing the scene's
loops at load may make (the scene field ``closure_limit``). Closing only corrects a file's rounded
angles; a larger turn means the contact is not where the file puts it."""


@dataclass(frozen=True)
class Link:
    """One revolute joint and the link after it; `q` is the joint angle relative to the previous link."""

    name: str
    length: float
    mass: float
    q: float
    inertia: float  # about the centre of mass, z axis [kg m^2]
    active: bool = True
    torque_limit: float = 500.0


@dataclass(frozen=True)
class Robot:
    name: str
    base: tuple[float, float]
    base_angle: float
    links: tuple[Link, ...]


@dataclass(frozen=True)
class LinkFrame:
    """A frame fixed to a robot link: `point` and `angle` in the link frame (origin at the joint)."""

    robot: str
    link: str
    point: tuple[float, float]
    angle: float = 0.0


@dataclass(frozen=True)
class Attachment:
    """A rigid body fixed to a link, drawn and (with its mass) simulated as part of it."""

    name: str
    role: str  # "leg" | "peg" | "object" | "tool"
    robot: str
    link: str
    shape: str  # "segment" | "box"
    start: tuple[float, float] = (0.0, 0.0)
    end: tuple[float, float] = (0.0, 0.0)
    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.0, 0.0)
    angle: float = 0.0
    width: float = 0.03
    mass: float = 0.0


@dataclass(frozen=True)
class Feature:
    """An environment feature: a surface line, or a hole with its mouth at `point`."""

    name: str
    type: str  # "line" | "hole"
    point: tuple[float, float]
    direction: tuple[float, float]  # unit; along the line, or the hole axis pointing into the hole
    length: float = 2.0
    width: float = 0.06
    depth: float = 0.15
    velocity: tuple[float, float] = (0.0, 0.0)
    friction: float = 0.0


@dataclass(frozen=True)
class Contact:
    """A kinematic loop closed at a point. Branch a ends at `at`; branch b is `feature` or `other`."""

    name: str
    type: str  # "surface" | "hole" | "grasp"
    at: LinkFrame
    feature: str | None = None
    other: LinkFrame | None = None
    virtual_mass: float = 0.05


@dataclass(frozen=True)
class Task:
    """The default simulation task: end-effector waypoints (displacements from the start) and force."""

    duration: float
    waypoints: tuple[tuple[float, float, float], ...]
    force: tuple[float, ...]
    settle: float = 0.5


@dataclass(frozen=True)
class Scene:
    id: str
    title: str
    description: str
    robots: tuple[Robot, ...]
    end_effector: LinkFrame
    features: tuple[Feature, ...]
    attachments: tuple[Attachment, ...]
    contacts: tuple[Contact, ...]
    essential_position: tuple[str, ...]
    essential_force: tuple[str, ...]
    contact_force: tuple[float, ...]
    dr: tuple[float, float, float]
    task: Task
    control: Mapping[str, float] = field(default_factory=dict)
    gravity: tuple[float, float] = (0.0, -9.81)
    dt: float = 0.001
    closure_limit: float = CLOSURE_LIMIT  # [rad] see CLOSURE_LIMIT
    lesson: str | None = None  # the id of the lesson (lessons/ID.toml) the Lesson button opens first
    source: str = ""

    def robot(self, name: str) -> Robot:
        return next(r for r in self.robots if r.name == name)

    def feature(self, name: str) -> Feature:
        return next(f for f in self.features if f.name == name)

    def force_axis_names(self) -> tuple[str, ...]:
        """Names of the contact-wrench components: ``fx fy mz``, prefixed ``CONTACT.`` if several."""
        if len(self.contacts) == 1:
            return FORCE_AXES
        return tuple(f"{c.name}.{a}" for c in self.contacts for a in FORCE_AXES)

    def position_directions(self) -> dict[str, tuple[float, ...]]:
        """Return every named essential position direction, a twist (3,) in world axes.

        The world axes ``x y phi``, then each feature's own axes (task frames): a line's
        ``NAME.tangent`` (along its direction) and ``NAME.normal`` (the direction turned +90 degrees), a
        hole's ``NAME.axis`` (into the hole) and ``NAME.lateral`` (the axis turned +90 degrees).
        """
        return position_directions(self.features)

    def force_directions(self) -> dict[str, tuple[float, ...]]:
        """Return every named essential force direction, a wrench (3k,) over all contacts, world axes.

        The world components of ``force_axis_names``, then for each contact on a feature its feature's
        axes: ``normal`` and ``tangent`` on a surface, ``axis`` and ``lateral`` in a hole (prefixed
        ``CONTACT.`` when there are several contacts), as in ``position_directions``.
        """
        return force_directions(self.features, self.contacts)


CONTROL_KEYS = {
    "kp": "position gain on active joints [N m/rad]",
    "kd": "damping gain [N m s/rad]",
    "kf": "proportional force gain (dimensionless, < 1)",
    "ki": "integral force gain [1/s]",
    "iterations": "pymunk solver iterations",
}
"""The gains a scene's ``[control]`` may set, with their units. Their defaults belong to the simulation
(``sim.control.DEFAULT_GAINS``, lowered where the scene's dt and inertia would make them unstable;
``sim.plant.ITERATIONS_PER_CONTACT`` times the number of contacts)."""


# --------------------------------------------------------------------------------------------------
# Loading


def discover(directory: Path | str = SCENES_DIR) -> dict[str, Path]:
    """Return every scene file in `directory`, keyed by scene id (the file stem), sorted."""
    directory = Path(directory)
    return {p.stem: p for p in sorted(directory.glob("*.toml"))}


def load_scene(name_or_path: str | Path, directory: Path | str = SCENES_DIR) -> Scene:
    """Load and validate a scene by id (a file in `directory`) or by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        found = discover(directory)
        if str(name_or_path) not in found:
            known = ", ".join(found) or "none"
            raise SceneError(f"unknown scene {str(name_or_path)!r}: the scenes are {known}")
        path = found[str(name_or_path)]
    try:
        with path.open("rb") as handle:
            data = handle.read(MAX_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        reason = getattr(exc, "strerror", None) or "not a file name"
        raise SceneError(f"{path}: cannot read the file ({reason})") from None
    if len(data) > MAX_FILE_BYTES:
        raise SceneError(f"{path}: the file is larger than {MAX_FILE_BYTES // 1000} kB; a scene is a short text file")
    return parse_scene(decode(data, str(path)), scene_id=path.stem, source=str(path))


def decode(data: bytes, source: str) -> str:
    """Return the UTF-8 text of a scene file (a leading byte-order mark, as some editors write, is
    dropped), or raise SceneError saying where it is not UTF-8."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise SceneError(f"{source}: not UTF-8 text (byte 0x{data[exc.start]:02x} at line {line}, column "
                         f"{column}): save the file as UTF-8 (a Latin-1 editor writes accents this way)") from None


def parse_scene(text: str, scene_id: str, source: str = "<string>") -> Scene:
    """Parse and validate scene TOML text; raise SceneError naming `source` and the field."""
    try:
        raw = tomllib.loads(text)
    except RecursionError:
        raise SceneError(f"{source}: not valid TOML (arrays or tables nested too deeply)") from None
    except ValueError as exc:  # TOMLDecodeError, and integers of more than 4300 digits
        raise SceneError(f"{source}: not valid TOML ({' '.join(str(exc).split())[:200]})") from None
    try:
        return _build_scene(Fields(raw, ""), scene_id, source)
    except FieldError as exc:
        raise SceneError(f"{source}: field '{exc.field}': {exc.message}") from None


def _build_scene(f: Fields, scene_id: str, source: str) -> Scene:
    title = f.string("title", max_length=200)
    description = f.string("description", default=" ", max_length=10_000).strip()
    gravity = f.vector("gravity", 2, default=(0.0, -9.81), bound=MAX_GRAVITY, units="m/s^2")
    dt = f.number("dt", default=0.001, minimum=DT_RANGE[0], maximum=DT_RANGE[1], unit="s")
    closure_limit = f.number("closure_limit", default=CLOSURE_LIMIT, positive=True, maximum=math.pi,
                             unit="rad")
    lesson = f.string("lesson", max_length=64) if "lesson" in f.raw else None
    if lesson is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", lesson):
        raise FieldError("lesson", f"expected a lesson's id (the name of its file in lessons/ without .toml), "
                                   f"got {lesson!r}")

    robots = tuple(_robot(r) for r in f.tables("robots", max_count=MAX_ROBOTS))
    _unique([r.name for r in robots], "robots", "robot")
    links = {(r.name, link.name) for r in robots for link in r.links}

    ee = _link_frame(f.table("end_effector"), robots, links, default_tip=True)
    features = tuple(_feature(t) for t in f.tables("features", required=False, max_count=MAX_FEATURES))
    _unique([x.name for x in features], "features", "feature")
    attachments = tuple(_attachment(t, robots, links)
                        for t in f.tables("attachments", required=False, max_count=MAX_ATTACHMENTS))
    contacts = tuple(_contact(t, robots, links, features) for t in f.tables("contacts", max_count=MAX_CONTACTS))
    _unique([c.name for c in contacts], "contacts", "contact")

    # The directions the defaults may name: world axes and the scene's features' own axes.
    defaults = f.table("defaults")
    essential_position = _essential(defaults, "essential_position", position_directions(features), "axis")
    essential_force = _essential(defaults, "essential_force", force_directions(features, contacts), "axis")
    contact_force = defaults.vector("contact_force", 3 * len(contacts), bound=MAX_FORCE, units="N (N m)")
    dr = defaults.vector("dr", 3, bound=1.0, units="m (rad)")
    defaults.finish()

    task_f = f.table("task")
    duration = task_f.number("duration", positive=True, maximum=MAX_DURATION, unit="s")
    if duration / dt > MAX_STEPS:
        raise FieldError("task.duration", f"{duration:g} s at dt = {dt:g} s is {duration / dt:.3g} steps; "
                                          f"at most {MAX_STEPS:,} (shorten the task or raise dt)")
    task = Task(
        duration=duration,
        waypoints=task_f.vectors("waypoints", 3, what="[dx, dy, dphi] displacements", bound=MAX_COORDINATE,
                                 units="m (rad)"),
        force=task_f.vector("force", 3 * len(contacts), bound=MAX_FORCE, units="N (N m)"),
        settle=task_f.number("settle", default=0.5, minimum=0.0, maximum=MAX_DURATION, unit="s"),
    )
    task_f.finish()

    control: dict[str, float] = {}
    control_f = f.table("control", required=False)
    if control_f is not None:
        for key in control_f.raw:
            if key not in CONTROL_KEYS:
                raise FieldError(f"control.{key}",
                                  f"unknown gain (known: {', '.join(CONTROL_KEYS)})")
            low, high, strict = CONTROL_RANGES[key]
            control[key] = control_f.number(key, minimum=low, maximum=None if strict else high,
                                            below=high if strict else None, integer=key == "iterations")
    f.finish()
    return Scene(
        id=scene_id, title=title, description=description, robots=robots, end_effector=ee,
        features=features, attachments=attachments, contacts=contacts,
        essential_position=essential_position, essential_force=essential_force,
        contact_force=contact_force, dr=dr, task=task, control=control, gravity=gravity, dt=dt,
        closure_limit=closure_limit, lesson=lesson, source=source,
    )


def _angle(f: Fields, key: str) -> float:
    """Read an angle in radians, 0 by default; more than a turn either way is refused (degrees?)."""
    value = f.number(key, default=0.0, unit="rad")
    if abs(value) > MAX_ANGLE:
        raise FieldError(f._name(key), f"expected an angle in radians between -2 pi and 2 pi, got {value:g} "
                                       "(degrees? multiply by pi / 180)")
    return value


def position_directions(features) -> dict[str, tuple[float, ...]]:
    """Return the named essential position directions of a scene with `features`: see Scene."""
    out = {name: tuple(float(i == j) for i in range(3)) for j, name in enumerate(POSITION_AXES)}
    for feature in features:
        for axis, (dx, dy) in _feature_axes(feature).items():
            out[f"{feature.name}.{axis}"] = (dx, dy, 0.0)
    return out


def force_directions(features, contacts) -> dict[str, tuple[float, ...]]:
    """Return the named essential force directions of a scene with `features` and `contacts`: see Scene."""
    k3 = 3 * len(contacts)
    several = len(contacts) > 1
    world = tuple(f"{c.name}.{a}" for c in contacts for a in FORCE_AXES) if several else FORCE_AXES
    out = {name: tuple(float(i == j) for i in range(k3)) for j, name in enumerate(world)}
    by_name = {f.name: f for f in features}
    for c_index, contact in enumerate(contacts):
        if contact.feature is None:
            continue
        for axis, (dx, dy) in _feature_axes(by_name[contact.feature]).items():
            column = [0.0] * k3
            column[3 * c_index:3 * c_index + 2] = dx, dy
            out[f"{contact.name}.{axis}" if several else axis] = tuple(column)
    return out


def _feature_axes(feature: Feature) -> dict[str, tuple[float, float]]:
    """Return a feature's own unit axes by name: tangent, normal (a line) or axis, lateral (a hole)."""
    dx, dy = feature.direction
    first, second = ("tangent", "normal") if feature.type == "line" else ("axis", "lateral")
    return {first: (dx, dy), second: (-dy, dx)}


def _essential(f: Fields, key: str, directions: dict[str, tuple[float, ...]], what: str) -> tuple[str, ...]:
    """Read essential direction names: each known, and together linearly independent (E of full rank)."""
    names = f.strings(key)
    field_name = f"defaults.{key}"
    chosen: list[tuple[float, ...]] = []
    for name in names:
        if name not in directions:
            raise FieldError(field_name, f"unknown {what} {name!r}: expected names from {', '.join(directions)}")
        if name in names[:len(chosen)]:
            raise FieldError(field_name, f"{name!r} is listed twice; list each essential direction once")
        chosen.append(directions[name])
        if linalg.rank(np.array(chosen).T) < len(chosen):
            raise FieldError(field_name, f"the essential directions are linearly dependent: {name!r} is a "
                                         f"combination of {', '.join(map(repr, names[:len(chosen) - 1]))}; "
                                         "remove it (E_p and E_f need independent columns)")
    return names


def _unique(names: list[str], where: str, what: str) -> None:
    seen = set()
    for name in names:
        if name in seen:
            raise FieldError(where, f"two {what}s are named {name!r}: names must be unique")
        seen.add(name)


def _robot(f: Fields) -> Robot:
    name = f.string("name", max_length=64)
    base = f.vector("base", 2, default=(0.0, 0.0), bound=MAX_COORDINATE, units="m")
    base_angle = _angle(f, "base_angle")
    links = []
    for lf in f.tables("links", max_count=MAX_LINKS):
        length = lf.number("length", minimum=MIN_LENGTH, maximum=MAX_LENGTH, unit="m")
        mass = lf.number("mass", positive=True, maximum=MAX_MASS, unit="kg")
        links.append(Link(
            name=lf.string("name", max_length=64),
            length=length,
            mass=mass,
            q=_angle(lf, "q"),
            inertia=lf.number("inertia", default=mass * length**2 / 12.0, positive=True, maximum=MAX_INERTIA,
                              unit="kg m^2"),
            active=lf.boolean("active", True),
            torque_limit=lf.number("torque_limit", default=500.0, positive=True, maximum=MAX_FORCE, unit="N m"),
        ))
        lf.finish()
    _unique([link.name for link in links], f"{f.path}.links", "link")
    f.finish()
    return Robot(name=name, base=base, base_angle=base_angle, links=tuple(links))


def _link_frame(f: Fields, robots, links, default_tip: bool = False) -> LinkFrame:
    robot_name = f.string("robot")
    robot = next((r for r in robots if r.name == robot_name), None)
    if robot is None:
        raise FieldError(f"{f.path}.robot",
                          f"no robot named {robot_name!r} (robots: {', '.join(r.name for r in robots)})")
    link = f.string("link", default=robot.links[-1].name)
    if (robot_name, link) not in links:
        raise FieldError(f"{f.path}.link", f"robot {robot_name!r} has no link {link!r} "
                          f"(links: {', '.join(li.name for li in robot.links)})")
    tip = next(li for li in robot.links if li.name == link).length if default_tip else 0.0
    point = f.vector("point", 2, default=(tip, 0.0), bound=MAX_COORDINATE, units="m")
    angle = _angle(f, "angle")
    f.finish()
    return LinkFrame(robot=robot_name, link=link, point=point, angle=angle)


def _feature(f: Fields) -> Feature:
    kind = f.string("type", choices=FEATURE_TYPES)
    feature = Feature(
        name=f.string("name", max_length=64),
        type=kind,
        point=f.vector("point", 2, bound=MAX_COORDINATE, units="m"),
        direction=f.vector("direction", 2, unit=True, bound=MAX_COORDINATE),
        length=f.number("length", default=2.0, positive=True, maximum=MAX_LENGTH, unit="m"),
        width=f.number("width", default=0.06, positive=True, maximum=MAX_LENGTH, unit="m"),
        depth=f.number("depth", default=0.15, positive=True, maximum=MAX_LENGTH, unit="m"),
        velocity=f.vector("velocity", 2, default=(0.0, 0.0), bound=MAX_SPEED, units="m/s"),
        friction=f.number("friction", default=0.0, minimum=0.0, maximum=10.0),
    )
    f.finish()
    return feature


def _attachment(f: Fields, robots, links) -> Attachment:
    frame = Fields({k: v for k, v in f.raw.items() if k in ("robot", "link")}, f.path)
    robot_link = _link_frame(frame, robots, links)
    f.used.update({"robot", "link"})
    shape = f.string("shape", choices=("segment", "box"))
    m = dict(bound=MAX_COORDINATE, units="m")
    att = Attachment(
        name=f.string("name", max_length=64),
        role=f.string("role", choices=("leg", "peg", "object", "tool")),
        robot=robot_link.robot,
        link=robot_link.link,
        shape=shape,
        start=f.vector("start", 2, default=(0.0, 0.0), **m),
        end=f.vector("end", 2, default=(0.0, 0.0), **m) if shape == "box" else f.vector("end", 2, **m),
        center=f.vector("center", 2, default=(0.0, 0.0), **m),
        size=f.vector("size", 2, default=(0.1, 0.1), **m),
        angle=_angle(f, "angle"),
        width=f.number("width", default=0.03, positive=True, maximum=MAX_LENGTH, unit="m"),
        mass=f.number("mass", default=0.0, minimum=0.0, maximum=MAX_MASS, unit="kg"),
    )
    f.finish()
    return att


def _contact(f: Fields, robots, links, features) -> Contact:
    name = f.string("name", max_length=64)
    kind = f.string("type", choices=CONTACT_TYPES)
    at = _link_frame(f.table("at"), robots, links)
    feature = other = None
    if kind == "grasp":
        other = _link_frame(f.table("other"), robots, links)
        if other.robot == at.robot:
            raise FieldError(f"{f.path}.other.robot", "a grasp joins two different robots")
    else:
        feature = f.string("feature")
        want = "line" if kind == "surface" else "hole"
        match = next((x for x in features if x.name == feature), None)
        if match is None or match.type != want:
            raise FieldError(f"{f.path}.feature",
                              f"a {kind} contact needs a feature of type {want!r}; {feature!r} is not one")
    contact = Contact(name=name, type=kind, at=at, feature=feature, other=other,
                      virtual_mass=f.number("virtual_mass", default=0.05, minimum=1e-4, maximum=MAX_MASS,
                                            unit="kg"))
    f.finish()
    return contact
