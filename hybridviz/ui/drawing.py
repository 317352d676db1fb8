"""The 3D view of one session: meshes, arrows, ghost arms, the gizmo, the twist-space inset.

Each class draws one concept into a viser scene API and has ``update(analysis, ...)``, returning at once
when its inputs did not change (docs/design.md, "The browser app"). No method math here.
"""

from __future__ import annotations

import functools
import html
import math
import re
import threading

import numpy as np

from hybridviz import geometry
from hybridviz.analysis import Analysis
from hybridviz.mechanism import Mechanism

P = geometry.PALETTE
Z_ARROWS = 0.08
VECTORS = (("dr", "dr", "dr"), ("dr_allowable", "dr'", "dr_allowable"), ("dr_filtered", "dr''", "dr_filtered"))
MIN_ARROW = 1e-6  # [m] shorter arrows are hidden (a zero-length arrow has no direction)
MIN_DRAWN = 0.12  # [m] the longest arrow is drawn at least this long (all three magnified together)
LABEL_MERGE_PX = 8.0  # [px] arrow tips closer than this on screen share one label
GIZMO_SCALE = 0.28  # [m] the gizmo's handle length
GIZMO_QUADRANT = 0.6  # the plane handle and rotation ring reach this fraction of a handle's length
DEFAULT_PPM = 300.0  # [px/m] the zoom assumed until the browser reports its camera
ARC_SEGMENTS = 24  # line segments per rotation arc
GHOST_OPACITY = 0.35


def _rgb(name: str) -> tuple[int, int, int]:
    """The palette colour for per-vertex colours (arrows, line segments given a colour per point):
    the page treats those as linear and shows them as sRGB, so undo that to match the meshes.
    A single colour for a whole line set is managed as sRGB already: use ``P[name]`` there."""
    return _linear(P[name])


def _linear(color) -> tuple[int, int, int]:
    return tuple(int(round(255.0 * (c / 255.0) ** 2.2)) for c in color)


def flat_lighting(scene_api) -> None:
    """Light the view like a printed figure: true colours, no shading, no shadows, no fog."""
    scene_api.configure_fog(1.0, 1e4, enabled=False)
    scene_api.configure_environment_map(None)
    scene_api.configure_default_lights(enabled=False, cast_shadow=False)
    scene_api.add_light_ambient("/light", intensity=math.pi)  # three.js: ambient * albedo / pi


def add_part_mesh(scene_api, name: str, mesh, opacity: float | None = None) -> None:
    """Add a vertex-coloured trimesh as one flat-coloured mesh per colour (true colours under
    ambient light; viser's GLB path renders vertex colours dark without an environment map)."""
    _add_pieces(scene_api, name, _mesh_pieces(mesh), opacity)


def _mesh_pieces(mesh) -> list:
    """Split a vertex-coloured trimesh into (vertices, faces, colour) of one colour each."""
    colors = mesh.visual.vertex_colors[:, :3]
    face_colors = colors[mesh.faces[:, 0]]
    pieces = []
    for color in np.unique(face_colors, axis=0):
        faces = mesh.faces[np.all(face_colors == color, axis=1)]
        used, inverse = np.unique(faces, return_inverse=True)
        pieces.append((mesh.vertices[used].astype(np.float32), inverse.reshape(-1, 3).astype(np.uint32),
                       tuple(int(c) for c in color)))
    return pieces


def _add_pieces(scene_api, name: str, pieces, opacity: float | None = None) -> None:
    for i, (vertices, faces, color) in enumerate(pieces):
        scene_api.add_mesh_simple(f"{name}/c{i}", vertices, faces, color=color, opacity=opacity,
                                  flat_shading=True, cast_shadow=False, receive_shadow=False)


_SCENE_MESHES: list = []  # (scene, (environment, moving)): the last few scenes drawn
_SCENE_MESHES_LOCK = threading.Lock()


def _scene_meshes(mechanism: Mechanism):
    """The mechanism view's meshes, split by colour, memoised per scene (equal scenes give equal
    meshes): a Reset rebuilds the view, and building the hatched ground, bars and joints costs
    ~40 ms of CPU per tab. The arrays are only read (sent to the page), never changed."""
    scene = mechanism.scene
    with _SCENE_MESHES_LOCK:
        for cached, value in _SCENE_MESHES:
            if cached is scene or cached == scene:
                return value
    environment = [(part.name, _mesh_pieces(part.mesh)) for part in geometry.environment_parts(scene)]
    moving = [(part.frame, part.name, _mesh_pieces(part.mesh))
              for part in geometry.link_parts(scene) + geometry.virtual_joint_parts(mechanism)]
    value = (environment, moving)
    with _SCENE_MESHES_LOCK:
        _SCENE_MESHES.insert(0, (scene, value))
        del _SCENE_MESHES[8:]
    return value


class MechanismView:
    """The environment, the links, the joints (active and virtual drawn differently), the contacts."""

    def __init__(self, scene_api, mechanism: Mechanism, root: str = "/mech"):
        self.mechanism = mechanism
        self.root = root
        self.frames: dict[tuple, object] = {}
        self._fixed = geometry.fixed_drawing_frames(mechanism)  # posed by their parent: no message a frame
        self._parents = geometry.link_drawing_parents(mechanism.scene)  # posed relative to their parent
        self._drawn_q: bytes | None = None  # the configuration on the page
        self._drawn_poses: dict = {}  # frame key -> the pose on the page
        environment, moving = _scene_meshes(mechanism)
        for name, pieces in environment:
            _add_pieces(scene_api, f"{root}/env/{name}", pieces)
        for frame_key, name, pieces in moving:
            frame = self._frame(scene_api, frame_key)
            _add_pieces(scene_api, f"{frame.name}/{name}", pieces)
        # A contact's point (branch a) is a point fixed on a link: its marker is a child of that link's
        # frame, so a redraw of the arm sends nothing for it (with the foot's pivot: 8 -> 6 messages a
        # frame on the jig hand).
        self.contacts = []
        for i, contact in enumerate(mechanism.scene.contacts):
            at = contact.at
            link = self._frame(scene_api, ("link", at.robot, at.link))
            self.contacts.append(scene_api.add_frame(f"{link.name}/contact_{i}", show_axes=False,
                                                     position=(float(at.point[0]), float(at.point[1]), 0.0)))
            add_part_mesh(scene_api, f"{link.name}/contact_{i}/marker", geometry.contact_marker())

    def _frame(self, scene_api, key: tuple):
        if key not in self.frames:
            if key in self._fixed:
                parent, angle = self._fixed[key]
                name = f"{self._frame(scene_api, parent).name}/" + "_".join(str(k) for k in key)
                self.frames[key] = scene_api.add_frame(name, show_axes=False, wxyz=geometry.quaternion_z(angle))
            elif key in self._parents:  # a link: under the link before it, as a kinematic tree
                name = f"{self._frame(scene_api, self._parents[key]).name}/{key[-1]}"
                self.frames[key] = scene_api.add_frame(name, show_axes=False)
            else:
                name = f"{self.root}/" + "/".join(str(k) for k in key)
                self.frames[key] = scene_api.add_frame(name, show_axes=False)
        return self.frames[key]

    def update(self, q: np.ndarray) -> None:
        """Pose every frame at configuration `q` (n,); nothing to do when `q` is the one drawn."""
        q = np.asarray(q, dtype=float)
        key = q.tobytes()
        if key == self._drawn_q:
            return
        poses = geometry.part_poses(self.mechanism, q)
        drawn = self._drawn_poses
        for frame_key, frame in self.frames.items():
            if frame_key in self._fixed:  # its parent's pose places it
                continue
            pose = poses[frame_key]
            if frame_key in self._parents:  # its offset along the link before it never changes: _set_pose
                pose = geometry.relative_pose(poses[self._parents[frame_key]], pose)  # then sends no position
            if drawn.get(frame_key) == pose:  # a frame that did not move (a fixed joint): no message
                continue
            x, y, angle = pose
            _set_position(frame, (x, y, 0.0))
            _set_wxyz(frame, tuple(float(c) for c in geometry.quaternion_z(angle)))
            drawn[frame_key] = pose
        self._drawn_q = key


