"""The batch stepper: step_many over a group against stepping each simulation alone (Simulation.step) and
against the reference path (fast=False), on every scene and mode and over square and non-square choices
of essential variables; the batched kinematics against Pinocchio; the closed-form filters against
Controller.filters; failures, zero counts, guards and uncovered mechanisms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from hybridviz.sim import batch, batch_kinematics, compiled, control, shared_space

from hybridviz.tools import bench
from hybridviz.analysis import Settings, analyze
from hybridviz.sim.control import Controller, reference_pose
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import PLANAR_ROWS, Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Simulation
from hybridviz.sim.records import StepRecord

SCENES = ("jig_hand", "peg_in_hole", "two_robot_grasp")
OFFSET = {"jig_hand": (0.004, 0.0, 0.0), "peg_in_hole": (0.0, -0.003, 0.0),  # along what each allows
          "two_robot_grasp": (0.004, 0.002, 0.01)}
SERIES = ("q", "qd", "tau", "contact_force", "force_target", "ee_position", "ee_target", "essential_error")
REL = 1e-9


def one_step(group: batch._Group, raw: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
    """One compiled controller step of a whole group from readings raw (B, raw_width): (the new state,
    ok, tau), the step's row in group.rows[0]."""
    B = len(group.sims)
    group.rows = np.zeros((1, B, group.width + 3))
    group._stepper.bind_rows(group.rows)
    group._control(np.ascontiguousarray(raw), B, 0)
    return group.new, group.ok, group.tau


@pytest.fixture(autouse=True, params=["shared spaces", "own spaces"])
def every_group_in_lock_step(monkeypatch, request):
    """Every test twice: the plants of any number of simulations in shared chipmunk spaces where they
    can (SHARE_FROM 1), and each in its own, with the compiled step (hybridviz.sim.compiled, which must
    have been built). A plant made to fail (_break_plant) steps in its own space, where
    Plant.step_values runs."""
    monkeypatch.setattr(batch, "SHARE_FROM", 10**6 if request.param == "own spaces" else 1)
    assert compiled.lockstep is not None, ("hybridviz.sim._lockstep is not built: install with a C compiler "
                                        "(`pip install -e .`)")
    can_share = shared_space.can_share
    monkeypatch.setattr(shared_space, "can_share", lambda plant: not hasattr(plant, "broken") and can_share(plant))


def _rotated(scene):
    """The scene with its first robot's base turned and moved (placements with angles); the loops close
    from the file's angles by more than a scene file may ask (scene.CLOSURE_LIMIT), so the limit is lifted,
    and a hole is made longer so that the peg starts inside it (scene validation)."""
    robot = dataclasses.replace(scene.robots[0], base_angle=0.3, base=(0.05, -0.02))
    # A hole's mouth moved 10 cm out along its axis and its depth 20 cm longer: the peg still starts in it.
    features = tuple(dataclasses.replace(f, point=tuple(np.subtract(f.point, np.multiply(0.1, f.direction))),
                                         depth=f.depth + 0.2) if f.type == "hole" else f for f in scene.features)
    return dataclasses.replace(scene, robots=(robot, *scene.robots[1:]), features=features, closure_limit=3.0)


def _settings(scene, choice):
    """Settings for a choice (position names or None, force names or None); None: the scene's."""
    if choice is None:
        return Settings.from_scene(scene)
    position, force = choice
    return Settings.from_scene(scene).with_names(scene, position=position, force=force)


def _assert_same_runs(records, expected, what: str) -> None:
    """Every step's vectors agree to REL of the run's scale; t, flags and warnings are equal."""
    assert len(records) == len(expected), f"{what}: {len(records)} records, expected {len(expected)}"
    for name in SERIES:  # flattened: the essential error changes length with the settings
        assert [getattr(r, name).shape for r in records] == [getattr(r, name).shape for r in expected], name
        a = np.concatenate([getattr(r, name) for r in records])
        b = np.concatenate([getattr(r, name) for r in expected])
        scale = max(float(np.max(np.abs(b), initial=0.0)), 1e-3)
        assert np.max(np.abs(a - b), initial=0.0) <= REL * scale, (
            f"{what}: {name} differs by {np.max(np.abs(a - b)):.3g} (scale {scale:.3g})")
    a, b = np.array([r.ee_angle for r in records]), np.array([r.ee_angle for r in expected])
    assert np.max(np.abs(a - b)) <= REL, f"{what}: ee_angle differs"
    for name in ("t", "in_contact", "torque_saturated", "warnings"):
        assert [getattr(r, name) for r in records] == [getattr(r, name) for r in expected], f"{what}: {name}"


def _assert_same_summaries(summary: dict, expected: dict, rel: float = 1e-6) -> None:
    """As tests/test_control.py: the force errors are small differences of large forces."""
    assert summary.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, float):
            assert summary[key] == pytest.approx(value, rel=rel, abs=1e-12), key
        elif isinstance(value, dict):
            assert summary[key] == pytest.approx(value, rel=rel, abs=1e-12), key
        else:
            assert summary[key] == value, key


def _assert_same_state(sim: Simulation, other: Simulation, what: str) -> None:
    """t, q, the controller's state and the plant's state agree (to rounding)."""
    assert sim.t == other.t and sim._steps == other._steps, what
    c, d = sim._controller, other._controller
    for name in ("q", "theta_d", "integral", "applied_offset", "offset"):
        a = getattr(sim, name) if name == "q" else getattr(c, name)
        b = getattr(other, name) if name == "q" else getattr(d, name)
        assert np.allclose(a, b, rtol=0, atol=1e-9 * max(1.0, float(np.max(np.abs(b), initial=0.0)))), (
            f"{what}: {name}")
    assert (c._x0 is None) == (d._x0 is None) and c._first == d._first, what
    for a, b in zip(sim._plant.read_state(), other._plant.read_state()):
        assert np.allclose(a, b, rtol=0, atol=1e-9), f"{what}: plant state"
    assert sim._plant.in_contact == other._plant.in_contact, what


