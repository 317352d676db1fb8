"""The fast path against the reference (``Controller._update_reference``, the paper's equations with
SVDs) on random scenes of tests/scenes_strategy.py (2-joint arms, moving features and passive robot
joints among them) and random states, in every mode: the compiled lock-step's one control step for B = 1
and B = 3 (``batch._Group._control``) to 1e-9 of scale, and whole short runs of ``Simulation.step`` and
of ``batch.step_many`` at B = 1 against ``Simulation(..., fast=False)``; what the lock-step leaves alone
is so for the reason ``alone_reason`` names. Scene files of its own (tests/scenes: a passive wrist, a
moving hole, a 1-joint robot, a 7-joint arm, three contacts, two 7-joint arms): every step in the
lock-step, as the reference, and the default task within issue 18's bounds."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybridviz.scene import load_scene
from hybridviz.sim import batch, compiled
from hybridviz.sim.plant import Simulation
from tests.scenes_strategy import scene_cases
from tests.test_every_scene import _scene_of

REL = 1e-9
RUN_REL = 1e-8  # whole runs: 150 steps of a closed loop, the forms' roundings apart (test_every_scene's bound)
SERIES = ("q", "qd", "tau", "contact_force", "essential_error")
_SETTINGS = dict(deadline=None, database=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                        HealthCheck.function_scoped_fixture])  # loops: the same for every input


@pytest.fixture(autouse=True)
def kernel():
    assert compiled.lockstep is not None, "hybridviz.sim._lockstep is not built (python setup.py build_ext --inplace)"
    return compiled.lockstep


def _uncovered_for_a_stated_reason(sim: Simulation) -> bool:
    """Whether a simulation the lock-step leaves to its own step is one of the cases alone_reason names
    (an end effector whose joints are more than J_t's rank at the start, passive joints whose columns of
    J_c change rank with the configuration, more joints or rows than the compiled matrices hold (24)),
    each checked here on the mechanism itself (Pinocchio's Jacobians, numpy's SVD)."""
    c, m = sim._controller, sim.mechanism
    J_t, J_c = m.jacobians(m.q_start)
    moving_ee = int(np.count_nonzero(np.any(J_t[:, :c.n_robot] != 0.0, axis=0)))
    rng = np.random.default_rng(1)
    ranks = set()
    for q in (m.q_start, *rng.uniform(-np.pi, np.pi, (3, c.n))):
        passive = m.jacobians(q)[1][:, c.passive]
        ranks.add(np.linalg.matrix_rank(passive[:, np.any(passive != 0.0, axis=0)], tol=1e-6))
    why = batch.alone_reason(sim)
    return why is not None and {
        "an end effector singular at the start": np.linalg.matrix_rank(J_t) < min(3, moving_ee),
        "passive joints whose columns of J_c change rank": bool(
            np.any(c.passive[:c.n_robot]) and (len(ranks) > 1 or max(ranks) >= J_c.shape[0])),
        "kinematics the compiled step does not cover": max(c.n, J_c.shape[0] + 3) > 24}.get(why, False)


MODES = ["west_asada", "p_ap", "no_force", "selection"]
CASES = scene_cases(moving=True, passive=True)  # 2-6 joints a robot (2: fewer than task coordinates)
WIDE = scene_cases(joints=(1, 7), contacts=(1, 3), moving=True, passive=True)  # one step: no run to diverge


@settings(max_examples=30, **_SETTINGS)
@given(case=WIDE, mode=st.sampled_from(MODES), size=st.sampled_from([1, 3]), seed=st.integers(0, 2**32 - 1))
def test_lockstep_control_step_equals_the_reference_on_random_scenes_and_states(case, mode, size, seed):
    """One lock-step control step from random states (angles near the start, rates, force readings, a
    target offset) against each member's reference step: theta_d and tau to 1e-9 of scale."""
    scene = _scene_of(case)
    sims = [Simulation(scene, mode) for _ in range(size)]
    if batch._group_key(sims[0], 1) is None:
        assert _uncovered_for_a_stated_reason(sims[0]), "the lock-step leaves this scene for no stated reason"
        return
    rng = np.random.default_rng(seed)
    for sim in sims:
        sim.set_target_offset(rng.normal(0.0, 0.005, 3))
        sim.step(int(rng.integers(1, 30)))
    group = batch._Group(sims, [1] * size)
    B, nr, k3 = size, group.nr, group.k3
    theta = np.array([sim._plant.read_state()[0] for sim in sims]) + rng.normal(0.0, 1e-3, (B, nr))
    theta_dot = rng.normal(0.0, 0.1, (B, nr))
    f_m = np.array([sim._plant._wrench for sim in sims]) + rng.normal(0.0, 0.5, (B, k3))
    group.rows = np.zeros((1, B, group.width + 3))
    group._stepper.bind_rows(group.rows)
    group._control(np.hstack((theta, theta_dot, f_m, np.ones((B, 1)))), B, 0)
    new, ok, tau = group.new, group.ok, group.tau
    for i, sim in enumerate(sims):
        out = sim._controller._update_reference(sim.t, theta[i], theta_dot[i], f_m[i], True)
        if not ok[i]:  # past a guard: that member takes the reference step alone (test_batch checks it)
            continue
        scale = max(float(np.max(np.abs(out.tau))), 1.0)
        assert np.max(np.abs(new["theta_d"][i] - sim._controller.theta_d)) <= REL * max(
            float(np.max(np.abs(sim._controller.theta_d))), 1.0), i
        assert np.max(np.abs(tau[i] - out.tau[:nr])) <= REL * scale, (i, tau[i], out.tau)