def _close(a, b) -> bool:
    """np.allclose(a, b) (viser's test for an unchanged pose) on a few plain floats."""
    return all(abs(x - y) <= 1e-8 + 1e-5 * abs(y) for x, y in zip(a, b))


def _set_pose(handle, value: tuple, attribute: str, message) -> None:
    """``handle.<attribute> = value`` as viser's setter does it (skip if unchanged, else store it and
    queue the message), without its numpy casts and ``np.allclose``: the arm sends these ~10 times a
    frame per tab, where viser's setter costs ~25 us each. Falls back to the setter elsewhere."""
    impl = getattr(handle, "_impl", None)
    current = getattr(impl, attribute, None)
    queue = getattr(getattr(impl, "api", None), "_queue_scene_message", None)
    if message is None or queue is None or current is None or len(current) != len(value):
        setattr(handle, attribute, value)
        return
    if _close(value, current.tolist()):
        return
    current[:] = value
    queue(message(impl.name, value))


def _set_position(handle, value: tuple) -> None:
    _set_pose(handle, value, "position", _POSITION_MESSAGE)


def _set_wxyz(handle, value: tuple) -> None:
    _set_pose(handle, value, "wxyz", _ORIENTATION_MESSAGE)


def set_props(handle, **props) -> int:
    """Assign props of one scene node as viser's setters do (an unchanged value sends nothing; a
    changed one is stored and sent), but all changed props in ONE ``SceneNodeUpdateMessage``, and
    without viser's per-assignment type-hint casts (~20-30 us each, a drag assigns ~15).

    Arrays are stored and sent at the dtype of the prop's current value (float32 points, ...), each
    as a private copy, as viser's setter does. Return the number of props sent (0: no message).
    Falls back to the public setters where viser's internals are not the ones expected.
    """
    impl = getattr(handle, "_impl", None)
    queue = getattr(getattr(impl, "api", None), "_queue_scene_message", None)
    stored = getattr(impl, "props", None)
    if _UPDATE_MESSAGE is None or queue is None or stored is None:
        for name, value in props.items():
            setattr(handle, name, value)
        return len(props)
    if impl.removed:  # as viser's setter: a removed node must not come back on the page
        raise RuntimeError(f"Cannot assign to {', '.join(props)!r} on a removed {type(handle).__name__}.")
    updates = {}
    for name, value in props.items():
        current = getattr(stored, name)
        if isinstance(current, np.ndarray):
            value = np.asarray(value, dtype=current.dtype)
            # Unchanged when the bytes are (a tenth of np.array_equal's ~4 us on these few numbers; it
            # differs only for -0.0 against 0.0, sent again, and NaN, kept, both harmless).
            if value.shape == current.shape and value.tobytes() == current.tobytes():
                continue
            setattr(stored, name, value.copy())
            updates[name] = value.copy()
        else:
            if current == value:
                continue
            setattr(stored, name, value)
            updates[name] = value
    if updates:
        queue(_UPDATE_MESSAGE(impl.name, updates))
    return len(updates)


try:
    from viser._messages import SceneNodeUpdateMessage as _UPDATE_MESSAGE
    from viser._messages import SetOrientationMessage as _ORIENTATION_MESSAGE
    from viser._messages import SetPositionMessage as _POSITION_MESSAGE
except ImportError:  # another viser: the public setters
    _ORIENTATION_MESSAGE = _POSITION_MESSAGE = _UPDATE_MESSAGE = None


class GhostArm:
    """A translucent copy of every moving body (links, legs, pegs, held objects) at a configuration:
    where a motion along the constraint ends (:mod:`hybridviz.motion`).

    One node for the whole ghost: every body is an instance of one unit bar (x from 0 to 1, width
    ``UNIT_WIDTH``), stretched along x to its length and across to its width, so a redraw is one
    assignment of positions and one of rotations.
    """

    UNIT_WIDTH = geometry.LINK_WIDTH * 0.7

    def __init__(self, scene_api, mechanism: Mechanism, name: str, color: tuple[int, int, int]):
        self.mechanism = mechanism
        # Each body: (robot, link) it rides on, its start in the link frame (2,), angle in the link frame.
        self.bodies: list[tuple[tuple[str, str], tuple[float, float], float]] = []
        scales = []
        for robot in mechanism.scene.robots:
            for link in robot.links:
                self.bodies.append(((robot.name, link.name), (0.0, 0.0), 0.0))
                scales.append((link.length, 1.0))
        for att in mechanism.scene.attachments:
            if att.shape == "box":
                c, s = math.cos(att.angle), math.sin(att.angle)
                hx = att.size[0] / 2.0
                start = (att.center[0] - c * hx, att.center[1] - s * hx)
                self.bodies.append(((att.robot, att.link), start, att.angle))
                scales.append((att.size[0], att.size[1] / self.UNIT_WIDTH))
            else:
                d = np.subtract(att.end, att.start)
                self.bodies.append(((att.robot, att.link), tuple(att.start), math.atan2(d[1], d[0])))
                scales.append((float(np.hypot(*d)), att.width / self.UNIT_WIDTH))
        self._drawn: bytes | None = None  # the configuration on the page
        self._wanted: np.ndarray | None = None  # the configuration asked for (None: nothing to show)
        self._allowed = True  # False while the simulation drives the arm
        self.handle = None
        if not self.bodies:
            return
        unit = geometry.bar((0.0, 0.0), (1.0, 0.0), self.UNIT_WIDTH, color, 0.015)
        n = len(self.bodies)
        self.handle = scene_api.add_batched_meshes_simple(
            f"/ghost_{name}", unit.vertices.astype(np.float32), unit.faces.astype(np.uint32),
            batched_wxyzs=np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1)),
            batched_positions=np.zeros((n, 3), np.float32),
            batched_scales=np.array([[length, width, 1.0] for length, width in scales], np.float32),
            batched_colors=_linear(color),  # instance colours are read as linear, like vertex colours
            opacity=GHOST_OPACITY, lod="off", flat_shading=True, cast_shadow=False, receive_shadow=False,
            visible=False)

    def set_visible(self, visible: bool) -> None:
        """Allow or forbid showing the ghost (the simulation forbids it while it drives the arm). A
        forbidden ghost is not redrawn; allowed again, it is first posed where it was last asked."""
        self._allowed = visible
        self._show()

    def update(self, q: np.ndarray | None) -> None:
        """Pose the ghost at configuration `q` (n,), or hide it (None: no motion to show)."""
        self._wanted = None if q is None else np.asarray(q, dtype=float)
        self._show()

    def _show(self) -> None:
        if self.handle is None:
            return
        visible = self._allowed and self._wanted is not None
        if visible:
            self._pose(self._wanted)
        if bool(self.handle.visible) != visible:
            self.handle.visible = visible

    def _pose(self, q: np.ndarray) -> None:
        key = q.tobytes()
        if key == self._drawn:
            return
        poses = self.mechanism.link_poses(q)
        positions, wxyzs = [], []
        for link, start, angle in self.bodies:
            origin, link_angle = poses[link]
            c, s = math.cos(link_angle), math.sin(link_angle)
            positions.append((origin[0] + c * start[0] - s * start[1], origin[1] + s * start[0] + c * start[1], 0.0))
            wxyzs.append(geometry.quaternion_z(link_angle + angle))
        set_props(self.handle, batched_positions=np.array(positions, dtype=np.float32),
                  batched_wxyzs=np.array(wxyzs, dtype=np.float32))
        self._drawn = key