# ------------------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("scene_name", SCENES)
@pytest.mark.parametrize("rotate", [False, True])
def test_batched_kinematics_equal_pinocchio(scene_name, rotate):
    """q (virtual joints from the contact), J_t, J_c, the end-effector pose, the closure residual and
    the gravity torques of MechanismKinematics against Pinocchio's frame Jacobians and
    computeGeneralizedGravity, at random configurations around the start."""
    scene = load_scene(scene_name)
    scene = _rotated(scene) if rotate else scene
    mechanism = Mechanism(scene)
    controller = Controller(mechanism, fast=False)
    kin = batch_kinematics.MechanismKinematics(mechanism, controller)
    nr = controller.n_robot
    theta = mechanism.q_start[:nr] + np.random.default_rng(3).normal(0.0, 0.3, (6, nr))
    q, pose, J_t, J_c, violation, gravity = kin.evaluate(theta)
    model, data = controller.model, controller.data
    P = list(PLANAR_ROWS)
    for b in range(len(theta)):
        q_ref = controller.measure(theta[b], np.zeros(nr))[0]  # the virtual joints' definition
        assert np.allclose(q[b], q_ref, rtol=0, atol=1e-12)
        pin.computeJointJacobians(model, data, q_ref)
        pin.updateFramePlacements(model, data)
        J_t_ref = pin.getFrameJacobian(model, data, controller._ee, pin.LOCAL_WORLD_ALIGNED)[P]
        J_c_ref = np.vstack([(pin.getFrameJacobian(model, data, fa, pin.LOCAL_WORLD_ALIGNED)
                              - pin.getFrameJacobian(model, data, fb, pin.LOCAL_WORLD_ALIGNED))[P]
                             for fa, fb in zip(controller._fa, controller._fb)])
        assert np.allclose(J_t[b], J_t_ref, rtol=0, atol=1e-12)
        assert np.allclose(J_c[b], J_c_ref, rtol=0, atol=1e-12)
        M = data.oMf[controller._ee]
        assert np.allclose(pose[b], [*M.translation[:2], np.arctan2(M.rotation[1, 0], M.rotation[0, 0])],
                           rtol=0, atol=1e-12)
        assert violation[b] == pytest.approx(np.max(np.abs(controller._residual())), abs=1e-12)
        g_ref = pin.computeGeneralizedGravity(model, data, q_ref)
        assert np.allclose(gravity[b], g_ref[:nr], rtol=0, atol=1e-11)


def test_the_kinematics_jacobians_are_the_derivatives_of_the_poses():
    """Central differences of PlanarTree.poses against PlanarTree.jacobians (a prismatic joint in)."""
    tree = batch_kinematics.PlanarTree([(-1, 0.1, 0.2, 0.3, True), (0, 1.0, 0.0, 0.0, False), (1, 0.5, 0.1, -0.2, True)],
                            [(2, 0.4, -0.3, 0.5), (1, 0.2, 0.1, 0.0)])
    q = np.array([[0.4, 0.3, -0.7]])
    nodes = [4, 5]
    x, y, c, s = tree.poses(q)
    J = tree.jacobians(x, y, c[:, 1:4], s[:, 1:4], nodes)[0]
    h = 1e-6
    for k in range(3):
        dq = np.zeros((1, 3))
        dq[0, k] = h
        (xp, yp, cp, sp), (xm, ym, cm, sm) = tree.poses(q + dq), tree.poses(q - dq)
        for i, v in enumerate(nodes):
            d = [(xp - xm)[0, v], (yp - ym)[0, v],
                 np.arctan2(sp[0, v], cp[0, v]) - np.arctan2(sm[0, v], cm[0, v])]
            assert np.allclose(np.array(d) / (2 * h), J[i, :, k], atol=1e-8)


@pytest.mark.parametrize("scene_name", SCENES)
def test_path_table_is_the_reference_pose_at_every_step(scene_name):
    scene = load_scene(scene_name)
    waypoints = np.array(scene.task.waypoints, dtype=float)
    table = batch_kinematics.path_table(waypoints, scene.task.duration, scene.dt)
    for k in range(len(table) + 5):
        disp, twist = reference_pose(waypoints, scene.task.duration, k * scene.dt)
        entry = table[min(k, len(table) - 1)]
        assert np.allclose(entry[0], disp, rtol=0, atol=1e-15), k
        assert np.allclose(entry[1], twist, rtol=0, atol=1e-15), k


# ----------------------------------------------------------------------------------- filters
@pytest.mark.parametrize("scene_name,mode,choices", [
    ("jig_hand", "west_asada", [None]), ("jig_hand", "west_asada", [(("y",), None)]),
    ("jig_hand", "west_asada", [(("x",), ())]), ("peg_in_hole", "west_asada", [(None, ("fx",))]),
    ("peg_in_hole", "p_ap", [None]), ("peg_in_hole", "selection", [None]),
    ("two_robot_grasp", "west_asada", [(("x",), ("fx", "fy"))]), ("two_robot_grasp", "p_ap", [None]),
    # mixed groups: per-simulation masks, padded Gram matrices and force filters
    ("jig_hand", "west_asada", [None, (("y",), None), (("x",), ()), (("phi", "x"), None)]),
    ("jig_hand", "no_force", [(("y",), None), None, (("x",), None)]),
    ("peg_in_hole", "west_asada", [((), ("fx",)), ((), ("mz",)), ((), ())]),  # no essential motion at all
    ("peg_in_hole", "west_asada", [None, (None, ("fx",)), ((), ("mz",)), (None, ())]),
    ("peg_in_hole", "p_ap", [(None, ("mz",)), None, ((), ())]),
    ("two_robot_grasp", "west_asada", [(("y", "x"), ("fx", "fy")), None, (None, ()), (("phi",), ("mz",))]),
])
def test_group_filters_equal_the_controllers(scene_name, mode, choices):
    """One step of the group's controller from given states: theta_d and tau against Controller.update on
    the reference path (SVD filters, eq. (29), (30), the arbitrary hold), at perturbed configurations;
    simulations of different essential variables in one group, each against its own controller."""
    scene = load_scene(scene_name)
    sims = [Simulation(scene, mode, settings=_settings(scene, choices[i % len(choices)])) for i in range(
        max(3, len(choices)))]
    for sim in sims:
        sim.step(20)
    group = batch._Group(sims, [1] * len(sims))
    assert group.mixed == (len(choices) > 1)
    B, nr, rng = len(sims), group.nr, np.random.default_rng(7)
    theta = np.array([sim._plant.read_state()[0] for sim in sims]) + rng.normal(0.0, 0.01, (B, nr))
    theta_dot = rng.normal(0.0, 0.1, (B, nr))
    f_m = np.array([sim._plant._wrench for sim in sims]) + rng.normal(0.0, 0.5, (B, group.k3))
    new, ok, tau = one_step(group, np.hstack((theta, theta_dot, f_m, np.ones((B, 1)))))
    assert ok.all()
    for i, sim in enumerate(sims):
        c = sim._controller
        out = c._update_reference(sim.t, theta[i], theta_dot[i], f_m[i], True)
        assert np.allclose(new["theta_d"][i], c.theta_d, rtol=0, atol=1e-12), i
        assert np.allclose(tau[i], out.tau[:nr], rtol=1e-9, atol=1e-9), (i, tau[i], out.tau)


# ------------------------------------------------------------------------------------ runs
CASES = [  # scene, mode, first choice, the choice set mid-run (None: the scene's)
    ("jig_hand", "west_asada", None, (("y",), None)),
    ("jig_hand", "west_asada", (("y",), None), (("x",), None)),
    ("jig_hand", "west_asada", (("x",), ()), None),
    ("jig_hand", "p_ap", None, (("y",), None)),
    ("jig_hand", "no_force", None, (("x",), None)),
    ("peg_in_hole", "west_asada", None, (None, ("fx",))),
    ("peg_in_hole", "p_ap", (None, ("fx",)), None),
    ("peg_in_hole", "selection", None, None),
    ("peg_in_hole", "selection", None, ((), None)),  # I - S follows the essential motions mid-run
    ("peg_in_hole", "no_force", None, None),
    ("two_robot_grasp", "west_asada", None, (("x", "y"), None)),
    ("two_robot_grasp", "west_asada", (("x",), None), None),
    ("two_robot_grasp", "p_ap", None, (None, ("fx", "fy"))),
    ("two_robot_grasp", "no_force", None, (("x", "y"), None)),
]
CALLS = ([300, 150, 220], [0, 170, 80], [250, 250, 1])  # then set_settings, then AFTER
AFTER = [200, 120, 201]