def _smooth_steps(reference: Simulation) -> int:
    """The reference run's steps up to its first clipped torque or lost contact, that step included:
    past it the run is not smooth, and a rounding-level difference grows as the run's own instability
    makes it (a selection run that fails as the paper predicts: 13 rad of joint travel, 0.66 m of
    error, torques at their limits), not as the two forms differ."""
    y, c = reference.series(), reference._controller
    limits = c.limits[:c.n_robot]
    rough = np.any(np.abs(y["tau"][:, :c.n_robot]) >= limits * (1.0 - 1e-12), axis=1) | ~y["in_contact"]
    return int(np.argmax(rough)) + 1 if rough.any() else len(rough)


def _assert_same_series(sim: Simulation, reference: Simulation, what: str) -> None:
    x, y = sim.series(), reference.series()
    T = _smooth_steps(reference)
    for key in SERIES:
        scale = max(float(np.max(np.abs(y[key][:T]), initial=0.0)), 1.0)  # a series may have no columns
        worst = np.max(np.abs(x[key][:T] - y[key][:T]), initial=0.0)
        assert worst <= RUN_REL * scale, (what, key, worst, T)
    assert np.array_equal(x["in_contact"][:T], y["in_contact"][:T]), what


@settings(max_examples=12, **_SETTINGS)
@given(case=CASES, mode=st.sampled_from(MODES))
def test_whole_short_runs_equal_the_reference_on_random_scenes(case, mode):
    """150 steps with a drag of the default task: Simulation.step and step_many at B = 1 (the lock-step,
    where it covers the scene) against Simulation(fast=False), series to rounding."""
    scene = _scene_of(case)
    reference = Simulation(scene, mode, fast=False, record_every=1)
    fast = Simulation(scene, mode, record_every=1)
    single = Simulation(scene, mode, record_every=1)
    for sim in (reference, fast, single):
        sim.set_target_offset([0.003, -0.002, 0.0])
    reference.step(150)
    fast.step(150)
    _assert_same_series(fast, reference, "Simulation.step")
    assert batch.alone_reason(single) is None or _uncovered_for_a_stated_reason(single), batch.alone_reason(single)
    for _ in range(3):
        result = batch.step_many([single], [50])[0]
        assert not isinstance(result, Exception), result
    _assert_same_series(single, reference, f"step_many, B = 1, {mode}")


# ---------------------------------------------------------------- scene files of the lock-step's own
SCENES = Path(__file__).parent / "scenes"
OWN = {  # what each file puts in the compiled step (alone_reason named these before)
    "arm4_passive_wrist_peg": "a passive robot joint that moves the contact: W at each step",
    "moving_hole_arm3": "a moving inclined hole: the drift in t and the filtered feedforward",
    "crank1_held": "a 1-joint robot carrying the end effector: J_t of rank 1",
    "arm7_inclined_jig": "7 joints, three arbitrary directions held loosely",
    "arm6_three_contacts": "three contacts (two surfaces and a hole), 11 joints, 9 closure rows",
    "two_arms7_two_tables": "two robots of 7 joints on two surfaces: 18 columns, past the former 16",
}


@pytest.fixture
def steps_alone(monkeypatch):
    """Count the steps simulations take on the reference (``Simulation._step_alone``) rather than the lock-step."""
    count = [0]
    alone = Simulation._step_alone

    def counted(self, n):
        count[0] += n
        return alone(self, n)

    monkeypatch.setattr(Simulation, "_step_alone", counted)
    return count