class VectorArrows:
    """dr, dr' and dr'' as arrows at the end effector, labelled at their tips, and their rotation
    parts as arcs. Arrows shorter than MIN_DRAWN are drawn magnified together (their ratios kept)
    and dr's label says by how much; tips that (nearly) coincide share one label ("dr = dr''")."""

    def __init__(self, scene_api, root: str = "/vectors"):
        self.arrows = {}
        for i, (key, _, color) in enumerate(VECTORS):  # dr widest and lowest, so dr'' on it shows both
            width = (0.013, 0.009, 0.006)[i]
            self.arrows[key] = scene_api.add_arrows(
                f"{root}/{key}", points=np.array([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]]),
                colors=_rgb(color), shaft_radius=width, head_radius=width * 2.4, head_length=width * 4.5)
        # Constant per frame: the fraction along each arc, each arc's radius, the colours.
        self._arc_t = np.linspace(0.0, 1.0, ARC_SEGMENTS + 1)
        self._arc_radius = (0.07 + 0.025 * np.arange(len(VECTORS)))[:, None]
        colors = np.array([_rgb(color) for _, _, color in VECTORS], dtype=np.uint8)
        colors = np.repeat(colors[:, None, None, :], ARC_SEGMENTS, axis=1).repeat(2, axis=2)
        self.arcs = scene_api.add_line_segments(f"{root}/arcs", points=np.zeros((len(VECTORS) * ARC_SEGMENTS, 2, 3)),
                                                colors=colors.reshape(-1, 2, 3),
                                                thickness=3.0, thickness_units="screen")
        self.labels = {key: scene_api.add_label(f"{root}/label_{key}", text, position=(0.0, 0.0, Z_ARROWS),
                                                font_screen_scale=0.9, anchor="top-left", visible=False)
                       for key, text, _ in VECTORS}
        self._ppm = DEFAULT_PPM
        self._window = None  # (x0, y0, x1, y1) [m] the world on the canvas, once the browser said
        self._drawn: tuple | None = None  # the end-effector pose and vectors on the page
        self._shown: list[bool] | None = None  # which arrows are visible on the page
        self._allowed = True  # False while a simulation drives the arm
        self._nodes = [*self.arrows.values(), self.arcs, *self.labels.values()]

    def set_visible(self, visible: bool) -> None:
        """Allow or hide the arrows (hidden while a simulation drives the arm; shown again, each
        arrow and label as its last update left it)."""
        self._allowed = visible
        if not visible:
            for node in self._nodes:
                node.visible = False
        else:
            self._drawn, self._shown = None, None  # redrawn in full at the next update
            self.arcs.visible = True

    def update(self, analysis: Analysis) -> None:
        """Draw dr, dr', dr'' of `analysis` at its end effector (nothing to do when unchanged)."""
        if not self._allowed:
            return
        p_ee, angle_ee = analysis.T_world_ee
        x0, y0, angle_ee = float(p_ee[0]), float(p_ee[1]), float(angle_ee)
        vectors = [getattr(analysis, key) for key, _, _ in VECTORS]
        feasible = bool(analysis.checks.position_feasible)  # infeasible: there is no dr'' to draw
        drawn = (x0, y0, angle_ee, feasible, *(float(c) for v in vectors for c in v))
        if drawn == self._drawn:
            return
        longest = max(math.hypot(float(v[0]), float(v[1])) for v in vectors)
        magnify = MIN_DRAWN / longest if MIN_ARROW < longest < MIN_DRAWN else 1.0
        shown, tips = [], []
        for i, ((key, _, _), v) in enumerate(zip(VECTORS, vectors)):
            arrow = self.arrows[key]
            vx, vy, z = magnify * float(v[0]), magnify * float(v[1]), Z_ARROWS + 0.002 * i
            visible = math.hypot(vx, vy) > MIN_ARROW * magnify and (feasible or key != "dr_filtered")
            if visible:
                set_props(arrow, points=np.array([[[x0, y0, z], [x0 + vx, y0 + vy, z]]], dtype=np.float32))
            shown.append(visible)
            tips.append((x0 + vx, y0 + vy))
        self._label_tips(shown, tips, magnify, (x0 + float(vectors[0][0]), y0 + float(vectors[0][1]),
                                                angle_ee + float(vectors[0][2])))
        if shown != self._shown:  # viser's setter costs a few us even when nothing changes
            for arrow, visible in zip(self.arrows.values(), shown):
                arrow.visible = visible
            self._shown = shown
        dphi = np.array([float(v[2]) for v in vectors])[:, None]
        if not feasible:
            dphi[2] = 0.0
        angles = angle_ee + dphi * self._arc_t  # (3, segments + 1)
        pts = np.empty(angles.shape + (3,), dtype=np.float32)
        pts[..., 0] = x0 + self._arc_radius * np.cos(angles)
        pts[..., 1] = y0 + self._arc_radius * np.sin(angles)
        pts[..., 2] = Z_ARROWS
        set_props(self.arcs, points=np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 3))
        self._drawn = drawn

    def set_view(self, ppm: float, window=None) -> bool:
        """Tell the labels the view's zoom `ppm` (screen px per metre) and the part of the world on
        the canvas, `window` (x0, y0, x1, y1) [m] or None; return whether they must be placed again
        (the zoom changed by a few per cent, or the window by more than a label's height)."""
        if not (math.isfinite(ppm) and ppm > 0.0):
            return False
        if window is not None:
            window = tuple(float(v) for v in window)
            if not all(math.isfinite(v) for v in window):
                window = None
        same_zoom = abs(ppm / self._ppm - 1.0) < 0.05
        same_window = (window is None) == (self._window is None) and (window is None or max(
            abs(a - b) for a, b in zip(window, self._window)) * ppm < LABEL_FONT_PX)
        if same_zoom and same_window:
            return False
        self._ppm, self._window = float(ppm), window
        self._drawn = None
        return True

    def _label_tips(self, shown: list[bool], tips: list[tuple[float, float]], magnify: float,
                    gizmo: tuple[float, float, float]) -> None:
        """One label at each visible tip (tips closer than LABEL_MERGE_PX share one), placed on screen
        by :func:`place_labels` so that labels never overlap each other or the gizmo's handles,
        at the view's zoom (labels keep their size on screen while the figure scales)."""
        ppm = self._ppm
        texts: dict[int, list[str]] = {}
        for i, ((_, text, _), visible) in enumerate(zip(VECTORS, shown)):
            if not visible:
                continue
            near = next((j for j in texts if math.dist(tips[i], tips[j]) * ppm < LABEL_MERGE_PX), None)
            texts.setdefault(i if near is None else near, []).append(text)
        order = sorted(texts)
        strings = {i: " = ".join(texts[i]) + (f"  (×{magnify:.2g})" if magnify > 1.0 and i == 0 else "")
                   for i in order}
        # Screen frame: x right, y down, px; the gizmo's handles are obstacles.
        obstacles, bounds = gizmo_handle_boxes(gizmo, ppm), _screen_box(self._window, ppm)
        boxes = place_labels([(tips[i][0] * ppm, -tips[i][1] * ppm) for i in order],
                             [label_size(strings[i]) for i in order], obstacles=obstacles, bounds=bounds, gap=6.0)
        for i, (key, _, _) in enumerate(VECTORS):
            label = self.labels[key]
            if i in texts:
                set_props(label, text=strings[i])
                box = boxes[order.index(i)]
                _set_position(label, ((box[0] + LABEL_PAD_PX) / ppm, -(box[1] + LABEL_PAD_PX) / ppm, Z_ARROWS))
            if bool(label.visible) != (i in texts):
                label.visible = i in texts


