"""Plants in a shared chipmunk space (hybridviz.sim.shared_space) against the same plants each in its own space:
bit for bit, through contacts that open and close, moves in and out, reorders and departures; what may
share and what may not; the one case a move does not carry (a contact broken in the last steps)."""

from __future__ import annotations

import numpy as np
import pytest

from hybridviz.sim import batch, compiled, shared_space
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim.shared_space import SharedSpace, can_share
from hybridviz.sim.plant import Plant, Simulation


@pytest.fixture(autouse=True, params=["compiled sensors", "python sensors"])
def sensors(request, monkeypatch):
    """Every test twice: the shared spaces' contact sensors read by the compiled loop
    (``_lockstep.surface_sensors``, which must have been built) and by the plants' Python callbacks (the
    lock-step compiled all the same: without it no plant shares a space)."""
    assert compiled.lockstep is not None, "hybridviz.sim._lockstep is not built: pip install -e . with a C compiler"
    if request.param == "python sensors":
        monkeypatch.setattr(SharedSpace, "_compiled_sensors", lambda self, sensors: None)
    return request.param


def _plants(n: int, scene_name: str = "jig_hand") -> list[Plant]:
    scene = load_scene(scene_name)
    mechanism = Mechanism(scene)
    return [Plant(scene, mechanism) for _ in range(n)]


def _state(plant: Plant) -> list:
    theta, theta_dot = plant.read_state()
    return [*theta, *theta_dot, *plant._wrench, plant.in_contact]


def _step_alone(plant: Plant, tau: np.ndarray) -> None:
    theta, theta_dot = plant.read_state()
    plant.step_values(tau.tolist(), theta, theta_dot)


def _torques(rng, step: int, B: int, nr: int) -> np.ndarray:
    """Random torques, large enough every other 100 steps to lift the feet off and put them down."""
    tau = rng.normal(0.0, 2.0, (B, nr))
    return tau * 0.2 if step % 200 < 100 else tau


def test_the_jig_hand_can_share_and_the_others_cannot():
    """The jig hand (one surface contact) shares; the peg and the grasp read their wrench from inverse
    dynamics (the per-plant Pinocchio step), so they step in their own spaces."""
    assert can_share(_plants(1)[0])
    assert not can_share(_plants(1, "peg_in_hole")[0])
    assert not can_share(_plants(1, "two_robot_grasp")[0])


def test_shared_plants_step_bit_for_bit_as_each_alone(sensors):
    """Six jig hands under random torques (feet lifting off and landing), in and out of one shared space
    every few steps (moves, departures from the middle of chipmunk's arrays, reorders), against six
    stepped each in its own space: the same state, wrench and contact flag at every step, to the bit.
    Plants out of the space step alone; one stays idle (a paused tab) for a stretch in both runs."""
    B, steps = 6, 1500
    alone, shared = _plants(B), _plants(B)
    nr = alone[0].n_robot
    space = SharedSpace(shared[0])
    space.bind(shared)
    rng = np.random.default_rng(7)
    moves = 0
    for step in range(steps):
        tau = _torques(rng, step, B, nr)
        idle = 3 if 400 <= step < 460 else None
        for i, plant in enumerate(alone):
            if i != idle:
                _step_alone(plant, tau[i])
        members = [shared.index(p) for p in space.plants]
        if idle in members:
            space.release(shared[idle])
            members.remove(idle)
        if members:
            space.step(tau[members])
        for i, plant in enumerate(shared):
            if plant._host is None and i != idle:
                _step_alone(plant, tau[i])
        space.sync()
        assert [_state(p) for p in shared] == [_state(p) for p in alone], f"step {step}"
        movable = [p for p in shared if not shared_space._recently_broken(p)]
        if step % 7 == 0 and movable:
            plant = movable[rng.integers(len(movable))]
            if plant._host is None:
                space.admit(plant)
            else:
                space.release(plant)
            moves += 1
        if step % 50 == 0:
            stay = [p for p in space.plants if shared_space._recently_broken(p)]
            others = [p for p in movable if rng.random() < 0.6]
            space.bind(list(rng.permutation(np.array(stay + others, dtype=object))))
    contacts = sum(1 for p in alone if p.in_contact)
    assert moves > 150 and 0 < contacts <= B  # the run moved plants and the feet touch
    assert (space._layout[-1] is not None) == (sensors == "compiled sensors")  # the loop this run tested