def _schedule(sims, step, settings_after):
    for counts in CALLS:
        step(sims, counts)
    for sim in sims:
        sim.set_settings(settings_after)
    step(sims, AFTER)


def _alone(sims, counts):
    for sim, count in zip(sims, counts):
        if count:
            sim.step(count)


@pytest.mark.parametrize("scene_name,mode,first,then", CASES)
def test_step_many_equals_each_simulation_stepped_alone(scene_name, mode, first, then):
    """A group of three with different target offsets, counts and calls, and a set_settings mid-run: the
    same records (every one kept for the first, every 10th for the others), summary and state as each
    stepped alone with Simulation.step, and the first the same as on the reference path."""
    scene = load_scene(scene_name)
    settings = _settings(scene, first)

    def make(**kw):
        sims = [Simulation(scene, mode, settings=settings, record_every=1 if i == 0 else None, **kw)
                for i in range(3)]
        for i, sim in enumerate(sims):
            sim.set_target_offset(np.array(OFFSET[scene_name]) * i)
        return sims

    batched, alone = make(), make()
    reference = make(fast=False)[:1]
    results = []
    _schedule(batched, lambda sims, counts: results.append(batch.step_many(sims, counts)),
              _settings(scene, then))
    _schedule(alone, _alone, _settings(scene, then))
    _schedule(reference, lambda sims, counts: _alone(sims, counts[:1]), _settings(scene, then))
    assert [r is None for r in results[1]] == [True, False, False], "a count of 0 gives None"
    for i, (sim, other) in enumerate(zip(batched, alone)):
        what = f"{scene_name}/{mode} {first} -> {then}, simulation {i}"
        _assert_same_runs(sim.records, other.records, what)
        _assert_same_runs([sim.last_record], [other.last_record], what + " (last record)")
        _assert_same_summaries(sim.summary(), other.summary())
        _assert_same_state(sim, other, what)
    assert results[-1][2] is batched[2].last_record
    _assert_same_runs(batched[0].records, reference[0].records, f"{scene_name}/{mode} against the reference")
    _assert_same_summaries(batched[0].summary(), reference[0].summary())


MIXES = {  # scene, the choices stepped side by side (None: the scene's), then the ones set mid-run
    "jig_hand": ("jig_hand", [None, (("y",), None), (("x",), None), (None, ()), (("phi", "x"), None)],
                 [(("y",), None), None, (("x",), None), (("y",), ()), (("x", "y"), ())]),
    "jig_hand_xy": ("jig_hand", [(("y",), None), None, (("y",), ()), (("y", "x"), ()), (("x",), None)],
                    [None, (("y", "x"), None), (("x",), ()), (("y",), None), None]),  # no phi: 2 axes
    "peg_in_hole": ("peg_in_hole", [None, (None, ("fx",)), (None, ("mz",)), ((), ("fx",)), (None, ())],
                    [(None, ()), (None, ("fx",)), (None, ("fx", "mz")), ((), ("fx",)), (None, ("mz",))]),
    "two_robot_grasp": ("two_robot_grasp",
                        [None, (None, ("fy",)), (None, ("fx", "mz")), (None, ()), (("x", "y"), None)],
                        [(("y", "x"), ("fx",)), (None, ("fy",)), None, (None, ("mz",)), None]),
}
MIXED_CALLS = ([300, 150, 220, 300, 90], [0, 170, 80, 10, 210], [130, 130, 1, 140, 130])
MIXED_AFTER = [200, 120, 201, 60, 150]


def _break_plant(sim: Simulation, at: int) -> None:
    """Make `sim`'s plant raise RuntimeError("the plant blew up") at its `at`-th step from now."""
    plant = sim._plant
    original, calls = plant.step_values, []

    def failing(*args):
        calls.append(1)
        if len(calls) == at:
            raise RuntimeError("the plant blew up")
        return original(*args)

    plant.step_values = failing
    plant.broken = True


def _count_groups(monkeypatch) -> tuple[list[int], list[int]]:
    """Record the size of every _Group step_many builds and the count of every step a simulation takes
    by itself (Simulation._step_alone)."""
    sizes, stepped_alone = [], []

    class Counted(batch._Group):
        def __init__(self, sims, counts):
            sizes.append(len(sims))
            super().__init__(sims, counts)

    step = Simulation._step_alone
    monkeypatch.setattr(batch, "_Group", Counted)
    monkeypatch.setattr(Simulation, "_step_alone", lambda self, n=1: stepped_alone.append(n) or step(self, n))
    return sizes, stepped_alone


def _count_runs(monkeypatch) -> list[int]:
    """Record the size of every group step_many runs (a call's lock-step: a group built for it or an
    earlier call's reused, batch._cached)."""
    sizes = []
    run = batch._Group.run

    def counted(self, results, members):
        sizes.append(len(self.sims))
        return run(self, results, members)

    monkeypatch.setattr(batch._Group, "run", counted)
    return sizes


@pytest.mark.parametrize("mix,mode", [
    ("jig_hand", "west_asada"), ("jig_hand", "p_ap"), ("jig_hand", "no_force"), ("jig_hand_xy", "west_asada"),
    ("peg_in_hole", "west_asada"), ("peg_in_hole", "selection"), ("two_robot_grasp", "west_asada"),
    ("two_robot_grasp", "no_force")])
def test_mixed_choices_step_in_one_lock_step_as_each_alone(mix, mode, monkeypatch):
    """Five simulations of different essential variables (positions, forces, none, square or not, axes in
    another order), counts and offsets, and a set_settings mid-run on four of them: one lock-step a call,
    no step taken alone, and the same records, summary and state as each stepped alone with
    Simulation.step, and the same runs as each on the reference path."""
    scene_name, first, then = MIXES[mix]
    scene = load_scene(scene_name)

    def make(**kw):
        sims = [Simulation(scene, mode, settings=_settings(scene, choice), record_every=1 if i == 0 else None,
                           **kw) for i, choice in enumerate(first)]
        for i, sim in enumerate(sims):
            sim.set_target_offset(np.array(OFFSET[scene_name]) * (i - 2))
        return sims

    def schedule(sims, step):
        for counts in MIXED_CALLS:
            step(sims, counts)
        for sim, choice in zip(sims[:4], then):  # the fifth keeps its choice
            sim.set_settings(_settings(scene, choice))
        step(sims, MIXED_AFTER)

    batched, alone, reference = make(), make(), make(fast=False)
    with monkeypatch.context() as patch:
        sizes, stepped_alone = _count_groups(patch)
        runs = _count_runs(patch)
        schedule(batched, batch.step_many)
    if mode != "selection":  # Raibert-Craig's I - S follows the essential motions: equal choices group
        assert runs == [5, 4, 5, 5], "every call one lock-step of all the simulations it steps"
        assert sizes == runs, "each call another set or order of counts: a group built for each"
        assert stepped_alone == [], "no simulation stepped alone"
    else:  # Raibert-Craig's I - S follows the essential motions: equal essential motions group
        # (y for four, none for ((), ("fx",)): a group of each a call; the second call steps three y ones)
        assert runs == [4, 1, 3, 1, 4, 1, 4, 1], "one lock-step a call and choice of essential motions"
        # the group of one (none) is reused while its simulation and choice do not change
        assert sizes == [4, 1, 3, 4, 4, 1], "a group built for each new set or order of counts"
        assert stepped_alone == [], "no simulation stepped alone"
    schedule(alone, _alone)
    schedule(reference, _alone)
    for i, (sim, other, ref) in enumerate(zip(batched, alone, reference)):
        what = f"{scene_name}/{mode} {first[i]} -> {then[i] if i < 4 else first[i]}, simulation {i}"
        _assert_same_runs(sim.records, other.records, what)
        _assert_same_runs([sim.last_record], [other.last_record], what + " (last record)")
        _assert_same_summaries(sim.summary(), other.summary())
        _assert_same_state(sim, other, what)
        _assert_same_runs(sim.records, ref.records, what + " against the reference")
        _assert_same_summaries(sim.summary(), ref.summary())