def gizmo_handle_boxes(pose, ppm: float) -> list[tuple]:
    """Screen boxes [px, y down] around the gizmo's x and y handles (GIZMO_SCALE m long) and the
    quadrant between them (its plane handle and rotation ring) at the planar pose (x, y, angle), at
    `ppm` px per metre: where a label would hide a handle."""
    gx, gy, ga = pose
    boxes = []
    for direction in (ga, ga + math.pi / 2.0):
        ex, ey = gx + GIZMO_SCALE * math.cos(direction), gy + GIZMO_SCALE * math.sin(direction)
        boxes.append((min(gx, ex) * ppm - 3, -max(gy, ey) * ppm - 3, max(gx, ex) * ppm + 3, -min(gy, ey) * ppm + 3))
    # the plane handle and the rotation ring between the two handles: the quadrant they span
    r = GIZMO_SCALE * GIZMO_QUADRANT
    c, s = math.cos(ga), math.sin(ga)
    xs = [gx, gx + r * c, gx - r * s, gx + r * (c - s)]
    ys = [gy, gy + r * s, gy + r * c, gy + r * (s + c)]
    boxes.append((min(xs) * ppm, -max(ys) * ppm, max(xs) * ppm, -min(ys) * ppm))
    return boxes


def _screen_box(window, ppm: float):
    """The world box `window` (x0, y0, x1, y1) [m] in the labels' screen frame [px, y down], or None."""
    if window is None:
        return None
    x0, y0, x1, y1 = window
    return (x0 * ppm, -y1 * ppm, x1 * ppm, -y0 * ppm)


class RunTarget:
    """While a run drives the arm: a line from the simulated end effector to the target a drag set
    (limited to what the arm reaches with its contact kept), labelled "target"."""

    def __init__(self, scene_api, root: str = "/run_target"):
        self.line = scene_api.add_line_segments(f"{root}/line", points=np.zeros((1, 2, 3), np.float32),
                                                colors=P["dr"], thickness=3.0, thickness_units="screen",
                                                visible=False)
        self.label = scene_api.add_label(f"{root}/label", "target", position=(0.0, 0.0, Z_ARROWS),
                                         font_screen_scale=0.9, anchor="top-left", visible=False)
        self.ppm, self.window = DEFAULT_PPM, None  # the view's zoom and world on the canvas (VectorArrows.set_view)

    def update(self, p_from, p_to, angle: float = 0.0) -> None:
        """Draw the line from `p_from` to `p_to` (each (x, y) [m]; the gizmo there at `angle`) and
        show it, its label beside the target clear of the gizmo's handles."""
        points = np.array([[[p_from[0], p_from[1], Z_ARROWS], [p_to[0], p_to[1], Z_ARROWS]]], np.float32)
        set_props(self.line, points=points)
        ppm, x, y = self.ppm, float(p_to[0]), float(p_to[1])
        (box,) = place_labels([(x * ppm, -y * ppm)], [label_size("target")], gap=6.0,
                              obstacles=gizmo_handle_boxes((x, y, float(angle)), ppm),
                              bounds=_screen_box(self.window, ppm))
        _set_position(self.label, ((box[0] + LABEL_PAD_PX) / ppm, -(box[1] + LABEL_PAD_PX) / ppm, Z_ARROWS))
        for node in (self.line, self.label):
            if not node.visible:
                node.visible = True

    def hide(self) -> None:
        for node in (self.line, self.label):
            if node.visible:
                node.visible = False


class DragGizmo:
    """The planar gizmo at the end effector (x, y, rotation about z); its pose minus the end
    effector's pose is dr."""

    def __init__(self, scene_api, on_change, name: str = "/gizmo", echo: bool = True):
        """`echo` False: the gizmo is in one tab's own scene (``client.scene``), where viser's echo
        of every dragged pose to the scene's other viewers reaches nobody (the dragging tab is
        excluded from it) yet queues two messages per update on the event loop (its handling of
        an update 19 -> 5 us) and wakes the tab's sender for nothing: it is switched off."""
        self.handle = scene_api.add_transform_controls(
            name, scale=GIZMO_SCALE, active_axes=(True, True, False), depth_test=False, line_width=3.0)
        self.handle.on_update(on_change)
        aux = getattr(self.handle, "_impl_aux", None)
        if not echo and hasattr(aux, "sync_cb"):
            aux.sync_cb = None

    def place(self, analysis: Analysis) -> None:
        """Put the gizmo at the end effector plus dr (does not fire the callback)."""
        p_ee, angle_ee = analysis.T_world_ee
        dr = analysis.dr
        self.place_at(p_ee[0] + dr[0], p_ee[1] + dr[1], angle_ee + dr[2])

    def place_at(self, x: float, y: float, angle: float) -> None:
        """Put the gizmo at the planar pose (x, y, angle) (does not fire the callback)."""
        _set_position(self.handle, (float(x), float(y), 0.1))
        _set_wxyz(self.handle, tuple(float(c) for c in geometry.quaternion_z(angle)))

    def pose(self) -> tuple[float, float, float]:
        """Return the gizmo's planar pose (x, y, angle)."""
        w, x, y, z = (float(v) for v in self.handle.wxyz)
        px, py = (float(v) for v in self.handle.position[:2])
        return px, py, 2.0 * math.atan2(z, w)


