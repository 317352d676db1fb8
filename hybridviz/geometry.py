"""Build the meshes of a scene with trimesh: links, joints, jig-hand leg, surface, peg, hole, object.

Drawing only, no method: every pose comes from :class:`~hybridviz.mechanism.Mechanism`; each part lives
in the world, a link's or a virtual joint's frame (docs/design.md, "The math").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from hybridviz.mechanism import Mechanism
from hybridviz.motion import HOLE_BOTTOM, HOLE_SIDE  # the solids that motions must not cross
from hybridviz.scene import Attachment, Feature, Scene

# One palette for the 3D view, the legend, the GLB export and the screenshot (RGB, 0-255).
PALETTE: dict[str, tuple[int, int, int]] = {
    "link": (58, 78, 106),
    "active_joint": (20, 20, 20),
    "active_joint_core": (245, 245, 245),
    "virtual_joint": (142, 68, 173),
    "ground": (150, 150, 150),
    "hatch": (110, 110, 110),
    "leg": (96, 125, 139),
    "peg": (161, 110, 64),
    "hole": (120, 120, 120),
    "object": (214, 170, 80),
    "contact": (200, 40, 40),
    # The three motions and the two subspaces in five colours of their own: none is the gizmo's
    # (red x, green y, blue plane and ring), the passive joints' purple or another's.
    "dr": (200, 30, 140),
    "dr_allowable": (240, 130, 0),
    "dr_filtered": (0, 140, 130),
    "allowable_space": (95, 135, 200),
    "essential_space": (150, 100, 40),
    "ghost_allowable": (240, 130, 0),
    "ghost_filtered": (0, 140, 130),
    "axes": (60, 60, 60),
}

LINK_WIDTH = 0.045  # [m] drawn width of a link bar
JOINT_RADIUS = 0.038  # [m]
LAYER = {"ground": 0.0, "attachment": 0.01, "link": 0.02, "joint": 0.035, "contact": 0.045}
THICKNESS = 0.01  # [m] extent of a flat part along z


@dataclass(frozen=True)
class Part:
    """One mesh and the frame it is drawn in: ``("world",)``, ``("link", robot, link)`` or ``("joint", i)``."""

    name: str
    mesh: trimesh.Trimesh
    frame: tuple


# ------------------------------------------------------------------------------------------ helpers


def pose_matrix(origin, angle: float, z: float = 0.0) -> np.ndarray:
    """Return the 4x4 homogeneous transform of a planar pose (origin (2,) [m], angle [rad])."""
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3], T[2, 3] = float(origin[0]), float(origin[1]), z
    return T


def quaternion_z(angle: float) -> tuple[float, float, float, float]:
    """Return the wxyz quaternion of a rotation by `angle` [rad] about z."""
    return (math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0))


def _paint(mesh: trimesh.Trimesh, color) -> trimesh.Trimesh:
    rgba = np.array([*color, 255], dtype=np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)))
    return mesh


def _join(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    vertices, faces, colors, offset = [], [], [], 0
    for m in meshes:
        vertices.append(m.vertices)
        faces.append(m.faces + offset)
        colors.append(m.visual.vertex_colors)
        offset += len(m.vertices)
    mesh = trimesh.Trimesh(np.vstack(vertices), np.vstack(faces), process=False)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.vstack(colors))
    return mesh


def bar(start, end, width: float, color, z: float, thickness: float = THICKNESS) -> trimesh.Trimesh:
    """Return a flat bar from `start` to `end` (2,) of `width` [m], lying at height `z`."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    length = float(np.hypot(*(end - start)))
    box = trimesh.creation.box(extents=(max(length, 1e-6), width, thickness))
    mid = (start + end) / 2.0
    box.apply_transform(pose_matrix(mid, math.atan2(*(end - start)[::-1]), z))
    return _paint(box, color)


def rectangle(center, size, angle: float, color, z: float) -> trimesh.Trimesh:
    """Return a flat rectangle of `size` (2,) [m] centred at `center`, turned by `angle`."""
    box = trimesh.creation.box(extents=(size[0], size[1], THICKNESS))
    box.apply_transform(pose_matrix(center, angle, z))
    return _paint(box, color)


def disk(radius: float, color, z: float, center=(0.0, 0.0)) -> trimesh.Trimesh:
    """Return a flat disk (a short cylinder along z)."""
    cyl = trimesh.creation.cylinder(radius=radius, height=THICKNESS, sections=32)
    cyl.apply_translation((center[0], center[1], z))
    return _paint(cyl, color)


