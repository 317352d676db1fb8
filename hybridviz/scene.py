"""Scenes as data: the TOML schema, its validation and discovery of ``scenes/*.toml``.

Every problem in a file is one :class:`~hybridviz.errors.SceneError` that names the file, the field and
what was expected. The fields are annotated in ``scenes/jig_hand.toml``; conventions: docs/design.md.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from hybridviz.errors import SceneError
from hybridviz.fields import FieldError, Fields

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
POSITION_AXES = ("x", "y", "phi")
FORCE_AXES = ("fx", "fy", "mz")
CONTACT_TYPES = ("surface", "hole", "grasp")
FEATURE_TYPES = ("line", "hole")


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


CONTROL_KEYS = {
    "kp": 1500.0,  # position gain on active joints [N m/rad]
    "kd": 30.0,  # damping gain [N m s/rad]
    "kf": 0.5,  # proportional force gain (dimensionless, < 1)
    "ki": 200.0,  # integral force gain [1/s]
    "iterations": 30.0,  # pymunk solver iterations
}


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
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read the file ({exc.strerror})") from None
    return parse_scene(text, scene_id=path.stem, source=str(path))


def parse_scene(text: str, scene_id: str, source: str = "<string>") -> Scene:
    """Parse and validate scene TOML text; raise SceneError naming `source` and the field."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML ({exc})") from None
    try:
        return _build_scene(Fields(raw, ""), scene_id, source)
    except FieldError as exc:
        raise SceneError(f"{source}: field '{exc.field}': {exc.message}") from None


def _build_scene(f: Fields, scene_id: str, source: str) -> Scene:
    title = f.string("title")
    description = f.string("description", default=" ").strip()
    gravity = f.vector("gravity", 2, default=(0.0, -9.81))
    dt = f.number("dt", default=0.001, positive=True)

    robots = tuple(_robot(r) for r in f.tables("robots"))
    _unique([r.name for r in robots], "robots", "robot")
    links = {(r.name, link.name) for r in robots for link in r.links}

    ee = _link_frame(f.table("end_effector"), robots, links, default_tip=True)
    features = tuple(_feature(t) for t in f.tables("features", required=False))
    _unique([x.name for x in features], "features", "feature")
    attachments = tuple(_attachment(t, robots, links) for t in f.tables("attachments", required=False))
    contacts = tuple(_contact(t, robots, links, features) for t in f.tables("contacts"))
    _unique([c.name for c in contacts], "contacts", "contact")

    force_names = (FORCE_AXES if len(contacts) == 1
                   else tuple(f"{c.name}.{a}" for c in contacts for a in FORCE_AXES))
    defaults = f.table("defaults")
    essential_position = defaults.strings("essential_position")
    for name in essential_position:
        if name not in POSITION_AXES:
            raise FieldError("defaults.essential_position",
                              f"unknown axis {name!r}: expected names from {', '.join(POSITION_AXES)}")
    essential_force = defaults.strings("essential_force")
    for name in essential_force:
        if name not in force_names:
            raise FieldError("defaults.essential_force",
                              f"unknown axis {name!r}: expected names from {', '.join(force_names)}")
    contact_force = defaults.vector("contact_force", 3 * len(contacts))
    dr = defaults.vector("dr", 3)
    defaults.finish()

    task_f = f.table("task")
    duration = task_f.number("duration", positive=True)
    task = Task(
        duration=duration,
        waypoints=task_f.vectors("waypoints", 3, what="[dx, dy, dphi] displacements"),
        force=task_f.vector("force", 3 * len(contacts)),
        settle=task_f.number("settle", default=0.5, minimum=0.0),
    )
    task_f.finish()

    control: dict[str, float] = {}
    control_f = f.table("control", required=False)
    if control_f is not None:
        for key in control_f.raw:
            if key not in CONTROL_KEYS:
                raise FieldError(f"control.{key}",
                                  f"unknown gain (known: {', '.join(CONTROL_KEYS)})")
            control[key] = control_f.number(key, minimum=0.0)
    f.finish()
    return Scene(
        id=scene_id, title=title, description=description, robots=robots, end_effector=ee,
        features=features, attachments=attachments, contacts=contacts,
        essential_position=essential_position, essential_force=essential_force,
        contact_force=contact_force, dr=dr, task=task, control=control, gravity=gravity, dt=dt,
        source=source,
    )


def _unique(names: list[str], where: str, what: str) -> None:
    seen = set()
    for name in names:
        if name in seen:
            raise FieldError(where, f"two {what}s are named {name!r}: names must be unique")
        seen.add(name)


def _robot(f: Fields) -> Robot:
    name = f.string("name")
    base = f.vector("base", 2, default=(0.0, 0.0))
    base_angle = f.number("base_angle", default=0.0)
    links = []
    for lf in f.tables("links"):
        length = lf.number("length", positive=True)
        mass = lf.number("mass", positive=True)
        links.append(Link(
            name=lf.string("name"),
            length=length,
            mass=mass,
            q=lf.number("q", default=0.0),
            inertia=lf.number("inertia", default=mass * length**2 / 12.0, positive=True),
            active=lf.boolean("active", True),
            torque_limit=lf.number("torque_limit", default=500.0, positive=True),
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
    point = f.vector("point", 2, default=(tip, 0.0))
    angle = f.number("angle", default=0.0)
    f.finish()
    return LinkFrame(robot=robot_name, link=link, point=point, angle=angle)


def _feature(f: Fields) -> Feature:
    kind = f.string("type", choices=FEATURE_TYPES)
    feature = Feature(
        name=f.string("name"),
        type=kind,
        point=f.vector("point", 2),
        direction=f.vector("direction", 2, unit=True),
        length=f.number("length", default=2.0, positive=True),
        width=f.number("width", default=0.06, positive=True),
        depth=f.number("depth", default=0.15, positive=True),
        velocity=f.vector("velocity", 2, default=(0.0, 0.0)),
        friction=f.number("friction", default=0.0, minimum=0.0),
    )
    f.finish()
    return feature


def _attachment(f: Fields, robots, links) -> Attachment:
    frame = Fields({k: v for k, v in f.raw.items() if k in ("robot", "link")}, f.path)
    robot_link = _link_frame(frame, robots, links)
    f.used.update({"robot", "link"})
    shape = f.string("shape", choices=("segment", "box"))
    att = Attachment(
        name=f.string("name"),
        role=f.string("role", choices=("leg", "peg", "object", "tool")),
        robot=robot_link.robot,
        link=robot_link.link,
        shape=shape,
        start=f.vector("start", 2, default=(0.0, 0.0)),
        end=f.vector("end", 2, default=(0.0, 0.0)) if shape == "box" else f.vector("end", 2),
        center=f.vector("center", 2, default=(0.0, 0.0)),
        size=f.vector("size", 2, default=(0.1, 0.1)),
        angle=f.number("angle", default=0.0),
        width=f.number("width", default=0.03, positive=True),
        mass=f.number("mass", default=0.0, minimum=0.0),
    )
    f.finish()
    return att


def _contact(f: Fields, robots, links, features) -> Contact:
    name = f.string("name")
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
                      virtual_mass=f.number("virtual_mass", default=0.05, positive=True))
    f.finish()
    return contact
