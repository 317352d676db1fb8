"""Random valid scenes (tests/scenes_strategy.py) load, analyse as an independent computation says, and
their snapshots pass ``snapshot --check``."""

import tempfile

import numpy as np
from hypothesis import HealthCheck, given, settings

from hybridviz import snapshot
from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from tests.scenes_strategy import scene_cases, scene_file


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=scene_cases())
def test_random_scenes_load_analyse_and_check(case):
    with tempfile.TemporaryDirectory() as directory:
        scene_file(case, directory)
        scene = load_scene("generated", directory)
        mech = Mechanism(scene)
        assert mech.n == case.expected["n"]
        np.testing.assert_allclose(mech.q_start, case.expected["q"], atol=1e-8)
        J_t, J_c = mech.jacobians(mech.q_start)
        np.testing.assert_allclose(J_t, case.expected["J_t"], atol=1e-6)
        np.testing.assert_allclose(J_c, case.expected["J_c"], atol=1e-6)
        a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
        assert a.checks.position_feasible, a.checks.position_reason
        assert a.checks.force_feasible, a.checks.force_reason
        assert not a.checks.singular, a.checks.warnings
        np.testing.assert_allclose(a.wP_ep @ a.dr_filtered, a.wP_ep @ a.dr, atol=1e-9)
        np.testing.assert_allclose(J_c @ a.dtheta_filtered, 0.0, atol=1e-9)
        text = snapshot.dumps(mech, a)
        assert snapshot.check(text, directory) == []


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=scene_cases(joints=(1, 7)))
def test_robots_of_one_to_seven_joints_analyse_without_a_false_singularity(case):
    """Issue 18: 1 to 7 joints a robot. A 1- or 2-joint arm's J_t has rank 1 or 2 everywhere: no warning,
    and dr'' keeps the essential part of dr (workspace coordinates)."""
    with tempfile.TemporaryDirectory() as directory:
        scene = load_scene(scene_file(case, directory))
        mech = Mechanism(scene)
        assert mech.structural_ranks["J_t"] == min(3, len(case.robots[0].lengths))
        a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
        assert a.checks.position_feasible and a.checks.force_feasible, a.checks.verdict
        assert not a.checks.singular, a.checks.warnings
        np.testing.assert_allclose(a.wP_ep @ a.dr_filtered, a.wP_ep @ a.dr, atol=1e-9)
