"""The plant's compiled step and its inverse-dynamics wrench sensor (hybridviz/sim/_plant.c) against an
independent computation: Pinocchio's rnea and frame Jacobians with numpy's solve or lstsq (the sensor
without a compiler, ``Plant._reference_wrenches``), to 1e-9 of the wrench's scale; on the shipped scenes,
the test scenes with several contacts and random scenes of 1-2 robots of 2-6 joints; through a contact
lost and saturated torques; a refused (singular) solve; the plain and the lean step bit for bit."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybridviz.mechanism import PLANAR_ROWS, Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim import compiled
from hybridviz.sim.control import Controller
from hybridviz.sim.plant import Plant, Simulation
from tests.scenes_strategy import scene_cases

SCENES = Path(__file__).parent / "scenes"
STRUCTURES = ["peg_in_hole", "two_robot_grasp", "jig_hand", *(str(SCENES / name) for name in (
    "two_robots_3_2.toml", "arm4_hole.toml", "braced_peg.toml", "two_link_arm_holds_bar.toml", "inclined_hole.toml"))]


@pytest.fixture(autouse=True)
def built():
    assert compiled.plant is not None, "hybridviz.sim._plant is not built: pip install -e . with a C compiler"


def _scene_of(case):
    with tempfile.TemporaryDirectory() as directory:
        Path(directory, "generated.toml").write_text(case.text, encoding="utf-8")
        return load_scene("generated", directory)


def _reference(plant: Plant, theta, theta_dot, theta_dot_after, tau, surface: list) -> np.ndarray:
    """The wrench by Pinocchio and numpy, written out here: J_c^T w = tau - RNEA(q, qd, qdd) on the robot
    joints, the surface readings moved to the right, least squares over w = W y."""
    model, data, nr = plant.model, plant.model.createData(), plant.n_robot
    q, v, a = np.zeros(model.nq), np.zeros(model.nv), np.zeros(model.nv)
    q[:nr], v[:nr] = theta, theta_dot
    a[:nr] = (np.asarray(theta_dot_after) - np.asarray(theta_dot)) / plant.dt
    rhs = np.asarray(tau, dtype=float)[:nr] - pin.rnea(model, data, q, v, a)[:nr]
    pin.computeJointJacobians(model, data, q)

    def J_c(ci):
        fa, fb = plant._frames[ci]
        return (pin.getFrameJacobian(model, data, fa, pin.LOCAL_WORLD_ALIGNED)
                - pin.getFrameJacobian(model, data, fb, pin.LOCAL_WORLD_ALIGNED))[list(PLANAR_ROWS), :nr]

    wrench = np.array(surface, dtype=float)
    if not plant._dynamic:
        return wrench
    for ci in plant._surface_rows:
        rhs -= J_c(ci).T @ wrench[3 * ci:3 * ci + 3]
    A = np.hstack([J_c(ci).T for ci in plant._dynamic])
    W = plant._wrench_basis if plant._wrench_basis is not None else np.eye(A.shape[1])
    w = W @ np.linalg.lstsq(A @ W, rhs, rcond=None)[0]
    for i, ci in enumerate(plant._dynamic):
        wrench[3 * ci:3 * ci + 3] = w[3 * i:3 * i + 3]
    return wrench


def _check_run(scene, steps: int, rng, kick: float = 0.0, saturate: bool = False) -> dict:
    """Run the scene's controller on the compiled plant, torques disturbed by `kick` N m (and pushed to
    the torque limits where `saturate`); check every step's wrench against :func:`_reference`."""
    mechanism = Mechanism(scene)
    plant, controller = Plant(scene, mechanism), Controller(mechanism, "west_asada")
    assert plant._compiled_step is not None, "the compiled step covers this structure"
    nr = plant.n_robot
    limits = np.array([link.torque_limit for robot in scene.robots for link in robot.links])
    seen = {"lost": 0, "saturated": 0, "steps": 0}
    for i in range(steps):
        theta, theta_dot = plant.read_state()
        tau = np.array(controller.step_values(i * plant.dt, theta, theta_dot, list(plant._wrench),
                                              plant.in_contact)[0][:nr], dtype=float)
        tau += kick * rng.normal(size=nr)
        if saturate and i % 3 == 0:
            tau = np.where(rng.random(nr) < 0.5, limits, -limits)
        tau = np.clip(tau, -limits, limits)
        seen["saturated"] += int(np.any(np.abs(tau) >= limits))
        plant.step_values(tau.tolist(), theta, theta_dot)
        if not all(map(math.isfinite, plant._state[0])):
            break
        surface = [0.0] * len(plant._wrench)
        for ci in plant._surface_rows:
            surface[3 * ci:3 * ci + 3] = plant._wrench[3 * ci:3 * ci + 3]
        expected = _reference(plant, theta, theta_dot, plant._state[1], tau, surface)
        got = np.array(plant._wrench)
        scale = max(1.0, float(np.max(np.abs(expected))))
        assert np.max(np.abs(got - expected)) <= 1e-9 * scale, (i, got, expected)
        seen["lost"] += int(not plant.in_contact)
        seen["steps"] += 1
    return seen


