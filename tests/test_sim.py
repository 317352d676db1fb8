"""The pymunk plant against independent computations: Pinocchio's constrained dynamics, statics,
Newton's third law across a grasp, and determinism; the lean plant step against ``Plant.step``."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pinocchio as pin
import pytest

from hybridviz.sim.control import Controller
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import PLANAR_ROWS, Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Plant, Simulation, StepRecord


def _light_virtual_joints(scene):
    """The scene with massless-ish virtual joints, as in the plant (which has no virtual bodies)."""
    return dataclasses.replace(scene, contacts=tuple(dataclasses.replace(c, virtual_mass=1e-6)
                                                      for c in scene.contacts))


def test_jig_hand_plant_matches_pinocchio_constrained_dynamics():
    scene = _light_virtual_joints(load_scene("jig_hand"))
    mechanism = Mechanism(scene)
    plant, controller = Plant(scene, mechanism), Controller(mechanism)
    model = controller.model
    data = model.createData()
    fa, fb = (model.frames[model.getFrameId(name)] for name in ("foot/a", "foot/b"))
    cm = pin.RigidConstraintModel(pin.ContactType.CONTACT_6D, model, fa.parentJoint, fa.placement,
                                  fb.parentJoint, fb.placement, pin.LOCAL_WORLD_ALIGNED)
    cd = cm.createData()
    pin.initConstraintDynamics(model, data, [cm], [cd])
    settings = pin.ProximalSettings(1e-12, 1e-10, 50)

    q, _, _, J_c = controller.measure(mechanism.q_start[:3], np.zeros(3))
    N = np.linalg.svd(J_c)[2][3:].T
    qd = N @ np.array([0.4, -0.3])  # an allowable motion: the foot slides and turns
    plant.set_state(q[:3], qd[:3])
    tau = pin.computeGeneralizedGravity(model, data, q) + J_c.T @ np.array([0.0, -20.0, 0.0])
    tau += np.array([2.0, -1.0, 0.5, 0.0, 0.0])
    tau[3:] = 0.0
    for _ in range(50):
        theta, theta_dot = plant.joint_state()
        q, qd, _, _ = controller.measure(theta, theta_dot)
        qdd = pin.constraintDynamics(model, data, q, qd, tau, [cm], [cd], settings)[:3]
        wrench_pin = -data.lambda_c[list(PLANAR_ROWS)]  # lambda is the force on the arm
        plant.step(tau[:3])
        qdd_plant = (plant.joint_state()[1] - theta_dot) / plant.dt
        assert np.linalg.norm(qdd_plant - qdd) < 0.02 * np.linalg.norm(qdd), (
            f"joint accelerations differ: plant {qdd_plant}, Pinocchio {qdd}")
        assert plant.wrench[1] == pytest.approx(wrench_pin[1], rel=0.02), "normal contact force differs"
        assert abs(plant.wrench[0]) < 1e-6, "a frictionless surface pushes along its normal only"
        assert plant.in_contact


def test_jig_hand_static_hold_reads_the_pushed_force():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    plant, controller = Plant(scene, mechanism), Controller(mechanism)
    q, _, _, J_c = controller.measure(mechanism.q_start[:3], np.zeros(3))
    # Hold the arm with a torque that statics says presses 20 N down and nothing else.
    tau = pin.computeGeneralizedGravity(controller.model, controller.data, q) + J_c.T @ np.array([0, -20.0, 0])
    for _ in range(200):
        plant.step(tau[:3])
    assert plant.wrench[1] == pytest.approx(-20.0, rel=1e-3)


def test_jig_hand_lifts_off_when_pulled_up():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    plant, controller = Plant(scene, mechanism), Controller(mechanism)
    q, _, _, J_c = controller.measure(mechanism.q_start[:3], np.zeros(3))
    tau = pin.computeGeneralizedGravity(controller.model, controller.data, q) + J_c.T @ np.array([0, 5.0, 0])
    for _ in range(50):
        plant.step(tau[:3])
    assert not plant.in_contact, "a one-sided contact must let go when the arm pulls up"
    assert np.allclose(plant.wrench, 0.0)


def test_grasp_wrench_obeys_newtons_third_law():
    """The grasp sensor reads branch b's inverse dynamics; branch a's must read the opposite wrench."""
    scene = load_scene("two_robot_grasp")
    sim = Simulation(scene)
    plant = sim._plant
    sim.step(300)
    model, data = plant.model, plant.data
    theta0, theta_dot0 = plant.joint_state()
    tau = sim._controller.update(sim.t, theta0, theta_dot0, plant.wrench, True).tau
    plant.step(tau[:6])
    qdd = (plant.joint_state()[1] - theta_dot0) / plant.dt
    inverse = pin.rnea(model, data, theta0, theta_dot0, qdd)
    pin.computeJointJacobians(model, data, theta0)
    J_a = pin.getFrameJacobian(model, data, model.getFrameId("grasp/a"), pin.LOCAL_WORLD_ALIGNED)
    J_a = J_a[list(PLANAR_ROWS)][:, :3]
    force_on_a = np.linalg.solve(J_a.T, inverse[:3] - tau[:3])
    assert np.allclose(-force_on_a, plant.wrench, atol=0.05), (force_on_a, plant.wrench)
    assert plant.wrench[0] == pytest.approx(10.0, rel=0.02)


def test_same_run_twice_is_identical():
    a, b = Simulation(load_scene("jig_hand")), Simulation(load_scene("jig_hand"))
    ra, rb = a.step(400), b.step(400)
    assert np.array_equal(ra.q, rb.q) and np.array_equal(ra.tau, rb.tau)
    assert np.array_equal(ra.contact_force, rb.contact_force)
    a.reset()
    again = a.step(400)
    assert np.array_equal(again.q, ra.q), "reset must give back the same run"


def test_records_are_frozen_bounded_and_shaped():
    scene = load_scene("jig_hand")
    sim = Simulation(scene, record_seconds=0.05, record_every=1)
    record = sim.step(100)
    assert isinstance(record, StepRecord)
    assert len(sim.records) == 50 and sim.records[-1] is record
    assert sim.t == pytest.approx(0.1)
    n = sim.mechanism.n
    assert record.q.shape == (n,) and record.qd.shape == (n,) and record.tau.shape == (n,)
    assert record.contact_force.shape == (3,) and record.ee_target.shape == (3,)
    assert record.essential_error.shape == (2,) and record.ee_position.shape == (2,)
    assert np.all(record.tau[~sim.mechanism.active] == 0.0), "passive joints get no torque"
    assert sim.q.shape == (n,)
    assert np.max(np.abs(sim.mechanism.closure_residual(sim.q))) < 1e-3
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.t = 0.0  # type: ignore[misc]
    with pytest.raises(HybridvizError):
        sim.step(0)


@pytest.mark.parametrize("scene_name", ["jig_hand", "peg_in_hole", "two_robot_grasp"])
def test_a_pickled_record_is_the_record(scene_name):
    """A worker pickles a record a frame for every playing tab (StepRecord.__reduce__ packs its arrays
    into one): unpickled, every field is equal, of the same type, dtype and shape, in the same order,
    its arrays writable and independent of each other, and a record off contact keeps its warnings."""
    sim = Simulation(load_scene(scene_name))
    record = sim.step(30)
    lifted = dataclasses.replace(record, in_contact=False, torque_saturated=True,
                                 warnings=("contact lost", "torque limit hit on j1"))
    for original in (record, lifted):
        copy = pickle.loads(pickle.dumps(original, protocol=pickle.HIGHEST_PROTOCOL))
        assert type(copy) is StepRecord and list(vars(copy)) == list(vars(original))
        for field in dataclasses.fields(StepRecord):
            a, b = getattr(original, field.name), getattr(copy, field.name)
            assert type(a) is type(b), field.name
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), field.name
                assert b.flags.writeable, field.name
            else:
                assert a == b, field.name
        copy.q[:] = 7.0  # a view of the copy's own buffer: nothing else changes
        assert not np.any(copy.qd == 7.0) and not np.any(original.q == 7.0)


@pytest.mark.parametrize("scene_name", ["jig_hand", "peg_in_hole", "two_robot_grasp"])
def test_lean_plant_step_matches_plant_step(scene_name):
    """Plant.step_values (one compiled call: chipmunk's functions, the arbiter walk, the closed-form
    inverse-dynamics sensor) against Plant.step (pymunk's API, the same sensor): the same torques give
    the same states and wrenches, bit for bit (the same chipmunk inputs, the same sensor arithmetic)."""
    scene = load_scene(scene_name)
    mechanism = Mechanism(scene)
    plants = Plant(scene, mechanism), Plant(scene, mechanism)
    controller = Controller(mechanism, fast=False)
    q, _, _, J_c = controller.measure(mechanism.q_start[:plants[0].n_robot], np.zeros(plants[0].n_robot))
    nr = plants[0].n_robot
    hold = pin.computeGeneralizedGravity(controller.model, controller.data, q)[:nr]
    push = (J_c.T @ np.asarray(scene.task.force, dtype=float))[:nr]
    lean, reference = plants
    for i in range(150):
        tau = hold + push + 0.5 * np.sin(0.05 * i + np.arange(nr))
        theta, theta_dot = lean.read_state()
        lean.step_values(tau.tolist(), theta, theta_dot)
        reference.step(tau)
        a, b = lean.joint_state(), reference.joint_state()
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), f"states differ at step {i}"
        assert lean.read_state() == (a[0].tolist(), a[1].tolist()), "the cached state is the plant's"
        assert np.array_equal(lean.wrench, reference.wrench), (lean.wrench, reference.wrench)
        assert lean.in_contact == reference.in_contact


def _same_summary(a: dict, b: dict) -> bool:
    """Whether two summaries are equal, their sums to rounding: the lock-step adds a call's steps up
    before it adds them to the run's, so runs stepped in other call sizes differ in the last bits."""
    def close(x, y):
        if isinstance(y, float) and isinstance(x, float):
            return x == pytest.approx(y, rel=1e-12, abs=1e-300)
        if isinstance(y, dict):
            return x.keys() == y.keys() and all(close(x[k], y[k]) for k in y)
        return x == y
    return close(a, b)


@pytest.mark.parametrize("fast", [True, False])
def test_both_paths_are_deterministic(fast):
    a, b = Simulation(load_scene("peg_in_hole"), fast=fast), Simulation(load_scene("peg_in_hole"), fast=fast)
    ra, rb = a.step(300), b.step(300)
    assert np.array_equal(ra.q, rb.q) and np.array_equal(ra.tau, rb.tau)
    assert np.array_equal(ra.contact_force, rb.contact_force)
    assert a.summary() == b.summary()


def test_records_built_on_demand_are_step_records_whatever_the_step_sizes():
    sim = Simulation(load_scene("jig_hand"), record_seconds=0.02, record_every=1)
    first = sim.step(1)
    sim.step(7)
    last = sim.step(1)
    records = sim.records
    assert len(records) == 9 and all(isinstance(r, StepRecord) for r in records)
    assert records[0] is first and records[-1] is last and sim.records[3] is records[3]
    assert [r.t for r in records] == pytest.approx([i * sim.dt for i in range(9)])
    sim.step(30)
    assert len(sim.records) == 20 and all(isinstance(r, StepRecord) for r in sim.records)


@pytest.mark.parametrize("fast", [True, False])
def test_history_is_decimated_bounded_and_ends_with_the_latest_step(fast):
    """By default every 10th step of the last record_seconds is kept, plus the latest step; the kept
    records are the very ones a full history has, whatever the step sizes."""
    scene = load_scene("jig_hand")
    full = Simulation(scene, record_seconds=0.05, record_every=1, fast=fast)
    sim = Simulation(scene, record_seconds=0.05, fast=fast)
    assert sim.record_every == Simulation.RECORD_EVERY == 10 and sim.last_record is None and sim.records == []
    first = sim.step(1)
    assert sim.records == [first] and sim.last_record is first
    for n in (1, 7, 1, 13, 77):
        last = sim.step(n)
        assert sim.last_record is last and sim.records[-1] is last
    full.step(100)
    assert sim.records[0] is sim.records[0], "records are built once"
    ts = [r.t for r in sim.records]
    assert ts == pytest.approx([0.05, 0.06, 0.07, 0.08, 0.09, 0.099]), ts
    by_t = {round(r.t / scene.dt): r for r in full.records}
    for r in sim.records:
        other = by_t[round(r.t / scene.dt)]
        for field in dataclasses.fields(StepRecord):
            a, b = getattr(r, field.name), getattr(other, field.name)
            assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, field.name
    assert len(full.records) == 50
    assert _same_summary(sim.summary(), full.summary()), "the summary covers every step whatever the history keeps"
    with pytest.raises(HybridvizError):
        Simulation(scene, record_every=0)


@pytest.mark.parametrize("scene_name", ["jig_hand", "two_robot_grasp"])
def test_summary_running_sums_equal_the_full_history(scene_name):
    """The summary's running sums and maxima against the same figures computed from every step."""
    scene = load_scene(scene_name)
    robot = scene.robots[0]  # weak first robot: some torque-limit hits to count
    weak = dataclasses.replace(robot, links=tuple(dataclasses.replace(l, torque_limit=l.torque_limit * 0.6)
                                                  for l in robot.links))
    scene = dataclasses.replace(scene, robots=(weak, *scene.robots[1:]))
    full = Simulation(scene, record_every=1)
    decimated = Simulation(scene)
    full.step(900)
    for n in (1, 299, 600):
        decimated.step(n)
    records = full.records
    assert len(records) == 900
    summary = full.summary()
    assert _same_summary(decimated.summary(), summary)
    err = np.array([r.essential_error for r in records])
    assert summary["essential_error_rms"] == pytest.approx(np.sqrt(np.mean(np.sum(err**2, axis=1))), rel=1e-12)
    for name, column in zip(summary["essential_error_rms_axes"], err.T):
        assert summary["essential_error_rms_axes"][name] == pytest.approx(np.sqrt(np.mean(column**2)), rel=1e-12)
    E_f = full._controller.E_f
    after = [r for r in records[1:] if r.t >= scene.task.settle]
    fe = np.array([E_f.T @ (r.contact_force - r.force_target) for r in after]).reshape(len(after), -1)
    if fe.size:
        assert summary["force_error_rms"] == pytest.approx(np.sqrt(np.mean(np.sum(fe**2, axis=1))), rel=1e-12)
        assert summary["force_error_max"] == pytest.approx(np.max(np.abs(fe)), rel=1e-12)
    assert summary["torque_limit_hits"] == sum(r.torque_saturated for r in records)
    assert summary["time_without_contact"] == pytest.approx(sum(not r.in_contact for r in records) * scene.dt)
    assert summary["steps"] == 900 and summary["t"] == pytest.approx(0.9)


@pytest.mark.parametrize("fast", [True, False])
def test_a_run_that_blows_up_stops_with_a_clear_error(fast):
    """A state that is no longer finite (here injected into the plant) ends the run with a one-line
    HybridvizError that says when and what to do, on every path, and every later step says it again."""
    from hybridviz.sim.batch import step_many
    from hybridviz.sim.plant import SimulationDivergedError

    scene = load_scene("jig_hand")
    sims = [Simulation(scene, fast=fast) for _ in range(3)]
    for sim in sims:
        sim.step(20)
    sims[0]._plant.bodies[1].angular_velocity = float("nan")
    with pytest.raises(SimulationDivergedError, match=r"diverged by t = 0\.0[2-3]\d s .*press Reset") as caught:
        sims[0].step(10)
    assert "\n" not in str(caught.value) and isinstance(caught.value, HybridvizError)
    with pytest.raises(SimulationDivergedError):
        sims[0].step(1)
    sims[1]._plant.bodies[1].angular_velocity = float("nan")
    results = step_many(sims[1:], [10, 10])  # in a group: the blown-up one fails, the other goes on
    assert isinstance(results[0], SimulationDivergedError)
    assert results[1].t == pytest.approx(0.029) and np.all(np.isfinite(results[1].q))
    sims[0].reset()
    assert np.all(np.isfinite(sims[0].step(5).q))


@pytest.mark.parametrize("scene_name", ["jig_hand", "peg_in_hole"])
def test_a_blown_up_run_is_left_alike_by_the_lockstep_and_the_reference(scene_name):
    """Simulation.step on the lock-step (an exception result of step_many, raised) and on the reference
    loop: the same error, at the same step, with the same history and figures left, and it says so again."""
    from hybridviz.sim.plant import SimulationDivergedError

    left = []
    for fast in (True, False):
        sim = Simulation(load_scene(scene_name), fast=fast, record_every=1)
        assert sim.path == ("lock-step, compiled" if fast else "reference: the reference path (fast=False)")
        sim.step(20)
        sim._plant.bodies[1].angular_velocity = float("nan")
        with pytest.raises(SimulationDivergedError) as first:
            sim.step(10)
        with pytest.raises(SimulationDivergedError) as again:
            sim.step(1)
        left.append((str(first.value), str(again.value), sim.t, len(sim.records), sim.summary()))
    (message, repeated, t, kept, summary), other = left
    assert (message, repeated, t, kept) == other[:4] and "diverged by t = 0.021 s" in message
    assert summary.keys() == other[4].keys()
    for key, value in other[4].items():  # the two paths' runs, to their rounding
        assert summary[key] == (pytest.approx(value, rel=1e-6) if isinstance(value, (float, dict)) else value), key