def test_a_failing_simulation_in_a_mixed_group_does_not_affect_the_others(monkeypatch):
    """Four jig-hand choices in one lock-step; the (y) one's plant raises at its 40th step: its result is
    the exception and its figures stop at the step before (as 39 steps alone), the others run as if
    stepped alone."""
    scene = load_scene("jig_hand")
    choices = [None, (("y",), None), (("x",), None), (None, ())]
    sims = [Simulation(scene, settings=_settings(scene, c)) for c in choices]
    alone = [Simulation(scene, settings=_settings(scene, c)) for c in choices]
    _break_plant(sims[1], at=40)
    with monkeypatch.context() as patch:
        sizes, stepped_alone = _count_groups(patch)
        results = batch.step_many(sims, [100, 100, 100, 100])
    assert sizes == [4] and stepped_alone == []
    assert isinstance(results[1], RuntimeError) and sims[1].t == pytest.approx(39 * scene.dt)
    _alone(alone, [100, 39, 100, 100])
    for i in range(4):
        _assert_same_summaries(sims[i].summary(), alone[i].summary())
        if i != 1:
            _assert_same_runs(sims[i].records, alone[i].records, f"{choices[i]} next to a failing one")


def test_general_directions_group_with_equal_choices_only(monkeypatch):
    """An essential motion along (0.6, 0.8, 0) is no axis mask: simulations of that choice lock-step
    together, apart from the axis choices (which lock-step together whatever their mix), each as alone."""
    scene = load_scene("jig_hand")
    general = dataclasses.replace(Settings.from_scene(scene), essential_position=((0.6, 0.8, 0.0),))
    settings = [general, _settings(scene, (("y",), None)), general, _settings(scene, None)]
    sims, alone = [[Simulation(scene, settings=s) for s in settings] for _ in range(2)]
    with monkeypatch.context() as patch:
        sizes, stepped_alone = _count_groups(patch)
        batch.step_many(sims, [120, 120, 120, 120])
    assert sorted(sizes) == [2, 2] and stepped_alone == []
    _alone(alone, [120, 120, 120, 120])
    for sim, other in zip(sims, alone):
        _assert_same_runs(sim.records, other.records, "general directions")
        _assert_same_summaries(sim.summary(), other.summary())


def test_records_are_built_as_simulation_step_builds_them():
    """The history's tuples turn into StepRecords on demand, the latest record is the history's last
    when that step is kept, and a drag followed by a reset of the offset runs alike."""
    scene = load_scene("jig_hand")
    batched, alone = [Simulation(scene) for _ in range(2)], [Simulation(scene) for _ in range(2)]
    for sims, step in ((batched, batch.step_many), (alone, _alone)):
        step(sims, [31, 31])
        for sim in sims:
            sim.set_target_offset([0.03, 0.0, 0.0])
        step(sims, [400, 10])
        for sim in sims:
            sim.set_target_offset([0.0, 0.0, 0.0])
        step(sims, [290, 1])
    for sim, other in zip(batched, alone):
        assert sim._pending == other._pending
        assert (sim.records[-1] is sim.last_record) == (other.records[-1] is other.last_record)
        assert all(type(r) is type(o) for r, o in zip(sim.records, other.records))
        _assert_same_runs(sim.records, other.records, "jig_hand with drags")
        _assert_same_summaries(sim.summary(), other.summary())


# ------------------------------------------------------------------------------ the group cache
def _twins(scene, count: int = 2, **kw) -> tuple[list[Simulation], list[Simulation]]:
    """Simulations on the lock-step and their twins on the reference path (fast=False), offsets apart."""
    fast, reference = [Simulation(scene, **kw) for _ in range(count)], [Simulation(scene, fast=False, **kw)
                                                                          for _ in range(count)]
    for i, (sim, ref) in enumerate(zip(fast, reference)):
        sim.set_target_offset(np.array(OFFSET[scene.id]) * (i + 1))
        ref.set_target_offset(np.array(OFFSET[scene.id]) * (i + 1))
    return fast, reference


def _assert_as_reference(sims, reference, what: str) -> None:
    for i, (sim, ref) in enumerate(zip(sims, reference)):
        _assert_same_runs(sim.records, ref.records, f"{what}, simulation {i}")
        _assert_same_runs([sim.last_record], [ref.last_record], f"{what}, simulation {i} (last record)")
        _assert_same_summaries(sim.summary(), ref.summary())
        _assert_same_state(sim, ref, f"{what}, simulation {i}")


def test_a_simulation_and_a_class_reuse_their_group_while_nothing_changed(monkeypatch):
    """Calls of the same simulations in the same order of counts build one group (one simulation, a class),
    a different set or order builds its own, and the runs are the reference path's."""
    scene = load_scene("jig_hand")
    (one, *klass), (one_ref, *klass_ref) = _twins(scene, 4)
    sizes, _ = _count_groups(monkeypatch)  # (the reference twins step alone)
    for count in (33, 33, 1, 2, 40):
        one.step(count)
        one_ref.step(count)
    assert sizes == [1], "one group for a simulation stepped alone call after call"
    calls = ([33, 33, 33], [33, 33, 33], [20, 33, 20], [32, 33, 34], [33, 33, 33], [300, 300, 300])
    for counts in calls:
        batch.step_many(klass, counts)
        _alone(klass_ref, counts)
    assert sizes == [1, 3], "a class of one choice reuses its group, whatever the order of its counts"
    klass[0].step(5)  # by itself: its own group, so the class's next call builds the class's again
    klass_ref[0].step(5)
    batch.step_many(klass, [33, 33, 33])
    _alone(klass_ref, [33, 33, 33])
    assert sizes == [1, 3, 1, 3]
    _assert_as_reference([one, *klass], [one_ref, *klass_ref], "reused groups")
    mixed = [Simulation(scene, settings=_settings(scene, c)) for c in (None, (("y",), None), (("x",), None))]
    mixed_ref = [Simulation(scene, settings=_settings(scene, c), fast=False)
                 for c in (None, (("y",), None), (("x",), None))]
    for counts in ([33, 33, 33], [33, 33, 33], [20, 33, 20], [20, 33, 20], [34, 33, 32]):
        batch.step_many(mixed, counts)
        _alone(mixed_ref, counts)
    assert sizes == [1, 3, 1, 3, 3, 3, 3], "a mixed group is reused in its own order of counts only"
    _assert_as_reference(mixed, mixed_ref, "a reused mixed group")


