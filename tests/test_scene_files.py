"""The scene files of tests/scenes/, one per analysis or validation failure found in issues 18 and 20,
each with its expected outcome: it loads and analyses as computed here, or it is refused in one line
that names the file and the field."""

import math
from pathlib import Path

import numpy as np
import pytest

from hybridviz.analysis import Settings, analyze
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene

HERE = Path(__file__).resolve().parent / "scenes"

REFUSED = {
    "peg_outside_hole": "field 'contacts[0].at': the peg's point starts 0.29 m outside the mouth of hole 'hole'",
    "peg_below_hole_bottom": "field 'contacts[0].at': the peg's point starts 0.25 m along the axis of hole "
                             "'hole', below its bottom",
    "hole_axis_mismatch": "field 'robots[0].links[2].q': closing the loops turns joint 'wrist' by 2.1 rad "
                          "(120 degrees) from the file's value, more than closure_limit = 0.2 rad",
    "two_link_arm_three_essentials": "field 'defaults.essential_position': 3 essential motions (x, y, phi), but "
                                     "the joints between the base and the end effector give it only 2",
    "dependent_essential_defaults": "field 'defaults.essential_position': 'x' is listed twice; list each "
                                    "essential direction once",
    "impossible_default_task": "field 'defaults.essential_position': the default task is impossible at the start: "
                               "3 essential motions (x, y, phi) but the constraint leaves only 2",
    "latin1_title": "not UTF-8 text (byte 0xe0 at line 2, column 37)",
}
LOADS = ("inclined_hole", "inclined_surface", "two_link_arm_holds_bar")
SIMULATED = ("arm4_hole", "arm4_jig", "arm2_surface", "two_robots_3_2", "braced_peg", "rising_table",
             "friction_table", "infeasible_default")  # their outcomes are in tests/test_every_scene.py
LOCKSTEPPED = ("arm4_passive_wrist_peg", "moving_hole_arm3", "crank1_held", "arm7_inclined_jig", "arm6_three_contacts",
               "two_arms7_two_tables", "arm3_stretched_start")  # the fast path's: outcomes in tests/test_fast_path.py


def test_every_file_has_an_expected_outcome():
    # (the audit's scenes, audit_*.toml, have theirs in tests/test_audit_scenes.py)
    assert {p.stem for p in HERE.glob("*.toml") if not p.stem.startswith("audit_")} == \
        set(REFUSED) | set(LOADS) | set(SIMULATED) | set(LOCKSTEPPED)


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_refused_with_one_line_naming_the_file_and_the_field(name):
    path = HERE / f"{name}.toml"
    with pytest.raises(HybridvizError) as info:
        Mechanism(load_scene(path))
    text = str(info.value)
    assert text.startswith(f"{path}: {REFUSED[name]}"), text
    assert "\n" not in text


def _axis(scene, name):
    return np.array(scene.feature(name).direction)


def test_inclined_hole_in_its_own_frame():
    """Essential: motion along the hole's axis; lateral force and moment. dr'' is dr along the axis."""
    scene = load_scene(HERE / "inclined_hole.toml")
    mech = Mechanism(scene)
    a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
    assert a.checks.position_feasible and a.checks.force_feasible, a.checks.verdict
    assert a.position_names == ("hole.axis",) and a.force_names == ("lateral", "mz")
    d = _axis(scene, "hole")
    assert math.isclose(math.degrees(math.atan2(d[1], d[0])), -68.75, abs_tol=0.01)
    axis = np.array([d[0], d[1], 0.0])
    np.testing.assert_allclose(a.E_p[:, 0], axis, atol=1e-15)
    np.testing.assert_allclose(a.dr_filtered, axis * (axis @ a.dr), atol=1e-12)
    np.testing.assert_allclose(a.wF_p, np.outer(axis, axis), atol=1e-10)  # Raibert and Craig's I - S
    lateral = np.array([-d[1], d[0], 0.0])
    np.testing.assert_allclose(a.E_f.T, [lateral, [0.0, 0.0, 1.0]], atol=1e-15)


def test_inclined_surface_in_its_own_frame():
    """Essential: along and across the slope, and the force along its normal, kept by dr'' and F_f."""
    scene = load_scene(HERE / "inclined_surface.toml")
    mech = Mechanism(scene)
    a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
    assert a.checks.position_feasible and a.checks.force_feasible, a.checks.verdict
    d = _axis(scene, "slope")
    tangent, normal = np.array([d[0], d[1], 0.0]), np.array([-d[1], d[0], 0.0])
    for e in (tangent, normal):
        assert math.isclose(e @ a.dr_filtered, e @ a.dr, abs_tol=1e-12)
    assert abs(a.dr_filtered @ np.array([0.0, 0.0, 1.0]) - a.dr[2]) > 1e-4, "phi is arbitrary here"
    J_t, J_c = mech.jacobians(mech.q_start)
    f_made = np.linalg.lstsq(J_c.T, a.tau_filtered, rcond=None)[0]
    assert math.isclose(normal @ f_made, normal @ np.array(scene.contact_force), rel_tol=1e-9)
    assert math.isclose(normal @ np.array(scene.contact_force), -20.0, rel_tol=1e-12)


def test_closure_limit_is_a_scene_field_with_a_default_of_0_2_rad():
    """The jig hand's shoulder written 0.3 rad off lifts the foot 0.39 m: closing the loop turns the
    shoulder by 0.24 rad, more than 0.2, and the file is refused; with closure_limit = 0.6 it loads,
    closed, as the teacher asked."""
    from hybridviz.scene import parse_scene

    text = Path(load_scene("jig_hand").source).read_text().replace("q = 1.095", "q = 1.4")
    with pytest.raises(HybridvizError) as info:
        Mechanism(parse_scene(text, "jig", source="jig.toml"))
    assert str(info.value) == (
        "jig.toml: field 'robots[0].links[0].q': closing the loops turns joint 'shoulder' by -0.243 rad "
        "(-14 degrees) from the file's value, more than closure_limit = 0.2 rad: at the file's angles contact "
        "'foot' is 0.39 m from the surface; put the joints where the contacts close (or raise closure_limit)")
    loose = Mechanism(parse_scene("closure_limit = 0.6\n" + text, "jig", source="jig.toml"))
    assert np.max(np.abs(loose.closure_residual(loose.q_start))) < 1e-10
