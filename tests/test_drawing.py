"""The view's screen-space geometry (no browser): the label placer, the twist-space inset's SVG
(every label inside it and none overlapping another, dr'' absent from an infeasible task), the
arrows' labels at any zoom, and the run's plots naming task-frame columns."""

from __future__ import annotations

import itertools
import re
import types

import numpy as np
import pytest

from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz.ui import drawing

SCENES = ("jig_hand", "peg_in_hole", "two_robot_grasp")


def _overlap(a, b) -> float:
    """The overlap of boxes (x0, y0, x1, y1) as its smaller side (0 when apart), written here anew."""
    dx = min(a[2], b[2]) - max(a[0], b[0])
    dy = min(a[3], b[3]) - max(a[1], b[1])
    return max(0.0, min(dx, dy))


def test_crowded_labels_get_boxes_that_overlap_nothing_and_stay_near_their_anchors():
    rng = np.random.default_rng(3)
    for trial in range(40):
        n = int(rng.integers(2, 9))
        anchors = rng.uniform(100, 160, size=(n, 2))  # all within 60 px: they would collide in place
        sizes = np.column_stack([rng.uniform(20, 90, n), np.full(n, 18.0)])
        obstacle = (120.0, 120.0, 140.0, 140.0)
        boxes = drawing.place_labels(anchors, sizes, obstacles=[obstacle], bounds=(0, 0, 400, 400))
        for (i, a), (j, b) in itertools.combinations(enumerate(boxes), 2):
            assert _overlap(a, b) < 1e-9, (trial, i, j, a, b)
        for box, anchor, size in zip(boxes, anchors, sizes):
            assert _overlap(box, obstacle) < 1e-9
            assert np.allclose([box[2] - box[0], box[3] - box[1]], size)
            assert 0 <= box[0] and box[2] <= 400 and 0 <= box[1] and box[3] <= 400
            # near its anchor: the nearest point of the box within a few label heights
            nearest = np.clip(anchor, [box[0], box[1]], [box[2], box[3]])
            assert np.linalg.norm(nearest - anchor) < 8 * size[1], (trial, box, anchor)


def test_a_free_label_sits_just_above_right_of_its_anchor():
    (box,) = drawing.place_labels([(50.0, 50.0)], [(30.0, 15.0)], gap=4.0)
    assert box == (54.0, 31.0, 84.0, 46.0)


def test_a_label_with_no_free_room_takes_the_box_of_least_overlap():
    walls = [(-500, -500, 500, 500)]  # everything is blocked
    (box,) = drawing.place_labels([(0.0, 0.0)], [(10.0, 10.0)], obstacles=walls, rings=2)
    assert box[2] - box[0] == 10.0  # still placed, with its size


def _texts(svg: str) -> list[tuple[float, float, str]]:
    return [(float(x), float(y), text) for x, y, text in re.findall(r'<text x="([-\d.]+)" y="([-\d.]+)"[^>]*>([^<]*)<', svg)]


@pytest.mark.parametrize("scene_id", SCENES)
@pytest.mark.parametrize("dr", [(0.1, 0.05, 0.0), (0.0, 1e-4, 0.0), (-0.2, 0.1, 0.8)])
def test_the_insets_labels_lie_inside_it_and_never_overlap(scene_id, dr):
    scene = load_scene(scene_id)
    mechanism = Mechanism(scene)
    for position in (scene.essential_position, ("x", "y", "phi"), ("y",)):
        analysis = analyze(mechanism, mechanism.q_start, np.array(dr),
                           Settings.from_scene(scene).with_names(scene, position=position))
        inset = drawing.TwistSpaceInset()
        svg = inset.svg(analysis)
        assert svg.startswith("<svg") and svg.endswith("</svg>")
        boxes = []
        for x, baseline, text in _texts(svg):
            # the text's box from its baseline, at 11 px: a sans-serif character is about 0.55 em wide on average
            width = 0.58 * 11 * len(text.replace("&#x27;", "'"))
            box = (x, baseline - 11, x + width, baseline + 3)
            assert -0.5 <= box[0] and box[2] <= inset.WIDTH + 0.5 and 0 <= box[1] and box[3] <= inset.HEIGHT, (text, box)
            boxes.append((text, box))
        for (ta, a), (tb, b) in itertools.combinations(boxes, 2):
            assert _overlap(a, b) < 0.5, (scene_id, position, ta, tb, a, b)


def test_the_inset_of_an_infeasible_task_has_no_dr_filtered_and_says_so():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene).with_names(scene, position=("x", "y", "phi"))
    analysis = analyze(mechanism, mechanism.q_start, np.array([0.1, 0.05, 0.0]), settings)
    assert not analysis.checks.position_feasible
    svg = drawing.TwistSpaceInset().svg(analysis)
    labels = [text.replace("&#x27;", "'") for _, _, text in _texts(svg)]
    assert 'data-feasible="false"' in svg and any("infeasible" in t for t in labels)
    assert not any("dr''" in t for t in labels if "infeasible" not in t), labels