@pytest.mark.parametrize("change", ["reset", "set_mode", "set_settings", "set_target_offset", "fast",
                                    "record_every", "step alone"])
def test_a_cached_group_follows_what_changed_between_calls(change, monkeypatch):
    """Between two calls of a class (and of one of its simulations alone), each thing a group is built
    from or loads changes on one simulation: the next calls run as the reference path does the same."""
    scene = load_scene("jig_hand")
    sims, reference = _twins(scene, 3)
    y = _settings(scene, (("y",), None))

    def apply(sim):
        if change == "reset":
            sim.reset()
        elif change == "set_mode":
            sim.set_mode("p_ap")
        elif change == "set_settings":
            sim.set_settings(y)
        elif change == "set_target_offset":
            sim.set_target_offset([-0.006, 0.0, 0.0])
        elif change == "fast":  # a few steps on the reference loop, then the lock-step again
            sim.fast = not sim.fast
            sim.step(7)
            sim.fast = not sim.fast
        elif change == "record_every":
            sim.record_every = 1
        else:
            sim._step_alone(7)

    for counts in ([33, 33, 33], [33, 33, 33]):
        batch.step_many(sims, counts)
        _alone(reference, counts)
    apply(sims[1])
    apply(reference[1])
    for counts in ([33, 33, 33], [40, 40, 40]):
        batch.step_many(sims, counts)
        _alone(reference, counts)
    _assert_as_reference(sims, reference, f"a class after {change}")
    sims[0].step(25)  # its own group, then that group again after the change
    reference[0].step(25)
    apply(sims[0])
    apply(reference[0])
    sims[0].step(25)
    reference[0].step(25)
    _assert_as_reference(sims[:1], reference[:1], f"one simulation after {change}")


def _assert_left_as_alone(sim: Simulation, other: Simulation, what: str) -> None:
    """The state, the history (every record built, as the reference's) and the latest record agree."""
    _assert_same_state(sim, other, what)
    assert sim._controller._first == other._controller._first
    records = sim.records
    assert all(type(r) is StepRecord for r in records), f"{what}: the history holds unbuilt tuples"
    _assert_same_runs(records, other.records, what)
    assert sim.last_record is not None and sim.last_record.t == other.last_record.t, what
    _assert_same_runs([sim.last_record], [other.last_record], f"{what} (latest record)")
    _assert_same_summaries(sim.summary(), other.summary())


@pytest.mark.parametrize("at", [1, 40, 300])
@pytest.mark.parametrize("every", [1, 10])
def test_a_member_failing_mid_group_is_left_as_its_steps_alone_leave_it(at, every):
    """A plant that raises at its `at`-th step of a call (the first; mid-chunk; past a full chunk of the
    row buffer) leaves its simulation, alone (Simulation.step) or in a group of three (step_many),
    exactly as Simulation._step_alone leaves it: state, history and latest record."""
    scene = load_scene("jig_hand")
    sims, twins = [[Simulation(scene, record_every=every) for _ in range(3)] for _ in range(2)]
    for sim, twin in zip(sims, twins):
        sim.step(12)
        twin._step_alone(12)
    _break_plant(sims[1], at=at)
    _break_plant(twins[1], at=at)
    results = batch.step_many(sims, [400, 400, 400])
    with pytest.raises(RuntimeError, match="blew up"):
        twins[1]._step_alone(400)
    assert isinstance(results[1], RuntimeError) and sims[1].t == pytest.approx((12 + at - 1) * scene.dt)
    _assert_left_as_alone(sims[1], twins[1], f"a member failing at step {at} of a group")
    one, twin = Simulation(scene, record_every=every), Simulation(scene, record_every=every)
    one.step(12)
    twin._step_alone(12)
    _break_plant(one, at=at)
    _break_plant(twin, at=at)
    for sim in (one, twin):
        with pytest.raises(RuntimeError, match="blew up"):
            (sim.step if sim is one else sim._step_alone)(400)
    _assert_left_as_alone(one, twin, f"one simulation failing at step {at}")


# ----------------------------------------------------------------- the whole call in one C loop
WHOLE_CALL_CASES = [("jig_hand", "west_asada"), ("jig_hand", "no_force"), ("peg_in_hole", "west_asada"),
                    ("two_robot_grasp", "west_asada"), ("tests/scenes/arm4_jig.toml", "west_asada"),
                    ("tests/scenes/arm4_hole.toml", "west_asada"), ("tests/scenes/two_robots_3_2.toml", "west_asada"),
                    ("tests/scenes/audit_arm7.toml", "west_asada"), ("tests/scenes/audit_three_contacts.toml", "west_asada"),
                    ("tests/scenes/audit_grasp_surface.toml", "west_asada"), ("tests/scenes/rising_table.toml", "west_asada"),
                    ("tests/scenes/audit_moving_hole.toml", "west_asada"), ("tests/scenes/arm2_surface.toml", "west_asada"),
                    ("tests/scenes/two_arms7_two_tables.toml", "west_asada"), ("tests/scenes/friction_table.toml", "west_asada")]


def _step_by_step(monkeypatch) -> None:
    """Make every group take its steps one by one in Python (_lockstep), not in _lockstep.run_steps."""
    monkeypatch.setattr(batch._Group, "_compiled_plants", lambda self: None)


def _assert_identical(sim: Simulation, other: Simulation, what: str) -> None:
    """The same run bit for bit: every series, the summary, the state, the latest record."""
    a, b = sim.series(), other.series()
    for key in b:
        assert np.array_equal(a[key], b[key]), f"{what}: {key}"
    assert sim.summary() == other.summary(), what
    assert sim._q == other._q and sim._plant.read_state() == other._plant.read_state(), what
    assert sim._plant._wrench == other._plant._wrench and sim._plant.in_contact == other._plant.in_contact, what
    c, d = sim._controller, other._controller
    assert (c._theta_d, c._integral, c._applied, c._x0, c._first) == (d._theta_d, d._integral, d._applied,
                                                                     d._x0, d._first), what
    assert np.array_equal(sim.last_record.q, other.last_record.q) and sim.last_record.t == other.last_record.t