class SubspaceView:
    """One subspace of twist space, drawn from an orthonormal basis (3, r) of it: nothing (r = 0), a
    line through the origin (r = 1), a disc in its plane, outlined and lightly filled (r = 2), or the
    whole space, a faint cube labelled "all of R³" (r = 3). Every point drawn is origin ± s * columns.

    A disc, not a square, because a disc depends only on the plane, not on which orthonormal pair
    spans it: the picture does not spin when the basis turns within the same plane.
    """

    RIM_SEGMENTS = 48

    def __init__(self, scene_api, root: str, title: str, color: str, extent: float, cube: float,
                 label_toward, label_anchor: str, thickness: float = 1.0, lift=(0.0, 0.0, 0.0)):
        self.title = title
        self.extent = extent  # [inset units] half-length of the line, radius of the disc
        self._toward = np.asarray(label_toward, dtype=float)  # the label sits at the end drawn this way
        c = P[color]
        angles = np.linspace(0.0, 2.0 * math.pi, self.RIM_SEGMENTS + 1)
        self._circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (segments + 1, 2)
        # Lifted toward the camera, so a subspace drawn on top of the other one shows both.
        scene_api.add_frame(root, show_axes=False, position=tuple(float(v) for v in lift))
        zeros = np.zeros((1, 2, 3), np.float32)
        self.line = scene_api.add_line_segments(f"{root}/line", points=zeros, colors=c, thickness=4.0 * thickness,
                                                thickness_units="screen", visible=False)
        self.rim = scene_api.add_line_segments(f"{root}/rim", points=np.zeros((self.RIM_SEGMENTS, 2, 3), np.float32),
                                               colors=c, thickness=2.5 * thickness, thickness_units="screen",
                                               visible=False)
        fan = [(0, i, i + 1) for i in range(1, self.RIM_SEGMENTS)] + [(0, self.RIM_SEGMENTS, 1)]
        self.fill = scene_api.add_mesh_simple(
            f"{root}/fill", np.zeros((self.RIM_SEGMENTS + 1, 3), np.float32), np.array(fan, np.uint32),
            color=c, opacity=0.16, side="double", flat_shading=True, cast_shadow=False,
            receive_shadow=False, visible=False)
        self.corner = np.array([cube, cube, cube])
        self.cube = scene_api.add_line_segments(f"{root}/all", points=_cube_edges(cube).astype(np.float32),
                                                colors=_faint(c), thickness=1.5, thickness_units="screen",
                                                visible=False)
        self.label = scene_api.add_label(f"{root}/label", title, position=(0.0, 0.0, 0.0),
                                         font_screen_scale=0.75, anchor=label_anchor, visible=False)
        self._drawn: tuple | None = None  # the basis on the page

    def update(self, basis: np.ndarray) -> None:
        """Draw the subspace spanned by the columns of `basis` (3, r), orthonormal; nothing to do
        when it is the basis drawn."""
        B = np.asarray(basis, dtype=float).reshape(3, -1)
        key = (B.shape, B.tobytes())
        if key == self._drawn:
            return
        r = B.shape[1]
        h = self.extent
        if r == 1:
            end = h * B[:, 0]
            end = end if end @ self._toward >= 0.0 else -end
            set_props(self.line, points=np.array([[-end, end]]))
            self.label.position = tuple(float(v) for v in 1.12 * end)
            self.label.text = f"{self.title}: a line"
        elif r == 2:
            rim = h * self._circle @ B.T  # (segments + 1, 3): origin + s * (cos t, sin t) columns
            set_props(self.rim, points=np.stack([rim[:-1], rim[1:]], axis=1))
            set_props(self.fill, vertices=np.vstack([np.zeros((1, 3)), rim[:-1]]))
            self.label.position = tuple(float(v) for v in 1.08 * rim[int(np.argmax(rim @ self._toward))])
            self.label.text = f"{self.title}: a plane"
        elif r >= 3:
            self.label.position = tuple(float(v) for v in self.corner * np.sign(self._toward) * 1.05)
            self.label.text = f"{self.title}: all of R³"
        self.line.visible = r == 1
        self.rim.visible = self.fill.visible = r == 2
        self.cube.visible = r >= 3
        self.label.visible = r >= 1
        self._drawn = key


class TwistSpaceView:
    """The paper's Figures 5 and 6: twist space (dx, dy, dphi) with the allowable subspace (the
    end-effector motions the constraints allow, range(J_t P_ap)), the essential subspace
    (range(E_p)) and dr, dr', dr''.

    The subspaces come from the analysis's orthonormal bases, not from wP_ap and wP_ep: eq. (17)'s
    wP_ap = J_t P_ap J_t^+ is not a projector when some joints do not move the end effector, so its
    image of a cube is not the allowable subspace. Vectors are scaled together to fit the inset; a
    dashed line from the tip of dr to the tips of dr' and dr'' shows what each changed (for dr'' it
    is perpendicular to the essential subspace: the essential part is kept).
    """

    SIZE = 0.32  # [m] half-size of the inset in the world view
    DASHES = 8  # dashes per connector

    def __init__(self, scene_api, origin, root: str = "/twist"):
        # An oblique view: the dx-dy plane nearly face-on like the main view (dx right, dy up, so dr
        # points the same way in both), dphi receding up and to the left. Rotation about x, then y.
        a, b = -0.41, -0.58
        qx = (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)
        qy = (math.cos(b / 2), 0.0, math.sin(b / 2), 0.0)
        self.group = scene_api.add_frame(root, show_axes=False, position=(origin[0], origin[1], 0.0),
                                         wxyz=_qmul(qy, qx))
        # The direction toward the camera (world +z) in inset coordinates: the last row of Ry(b) Rx(a).
        toward_camera = np.array([-math.sin(b), math.cos(b) * math.sin(a), math.cos(b) * math.cos(a)])
        s = self.SIZE
        axes = np.array([[[-s, 0, 0], [s, 0, 0]], [[0, -s, 0], [0, s, 0]], [[0, 0, -s], [0, 0, s]]])
        scene_api.add_line_segments(f"{root}/axes", points=axes, colors=P["axes"], thickness=1.5, thickness_units="screen")
        for text, pos in (("dx", (s * 1.1, 0, 0)), ("dy", (0, s * 1.1, 0)), ("dφ", (0, 0, s * 1.1))):
            scene_api.add_label(f"{root}/label_{text}", text, position=pos, font_screen_scale=0.8)
        scene_api.add_label(f"{root}/title", "twist space (Fig. 5, 6)", position=(0.0, -s * 1.45, 0.0),
                            anchor="top-center", font_screen_scale=0.8)
        self.infeasible = scene_api.add_label(f"{root}/infeasible", "✗ task infeasible: no dr''",
                                              position=(0.0, s * 1.35, 0.0), anchor="bottom-center",
                                              font_screen_scale=0.9, visible=False)
        self.infeasible_box = scene_api.add_line_segments(
            f"{root}/infeasible_box", points=_cube_edges(s * 1.05).astype(np.float32), colors=(200, 30, 30),
            thickness=2.0, thickness_units="screen", visible=False)
        self._drawn_feasible: bool | None = None
        # Labels at opposite corners, so two subspaces on one line (the peg) do not run into each
        # other: allowable to the lower right, essential to the upper left (the label_toward
        # directions are those screen directions in inset coordinates). The essential subspace is drawn thinner and on top of the allowable one.
        self.spaces = {
            "allowable_twist_basis": SubspaceView(scene_api, f"{root}/allowable", "allowable", "allowable_space",
                                                  s * 0.9, s * 0.8, label_toward=(0.84, -0.7, -0.9),
                                                  label_anchor="top-left", thickness=1.4),
            "essential_twist_basis": SubspaceView(scene_api, f"{root}/essential", "essential", "essential_space",
                                                  s * 0.9, s * 0.7, label_toward=(-0.84, 1.1, 0.1),
                                                  label_anchor="bottom-right", thickness=0.8,
                                                  lift=toward_camera * 0.01),
        }
        # dr widest, dr'' thinnest (as in the main view), each thinner one lifted toward the camera
        # past the wider ones' surface, so dr'' lying on dr shows both.
        self.arrows, self._widths = [], (0.011, 0.0075, 0.0045)
        for i, (width, (key, _, color)) in enumerate(zip(self._widths, VECTORS)):
            self.arrows.append(scene_api.add_arrows(
                f"{root}/{key}", points=np.zeros((1, 2, 3), np.float32), colors=_rgb(color),
                shaft_radius=width, head_radius=width * 2.4, head_length=width * 4.5,
                position=tuple(float(v) for v in toward_camera * 0.03 * i), visible=False))
        colors = np.array([_rgb(color) for _, _, color in VECTORS[1:]], dtype=np.uint8)
        self.connectors = scene_api.add_line_segments(
            f"{root}/connectors", points=np.zeros((2 * self.DASHES, 2, 3), np.float32),
            colors=np.repeat(colors, self.DASHES, axis=0)[:, None, :].repeat(2, axis=1),
            thickness=1.5, thickness_units="screen")
        dash = np.linspace(0.0, 1.0, 2 * self.DASHES + 1)[:-1].reshape(self.DASHES, 2)  # (dashes, 2)
        self._dash = dash[None, :, :, None]  # fractions along each connector
        self._drawn_vectors: bytes | None = None
        self._drawn_shown: tuple[bool, ...] | None = None  # which arrows are visible on the page

    def update(self, analysis: Analysis) -> None:
        for key, space in self.spaces.items():  # the bases change with q and settings, not with dr
            space.update(getattr(analysis, key))
        feasible = bool(analysis.checks.position_feasible)
        if feasible != self._drawn_feasible:
            self.infeasible.visible = self.infeasible_box.visible = not feasible
            self._drawn_feasible = feasible
            self._drawn_vectors = None
        V = np.array([getattr(analysis, key) for key, _, _ in VECTORS], dtype=float)  # (3 vectors, 3)
        if not feasible:
            V[2] = 0.0  # no dr'' in an infeasible task
        if V.tobytes() == self._drawn_vectors:
            return
        lengths = np.linalg.norm(V, axis=1)
        scale = self.SIZE / float(lengths.max()) if lengths.max() > MIN_ARROW else 0.0
        tips, lengths = V * scale, lengths * scale
        shown = tuple(bool(v) for v in lengths > 1e-4)  # a shorter arrow has no direction to show
        for arrow, tip, length, width, visible in zip(self.arrows, tips, lengths, self._widths, shown):
            if visible:  # a short arrow gets a smaller head, so it still shows a shaft and a direction
                head_length = min(width * 4.5, 0.4 * float(length))
                set_props(arrow, points=np.array([[[0.0, 0.0, 0.0], tip]], dtype=np.float32),
                          head_length=head_length, head_radius=min(width * 2.4, 0.55 * head_length))
        # Dashes from dr's tip to the tips of dr' and dr'' (points along the segment between two tips).
        ends = tips[1:, None, None, :]
        set_props(self.connectors, points=(tips[0] + (ends - tips[0]) * self._dash).reshape(-1, 2, 3))
        if shown != self._drawn_shown:
            for arrow, visible in zip(self.arrows, shown):
                arrow.visible = visible
            self._drawn_shown = shown
        self._drawn_vectors = V.tobytes()


