"""The fast path against the reference (``Controller._update_reference``, the paper's equations with
SVDs) on random scenes of tests/scenes_strategy.py and random states, in every mode: the compiled
lock-step's one control step for B = 1 and B = 3 (``batch._Group._control``) to 1e-9 of scale, and
whole short runs of ``Simulation.step`` and of ``batch.step_many`` at B = 1 against
``Simulation(..., fast=False)``; what the lock-step leaves alone is so for the reason ``alone_reason``
names."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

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
    (a moving feature, fewer joints than task coordinates, a passive robot joint), each checked here on
    the controller itself."""
    c = sim._controller
    why = batch.alone_reason(sim)
    return why is not None and {
        "a moving feature": bool(c._moving), "fewer joints than task coordinates": c.task_rank < 3,
        "a passive robot joint": bool(np.any(c.passive[:c.n_robot]))}.get(why, False)


@settings(max_examples=10, **_SETTINGS)
@given(case=scene_cases(), mode=st.sampled_from(["west_asada", "p_ap", "no_force", "selection"]), size=st.sampled_from([1, 3]),
       seed=st.integers(0, 2**32 - 1))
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


def _assert_same_series(sim: Simulation, reference: Simulation, what: str) -> None:
    x, y = sim.series(), reference.series()
    for key in SERIES:
        scale = max(float(np.max(np.abs(y[key]), initial=0.0)), 1.0)  # a series may have no columns
        worst = np.max(np.abs(x[key] - y[key]), initial=0.0)
        assert worst <= RUN_REL * scale, (what, key, worst)
    assert np.array_equal(x["in_contact"], y["in_contact"]), what


@settings(max_examples=8, **_SETTINGS)
@given(case=scene_cases(), mode=st.sampled_from(["west_asada", "p_ap", "no_force", "selection"]))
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