@pytest.mark.parametrize("scene_name,mode", WHOLE_CALL_CASES)
def test_the_whole_call_loop_is_the_step_by_step_loop_bit_for_bit(scene_name, mode, monkeypatch):
    """_lockstep.run_steps (controller, compiled plants, commit, a call's steps in one C loop) leaves exactly
    what the step-by-step loop leaves: one simulation and a group of three, counts across the row buffer's
    chunks, a drag between calls, every step kept and every tenth (the jig hand without its force loop
    loses its contact)."""
    scene = load_scene(scene_name)
    calls = [[300, 300, 300], [33, 20, 33], [1, 1, 1], [520, 7, 520]]

    def run(sims):
        one, *group = sims
        for i, counts in enumerate(calls):
            one.step(counts[0])
            batch.step_many(group, counts)
            if i == 1:
                for sim in sims:
                    sim.set_target_offset(np.array(OFFSET.get(scene_name, (0.003, 0.0, 0.0))) * 0.5)
        return sims

    def make():
        return [Simulation(scene, mode, record_every=1 if i % 2 else None) for i in range(4)]

    taken = []
    original = compiled.lockstep.run_steps
    with monkeypatch.context() as patch:
        patch.setattr(compiled.lockstep, "run_steps", lambda *a: taken.append(original(*a)) or taken[-1])
        whole = run(make())
    with monkeypatch.context() as patch:
        _step_by_step(patch)
        stepwise = run(make())
    if batch.SHARE_FROM > 3:  # own spaces: every call in the C loop (shared spaces: the group's go step by step)
        assert sum(taken) == sum(c[0] for c in calls) + sum(max(c) for c in calls), "every step in run_steps"
    assert all(t >= 1 for t in taken)
    if mode == "no_force" and scene_name == "jig_hand":
        assert whole[0].summary()["time_without_contact"] > 0, "the contact is lost"
    for i, (sim, other) in enumerate(zip(whole, stepwise)):
        _assert_identical(sim, other, f"{scene_name}/{mode}, simulation {i}")


def test_a_refused_solve_in_the_whole_call_loop_is_read_as_the_step_by_step_loop_reads_it(monkeypatch):
    """Where the compiled inverse-dynamics solve is refused (forced every 50th step), both loops read that
    step's hole wrench with the reference (Plant._reference_wrenches): the same run bit for bit."""
    scene = load_scene("peg_in_hole")
    original, done = compiled.lockstep.run_steps, []

    def refusing(stepper, plants, row_step, raw, before, unsolved, b, s, count):  # one step a call
        done.append(original(stepper, plants, row_step, raw, before, unsolved, b, s, 1))
        if done[-1] and sum(done) % 50 == 0:
            unsolved[:b] = True
        return done[-1]

    sims = {}
    for loop in ("whole", "stepwise"):
        sim = Simulation(scene, record_every=1)
        with monkeypatch.context() as patch:
            if loop == "whole":
                patch.setattr(compiled.lockstep, "run_steps", refusing)
                sim.step(1)
                sim.step(400)
            else:
                _step_by_step(patch)
                step, calls = sim._plant._compiled_step, []

                def refused(tau, theta, theta_dot):
                    calls.append(1)
                    out = step(tau, theta, theta_dot)
                    return (*out[:4], out[4] and len(calls) % 50 != 0)

                sim._plant._compiled_step = refused
                sim.step(401)
        sims[loop] = sim
    if batch.SHARE_FROM > 1:  # (shared spaces: a group of one is not in one)
        assert sum(done) == 401, "every step in run_steps"
    _assert_identical(sims["whole"], sims["stepwise"], "refused solves")


# ------------------------------------------------------------------------ failures and guards
def test_counts_of_zero_leave_a_simulation_untouched():
    scene = load_scene("jig_hand")
    sims = [Simulation(scene) for _ in range(3)]
    batch.step_many(sims, [120, 120, 120])
    before = (sims[0].t, sims[0].records, sims[0].summary(), sims[0]._controller.theta_d,
              sims[0]._plant.read_state(), sims[0].last_record)
    results = batch.step_many(sims, [0, 50, 70])
    after = (sims[0].t, sims[0].records, sims[0].summary(), sims[0]._controller.theta_d,
             sims[0]._plant.read_state(), sims[0].last_record)
    assert results[0] is None and results[1].t == pytest.approx(169 * scene.dt)
    assert before[0] == after[0] and before[2] == after[2] and before[5] is after[5]
    assert len(before[1]) == len(after[1]) and np.array_equal(before[3], after[3])
    assert before[4] == after[4]
    assert batch.step_many([], []) == []


def test_a_failing_simulation_does_not_affect_the_others():
    """Its plant raises at its 40th step of a call: its result is the exception, its history stops at
    the step before, and the two others run as if stepped alone; a negative count is that one's error."""
    scene = load_scene("peg_in_hole")
    sims, alone = [Simulation(scene) for _ in range(3)], [Simulation(scene) for _ in range(3)]
    for i, (sim, other) in enumerate(zip(sims, alone)):
        sim.set_target_offset([0.0, -0.003 * i, 0.0])
        other.set_target_offset([0.0, -0.003 * i, 0.0])
    _break_plant(sims[1], at=40)
    results = batch.step_many(sims, [100, 100, 100])
    assert isinstance(results[1], RuntimeError) and "blew up" in str(results[1])
    assert sims[1].t == pytest.approx(39 * scene.dt) and len(sims[1].summary()) > 0
    _alone(alone, [100, 100, 100])
    for i in (0, 2):
        _assert_same_runs(sims[i].records, alone[i].records, f"simulation {i} next to a failing one")
    results = batch.step_many(sims, [10, -1, 10])
    assert isinstance(results[1], HybridvizError) and "n >= 1" in str(results[1])
    assert results[0].t == pytest.approx(109 * scene.dt)
    with pytest.raises(ValueError, match="one count per simulation"):
        batch.step_many(sims, [1, 2])
    with pytest.raises(ValueError, match="the same simulation twice"):
        batch.step_many([sims[0], sims[0]], [1, 2])


@pytest.mark.parametrize("choices", [[(("y",), None)] * 3, [(("y",), None), None, (("x",), ())]])
def test_a_simulation_past_a_guard_takes_the_step_alone(monkeypatch, choices):
    """Rows whose inverse fails the condition guard step alone (Simulation._step_alone(1)), the others keep the
    lock-step; every row past the guard at every step gives the same runs too (one choice, mixed)."""
    scene = load_scene("jig_hand")
    original = batch._Group._control
    calls = []

    def flaky(self, raw, b, s):  # every 7th step, row 1 past a guard
        all_ok = original(self, raw, b, s)
        calls.append(1)
        if len(calls) % 7 == 0 and b > 1:
            self.ok[1] = False
            return False
        return all_ok

    stepped_alone = []
    step = Simulation._step_alone
    monkeypatch.setattr(Simulation, "_step_alone", lambda self, n=1: stepped_alone.append(n) or step(self, n))
    batched = [Simulation(scene, settings=_settings(scene, c)) for c in choices]
    alone = [Simulation(scene, settings=_settings(scene, c)) for c in choices]
    for i, (sim, other) in enumerate(zip(batched, alone)):
        sim.set_target_offset([0.01 * i, 0.0, 0.0])
        other.set_target_offset([0.01 * i, 0.0, 0.0])
    monkeypatch.setattr(batch._Group, "_control", flaky)
    with monkeypatch.context() as patch:
        _step_by_step(patch)  # the flaky guard is the step-by-step loop's (_control); the real one below is
        batch.step_many(batched, [300, 300, 300])  # both loops' (run_steps stops before such a step)
    assert len(stepped_alone) == 300 // 7 and set(stepped_alone) == {1}, "past the guard: Simulation.step(1)"
    monkeypatch.setattr(batch._Group, "_control", original)
    _alone(alone, [300, 300, 300])
    for sim, other in zip(batched, alone):
        _assert_same_runs(sim.records, other.records, "jig_hand y with steps alone")
        _assert_same_summaries(sim.summary(), other.summary())
        _assert_same_state(sim, other, "jig_hand y with steps alone")
    monkeypatch.setattr(control, "FAST_COND_LIMIT", 0.0)  # every closed form is ill-conditioned
    stepped_alone.clear()
    batch.step_many(batched, [50, 50, 50])
    assert len(stepped_alone) == 150
    _alone(alone, [50, 50, 50])
    for sim, other in zip(batched, alone):
        _assert_same_runs(sim.records, other.records, "every step alone")