class ScaleBar:
    """A 0.5 m scale bar with its label."""

    def __init__(self, scene_api, corner, length: float = 0.5, root: str = "/scale"):
        x, y = corner
        ticks = np.array([[[x, y, 0.05], [x + length, y, 0.05]],
                          [[x, y - 0.02, 0.05], [x, y + 0.02, 0.05]],
                          [[x + length, y - 0.02, 0.05], [x + length, y + 0.02, 0.05]]])
        scene_api.add_line_segments(f"{root}/bar", points=ticks, colors=(30, 30, 30), thickness=3.0, thickness_units="screen")
        scene_api.add_label(f"{root}/label", f"{length:g} m", position=(x + length / 2, y - 0.05, 0.05),
                            anchor="top-center", font_screen_scale=0.8)


class SceneLegend:
    """A legend drawn in the view (so screenshots and the HTML export carry it): swatch and words."""

    ENTRIES = (("dr", "dr requested (gizmo)"), ("dr_allowable", "dr' = J_t P_ap J_t+ dr, ghost after dθ'"),
               ("dr_filtered", "dr'' = J_t F_p J_t+ dr, ghost after dθ''"),
               ("allowable_space", "allowable subspace: range(J_t P_ap), inset"),
               ("essential_space", "essential subspace: range(E_p), inset"),
               ("active_joint", "● active joint"), ("virtual_joint", "○ ▭ passive virtual joints"),
               ("contact", "contact point"))

    def __init__(self, scene_api, corner, columns: int = 2, width: float = 1.2, root: str = "/legend"):
        x0, y0 = corner
        self.group = scene_api.add_frame(root, show_axes=False)
        segments, colors = [], []
        for i, (key, text) in enumerate(self.ENTRIES):
            row, col = i % math.ceil(len(self.ENTRIES) / columns), i // math.ceil(len(self.ENTRIES) / columns)
            x, y = x0 + col * width, y0 - row * 0.075
            segments.append([[x, y, 0.05], [x + 0.08, y, 0.05]])
            colors.append([_rgb(key), _rgb(key)])
            scene_api.add_label(f"{root}/{i}", text, position=(x + 0.11, y, 0.05), anchor="center-left",
                                font_screen_scale=0.8)
        scene_api.add_line_segments(f"{root}/swatches", points=np.array(segments, dtype=np.float32),
                                    colors=np.array(colors, dtype=np.uint8), thickness=6.0,
                                    thickness_units="screen")


def _cube_edges(h: float) -> np.ndarray:
    """The 12 edges of the cube [-h, h]^3 as (12, 2, 3) segments."""
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8)
             if np.count_nonzero(corners[i] != corners[j]) == 1]
    return np.array([[corners[i], corners[j]] for i, j in edges], dtype=float)


def _faint(color, amount: float = 0.55) -> tuple[int, int, int]:
    """The colour mixed `amount` of the way toward white (for the quiet 'all of R³' cube)."""
    return tuple(int(round(c + (255 - c) * amount)) for c in color)


def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


# ---------------------------------------------------------------------------------- lesson emphasis
FIGURE_NODES = {  # lesson.FIGURE_PARTS and arrows by name -> the scene nodes that draw them (regexes)
    "arm": r"^/mech/link/(?!.*/contact_\d)", "virtual_joints": r"^/mech/joint/",
    "contact": r"^/mech/env/feature_|/contact_\d+/", "ghost_allowable": r"^/ghost_allowable$",
    "ghost_filtered": r"^/ghost_filtered$", "allowable_motion": r"^/twist/allowable/",
    "essential_motion": r"^/twist/essential/", "twist_inset": r"^/twist/",
    "dr": r"^/vectors/(label_)?dr$|^/vectors/arcs$|^/twist/dr$",
    "dr_allowable": r"^/vectors/(label_)?dr_allowable$|^/vectors/arcs$|^/twist/dr_allowable$|^/twist/connectors$",
    "dr_filtered": r"^/vectors/(label_)?dr_filtered$|^/vectors/arcs$|^/twist/dr_filtered$|^/twist/connectors$",
}
DIM_OPACITY = 0.2  # a dimmed mesh's opacity (times its own)
DIM_TOWARD_WHITE = 0.8  # a dimmed arrow's or line's colour, this much of the way to white
_NEVER_DIMMED = re.compile(r"^/(legend|scale|lesson|light|WorldAxes)(/|$)")


class Emphasis:
    """A lesson step's emphasis: the scene nodes of the named figure parts drawn as usual, every other
    mesh, arrow and line set dimmed (meshes by opacity, arrows and lines by a faint colour; labels,
    the legend and the scale stay). Only what the views never change after building is touched."""

    def __init__(self, scene_api):
        self.scene_api = scene_api
        self._original: dict[str, tuple[object, str, object]] = {}  # name -> (handle, prop, value)

    def set(self, parts) -> None:
        """Emphasise `parts` (names of FIGURE_NODES; others are ignored) and dim the rest; None:
        everything as drawn."""
        patterns = [re.compile(FIGURE_NODES[p]) for p in (parts or ()) if p in FIGURE_NODES]
        nodes = dict(getattr(self.scene_api, "_handle_from_node_name", {}))  # viser 1.1.1's registry
        for name, (handle, prop, value) in list(self._original.items()):
            if nodes.get(name) is not handle:  # removed, or built again since (a scene change)
                del self._original[name]
        for name, handle in nodes.items():
            prop = _dim_prop(handle)
            if prop is None or _NEVER_DIMMED.match(name):
                continue
            dim = parts is not None and not any(p.search(name) for p in patterns)
            if name not in self._original:
                if not dim:
                    continue
                self._original[name] = (handle, prop, _copy(getattr(handle, prop)))
            original = self._original[name][2]
            if dim:
                value = ((1.0 if original is None else float(original)) * DIM_OPACITY if prop == "opacity"
                         else (np.asarray(original, float) + (255.0 - np.asarray(original, float))
                               * DIM_TOWARD_WHITE).astype(np.uint8))
            else:
                value = original
                del self._original[name]
            setattr(handle, prop, value)

    def dimmed(self) -> tuple[str, ...]:
        """The names of the nodes dimmed now."""
        return tuple(sorted(self._original))


