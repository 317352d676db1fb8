"""The essential-variable checkboxes offer a scene's task frames (its features' own axes) next to the
world axes, and rebuild them when the scene changes. Driven through a stand-in for viser's GUI API
(the browser tests drive the real one)."""

from contextlib import nullcontext
from pathlib import Path

import numpy as np

from hybridviz.analysis import Settings
from hybridviz.scene import load_scene
from hybridviz.ui.panels import EssentialToggles

HERE = Path(__file__).resolve().parent / "scenes"


class _Box:
    def __init__(self, gui, label, value):
        self.gui, self.label, self.value, self.callbacks = gui, label, value, []

    def on_update(self, callback):
        self.callbacks.append(callback)

    def remove(self):
        self.gui.boxes.remove(self)


class _Gui:
    """The three calls EssentialToggles makes: add_folder (a context), add_checkbox, and remove."""

    def __init__(self):
        self.boxes = []

    def add_folder(self, label, order):
        return nullcontext()

    def add_checkbox(self, label, initial_value):
        box = _Box(self, label, initial_value)
        self.boxes.append(box)
        return box


def test_axes_along_world_axes_have_no_box_of_their_own():
    """The jig hand's surface and the peg's hole lie along world axes: their boxes are x, y, fx...;
    a direction named by its feature is ticked on the world box along it."""
    gui = _Gui()
    jig = load_scene("jig_hand")
    toggles = EssentialToggles(gui, jig, lambda: None, order=1.0)
    assert [b.label for b in gui.boxes] == ["x", "y", "phi", "fx", "fy", "mz"]
    peg = load_scene("peg_in_hole")
    toggles.build_force(peg)
    assert [b.label for b in gui.boxes] == ["x", "y", "phi", "fx", "fy", "mz"]
    toggles.show(("hole.axis",), ("lateral", "mz"))  # the hole's axis is -y, its lateral +x
    assert toggles.names() == (("y",), ("fx", "mz"))


def test_task_frame_toggles_follow_the_scene_and_give_its_columns():
    gui, changes = _Gui(), []
    hole = load_scene(HERE / "inclined_hole.toml")
    toggles = EssentialToggles(gui, hole, lambda: changes.append(1), order=1.0)
    labels = [b.label for b in gui.boxes]
    assert labels == ["x", "y", "phi", "hole.axis", "hole.lateral", "fx", "fy", "mz", "axis", "lateral"]
    assert toggles.names() == (("hole.axis",), ("mz", "lateral"))  # in the order of the boxes
    position, force = toggles.names()
    settings = Settings.from_scene(hole).with_names(hole, position=position, force=force)
    d = hole.feature("hole").direction
    np.testing.assert_allclose(settings.essential_position, [(d[0], d[1], 0.0)])
    np.testing.assert_allclose(settings.essential_force, [(0.0, 0.0, 1.0), (-d[1], d[0], 0.0)])
    next(b for b in gui.boxes if b.label == "x").callbacks[0](None)
    assert changes == [1]

    slope = load_scene(HERE / "inclined_surface.toml")
    toggles.build_force(slope)
    assert [b.label for b in gui.boxes] == ["x", "y", "phi", "slope.tangent", "slope.normal", "fx", "fy", "mz",
                                            "tangent", "normal"]
    assert toggles.names() == (("slope.tangent", "slope.normal"), ("normal",))