def test_what_the_batch_does_not_cover_steps_alone():
    """The reference path (fast=False) and an overridden filters step alone, with Simulation.step's own
    results; a passive robot joint lock-steps (W at each step: tests/test_fast_path.py and test_lockstep.py
    hold it to the reference)."""
    scene = load_scene("two_robot_grasp")
    links = tuple(dataclasses.replace(link, active=(i != 1)) for i, link in enumerate(scene.robots[1].links))
    right = dataclasses.replace(scene.robots[1], links=links)
    passive = dataclasses.replace(scene, robots=(scene.robots[0], right))
    assert batch._group_key(Simulation(passive), 1) is not None, "a passive robot joint lock-steps"
    cases = {"reference path": lambda: Simulation(scene, fast=False)}
    for what, make in cases.items():
        sims, alone = [make(), make()], [make(), make()]
        assert all(batch._group_key(sim, 1) is None for sim in sims), what
        batch.step_many(sims, [60, 40])
        _alone(alone, [60, 40])
        for sim, other in zip(sims, alone):
            assert all(np.array_equal(a.tau, b.tau) for a, b in zip(sim.records, other.records)), what
    sim = Simulation(load_scene("jig_hand"))
    sim._controller.filters = sim._controller.filters  # an instance override: the reference path
    assert batch._group_key(sim, 1) is None


def test_a_group_the_compiled_step_refuses_steps_each_alone(monkeypatch):
    """Dimensions the compiled step refuses (its ValueError, forced here) leave each simulation to its own
    step, with its own results."""
    scene = load_scene("jig_hand")
    sims, alone = [Simulation(scene) for _ in range(2)], [Simulation(scene) for _ in range(2)]

    def refuse(self):
        raise ValueError("_lockstep.Stepper: inconsistent dimensions")

    monkeypatch.setattr(batch._Group, "_make_stepper", refuse)
    results = batch.step_many(sims, [30, 20])
    assert not any(isinstance(r, Exception) for r in results), results
    _alone(alone, [30, 20])
    for sim, other in zip(sims, alone):
        _assert_same_runs(sim.records, other.records, "a refused group")


def test_measure_batch_returns_microseconds_per_simulation_step():
    figures = bench.measure_batch(load_scene("jig_hand"), sizes=(1, 3), steps=20, repeats=1)
    assert set(figures) == {1, 3} and all(v > 0.0 for v in figures.values())


def test_every_covered_group_lock_steps_from_one_and_none_without_the_compiled_step(monkeypatch):
    """One simulation is a lock-step of one, mixed choices or not; without the compiled step
    (compiled.lockstep None) no group is built and every simulation takes its own step, with the same
    runs."""
    scene = load_scene("jig_hand")
    others = [Simulation(scene), Simulation(scene, settings=_settings(scene, (("y",), None)))]
    _alone(others, [60, 60])
    sizes, stepped_alone = _count_groups(monkeypatch)
    sims = [Simulation(scene), Simulation(scene, settings=_settings(scene, (("y",), None)))]
    batch.step_many(sims[:1], [20])
    batch.step_many(sims[1:], [20])
    batch.step_many(sims, [20, 20])
    assert sizes == [1, 1, 2] and stepped_alone == []
    monkeypatch.setattr(compiled, "lockstep", None)
    assert batch.alone_reason(sims[0]) == "the lock-step is not compiled"
    assert sims[0].path == "reference: the lock-step is not compiled", "Simulation.path says alone_reason's why"
    batch.step_many(sims, [20, 20])
    assert sizes == [1, 1, 2] and stepped_alone == [20, 20]
    for sim, other in zip(sims, others):
        _assert_same_runs(sim.records, other.records, "with and without the compiled step")


def test_the_kinematics_cache_goes_with_the_simulations():
    """The batched kinematics are remembered per Mechanism, weakly: a closed tab's cost goes with it."""
    import gc

    sims = [Simulation(load_scene("jig_hand")) for _ in range(3)]
    batch.step_many(sims, [10, 10, 10])
    mechanisms = {id(sim.mechanism) for sim in sims}
    assert mechanisms <= {id(m) for m in batch_kinematics._REMEMBERED.keys()}
    del sims
    gc.collect()
    assert not mechanisms & {id(m) for m in batch_kinematics._REMEMBERED.keys()}


def test_mechanisms_of_one_scene_object_share_their_kinematics_while_it_lives():
    """A worker rebuilds a tab's Simulation (a new Mechanism) at each Reset from the one Scene object
    it keeps: the kinematics are made once for that object, and an equal copy makes its own."""
    import gc

    scene, copy = load_scene("jig_hand"), load_scene("jig_hand")
    first, again, other = Simulation(scene), Simulation(scene), Simulation(copy)
    kin = batch_kinematics.kinematics_of(first.mechanism, first._controller)
    assert batch_kinematics.kinematics_of(again.mechanism, again._controller) is kin
    assert batch_kinematics.kinematics_of(other.mechanism, other._controller) is not kin
    theta = np.array([first.mechanism.q_start[:kin.nr], [0.3, -0.4, 0.2]])
    for a, b in zip(kin.evaluate(theta), batch_kinematics.MechanismKinematics(again.mechanism,
                                                                              again._controller).evaluate(theta)):
        if a is not None:
            np.testing.assert_array_equal(a, b)  # the same numbers as its own would be
    key = id(scene)
    del first, again, scene
    gc.collect()
    assert key not in batch_kinematics._OF_SCENE, "gone with the scene object"


