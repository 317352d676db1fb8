"""Scene files: discovery, the shipped scenes, and one clear message for each kind of mistake."""

from pathlib import Path

import pytest

from hybridviz.errors import SceneError
from hybridviz.scene import discover, load_scene, parse_scene

JIG = Path(load_scene("jig_hand").source).read_text()


def test_shipped_scenes_are_discovered_and_load():
    found = discover()
    assert {"jig_hand", "peg_in_hole", "two_robot_grasp"} <= set(found)
    for scene_id in found:
        scene = load_scene(scene_id)
        assert scene.id == scene_id and scene.title and scene.contacts


def test_a_new_file_in_the_scenes_folder_is_discovered(tmp_path):
    (tmp_path / "my_scene.toml").write_text(JIG.replace('title = "Jig hand on a surface"', 'title = "Mine"'))
    assert list(discover(tmp_path)) == ["my_scene"]
    assert load_scene("my_scene", tmp_path).title == "Mine"


@pytest.mark.parametrize("change, message", [
    (("length = 1.0", "length = -1.0"), "robots[0].links[0].length': expected a number > 0"),
    (("length = 1.0", 'length = "long"'), "robots[0].links[0].length': expected a finite number"),
    (('feature = "surface"', 'feature = "floor"'), "contacts[0].feature'"),
    (('essential_position = ["x", "y"]', 'essential_position = ["x", "z"]'), "unknown axis 'z'"),
    (("contact_force = [0.0, -20.0, 0.0]", "contact_force = [0.0, -20.0]"), "contact_force': expected a list of 3"),
    (('type = "surface"', 'type = "glue"'), "expected one of surface, hole, grasp"),
    (('link = "wrist"\npoint = [0.5, 0.0]', 'link = "hand"\npoint = [0.5, 0.0]'), "has no link 'hand'"),
    (("duration = 3.0", "duration = 3.0\nspeed = 2"), "task.speed': unknown field"),
    (("[task]", "[task\n"), "not valid TOML"),
])
def test_broken_scene_gets_one_message_naming_file_and_field(change, message):
    old, new = change
    assert old in JIG
    with pytest.raises(SceneError) as info:
        parse_scene(JIG.replace(old, new, 1), "broken", source="scenes/broken.toml")
    text = str(info.value)
    assert text.startswith("scenes/broken.toml: ")
    assert message in text
    assert "\n" not in text


def test_unknown_scene_lists_the_known_ones():
    with pytest.raises(SceneError, match="unknown scene 'nope': the scenes are .*jig_hand"):
        load_scene("nope")


def test_a_bad_waypoint_is_named_by_its_index():
    text = JIG.replace("waypoints = [[0.3, 0.0, 0.0]]", "waypoints = [[0.3, 0.0]]")
    with pytest.raises(SceneError, match=r"field 'task.waypoints\[0\]': expected a list of 3 finite numbers"):
        parse_scene(text, "broken", source="broken.toml")