def _dim_prop(handle) -> str | None:
    kind = type(handle).__name__
    if kind in ("MeshHandle", "BatchedMeshHandle"):
        return "opacity"
    if kind in ("ArrowsHandle", "LineSegmentsHandle"):
        return "colors"
    return None


def _copy(value):
    return value.copy() if isinstance(value, np.ndarray) else value


# ------------------------------------------------------------------------------ screen-space labels

LABEL_FONT_PX = 12.0  # [px] height of a label line on screen (the view's labels and the inset's)
LABEL_CHAR_PX = 7.2  # [px] width of one label character at LABEL_FONT_PX (0.6 em: generous for a sans-serif)
LABEL_PAD_PX = 3.0  # [px] empty space kept around each label
# Where a label goes around its anchor, in order of preference: (dx, dy) of the box's top-left corner
# in units of (box width, box height), screen y down: up-right, down-right, up-left, down-left,
# right, left, above, below.
_LABEL_SLOTS = ((0.0, -1.0), (0.0, 0.0), (-1.0, -1.0), (-1.0, 0.0), (0.0, -0.5), (-1.0, -0.5),
                (-0.5, -1.0), (-0.5, 0.0))


def label_size(text: str, font_px: float = LABEL_FONT_PX) -> tuple[float, float]:
    """Return a label's (width, height) on screen [px], estimated from its characters."""
    scale = font_px / LABEL_FONT_PX
    return (len(text) * LABEL_CHAR_PX * scale + 2 * LABEL_PAD_PX, font_px * 1.25 + 2 * LABEL_PAD_PX)


def place_labels(anchors, sizes, obstacles=(), bounds=None, gap: float = 4.0, rings: int = 12) -> list[tuple]:
    """Place labels next to their anchors so that no two boxes overlap and none covers an obstacle.

    Greedy, in the order given: each label tries the slots around its anchor (up-right first), `gap`
    px from it, then the same slots pushed out ring by ring (one label height further each ring), and
    takes the first box that overlaps no box placed before, no obstacle and stays inside `bounds`;
    when none is free it takes the box of least overlap. Screen pixels, y down.

    anchors: (n, 2) points [px]; sizes: (n, 2) widths and heights [px]; obstacles: boxes
    (x0, y0, x1, y1) [px]; bounds: a box the labels must stay inside, or None.
    Return the n boxes (x0, y0, x1, y1).

    >>> place_labels([(0, 0), (1, 1)], [(40, 16), (40, 16)])
    [(4.0, -20.0, 44.0, -4.0), (5.0, 5.0, 45.0, 21.0)]
    """
    placed: list[tuple] = []
    blocked = [tuple(float(v) for v in b) for b in obstacles]
    for (ax, ay), (w, h) in zip(anchors, sizes):
        ax, ay, w, h = float(ax), float(ay), float(w), float(h)
        best, best_cost = None, math.inf
        for ring in range(rings):
            reach = gap + ring * h
            for fx, fy in _LABEL_SLOTS:
                # the slot's box, moved away from the anchor by `reach` on the sides it leaves from
                x = ax + fx * w + (reach if fx == 0.0 else -reach if fx == -1.0 else 0.0)
                y = ay + fy * h + (reach if fy == 0.0 else -reach if fy == -1.0 else 0.0)
                box = (x, y, x + w, y + h)
                cost = sum(_overlap_area(box, other) for other in placed + blocked)
                if bounds is not None:
                    cost += w * h - _overlap_area(box, bounds)
                if cost < 1e-6 * w * h:  # free (up to rounding)
                    cost = 0.0
                if cost < best_cost:
                    best, best_cost = box, cost
                if cost == 0.0:
                    break
            if best_cost == 0.0:
                break
        placed.append(best)
    return placed


def _overlap_area(a, b) -> float:
    """The area common to boxes a and b, each (x0, y0, x1, y1)."""
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


# ------------------------------------------------------------------------- the twist-space inset (SVG)

def _svg_color(color) -> str:
    return "rgb({},{},{})".format(*color)


def _svg_text(text: str, box, color) -> str:
    """An SVG text element filling the label box (x0, y0, x1, y1) [px] (its baseline above the bottom)."""
    escaped = _escaped(text)
    return (f'<text x="{box[0] + LABEL_PAD_PX:.1f}" y="{box[3] - LABEL_PAD_PX - 3:.1f}" fill="{_svg_color(color)}" '
            f'data-label="{escaped}">{escaped}</text>')


@functools.lru_cache(maxsize=256)
def _escaped(text: str) -> str:
    return html.escape(text)  # the few label texts, escaped once each