def ring(r_inner: float, r_outer: float, color, z: float) -> trimesh.Trimesh:
    """Return a flat ring: how a passive (virtual) revolute joint is drawn."""
    ann = trimesh.creation.annulus(r_min=r_inner, r_max=r_outer, height=THICKNESS, sections=32)
    ann.apply_translation((0.0, 0.0, z))
    return _paint(ann, color)


def hatched_ground(start, end, color, hatch_color, z: float, depth: float = 0.05) -> trimesh.Trimesh:
    """Return a ground line from `start` to `end` with hatching below it, the textbook way."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    along = (end - start) / max(np.hypot(*(end - start)), 1e-9)
    below = np.array([along[1], -along[0]])
    parts = [bar(start + below * 0.006, end + below * 0.006, 0.012, color, z)]
    length = float(np.hypot(*(end - start)))
    for s in np.arange(0.02, length, 0.06):
        a = start + along * s + below * 0.012
        b = a + below * depth * 0.8 - along * depth * 0.6
        parts.append(bar(a, b, 0.006, hatch_color, z))
    return _join(parts)


# ----------------------------------------------------------------------------------------- the parts


def environment_parts(scene: Scene) -> list[Part]:
    """Return the fixed parts in world coordinates: surfaces, holes and the robots' bases."""
    parts = []
    for feature in scene.features:
        mesh = surface_mesh(feature) if feature.type == "line" else hole_mesh(feature)
        parts.append(Part(f"feature_{feature.name}", mesh, ("world",)))
    for robot in scene.robots:
        bx, by = robot.base
        base = _join([
            rectangle((bx, by - 0.035), (0.16, 0.05), 0.0, PALETTE["ground"], LAYER["ground"]),
            hatched_ground((bx - 0.1, by - 0.06), (bx + 0.1, by - 0.06), PALETTE["ground"],
                           PALETTE["hatch"], LAYER["ground"], depth=0.04),
        ])
        parts.append(Part(f"base_{robot.name}", base, ("world",)))
    return parts


def surface_mesh(feature: Feature) -> trimesh.Trimesh:
    """Return a work surface: a ground line of the feature's length centred at its point."""
    p, d = np.asarray(feature.point), np.asarray(feature.direction)
    half = feature.length / 2.0
    return hatched_ground(p - d * half, p + d * half, PALETTE["ground"], PALETTE["hatch"], LAYER["ground"])


def hole_mesh(feature: Feature) -> trimesh.Trimesh:
    """Return a hole: two walls of the feature's depth on both sides of its axis, and a bottom."""
    angle = math.atan2(feature.direction[1], feature.direction[0])
    w, depth, side = feature.width, feature.depth, HOLE_SIDE
    wall = HOLE_BOTTOM
    # In the hole frame: x along the axis (into the hole), y across it.
    pieces = [
        rectangle((depth / 2.0, w / 2.0 + side / 2.0), (depth, side), 0.0, PALETTE["hole"], 0.0),
        rectangle((depth / 2.0, -w / 2.0 - side / 2.0), (depth, side), 0.0, PALETTE["hole"], 0.0),
        rectangle((depth + wall / 2.0, 0.0), (wall, w + 2 * side), 0.0, PALETTE["hole"], 0.0),
    ]
    mesh = _join(pieces)
    mesh.apply_transform(pose_matrix(feature.point, angle, LAYER["ground"]))  # motion.environment_solids: the same
    return mesh


def attachment_mesh(att: Attachment) -> trimesh.Trimesh:
    """Return an attachment in its link's frame: a leg or peg (segment) or a held object (box)."""
    color = PALETTE[{"leg": "leg", "peg": "peg", "object": "object"}.get(att.role, "leg")]
    if att.shape == "box":
        return rectangle(att.center, att.size, att.angle, color, LAYER["attachment"])
    mesh = bar(att.start, att.end, att.width, color, LAYER["attachment"])
    if att.role == "leg":  # a rounded foot
        mesh = _join([mesh, disk(att.width * 0.8, color, LAYER["attachment"], center=att.end)])
    return mesh


def link_parts(scene: Scene) -> list[Part]:
    """Return every robot link's bar, its (active) joint at the origin and its attachments."""
    parts = []
    for robot in scene.robots:
        for link in robot.links:
            frame = ("link", robot.name, link.name)
            parts.append(Part(f"{link.name}_bar", bar((0.0, 0.0), (link.length, 0.0), LINK_WIDTH,
                                                      PALETTE["link"], LAYER["link"]), frame))
            parts.append(Part(f"{link.name}_joint", joint_mesh("revolute", link.active), frame))
    for att in scene.attachments:
        parts.append(Part(f"attachment_{att.name}".replace(" ", "_"), attachment_mesh(att),
                          ("link", att.robot, att.link)))
    return parts