@pytest.mark.parametrize("scene_name", [name for name in STRUCTURES if name != "jig_hand"])
def test_compiled_sensor_equals_pinocchio_on_every_structure(scene_name):
    """A controlled run with disturbed torques: the same wrench as Pinocchio and numpy at every step."""
    seen = _check_run(load_scene(scene_name), 600, np.random.default_rng(1), kick=0.3)
    assert seen["steps"] == 600


def test_a_contact_lost_and_saturated_torques_read_the_same(tmp_path):
    """The braced peg (a foot on a table, a peg in a hole) with torque limits of 15 N m (near the least
    with which loading lets it press its contact force): torques thrown to their limits every third step
    lift the foot (the surface reads nothing) and the peg's wrench is still Pinocchio's."""
    text = (SCENES / "braced_peg.toml").read_text(encoding="utf-8").replace(" q = ", " torque_limit = 15.0, q = ")
    (tmp_path / "limited.toml").write_text(text, encoding="utf-8")
    seen = _check_run(load_scene("limited", tmp_path), 400, np.random.default_rng(2), saturate=True)
    assert seen["lost"] > 0, "the foot lifted off at least once"
    assert seen["saturated"] > 100


@settings(max_examples=10, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(case=scene_cases(), seed=st.integers(0, 2**32 - 1))
def test_compiled_sensor_equals_pinocchio_on_random_scenes(case, seed):
    """Random scenes (1-2 robots of 2-6 joints, surfaces, holes, grasps, 1-2 contacts, random bases):
    the compiled plant's wrench is Pinocchio's at every step of a disturbed controlled run."""
    scene = _scene_of(case)
    _check_run(scene, 150, np.random.default_rng(seed), kick=0.2)


def test_a_singular_solve_is_refused_and_the_reference_reads_it():
    """The peg's arm stretched out: J_c^T is singular (the tip's three wrench components from three
    joints that cannot tell them apart), the compiled solve says so and leaves the wrench alone, and
    Plant's sensor reads it the reference way (numpy's solve, which raises on the exact singularity)."""
    scene = load_scene("peg_in_hole")
    plant = Plant(scene, Mechanism(scene))
    theta = np.zeros(3)
    wrench = np.full(3, 7.0)
    ok = compiled.plant.wrenches(plant._compiled, theta, np.zeros(3), np.full(3, 1e-3), np.ones(3), wrench, plant.dt)
    assert ok is False and np.all(wrench == 7.0)
    calls = []
    plant._reference_wrenches = lambda *args: calls.append(args)
    plant._dynamic_wrenches(theta, np.zeros(3), np.full(3, 1e-3), np.ones(3), [0.0] * 3)
    assert len(calls) == 1, "the refused solve went to the reference"


@pytest.mark.parametrize("scene_name", STRUCTURES)
def test_plain_and_lean_steps_are_bit_for_bit_and_the_reference_within_rounding(scene_name, monkeypatch):
    """Plant.step (pymunk's API) and Plant.step_values (one compiled call): the same state, wrench and
    contact flag to the bit under the same torques; a plant built without the compiled module (cffi and
    Pinocchio) the same state to the bit and the wrench within 1e-9 of its scale."""
    scene = load_scene(scene_name)
    mechanism = Mechanism(scene)
    plain, lean = Plant(scene, mechanism), Plant(scene, mechanism)
    monkeypatch.setattr(compiled, "plant", None)
    reference = Plant(scene, mechanism)
    monkeypatch.undo()
    assert reference._compiled is None and lean._compiled_step is not None
    controller = Controller(mechanism, "west_asada")
    nr = lean.n_robot
    rng = np.random.default_rng(3)
    for i in range(300):
        theta, theta_dot = lean.read_state()
        tau = np.array(controller.step_values(i * lean.dt, theta, theta_dot, list(lean._wrench), lean.in_contact)[0][:nr])
        tau += 0.3 * rng.normal(size=nr)
        plain.step(tau)
        lean.step_values(tau.tolist(), theta, theta_dot)
        reference.step_values(tau.tolist(), *reference.read_state())
        assert plain.read_state() == lean.read_state() == reference.read_state(), f"states differ at step {i}"
        assert plain._wrench == lean._wrench and plain.in_contact == lean.in_contact
        expected = np.array(reference._wrench)
        assert np.max(np.abs(np.array(lean._wrench) - expected)) <= 1e-9 * max(1.0, float(np.max(np.abs(expected))))
        assert lean.in_contact == reference.in_contact


@pytest.mark.parametrize("scene_name", ["peg_in_hole", "two_robot_grasp"])
def test_simulation_runs_the_same_without_the_compiled_plant(scene_name, monkeypatch):
    """A whole run: the compiled plant and the cffi-and-Pinocchio one give the same run to rounding (the
    sensors differ in the last bits, which the controller's loops do not amplify)."""
    scene = load_scene(scene_name)
    fast = Simulation(scene)
    fast.step(800)
    monkeypatch.setattr(compiled, "plant", None)
    slow = Simulation(scene)
    slow.step(800)
    a, b = fast.series(), slow.series()
    for key in ("q", "contact_force", "tau"):
        scale = max(1.0, float(np.max(np.abs(b[key]))))
        assert np.max(np.abs(a[key] - b[key])) <= 1e-7 * scale, key
