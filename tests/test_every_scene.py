"""Every scene a teacher writes simulates as the paper says (issue 18): scene files of our own for each
failure once found (tests/scenes/), random valid scenes (tests/scenes_strategy.py), Raibert and Craig's
selection on the jig hand and the peg, and ``Simulation.step`` (the lock-step where it covers a scene)
against the reference step on random scenes and states."""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim.batch import step_many
from hybridviz.sim.control import Controller
from hybridviz.sim.plant import Simulation
from tests.scenes_strategy import scene_cases

ROOT = Path(__file__).resolve().parent.parent
SCENES = Path(__file__).resolve().parent / "scenes"
ESSENTIAL_RMS = 0.002  # [m]: the bound on the essential tracking error
FORCE_SHARE = 0.05  # the essential force within 5 % of its target after settling
FORCE_FLOOR = 0.5  # [N, N m]: the bound where the essential force target is zero


def _run(scene, mode="west_asada", **kwargs) -> Simulation:
    sim = Simulation(scene, mode, **kwargs)
    sim.step(int(round((scene.task.duration + scene.task.settle) / scene.dt)))
    return sim


def _assert_succeeds(sim: Simulation, what: str) -> None:
    """The run kept its contact, tracked its essential motions and held its essential forces."""
    s = sim.summary()
    assert s["time_without_contact"] == 0.0, f"{what}: contact lost at {s['first_contact_loss']} s ({s['notes']})"
    assert s["essential_error_rms"] < ESSENTIAL_RMS, f"{what}: {s['essential_error_rms'] * 1000:.3g} mm RMS"
    if s["force_error_max_relative"] is not None:
        assert s["force_error_max_relative"] < FORCE_SHARE, f"{what}: force {s['force_error_max_relative']:.1%} off"
    else:
        assert s["force_error_max"] < FORCE_FLOOR, f"{what}: force error {s['force_error_max']:.3g}"
    assert s["max_constraint_violation"] < 1e-3, f"{what}: the controller's model left the constraint"
    assert np.all(np.isfinite(sim.series()["tau"])), what


# ------------------------------------------------------------------- scene files, one per failure
@pytest.mark.parametrize("name", ["arm4_hole", "arm4_jig", "arm2_surface", "two_robots_3_2", "braced_peg",
                                  "rising_table"])
def test_scene_that_once_failed_now_simulates_within_bounds(name):
    sim = _run(load_scene(SCENES / f"{name}.toml"))
    _assert_succeeds(sim, name)


def test_braced_peg_reads_the_table_and_the_hole_apart():
    """Two contacts on one robot: the table's 10 N is the table's, and the peg carries no lateral force
    (the sensor once charged the table's force to the peg; the hole's moment is not essential)."""
    sim = _run(load_scene(SCENES / "braced_peg.toml"))
    series = sim.series()
    after = series["t"] >= sim.scene.task.settle
    table, hole = series["contact_force"][after, :3], series["contact_force"][after, 3:]
    np.testing.assert_allclose(table[:, 1], -10.0, atol=0.5)
    d = np.array(sim.scene.feature("hole").direction)
    lateral = hole[:, :2] @ np.array([-d[1], d[0]])
    assert np.max(np.abs(lateral)) < FORCE_FLOOR  # hole.fx is essential; the hole's moment is not


def test_rising_table_is_followed_by_the_model_and_costs_no_essential_motion():
    """The feedforward J_c^+ v_c without its essential part, and the controller's model moving with the
    table: the summary's constraint violation is the real one (tenths of a millimetre), not the
    table's travel (5 cm over the run)."""
    scene = load_scene(SCENES / "rising_table.toml")
    sim = _run(scene)
    series = sim.series()
    table_y = scene.feature("table").point[1] + scene.feature("table").velocity[1] * series["t"][-1]
    assert table_y - scene.feature("table").point[1] > 0.04
    assert sim.summary()["max_constraint_violation"] < 1e-4
    # The lock-step moves the table with t too (its drift, the filtered feedforward); a reference run agrees.
    reference = _run(scene, fast=False)
    assert sim.path == "lock-step, compiled", sim.path
    assert sim.summary()["essential_error_rms"] == pytest.approx(reference.summary()["essential_error_rms"],
                                                                 rel=1e-6)