def test_a_plant_in_contact_moves_every_step_bit_for_bit():
    """A foot held on the surface (the torques of a controlled run, 20 N on the surface), its plant moved
    in and out of a shared space at every step: the contact (its warm-start impulses) goes with it, so
    the force reading is the one alone, to the bit."""
    sim = Simulation(load_scene("jig_hand"), record_every=1)
    sim.set_target_offset(np.array([0.004, 0.0, 0.0]))
    sim.step(400)
    alone, shared = _plants(1)[0], _plants(3)
    nr = alone.n_robot
    torques = [r.tau[:nr] for r in sim.records]
    space = SharedSpace(shared[0])
    space.bind(shared)
    for step, tau in enumerate(torques):
        _step_alone(alone, tau)
        if shared[0]._host is None:
            _step_alone(shared[0], tau)
            space.step(np.tile(tau, (2, 1)))
            space.admit(shared[0])
        else:
            space.step(np.tile(tau, (3, 1)))
            space.sync()
            space.release(shared[0])
        assert _state(shared[0]) == _state(alone), f"step {step}"
    assert all(r.in_contact for r in sim.records) and np.linalg.norm(alone.wrench) > 10.0


def test_a_just_broken_contact_waits_before_it_moves_in():
    """bind does not admit a plant whose contact broke in the last steps (a move would forget it): the
    plant steps in its own space, and joins once chipmunk has forgotten the contact."""
    plant, other = _plants(2)
    touched = False
    for _ in range(400):  # no torque: the arm settles on its foot, then bounces off
        _step_alone(plant, np.zeros(3))
        touched |= plant.in_contact
        if touched and not plant.in_contact:
            break
    assert touched and not plant.in_contact and shared_space._recently_broken(plant)
    space = SharedSpace(other)
    assert space.bind([other, plant]) == [other] and plant._host is None
    for _ in range(400):
        _step_alone(plant, np.zeros(3))
        if not shared_space._recently_broken(plant):
            break
    assert not shared_space._recently_broken(plant)
    assert space.bind([other, plant]) == [other, plant] and plant._host is space


def test_a_shared_space_holds_32_plants_and_a_group_uses_more_spaces():
    """One collision bit a plant: the 33rd is refused with the reason; a lock-step of 40 jig hands uses
    two shared spaces (32 + 8), each plant in one."""
    plants = _plants(33)
    space = SharedSpace(plants[0])
    for plant in plants[:32]:
        space.admit(plant)
    with pytest.raises(ValueError, match="at most 32"):
        space.admit(plants[32])
    scene = load_scene("jig_hand")
    sims = [Simulation(scene) for _ in range(40)]
    group = batch._Group(sims, [10] * 40)
    group._share_plants()
    assert sorted(len(h.plants) for h, _ in group._hosted) == [8, 32]
    assert sorted(i for _, rows in group._hosted for i in rows.tolist()) == list(range(40))


def test_another_scene_is_refused():
    """A plant of another space signature (here: another gravity) cannot join."""
    scene = load_scene("jig_hand")
    other = Plant(scene.__class__(**{**scene.__dict__, "gravity": (0.0, -1.0)}), Mechanism(scene))
    space = SharedSpace(_plants(1)[0])
    assert not space.accepts(other)
    with pytest.raises(ValueError, match="cannot share"):
        space.admit(other)


def test_a_hosted_plant_stepped_on_its_own_leaves_and_no_other_moves(monkeypatch):
    """Simulation.step on one simulation of a lock-step (a paused tab's Step button) first takes its plant
    out of the shared space: the others stay where they were (to the bit), and it steps as it would alone
    (to rounding: the lock-step's controller equals Simulation.step's to rounding, tests/test_batch.py)."""
    scene = load_scene("jig_hand")
    sims, twins = [Simulation(scene) for _ in range(5)], [Simulation(scene) for _ in range(5)]
    for sim, twin in zip(sims, twins):
        sim.set_target_offset(np.array([0.003, 0.0, 0.0]))
        twin.set_target_offset(np.array([0.003, 0.0, 0.0]))
    batch.step_many(sims, [40] * 5)
    for twin in twins:
        twin.step(40)
    host = sims[0]._plant._host
    assert host is not None and len(host.plants) == 5
    others = [_state(sim._plant) for sim in sims[1:]]
    sims[0].step(25)
    twins[0].step(25)
    assert sims[0]._plant._host is None and len(host.plants) == 4
    assert [_state(sim._plant) for sim in sims[1:]] == others
    assert np.allclose(_state(sims[0]._plant), _state(twins[0]._plant), rtol=0, atol=1e-9)
    sims[2].reset()  # a reset plant leaves too (a new plant takes its place)
    assert len(host.plants) == 3