def joint_mesh(kind: str, active: bool) -> trimesh.Trimesh:
    """Return a joint symbol: a filled disk with a light core (active revolute), a ring (passive
    revolute) or a slider block along x (passive prismatic)."""
    z = LAYER["joint"]
    if kind == "prismatic":
        color = PALETTE["virtual_joint"]
        l, h, t = 0.12, 0.05, 0.012
        return _join([bar((-l / 2, h / 2), (l / 2, h / 2), t, color, z),
                      bar((-l / 2, -h / 2), (l / 2, -h / 2), t, color, z),
                      bar((-l / 2, -h / 2 - t / 2), (-l / 2, h / 2 + t / 2), t, color, z),
                      bar((l / 2, -h / 2 - t / 2), (l / 2, h / 2 + t / 2), t, color, z)])
    if active:
        return _join([disk(JOINT_RADIUS, PALETTE["active_joint"], z),
                      disk(JOINT_RADIUS * 0.35, PALETTE["active_joint_core"], z + 0.004)])
    return ring(JOINT_RADIUS * 0.55, JOINT_RADIUS * 0.9, PALETTE["virtual_joint"], z + 0.004)


def virtual_joint_parts(mechanism: Mechanism) -> list[Part]:
    """Return the symbols of the virtual (passive) joints, each in its joint's frame."""
    return [Part(f"{joint.name}_symbol", joint_mesh(joint.type, False), ("joint", i))
            for i, joint in enumerate(mechanism.joints) if joint.virtual]


def contact_marker() -> trimesh.Trimesh:
    """Return the marker of a contact point."""
    return disk(0.014, PALETTE["contact"], LAYER["contact"])


def joint_angle_for_drawing(mechanism: Mechanism, index: int) -> float:
    """Return the drawing angle of a virtual joint's frame: along its slide, or 0 for a pivot."""
    joint = mechanism.joints[index]
    if joint.type == "prismatic" and joint.axis is not None:
        return math.atan2(joint.axis[1], joint.axis[0])
    return 0.0


def fixed_drawing_frames(mechanism: Mechanism) -> dict[tuple, tuple[tuple, float]]:
    """Return the drawing frames whose pose is fixed in another's, as {key: (parent key, angle)}: at
    every q the frame is at its parent's origin, turned by `angle` from it (a scene graph then poses
    it with no message of its own).

    A virtual pivot whose joint is placed at a virtual slide's with no offset (a surface contact's
    pivot on its slide) is one: a revolute joint does not move its own origin, and a pivot is drawn
    at angle 0 while its slide is drawn along the slide's constant direction.
    """
    model, out = mechanism.model, {}
    for i, joint in enumerate(mechanism.joints):
        parent = model.parents[i + 1] - 1  # column of the parent joint (-1: the world)
        if (joint.virtual and joint.type == "revolute" and parent >= 0 and mechanism.joints[parent].virtual
                and model.jointPlacements[i + 1].isIdentity()):
            out[("joint", i)] = (("joint", parent), joint_angle_for_drawing(mechanism, i)
                                 - joint_angle_for_drawing(mechanism, parent))
    return out


def link_drawing_parents(scene) -> dict[tuple, tuple]:
    """Return {link frame key: the previous link's frame key} along every robot's chain.

    Drawn as a child of the previous link, a link frame sits at a constant offset (the previous
    link's length, along it: each joint is a revolute at the end of the link before it) and only its
    angle changes, so an arm's redraw sends one orientation per link instead of a position too.
    """
    return {("link", robot.name, b.name): ("link", robot.name, a.name)
            for robot in scene.robots for a, b in zip(robot.links, robot.links[1:])}


def relative_pose(parent: tuple[float, float, float], child: tuple[float, float, float]
                  ) -> tuple[float, float, float]:
    """The planar pose (x, y, angle) of `child` in the frame of `parent`, both given in the world."""
    px, py, pa = parent
    c, s = math.cos(pa), math.sin(pa)
    dx, dy = child[0] - px, child[1] - py
    return (c * dx + s * dy, -s * dx + c * dy, child[2] - pa)


def part_poses(mechanism: Mechanism, q: np.ndarray) -> dict[tuple, tuple[float, float, float]]:
    """Return the planar pose (x [m], y [m], angle [rad]) of every drawing frame at configuration
    `q` (n,): the same frames as :func:`part_transforms`, as plain floats for a per-frame redraw."""
    out: dict[tuple, tuple[float, float, float]] = {("world",): (0.0, 0.0, 0.0)}
    for (robot, link), (origin, angle) in mechanism.link_poses(q).items():
        out[("link", robot, link)] = (float(origin[0]), float(origin[1]), float(angle))
    for i, p in enumerate(mechanism.joint_positions(q)):
        out[("joint", i)] = (float(p[0]), float(p[1]), joint_angle_for_drawing(mechanism, i))
    return out


