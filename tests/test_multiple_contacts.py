"""Two contacts on one arm (the paper's "robot constrained both by a jig hand and at the end effector")."""

import numpy as np
import pytest

from hybridviz import method, snapshot
from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import parse_scene

BRACED_PEG = """
title = "Braced peg"
[[robots]]
name = "arm"
links = [
    { name = "j1", length = 1.0, mass = 2.0, q = 1.1 },
    { name = "j2", length = 0.8, mass = 1.5, q = -1.9 },
    { name = "j3", length = 0.5, mass = 1.0, q = 0.8 },
    { name = "j4", length = 0.3, mass = 0.5, q = -1.57 },
]
[end_effector]
robot = "arm"
[[features]]
name = "surface"
type = "line"
point = [0.0, 0.0]
direction = [1.0, 0.0]
[[features]]
name = "hole"
type = "hole"
point = [1.46, 0.05]
direction = [0.0, -1.0]
[[contacts]]
name = "foot"
type = "surface"
feature = "surface"
at = { robot = "arm", link = "j3", point = [0.3, -0.3] }
[[contacts]]
name = "tip"
type = "hole"
feature = "hole"
at = { robot = "arm", link = "j4", point = [0.3, 0.0] }
[defaults]
essential_position = ["y"]
essential_force = ["foot.fy", "tip.fx"]
contact_force = [0.0, -20.0, 0.0, 0.0, 0.0, 0.0]
dr = [0.0, -0.01, 0.0]
[task]
duration = 1.0
waypoints = [[0.0, -0.02, 0.0]]
force = [0.0, -20.0, 0.0, 0.0, 0.0, 0.0]
"""


@pytest.fixture(scope="module")
def mech():
    return Mechanism(parse_scene(BRACED_PEG, "braced_peg"))


def test_two_contacts_stack_closure_rows_and_name_force_axes(mech):
    assert mech.n == 7 and mech.n_contacts == 2
    assert [j.name for j in mech.joints][4:] == ["foot_slide", "foot_pivot", "tip_slide"]
    assert mech.scene.force_axis_names()[:4] == ("foot.fx", "foot.fy", "foot.mz", "tip.fx")
    assert np.max(np.abs(mech.closure_residual(mech.q_start))) < 1e-10


@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_combined_projectors_equal_the_stacked_jacobian(mech, inverse):
    """(A7) of the motion spaces and (A6) of the force spaces equal the stacked J_c's projectors."""
    _, J_c = mech.jacobians(mech.q_start)
    pairs = [method.allowable_projectors(J_c[3 * i:3 * i + 3], inverse=inverse) for i in range(2)]
    P_ap, P_af = method.combine_constraints(pairs)
    P_ap_stacked, P_af_stacked = method.allowable_projectors(J_c, inverse="moore_penrose")
    np.testing.assert_allclose(P_ap, P_ap_stacked, atol=1e-9)
    np.testing.assert_allclose(P_af, P_af_stacked, atol=1e-9)
    assert np.linalg.matrix_rank(P_ap_stacked, tol=1e-9) == 1, "7 joints, 6 closure rows: 1 freedom left"


def test_braced_peg_inserts_along_the_axis_and_snapshot_round_trips(mech, tmp_path):
    scene = mech.scene
    a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
    assert a.checks.position_feasible and a.checks.force_feasible, a.checks.verdict
    np.testing.assert_allclose(a.dr_filtered, [0.0, -0.01, 0.0], atol=1e-12)
    (tmp_path / "braced_peg.toml").write_text(BRACED_PEG)
    text = snapshot.dumps(mech, a)
    assert '"essential_force_names": ["foot.fy", "tip.fx"]' in text
    assert snapshot.check(text, scenes_dir=tmp_path) == []
