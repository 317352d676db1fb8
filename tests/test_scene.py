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
    (("length = 1.0", "length = -1.0"), "robots[0].links[0].length': expected a number >= 0.001 m"),
    (("length = 1.0", 'length = "long"'), "robots[0].links[0].length': expected a finite number"),
    (('feature = "surface"', 'feature = "floor"'), "contacts[0].feature'"),
    (('essential_position = ["x", "y"]', 'essential_position = ["x", "z"]'), "unknown axis 'z'"),
    (("contact_force = [0.0, -20.0, 0.0]", "contact_force = [0.0, -20.0]"), "contact_force': expected a list of 3"),
    (('type = "surface"', 'type = "glue"'), "expected one of surface, hole, grasp"),
    (('link = "wrist"\npoint = [0.5, 0.0]', 'link = "hand"\npoint = [0.5, 0.0]'), "has no link 'hand'"),
    (("duration = 3.0", "duration = 3.0\nspeed = 2"), "task.speed': unknown field"),
    (("[task]", "[task\n"), "not valid TOML"),
    # Issue 20: numbers that overflowed, hung or aborted the plant are refused with the field named.
    (("length = 1.0", "length = 1e300"), "robots[0].links[0].length': expected a number <= 100 m"),
    (("length = 1.0", "length = " + "9" * 400), "robots[0].links[0].length': expected a finite number"),
    (("contact_force = [0.0, -20.0, 0.0]", "contact_force = [0.0, -1e300, 0.0]"),
     "defaults.contact_force': expected numbers between -100000 and 100000"),
    (("settle = 0.5", "settle = 0.5\n[control]\niterations = 0"), "control.iterations': expected a number >= 1"),
    (("settle = 0.5", "settle = 0.5\n[control]\niterations = 1e9"), "control.iterations': expected an integer"),
    (("settle = 0.5", "settle = 0.5\n[control]\niterations = 1000000000"),
     "control.iterations': expected a number <= 1000"),
    (("settle = 0.5", "settle = 0.5\n[control]\nkf = 1.0"), "control.kf': expected a number < 1"),
    (('title = "Jig hand on a surface"', 'title = "Jig hand on a surface"\ndt = 1e-12'),
     "field 'dt': expected a number >= 0.0001 s"),
    (("q = 1.095", "q = 62.7"), "robots[0].links[0].q': expected an angle in radians"),
    (("dr = [0.02, 0.01, 0.0]", "dr = [[[[[[1]]]]]]"), "defaults.dr': expected a list of 3 finite numbers"),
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


def test_a_task_of_too_many_steps_is_refused():
    text = JIG.replace('title = "Jig hand on a surface"', 'title = "Jig"\ndt = 0.0001').replace(
        "duration = 3.0", "duration = 600.0")
    with pytest.raises(SceneError, match="field 'task.duration': 600 s at dt = 0.0001 s is 6e"):
        parse_scene(text, "x", source="x.toml")


def test_nesting_too_deep_for_the_toml_parser_is_one_line():
    text = JIG.replace("dr = [0.02, 0.01, 0.0]", "dr = " + "[" * 5000 + "]" * 5000)
    with pytest.raises(SceneError, match=r"^x.toml: not valid TOML \(arrays or tables nested too deeply\)$"):
        parse_scene(text, "x", source="x.toml")


def test_an_integer_of_thousands_of_digits_is_one_line():
    with pytest.raises(SceneError, match="^x.toml: not valid TOML"):
        parse_scene(JIG.replace("length = 1.0", "length = " + "9" * 5000), "x", source="x.toml")


def test_a_latin1_file_is_refused_with_where_it_is_not_utf8(tmp_path):
    path = tmp_path / "latin.toml"
    path.write_bytes(JIG.replace("Jig hand on a surface", "Main gabarit à surface").encode("latin-1"))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert str(info.value) == (f"{path}: not UTF-8 text (byte 0xe0 at line 4, column 23): save the file as "
                               "UTF-8 (a Latin-1 editor writes accents this way)")


def test_a_utf8_file_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + JIG.replace("Jig hand on a surface", "Main gabarit à surface").encode())
    assert load_scene(path).title == "Main gabarit à surface"


def test_unreadable_paths_are_one_line(tmp_path):
    with pytest.raises(SceneError, match="cannot read the file"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(SceneError, match="cannot read the file"):
        load_scene(str(tmp_path / "nul\x00.toml"))
    big = tmp_path / "big.toml"
    big.write_text(JIG + "#" * 1_100_000)
    with pytest.raises(SceneError, match="larger than 1000 kB"):
        load_scene(big)


def test_unknown_scene_lists_the_known_ones():
    with pytest.raises(SceneError, match="unknown scene 'nope': the scenes are .*jig_hand"):
        load_scene("nope")


def test_a_bad_waypoint_is_named_by_its_index():
    text = JIG.replace("waypoints = [[0.3, 0.0, 0.0]]", "waypoints = [[0.3, 0.0]]")
    with pytest.raises(SceneError, match=r"field 'task.waypoints\[0\]': expected a list of 3 finite numbers"):
        parse_scene(text, "broken", source="broken.toml")


def test_an_essential_direction_listed_twice_is_named_as_such_and_a_dependent_one_as_a_combination():
    """'x' listed twice was reported as "'x' is a combination of 'x'"; a direction that is another's
    in a feature's frame (a horizontal surface's tangent is x) is the combination."""
    from hybridviz.errors import SceneError
    from hybridviz.scene import SCENES_DIR, parse_scene

    text = (SCENES_DIR / "jig_hand.toml").read_text()
    for listed, says in (('["x", "x"]', "'x' is listed twice; list each essential direction once"),
                         ('["x", "surface.tangent"]', "'surface.tangent' is a combination of 'x'")):
        changed = text.replace('essential_position = ["x", "y"]', f"essential_position = {listed}")
        assert changed != text
        with pytest.raises(SceneError) as info:
            parse_scene(changed, "jig", source="jig.toml")
        assert str(info.value).startswith("jig.toml: field 'defaults.essential_position': ") and says in str(info.value)