def part_transforms(mechanism: Mechanism, q: np.ndarray) -> dict[tuple, np.ndarray]:
    """Return the 4x4 world transform of every drawing frame at configuration `q` (n,)."""
    return {key: pose_matrix((x, y), angle) for key, (x, y, angle) in part_poses(mechanism, q).items()}


def bounds(mechanism: Mechanism, q: np.ndarray) -> np.ndarray:
    """Return the (2, 2) xy bounding box [[xmin, ymin], [xmax, ymax]] of the drawn scene at `q`."""
    T = part_transforms(mechanism, q)
    points = []
    for part in environment_parts(mechanism.scene) + link_parts(mechanism.scene):
        v = part.mesh.vertices @ T[part.frame][:3, :3].T + T[part.frame][:3, 3]
        points.append(v[:, :2])
    allp = np.vstack(points)
    return np.array([allp.min(axis=0), allp.max(axis=0)])


def arrow_mesh(start, end, radius: float, color, z: float) -> trimesh.Trimesh:
    """Return a flat-lying arrow from `start` to `end` (2,) [m]: a cylinder shaft and a cone head."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    length = float(np.hypot(*(end - start)))
    head = min(radius * 5.0, 0.5 * length)
    shaft = trimesh.creation.cylinder(radius=radius, height=max(length - head, 1e-6), sections=16)
    shaft.apply_translation((0.0, 0.0, (length - head) / 2.0))
    cone = trimesh.creation.cone(radius=radius * 2.4, height=max(head, 1e-6), sections=16)
    cone.apply_translation((0.0, 0.0, length - head))
    mesh = _join([_paint(shaft, color), _paint(cone, color)])
    # Local +z along the arrow: turn z onto x, then by the arrow's angle about z.
    to_x = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    mesh.apply_transform(pose_matrix(start, math.atan2(*(end - start)[::-1]), z) @ to_x)
    return mesh


def ghost_meshes(mechanism: Mechanism, q: np.ndarray, color) -> list[trimesh.Trimesh]:
    """Return every moving body (links, legs, pegs, held objects) at configuration `q` (n,) as flat
    bars of one colour in world coordinates: a ghost of the arm."""
    T = part_transforms(mechanism, q)
    out = []
    for robot in mechanism.scene.robots:
        for link in robot.links:
            out.append(bar((0.0, 0.0), (link.length, 0.0), LINK_WIDTH * 0.7, color, 0.015)
                       .apply_transform(T[("link", robot.name, link.name)]))
    for att in mechanism.scene.attachments:
        frame = T[("link", att.robot, att.link)]
        if att.shape == "box":
            out.append(rectangle(att.center, att.size, att.angle, color, 0.015).apply_transform(frame))
        else:
            out.append(bar(att.start, att.end, att.width, color, 0.015).apply_transform(frame))
    return out


def scene_glb(mechanism: Mechanism, q: np.ndarray, ghosts=(), arrows=()) -> bytes:
    """Return a GLB file of the scene at configuration `q`: environment, links, joints, contacts,
    and optionally ghosts ``(name, q (n,), colour)`` and arrows ``(name, start (2,), end (2,), colour)``."""
    T = part_transforms(mechanism, q)
    scene = trimesh.Scene()
    for name, q_ghost, color in ghosts:
        for i, mesh in enumerate(ghost_meshes(mechanism, q_ghost, color)):
            scene.add_geometry(mesh, node_name=f"ghost_{name}_{i}", geom_name=f"ghost_{name}_{i}")
    for name, start, end, color in arrows:
        if np.hypot(*(np.asarray(end, float) - np.asarray(start, float))) > 1e-9:
            scene.add_geometry(arrow_mesh(start, end, 0.008, color, 0.08), node_name=f"arrow_{name}",
                               geom_name=f"arrow_{name}")
    for part in environment_parts(mechanism.scene) + link_parts(mechanism.scene) + virtual_joint_parts(mechanism):
        scene.add_geometry(part.mesh.copy(), node_name=part.name, geom_name=part.name,
                           transform=T[part.frame])
    for i, p in enumerate(mechanism.contact_points(q)):
        scene.add_geometry(contact_marker(), node_name=f"contact_{i}", geom_name=f"contact_{i}",
                           transform=pose_matrix(p, 0.0))
    return scene.export(file_type="glb")