@pytest.mark.parametrize("mode", ["west_asada", "p_ap", "no_force", "selection"])
@pytest.mark.parametrize("name", sorted(OWN))
def test_own_scene_files_lockstep_every_step_as_the_reference(name, mode, steps_alone):
    """300 steps with a drag: every step in the compiled lock-step (none alone), series to rounding of
    Simulation(fast=False)."""
    scene = load_scene(SCENES / f"{name}.toml")
    reference = Simulation(scene, mode, fast=False, record_every=1)
    fast = Simulation(scene, mode, record_every=1)
    assert batch.alone_reason(fast) is None, (OWN[name], batch.alone_reason(fast))
    for sim in (reference, fast):
        sim.set_target_offset([0.003, -0.002, 0.0])
    reference.step(300)
    steps_alone[0] = 0
    for _ in range(3):
        fast.step(100)
    assert steps_alone[0] == 0, f"{name} {mode}: {steps_alone[0]} steps past a guard"
    _assert_same_series(fast, reference, f"{name} {mode}")


@pytest.mark.parametrize("name", sorted(OWN))
def test_own_scene_files_do_their_task_on_the_lockstep(name, steps_alone):
    """The default task (2.5 s, west_asada) on the lock-step: the contact held, the essential tracking error
    under 2 mm RMS and the essential force within 5 % after settling (issue 18's bounds)."""
    sim = Simulation(load_scene(SCENES / f"{name}.toml"))
    sim.step(2500)
    summary = sim.summary()
    assert steps_alone[0] == 0
    assert summary["time_without_contact"] == 0.0, summary
    assert summary["essential_error_rms"] < 2e-3, summary
    relative = summary["force_error_max_relative"]
    assert relative is None or relative < 0.05, summary
    assert summary["force_error_rms"] < 0.05, summary  # N: the tasks whose essential force is zero too


def test_a_passive_ankle_on_the_surface_repeats_the_pivot_and_lock_steps():
    """The jig hand's foot moved onto its wrist joint, the wrist passive (an ankle on the surface): the
    wrist's column of J_c is the surface pivot's at every configuration, so W stays constant (the
    wrist only takes no torque), the lock-step covers it and runs as the reference."""
    scene = load_scene("jig_hand")
    arm = scene.robots[0]
    p, angle = np.array(arm.base, dtype=float), arm.base_angle
    for link in arm.links[:2]:  # the wrist joint at the start
        angle += link.q
        p = p + link.length * np.array([np.cos(angle), np.sin(angle)])
    links = tuple(dataclasses.replace(link, active=link.name != "wrist") for link in arm.links)
    foot = dataclasses.replace(scene.contacts[0], at=dataclasses.replace(scene.contacts[0].at, point=(0.0, 0.0)))
    ankle = dataclasses.replace(scene, robots=(dataclasses.replace(arm, links=links),), contacts=(foot,),
                                features=(dataclasses.replace(scene.features[0], point=tuple(p)),), attachments=(),
                                essential_position=("x",))  # two actuators: x and the normal force
    fast, reference = Simulation(ankle, record_every=1), Simulation(ankle, fast=False, record_every=1)
    assert batch.alone_reason(fast) is None
    per_step, rest = batch._Group([fast], [1]).passive_cols
    assert per_step.tolist() == [] and rest.tolist() == [2], (per_step, rest)
    fast.step(200)
    reference.step(200)
    _assert_same_series(fast, reference, "a passive ankle")


def test_an_arm_singular_at_the_start_stays_on_the_reference_and_says_why():
    """A 3-joint arm that starts stretched: J_t has rank 2 there (numpy's rank of Pinocchio's J_t), so the
    reference keeps its rank-2 forms all run; the lock-step leaves it to the reference and names why."""
    scene = load_scene(SCENES / "arm3_stretched_start.toml")
    sim = Simulation(scene)
    J_t = sim.mechanism.jacobians(sim.mechanism.q_start)[0]
    assert np.linalg.matrix_rank(J_t) == 2 and np.count_nonzero(np.any(J_t != 0.0, axis=0)) == 3
    assert batch.alone_reason(sim) == "an end effector singular at the start"
    assert sim.path == "reference: an end effector singular at the start"
    sim.step(300)
    assert np.isfinite(sim.summary()["essential_error_rms"])