def test_friction_outside_the_paper_is_said_plainly():
    sim = _run(load_scene(SCENES / "friction_table.toml"))
    notes = " ".join(sim.summary()["notes"])
    assert "friction 0.4" in notes and "frictionless model" in notes
    assert "friction cone" in notes  # the measured tangential force reached mu times the normal force
    if sim.summary()["time_without_contact"] > 0:
        assert "contact was lost" in notes


def test_fewer_joints_than_task_coordinates_no_force_runs_and_paths_agree():
    """A 2-joint arm: no_force no longer dies at t = 0 on inv(J_t J_t^T), and the default step and the
    reference step give the same run (the float path, retired, once gave 0.17 against 91 mm RMS): where
    the lock-step leaves the scene to the reference step, it says why."""
    scene = load_scene(SCENES / "arm2_surface.toml")
    sim = _run(scene, "no_force")
    assert math.isfinite(sim.summary()["essential_error_rms"])
    fast = Simulation(scene, record_every=1)
    if fast.path != "lock-step, compiled":
        assert fast.path == "reference: fewer joints than task coordinates", fast.path
        return
    fast.step(int(round((scene.task.duration + scene.task.settle) / scene.dt)))
    reference = _run(scene, fast=False, record_every=1)
    a, b = fast.series(), reference.series()
    for key in ("q", "tau", "contact_force", "essential_error"):
        scale = max(float(np.max(np.abs(b[key]))), 1e-3)
        assert np.max(np.abs(a[key] - b[key])) <= 1e-9 * scale, key