class TwistSpaceInset:
    """The paper's Figures 5 and 6 as an SVG drawn in screen space (a panel beside the 3D view, never
    under the arm): twist space (dx, dy, dphi) in the oblique view of :class:`TwistSpaceView`, the
    allowable subspace range(J_t P_ap) and the essential subspace range(E_p) as a line, a disc or
    the whole space, and dr, dr', dr'' scaled together so the longest reaches the inset's edge.
    Every label keeps its size (SVG text in px) and is placed by :func:`place_labels`.

    ``svg(analysis)`` returns the markup; the parts that change only with q and settings (axes,
    subspaces) are kept from the last call, so a drag formats only the arrows and the labels.
    """

    WIDTH, HEIGHT = 280, 250  # [px]
    SCALE = 88.0  # [px] per inset unit (the axes run from -1 to 1)
    RIM = 48

    def __init__(self):
        a, b = -0.41, -0.58  # the 3D inset's rotation about x, then y
        ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
        Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
        R = Ry @ Rx
        # screen (px, y down) of an inset point p: centre + SCALE * (R p)_x, centre - SCALE * (R p)_y
        self._M = np.array([R[0], -R[1]]) * self.SCALE  # (2, 3)
        self._centre = np.array([self.WIDTH * 0.52, self.HEIGHT * 0.50])
        t = np.linspace(0.0, 2.0 * math.pi, self.RIM + 1)
        self._circle = np.stack([np.cos(t), np.sin(t)], axis=1)
        self._static_key = None
        self._static = ("", [], [])  # (markup, label requests, obstacle boxes)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Screen points [px] (n, 2) of inset points (n, 3)."""
        return np.asarray(points, float).reshape(-1, 3) @ self._M.T + self._centre

    def _path(self, points: np.ndarray, closed: bool = False) -> str:
        s = self.project(points)
        d = "M" + " L".join(f"{x:.1f},{y:.1f}" for x, y in s)
        return d + (" Z" if closed else "")

    def _subspace(self, basis: np.ndarray, color, title: str, toward, width: float):
        """Markup of one subspace and its label request (text, anchor px)."""
        B = np.asarray(basis, float).reshape(3, -1)
        r, c, h = B.shape[1], _svg_color(color), 0.9
        toward = np.asarray(toward, float)
        if r == 0:
            return "", None
        if r == 1:
            end = h * B[:, 0]
            end = end if end @ toward >= 0 else -end
            markup = f'<path d="{self._path(np.array([-end, end]))}" stroke="{c}" stroke-width="{3.2 * width:.1f}" fill="none"/>'
            return markup, (f"{title}: a line", self.project(end)[0])
        if r == 2:
            rim = h * self._circle @ B.T
            markup = (f'<path d="{self._path(rim[:-1], closed=True)}" stroke="{c}" stroke-width="{2 * width:.1f}" '
                      f'fill="{c}" fill-opacity="0.14"/>')
            return markup, (f"{title}: a plane", self.project(rim[int(np.argmax(rim @ toward))])[0])
        k = 0.8 if width > 1 else 0.7
        edges = _cube_edges(k)
        markup = "".join(f'<path d="{self._path(e)}" stroke="{c}" stroke-opacity="0.55" stroke-width="1.2" fill="none"/>'
                         for e in edges)
        corner = self.project(np.sign(toward) * k)[0]
        return markup, (f"{title}: all of R³", corner)

    def _static_part(self, analysis: Analysis):
        """The markup that depends on q and settings only (axes, subspaces, their labels placed,
        the title, the infeasible mark) and the boxes the arrows' labels must avoid."""
        feasible = bool(analysis.checks.position_feasible)
        key = (analysis.allowable_twist_basis.tobytes(), analysis.allowable_twist_basis.shape,
               analysis.essential_twist_basis.tobytes(), analysis.essential_twist_basis.shape, feasible)
        if key == self._static_key:
            return self._static
        parts, labels = [], []
        axes = np.array([[[-1, 0, 0], [1, 0, 0]], [[0, -1, 0], [0, 1, 0]], [[0, 0, -1], [0, 0, 1]]], float)
        for segment, text in zip(axes, ("dx", "dy", "dφ")):
            parts.append(f'<path d="{self._path(segment)}" stroke="{_svg_color(P["axes"])}" stroke-width="1.2"/>')
            labels.append((text, self.project(segment[1] * 1.04)[0]))
        for key_, color, title, toward, width in (
                ("allowable_twist_basis", P["allowable_space"], "allowable", (0.84, -0.7, -0.9), 1.4),
                ("essential_twist_basis", P["essential_space"], "essential", (-0.84, 1.1, 0.1), 0.8)):
            markup, label = self._subspace(getattr(analysis, key_), color, title, toward, width)
            parts.append(markup)
            if label is not None:
                labels.append(label)
        title = "twist space (Figs. 5, 6)"
        origin = self.project(np.zeros(3))[0]
        obstacles = [(4.0, self.HEIGHT - 18.0, 4.0 + label_size(title, 11)[0], self.HEIGHT - 2.0),
                     (origin[0] - 4, origin[1] - 4, origin[0] + 4, origin[1] + 4)]
        if not feasible:
            obstacles.append((0.0, 0.0, self.WIDTH, 20.0))
        boxes = place_labels([at for _, at in labels], [label_size(t, 11) for t, _ in labels],
                             obstacles=obstacles, bounds=(0.0, 0.0, self.WIDTH, self.HEIGHT))
        parts += [_svg_text(text, box, P["axes"]) for (text, _), box in zip(labels, boxes)]
        parts.append(f'<text x="{obstacles[0][0] + LABEL_PAD_PX:.1f}" y="{obstacles[0][3] - 4:.1f}" fill="#555">{title}</text>')
        if not feasible:
            parts.append('<rect x="1" y="1" width="{}" height="{}" fill="none" stroke="rgb(200,30,30)" '
                         'stroke-width="2"/>'.format(self.WIDTH - 2, self.HEIGHT - 2)
                         + '<text x="8" y="15" fill="rgb(200,30,30)" font-weight="600">✗ infeasible: no dr\'\' (see Checks)</text>')
        self._static_key, self._static = key, ("".join(parts), obstacles + boxes)
        return self._static

    def svg(self, analysis: Analysis) -> str:
        """Return the inset's SVG markup for `analysis` (dr'' hidden and the box marked red when the
        task is infeasible)."""
        static, taken = self._static_part(analysis)
        feasible = bool(analysis.checks.position_feasible)
        # On Python floats: a drag redraws this 20 times a second (numpy's per-call cost dominated).
        vectors = [[float(c) for c in getattr(analysis, key)] for key, _, _ in VECTORS]
        if not feasible:
            vectors[2] = [0.0, 0.0, 0.0]
        lengths = [math.sqrt(x * x + y * y + z * z) for x, y, z in vectors]
        scale = 1.0 / max(lengths) if max(lengths) > MIN_ARROW else 0.0
        (m00, m01, m02), (m10, m11, m12) = self._M.tolist()
        ox, oy = (float(c) for c in self._centre)
        tips = [(ox + scale * (m00 * x + m01 * y + m02 * z), oy + scale * (m10 * x + m11 * y + m12 * z))
                for x, y, z in vectors]
        parts, arrow_labels, shown = [], {}, set()
        for (key, text, color), (tx, ty), length, width in zip(VECTORS, tips, lengths, (4.0, 3.0, 2.0)):
            dx, dy = tx - ox, ty - oy
            n = math.hypot(dx, dy)
            if length * scale <= 1e-3 or n < 1.0:  # no direction to show (or seen end-on: a dot)
                continue
            shown.add(key)
            c = _svg_color(P[color])
            ux, uy = dx / n, dy / n
            head = min(11.0, 0.5 * n)
            bx, by = tx - ux * head, ty - uy * head
            sx, sy = -uy * head * 0.45, ux * head * 0.45
            parts.append(f'<line x1="{ox:.1f}" y1="{oy:.1f}" x2="{bx:.1f}" y2="{by:.1f}" '
                         f'stroke="{c}" stroke-width="{width:.1f}"/>'
                         f'<path d="M{tx:.1f},{ty:.1f} L{bx + sx:.1f},{by + sy:.1f} '
                         f'L{bx - sx:.1f},{by - sy:.1f} Z" fill="{c}"/>')
            near = next((k for k, (_, at) in arrow_labels.items() if math.dist(at, (tx, ty)) < 6.0), None)
            if near is None:
                arrow_labels[key] = ([text], (tx, ty))
            else:
                arrow_labels[near][0].append(text)
        for (key, _, color), tip in zip(VECTORS[1:], tips[1:]):  # dashes from dr's tip to dr' and dr''
            if key in shown and "dr" in shown:
                parts.append(f'<line x1="{tips[0][0]:.1f}" y1="{tips[0][1]:.1f}" x2="{tip[0]:.1f}" y2="{tip[1]:.1f}" '
                             f'stroke="{_svg_color(P[color])}" stroke-width="1.2" stroke-dasharray="3 3"/>')
        # The arrows' labels, around the labels of the axes and subspaces placed with them.
        requests = [(" = ".join(texts), at, P[key]) for key, (texts, at) in arrow_labels.items()]
        boxes = place_labels([at for _, at, _ in requests], [label_size(t, 11) for t, _, _ in requests],
                             obstacles=taken, bounds=(0.0, 0.0, self.WIDTH, self.HEIGHT))
        texts = [_svg_text(text, box, color) for (text, _, color), box in zip(requests, boxes)]
        return (f'<svg class="hv-inset" data-inset data-feasible="{str(feasible).lower()}" width="{self.WIDTH}" '
                f'height="{self.HEIGHT}" viewBox="0 0 {self.WIDTH} {self.HEIGHT}" '
                'font-family="system-ui, sans-serif" font-size="11" xmlns="http://www.w3.org/2000/svg">'
                f'{static}{"".join(parts)}{"".join(texts)}</svg>')