def test_the_insets_arrows_point_where_the_vectors_do_in_its_projection():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    analysis = analyze(mechanism, mechanism.q_start, np.array([0.1, 0.0, 0.0]), Settings.from_scene(scene))
    inset = drawing.TwistSpaceInset()
    svg = inset.svg(analysis)
    origin = inset.project(np.zeros(3))[0]
    tip = inset.project(np.array([1.0, 0.0, 0.0]))[0]  # dr is the longest: drawn at unit length
    heads = re.findall(r'<path d="M([-\d.]+),([-\d.]+) L[^"]*Z" fill="rgb\(200,30,140\)"', svg)
    assert heads, "dr's arrowhead"
    assert np.allclose([float(v) for v in heads[0]], tip, atol=0.1)
    assert tip[0] > origin[0] + 50, "dx points to the right, as in the main view"


class _Node:
    def __init__(self):
        self.visible, self.text, self.position = True, "", (0.0, 0.0, 0.0)


class _Api:
    """A scene API that records each label's text and position (other nodes' props are not read)."""

    def __init__(self):
        self.labels = {}

    def add_arrows(self, name, **_):
        return _Node()

    def add_line_segments(self, name, **_):
        return _Node()

    def add_label(self, name, text, **_):
        self.labels[name] = _Node()
        self.labels[name].text = text
        return self.labels[name]


def test_the_run_targets_label_never_sits_on_the_gizmos_handles():
    api = _Api()
    target = drawing.RunTarget(api)
    (label,) = api.labels.values()
    for ppm in (60.0, 300.0, 1200.0):
        for angle in np.linspace(-np.pi, np.pi, 9):
            target.ppm = ppm
            target.update((0.0, 0.0), (0.4, 0.3), float(angle))
            x, y = label.position[0] * ppm, -label.position[1] * ppm
            box = (x, y, x + 0.58 * 10.8 * len("target"), y + 13.0)
            # the handles: segments from the target along the gizmo's x and y axes, sampled on screen
            for axis in (angle, angle + np.pi / 2):
                for t in np.linspace(0.0, drawing.GIZMO_SCALE, 40):
                    px, py = (0.4 + t * np.cos(axis)) * ppm, -(0.3 + t * np.sin(axis)) * ppm
                    assert not (box[0] < px < box[2] and box[1] < py < box[3]), (ppm, angle, box, px, py)
            # nor on the plane handle between them (a quarter of the handles' length out, on the diagonal)
            diagonal = angle + np.pi / 4
            px, py = (0.4 + 0.3 * drawing.GIZMO_SCALE * np.cos(diagonal)) * ppm, -(0.3 + 0.3 * drawing.GIZMO_SCALE * np.sin(diagonal)) * ppm
            assert not (box[0] < px < box[2] and box[1] < py < box[3]), (ppm, angle, box, "the plane handle")


def test_the_arrows_labels_never_overlap_at_any_zoom():
    Api = _Api
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    api = Api()
    arrows = drawing.VectorArrows(api)
    for dr in ((0.05, 0.05, 0.0), (0.3, 0.0, 0.0), (0.01, 0.012, 0.0)):
        analysis = analyze(mechanism, mechanism.q_start, np.array(dr), Settings.from_scene(scene))
        for ppm in (40.0, 120.0, 300.0, 1500.0):
            arrows.set_view(ppm)
            arrows.update(analysis)
            boxes = []
            for node in api.labels.values():
                if node.visible:
                    x, y = node.position[0] * ppm, -node.position[1] * ppm  # its top-left corner on screen
                    boxes.append((x, y, x + 0.62 * 10.8 * len(node.text), y + 13.0))
            assert boxes
            for a, b in itertools.combinations(boxes, 2):
                assert _overlap(a, b) < 0.5, (dr, ppm, a, b)


def test_the_runs_plots_name_task_frame_columns_by_their_names():
    from hybridviz.ui.simulation import SimulationPanel

    scene = load_scene("tests/scenes/inclined_surface.toml")
    directions = scene.position_directions()
    slanted = [name for name, d in directions.items() if "." in name and abs(d[0]) not in (0.0, 1.0)]
    assert slanted, "the inclined surface has task-frame axes off the world axes"
    force = [name for name, d in scene.force_directions().items() if name.endswith("normal")]
    settings = Settings.from_scene(scene).with_names(scene, position=(slanted[0],), force=tuple(force))
    session = types.SimpleNamespace(scene=scene, mechanism=Mechanism(scene))
    names = [name for _, series, _ in SimulationPanel._series_of(session, settings) for name in series]
    assert f"{slanted[0]} error [mm]" in names, names
    assert any(name.startswith(force[0]) for name in names), names
    assert not any("(" in name.split("[")[0] for name in names), names