def test_infeasible_default_is_refused_with_the_analysis_reason():
    done = subprocess.run([sys.executable, "app.py", "simulate", "--scene", str(SCENES / "infeasible_default.toml")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    # Refused where it is first seen (loading, or simulate's own check): one line naming the file and the
    # essential variables, never "diverged (Singular matrix)".
    assert len(lines) == 1 and "infeasible_default" in lines[0] and "essential" in lines[0], lines
    assert "diverged" not in lines[0]


# --------------------------------------------------------------------------- Raibert and Craig
def test_jig_hand_under_selection_fails_as_the_paper_predicts():
    """S chosen by inspection at the end effector (x, y position-controlled, phi force-controlled) while
    the constraint is at the foot: the position loop pushes along motions the constraint forbids and
    nothing regulates the normal force, so the foot leaves the surface and the 20 N is not held."""
    sim = _run(load_scene("jig_hand"), "selection")
    s = sim.summary()
    assert s["time_without_contact"] > 0 or s["force_error_max_relative"] > 0.5
    assert s["essential_error_rms"] > 10 * ESSENTIAL_RMS or s["force_error_rms"] > 5.0
    notes = " ".join(s["notes"])
    assert "not at the end effector" in notes and "no constant S" in notes
    good = _run(load_scene("jig_hand"), "west_asada")
    _assert_succeeds(good, "jig_hand/west_asada")


@pytest.mark.parametrize("mode", ["selection", "west_asada"])
def test_peg_succeeds_under_selection_and_west_asada(mode):
    sim = _run(load_scene("peg_in_hole"), mode)
    _assert_succeeds(sim, f"peg_in_hole/{mode}")
    assert sim.summary()["notes"] == []


# ------------------------------------------------------------------------------ random scenes
def _scene_of(case):
    with tempfile.TemporaryDirectory() as directory:
        Path(directory, "generated.toml").write_text(case.text, encoding="utf-8")
        return load_scene("generated", directory)


@settings(max_examples=8, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=scene_cases())
def test_random_valid_scene_simulates_within_bounds(case):
    """Every random valid scene runs its default task with finite values; where its essential motions use
    every allowable degree of freedom (the paper's case: F_p then leaves no arbitrary direction, and
    dr'' is unique) it tracks and holds its forces within the issue's bounds. With arbitrary allowable
    directions left over, held only by the app's loose hold (outside the paper), runs with heavy free
    links beyond a mid-chain contact were found to drift or to drive the force loop unstable: an open
    problem (the issue-18 report), so those runs are held to finite values only."""
    scene = _scene_of(case)
    sim = _run(scene)
    series = sim.series()
    for key, values in series.items():
        assert np.all(np.isfinite(values)), key
    assert sim.summary()["steps"] == int(round((scene.task.duration + scene.task.settle) / scene.dt))
    if case.dof == len(case.essential_position):
        _assert_succeeds(sim, "generated scene:\n" + case.text)


RECORD_FIELDS = ("tau", "q", "qd", "ee_position", "ee_target", "essential_error", "force_target")


@settings(max_examples=12, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=scene_cases(), mode=st.sampled_from(["west_asada", "p_ap", "no_force", "selection"]),
       seed=st.integers(0, 2**32 - 1))
def test_default_step_equals_the_reference_step_on_random_scenes_and_states(case, mode, seed):
    """Two steps of ``Simulation.step`` from random states (angles near the start, rates, force readings,
    a target offset, after a random number of steps) against the reference step of a controller in the
    same state: every number of the step's record to 1e-9 of its scale, whichever path ran (the lock-step
    where it covers the scene, else the reference loop, which must say why)."""
    scene = _scene_of(case)
    rng = np.random.default_rng(seed)
    sim = Simulation(scene, mode)
    if sim.path != "lock-step, compiled":
        assert sim.path.startswith("reference: ") and len(sim.path) > len("reference: "), sim.path
    sim.set_target_offset(rng.normal(0.0, 0.01, 3))
    sim.step(int(rng.integers(1, 30)))
    plant, c = sim._plant, sim._controller
    reference = Controller(sim.mechanism, mode)  # the scene's essential variables, as the simulation's
    nr, k3 = plant.n_robot, 3 * sim.mechanism.n_contacts
    for k in range(2):
        for name in ("_theta_d", "_integral", "_offset", "_applied", "_x0", "_first"):  # the same state
            value = getattr(c, name)
            setattr(reference, name, list(value) if isinstance(value, list) else value)
        plant.set_state(np.array(plant.read_state()[0]) + rng.normal(0.0, 1e-3, nr), rng.normal(0.0, 0.1, nr))
        plant.wrench = np.array(plant.wrench) + rng.normal(0.0, 5.0, k3)
        plant.in_contact = True
        theta, theta_dot = plant.read_state()
        expected = reference.update(sim.t, np.array(theta), np.array(theta_dot), plant.wrench, True)
        record = sim.step(1)
        for name in RECORD_FIELDS:
            a, b = getattr(record, name), getattr(expected, name)
            scale = max(float(np.max(np.abs(b), initial=0.0)), 1.0)
            assert np.max(np.abs(a - b), initial=0.0) <= 1e-9 * scale, (
                f"step {k}, {name}: {np.max(np.abs(a - b)):.3g} ({sim.path})")
        assert abs(record.ee_angle - expected.ee_angle) <= 1e-9, (k, sim.path)
        assert record.torque_saturated == bool(expected.saturated) and record.in_contact, (k, sim.path)


@settings(max_examples=4, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=scene_cases())
def test_lockstep_of_random_scenes_equals_each_alone(case):
    """B = many: a class of four tabs of a random scene with different drags, stepped together by
    ``batch.step_many``, against each stepped alone (``Simulation.step``: the lock-step of one, or the
    reference loop where the lock-step leaves the scene)."""
    scene = _scene_of(case)
    together = [Simulation(scene, record_every=1) for _ in range(4)]
    alone = [Simulation(scene, record_every=1) for _ in range(4)]
    for i, (a, b) in enumerate(zip(together, alone)):
        a.set_target_offset([0.002 * i, -0.001 * i, 0.0])
        b.set_target_offset([0.002 * i, -0.001 * i, 0.0])
    for _ in range(3):
        results = step_many(together, [40] * 4)
        assert not any(isinstance(r, Exception) for r in results), results
        for b in alone:
            b.step(40)
    for a, b in zip(together, alone):
        x, y = a.series(), b.series()
        # 120 steps, not one: the lock-step's Gram forms (condition up to FAST_COND_LIMIT) and the reference
        # step round differently, and a link lying along its surface (a structurally locked joint) grew
        # that to 3e-9 of scale over the run; one step is held to 1e-9 above.
        for key in ("q", "tau", "contact_force"):
            scale = max(float(np.max(np.abs(y[key]))), 1.0)
            assert np.max(np.abs(x[key] - y[key])) <= 1e-8 * scale, key