def test_frames_of_the_same_choices_share_the_member_arrays_and_spaces(monkeypatch):
    """A worker steps the same tabs frame after frame: a group whose members' choices (in row order)
    are an earlier frame's takes that frame's per-simulation arrays (read only), its plants stay in
    the same shared space with no membership change, and the runs are those of each stepped alone.
    A changed choice builds its own arrays; the cache keeps MEMBER_CACHE choice sequences."""
    scene = load_scene("jig_hand")
    choices = [None, (("y",), None), (("x",), None), (None, ()), (("phi", "x"), None), (("y",), None)]

    def make():
        sims = [Simulation(scene, settings=_settings(scene, c)) for c in choices]
        for i, sim in enumerate(sims):
            sim.set_target_offset(np.array(OFFSET["jig_hand"]) * (i - 2))
        return sims

    groups = []

    class Kept(batch._Group):
        def __init__(self, sims, counts):
            super().__init__(sims, counts)
            groups.append(self)

    batched, alone = make(), make()
    with monkeypatch.context() as patch:
        patch.setattr(batch, "_Group", Kept)
        patch.setattr(batch, "MEMBER_CACHE", 2)
        for _ in range(3):
            batch.step_many(batched, [40] * len(batched))
        first, later = groups[0], groups[1:]
        for g in later:
            assert g.mixed and all(g.members[name] is first.members[name] for name in first.members)
        assert not first.members["keep_A"].flags.writeable and not first.E_f_all.flags.writeable
        host = batched[0]._plant._host
        versions = host.version if host is not None else None
        batch.step_many(batched, [40] * len(batched))
        if host is not None:  # shared spaces (this file runs every test with and without)
            assert all(sim._plant._host is host for sim in batched)
            assert host.version == versions, "no plant moved in or out between equal frames"
        batched[1].set_settings(_settings(scene, (("x",), None)))
        batch.step_many(batched, [40] * len(batched))
        changed = groups[-1]
        assert changed.members["axes"] is not first.members["axes"]
        assert changed.members["axes"][1].tolist() != first.members["axes"][1].tolist()
        for order in (batched[::-1], batched[1:] + batched[:1]):  # two more sequences: the first goes
            batch.step_many(order, [0] * len(order))  # counts of zero build no group
            batch.step_many(order, [1] * len(order))
        known = batch_kinematics.kinematics_of(batched[0].mechanism, batched[0]._controller).constants["members"]
        assert len(known) == 2 and ("west_asada", tuple(batch._choice(s._controller) for s in batched)) not in known
    for _ in range(4):
        _alone(alone, [40] * len(alone))
    alone[1].set_settings(_settings(scene, (("x",), None)))
    _alone(alone, [40] * len(alone))
    for order in (alone[::-1], alone[1:] + alone[:1]):
        _alone(order, [1] * len(order))
    for i, (sim, other) in enumerate(zip(batched, alone)):
        _assert_same_runs(sim.records, other.records, f"simulation {i}")
        _assert_same_state(sim, other, f"simulation {i}")


GRASP_AND_HOLE = """title = "Grasp and hole"
description = "A random scene of tests/scenes_strategy.py: W^T E_f square, not symmetric."

[[robots]]
name = "arm0"
base = [0.0, 0.0]
base_angle = 0.0
links = [
    { name = "arm0_j0", length = 0.5, mass = 1.9331838360904519, q = 0.0 },
    { name = "arm0_j1", length = 0.8626569781471773, mass = 1.5859850070531272, q = -1.2069024905436532 },
    { name = "arm0_j2", length = 0.8799052494227466, mass = 1.625226523793111, q = -1.320705971389303 },
    { name = "arm0_j3", length = 0.8023286311430977, mass = 2.2950138472075987, q = -1.6123392228480689 },
    { name = "arm0_j4", length = 0.43319133043676433, mass = 0.5, q = -0.8393146784773668 },
]

[[robots]]
name = "arm1"
base = [1.0655901193183626, 0.653353324918338]
base_angle = -2.2414809851150244
links = [
    { name = "arm1_j0", length = 0.8340010146699115, mass = 1.0, q = 0.0 },
    { name = "arm1_j1", length = 0.3671427805912227, mass = 1.6455099056406823, q = -0.9001116684747691 },
]

[end_effector]
robot = "arm0"
link = "arm0_j4"
point = [0.566651705618044, 0.0]

[[features]]
name = "hole1"
type = "hole"
point = [-0.19733976221663496, -0.09209245216538575]
direction = [0.2637167952612172, 0.9646001513047534]
depth = 0.1

[[attachments]]
name = "peg1"
role = "peg"
robot = "arm0"
link = "arm0_j4"
shape = "segment"
start = [0.43319133043676433, 0.0]
end = [0.566651705618044, 0.0]

[[contacts]]
name = "c0"
type = "grasp"
at = { robot = "arm0", link = "arm0_j0", point = [0.18009695019772604, 0.0], angle = 3.141592653589793 }
other = { robot = "arm1", link = "arm1_j1", point = [0.3671427805912227, 0.0] }

[[contacts]]
name = "c1"
type = "hole"
at = { robot = "arm0", link = "arm0_j4", point = [0.566651705618044, 0.0], angle = 0.0 }
feature = "hole1"

[defaults]
essential_position = ["x"]
essential_force = ["c0.fx", "c0.fy", "c0.mz", "c1.fx", "c1.mz"]
contact_force = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
dr = [0.02, 0.01, 0.0]

[task]
duration = 2.0
waypoints = [[0.02, 0.0, 0.0]]
force = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
settle = 0.5
"""
"""Two contacts (a grasp on the first link, a peg in an inclined hole) found by tests/scenes_strategy.py:
five essential forces on the five wrenches that load no passive joint, so the force filter is constant,
J_c^T W (E_f^T W)^-1 E_f^T, with V = W^T E_f square and not symmetric (every single-contact scene's is)."""


def test_a_constant_force_filter_of_an_unsymmetric_V_is_eq_30(tmp_path):
    """The constant force filter against the analysis's F_f of eq. (30), and a lock-step of three
    simulations against each alone (the transpose of V took the lock-step 1e-5 off from its third call)."""
    (tmp_path / "grasp_and_hole.toml").write_text(GRASP_AND_HOLE)
    scene = load_scene("grasp_and_hole", tmp_path)
    sims = [Simulation(scene, record_every=1) for _ in range(3)]
    group = batch._Group(sims, [1] * 3)
    V, M_f = group._force_filter(sims[0]._controller.E_f)
    assert V.shape[0] == V.shape[1] and np.abs(V - V.T).max() > 0.1  # the case this test is for
    mechanism = sims[0].mechanism
    J_t, J_c = mechanism.jacobians(mechanism.q_start)
    F_f = analyze(mechanism, mechanism.q_start, np.zeros(3), Settings.from_scene(scene)).F_f
    assert np.allclose(J_c.T @ M_f, F_f @ J_c.T, rtol=0, atol=1e-9)
    alone = [Simulation(scene, record_every=1) for _ in range(3)]
    for i, (a, b) in enumerate(zip(sims, alone)):
        a.set_target_offset([0.002 * i, -0.001 * i, 0.0])
        b.set_target_offset([0.002 * i, -0.001 * i, 0.0])
    for _ in range(3):
        assert batch._group_key(sims[0], 40) is not None
        results = batch.step_many(sims, [40] * 3)
        assert not any(isinstance(r, Exception) for r in results), results
        _alone(alone, [40] * 3)
    for sim, other in zip(sims, alone):
        x, y = sim.series(), other.series()
        for key in ("q", "tau", "contact_force"):
            scale = max(float(np.max(np.abs(y[key]))), 1.0)
            assert np.max(np.abs(x[key] - y[key])) <= 1e-9 * scale, key
