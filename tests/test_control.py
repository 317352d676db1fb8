"""The hybrid controller at work in the plant: one physical-outcome test per scene and mode, the
closed-form filters against the paper's literal formulas, ``Simulation.step`` (the compiled lock-step)
against the reference loop (``fast=False``: every scene and mode, to 1e-9 of each series' scale), and the
simulate command."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hybridviz.analysis import Settings, analyze
from hybridviz.sim import compiled, control
from hybridviz.sim.control import Controller, InfeasibleTaskError, reference_pose
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Simulation

ROOT = Path(__file__).resolve().parent.parent


def _run(scene_name: str, mode: str, seconds: float | None = None, scene=None) -> Simulation:
    scene = scene or load_scene(scene_name)
    sim = Simulation(scene, mode, record_every=1)
    duration = seconds if seconds is not None else scene.task.duration + scene.task.settle
    sim.step(int(round(duration / scene.dt)))
    return sim


@pytest.fixture(scope="module")
def jig():
    return {mode: _run("jig_hand", mode) for mode in ("west_asada", "p_ap", "no_force")}


@pytest.mark.parametrize("scene_name", ["jig_hand", "peg_in_hole", "two_robot_grasp"])
def test_closed_form_filters_equal_the_literal_formulas(scene_name):
    scene = load_scene(scene_name)
    mechanism = Mechanism(scene)
    controller = Controller(mechanism)
    q, _, J_t, J_c = controller.measure(mechanism.q_start[:controller.n_robot], np.zeros(controller.n_robot))
    F, _, _, force_map = controller.filters(J_t, J_c)
    a = analyze(mechanism, q, scene.dr, Settings.from_scene(scene))
    assert np.allclose(F, a.F_p, atol=1e-9), "F_p closed form differs from eq. (29)"
    assert np.allclose(force_map, a.F_f @ J_c.T, atol=1e-9), "F_f J_c^T closed form differs from eq. (30)"


def test_selection_filter_is_the_position_filter_for_the_peg():
    """With the constraint at the end effector, Raibert-Craig's I - S is West-Asada's filter."""
    mechanism = Mechanism(load_scene("peg_in_hole"))
    controller = Controller(mechanism, "selection")
    q, _, J_t, J_c = controller.measure(mechanism.q_start[:3], np.zeros(3))
    F_sel, _, _, _ = controller.filters(J_t, J_c)
    controller.set_mode("west_asada")
    F_p, _, _, _ = controller.filters(J_t, J_c)
    assert np.allclose(J_t @ F_sel, J_t @ F_p, atol=1e-9)


def test_reference_path_reaches_each_waypoint_smoothly():
    waypoints = np.array([[0.15, 0.1, 0.0], [0.3, 0.0, 0.0]])
    d, v = reference_pose(waypoints, 4.0, 2.0)
    assert np.allclose(d, waypoints[0]) and np.allclose(v, 0.0)
    d, v = reference_pose(waypoints, 4.0, 5.0)
    assert np.allclose(d, waypoints[1]) and np.allclose(v, 0.0)


def test_jig_hand_west_asada_regulates_force_and_tracks(jig):
    sim = jig["west_asada"]
    after = [r for r in sim.records if r.t >= 0.5]
    normal = np.array([-r.contact_force[1] for r in after])
    assert np.all(np.abs(normal - 20.0) < 0.05 * 20.0), (
        f"the normal force left 20 N +- 5 %: {normal.min():.2f} .. {normal.max():.2f} N")
    errors = np.array([r.essential_error for r in sim.records])
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    assert rms < 0.002, f"essential tracking error {rms * 1000:.2f} mm RMS (limit 2 mm)"
    assert all(r.in_contact for r in sim.records), "the jig hand lost contact"
    assert sim.summary()["time_without_contact"] == 0.0
    final = sim.records[-1]
    x0 = sim.mechanism.end_effector_pose(sim.mechanism.q_start)[0]
    assert final.ee_position[0] - x0[0] == pytest.approx(0.3, abs=0.002), "the end effector moved 0.3 m"


def test_jig_hand_p_ap_alone_tracks_much_worse(jig):
    good = jig["west_asada"].summary()["essential_error_rms"]
    bad = jig["p_ap"].summary()["essential_error_rms"]
    assert bad > 5 * good, f"P_ap alone: {bad * 1000:.2f} mm RMS vs the filter's {good * 1000:.2f} mm"


def test_jig_hand_without_force_loop_does_not_regulate_force(jig):
    sim = jig["no_force"]
    summary = sim.summary()
    normal = np.array([-r.contact_force[1] for r in sim.records if r.t >= 0.5])
    assert summary["time_without_contact"] > 0 or np.max(np.abs(normal - 20.0)) > 2.0
    assert any("contact lost" in w for r in sim.records for w in r.warnings)


@pytest.mark.parametrize("mode", ["west_asada", "selection"])
def test_peg_is_inserted_with_no_lateral_force(mode):
    sim = _run("peg_in_hole", mode)
    start = sim.mechanism.end_effector_pose(sim.mechanism.q_start)[0]
    final = sim.records[-1]
    assert final.ee_position[1] - start[1] == pytest.approx(-0.05, abs=0.002), "the peg went in 5 cm"
    lateral = np.array([r.contact_force[0] for r in sim.records if r.t >= sim.scene.task.settle])
    moment = np.array([r.contact_force[2] for r in sim.records if r.t >= sim.scene.task.settle])
    assert np.sqrt(np.mean(lateral**2)) < 1.0, "lateral force above 1 N RMS"
    assert np.sqrt(np.mean(moment**2)) < 0.1, "moment above 0.1 N m RMS"


def test_two_robots_carry_the_object_and_squeeze_it():
    sim = _run("two_robot_grasp", "west_asada")
    errors = np.array([r.essential_error[:2] for r in sim.records])  # x, y of the object
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    assert rms < 0.002, f"the object left its path: {rms * 1000:.2f} mm RMS"
    squeeze = np.array([r.contact_force[0] for r in sim.records if r.t >= sim.scene.task.settle])
    assert np.all(np.abs(squeeze - 10.0) < 1.0), f"squeeze {squeeze.min():.2f} .. {squeeze.max():.2f} N"


def test_unknown_mode_is_refused_and_the_run_goes_on():
    sim = Simulation(load_scene("jig_hand"))
    with pytest.raises(HybridvizError, match="unknown controller mode 'bogus'"):
        sim.set_mode("bogus")
    assert sim.mode == "west_asada"
    sim.set_mode("selection")  # Raibert-Craig applies to every scene (tests/test_every_scene.py)
    sim.set_mode("p_ap")
    assert sim.mode == "p_ap"


def test_torque_limit_hits_are_reported():
    scene = load_scene("jig_hand")
    robot = scene.robots[0]
    # 4.5 N m: above the elbow's 3.93 N m of the arm's own weight at the start (a scene that cannot hold it
    # is refused at load), below what pressing the foot down takes
    weak = dataclasses.replace(robot, links=tuple(dataclasses.replace(l, torque_limit=4.5) for l in robot.links))
    sim = Simulation(dataclasses.replace(scene, robots=(weak,)))
    record = sim.step(50)
    assert record.torque_saturated and any("torque limit" in w for w in record.warnings)
    assert np.all(np.abs(record.tau) <= 4.5 + 1e-12)
    assert sim.summary()["torque_limit_hits"] > 0


def test_target_offset_moves_the_end_effector():
    sim = Simulation(load_scene("jig_hand"))
    sim.step(600)
    x_before = sim.records[-1].ee_position[0]
    sim.set_target_offset([0.05, 0.0, 0.0])
    sim.step(600)
    moved = sim.records[-1]
    assert moved.ee_position[0] - x_before > 0.05, "the drag moved the end effector along x"
    assert np.max(np.abs(moved.essential_error)) < 0.002, "and it follows the dragged target"
    assert moved.in_contact
    with pytest.raises(HybridvizError):
        sim.set_target_offset([1.0, 2.0])


@pytest.mark.parametrize("phase", [0.0, 1.6, 3.1, 4.7])
def test_a_drag_moving_every_frame_keeps_the_jig_hand_on_its_surface(phase):
    """The load test's student: the target pulled round a 5 cm circle (4 s a turn), a new offset every
    frame (33 steps). With the offset followed at full speed frame by frame, every one of these lost
    contact within 1.7 s and the arm flailed at its torque limits."""
    scene = load_scene("jig_hand")
    sim = Simulation(scene, record_seconds=5.0)
    lost, worst = [], 0.0
    for frame in range(90):  # 3 s
        a = phase + 2.0 * np.pi * frame / 30.0 / 4.0
        sim.set_target_offset(np.array(scene.dr) + 0.05 * np.array([np.cos(a), np.sin(a), 0.0]))
        record = sim.step(33)
        if not record.in_contact:
            lost.append(record.t)
        worst = max(worst, float(np.max(np.abs(record.essential_error))))
    assert not lost, f"contact lost at t = {lost[0]:.3f} s"
    assert worst < 0.01, f"essential error up to {worst * 1e3:.1f} mm"
    assert sim.summary()["torque_limit_hits"] == 0


@pytest.mark.parametrize("phase,fast", [(3.75, True), (3.75, False), (4.5, True)])
def test_a_contact_lost_near_a_singular_configuration_is_regained_without_flailing(phase, fast):
    """The same circle drag for 8 s, from the two phases (of 26 tried, 0.25 apart) where the hand
    target nears a singular configuration of the constrained arm and the foot lifts off. With F's
    feedback alone off contact, the arm then spun at its torque limits (joint rates of hundreds of
    rad/s, 1.2 and 1.8 s off the surface, metres of error, NaN within seconds); with the feedback on
    every joint while the contact is lost, it is back on the surface within steps."""
    scene = load_scene("jig_hand")
    sim = Simulation(scene, record_seconds=10.0, record_every=1, fast=fast)
    for frame in range(240):
        a = phase + 2.0 * np.pi * frame / 30.0 / 4.0
        sim.set_target_offset(np.array(scene.dr) + 0.05 * np.array([np.cos(a), np.sin(a), 0.0]))
        sim.step(33)
    records, summary = sim.records, sim.summary()
    assert 0.0 < summary["time_without_contact"] < 0.05, "the foot lifts off, and only briefly"
    assert float(np.max(np.abs([r.qd for r in records]))) < 5.0, "no joint may spin up [rad/s]"
    assert summary["torque_limit_hits"] == 0
    assert float(np.max(np.abs([r.essential_error for r in records]))) < 0.01
    assert records[-1].in_contact


@pytest.mark.parametrize("fast", [True, False])
def test_the_applied_offset_reaches_the_requested_one_exactly(fast):
    """First order toward it (never faster than OFFSET_SPEED), then the last 1e-9 in one step."""
    controller = Controller(Mechanism(load_scene("jig_hand")), fast=fast)
    sim = Simulation(load_scene("jig_hand"), fast=fast)
    sim.set_target_offset([0.03, -0.01, 0.02])
    applied = [np.zeros(3)]
    for _ in range(3000):
        sim.step(1)
        applied.append(sim._controller.applied_offset)
    steps = np.abs(np.diff(applied, axis=0))
    assert np.all(steps <= controller.OFFSET_SPEED * sim.dt * (1 + 1e-12))
    assert steps[0, 0] == pytest.approx(controller.OFFSET_SPEED * sim.dt)  # 8 dt * 0.03 is more
    assert steps[0, 1] == pytest.approx(controller.OFFSET_RATE * sim.dt * 0.01)
    assert np.array_equal(applied[-1], [0.03, -0.01, 0.02])


def test_simulate_command_writes_a_json_summary_and_the_series_as_npz(tmp_path):
    out = tmp_path / "run.json"
    done = subprocess.run([sys.executable, "app.py", "simulate", "--scene", "peg_in_hole", "--duration", "0.2",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert result["scene"] == "peg_in_hole" and result["mode"] == "west_asada" and result["version"] == 2
    assert result["series"]["file"] == "run.npz" and result["series"]["steps"] == 200
    series = np.load(tmp_path / "run.npz")
    assert series["t"].shape == (200,) and series["q"].shape == (200, 4)
    assert result["series"]["columns"]["q"] == result["joints"]
    assert series["essential_error"].shape == (200, 1) and series["in_contact"].all()
    assert np.allclose(np.diff(series["t"]), result["dt"])
    # The arrays are the records, step for step.
    sim = Simulation(load_scene("peg_in_hole"), record_seconds=0.201, record_every=1)
    sim.step(200)
    records = sim.records
    for name in ("q", "qd", "tau", "contact_force", "force_target", "ee_target", "essential_error"):
        np.testing.assert_array_equal(series[name], np.array([getattr(r, name) for r in records]), err_msg=name)
    np.testing.assert_array_equal(series["ee_actual"][:, :2], [r.ee_position for r in records])
    np.testing.assert_array_equal(series["ee_actual"][:, 2], [r.ee_angle for r in records])
    assert "essential tracking error" in done.stdout and "run.npz" in done.stdout


@pytest.mark.parametrize("flags", [["--mode", "bogus"], ["--duration", "-1"], ["--mode", "fast"],
                                   ["--scene", "nowhere"]])
def test_simulate_command_bad_flags_exit_2(flags):
    done = subprocess.run([sys.executable, "app.py", "simulate", *flags], cwd=ROOT, capture_output=True,
                          text=True)
    assert done.returncode == 2
    assert done.stderr.startswith("error:") and len(done.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------ the lock-step against the reference
CASES = [("jig_hand", "west_asada"), ("jig_hand", "p_ap"), ("jig_hand", "no_force"),
         ("peg_in_hole", "west_asada"), ("peg_in_hole", "p_ap"), ("peg_in_hole", "selection"),
         ("peg_in_hole", "no_force"), ("two_robot_grasp", "west_asada"), ("two_robot_grasp", "p_ap"),
         ("two_robot_grasp", "no_force")]
SERIES = ("q", "qd", "tau", "contact_force", "force_target", "ee_position", "ee_target", "essential_error")
REL = 1e-9
# The default runs as the commit before the arbitrary-direction hold (45abb16) had them, on the float path
# retired since (the lock-step and the reference agree with them to rounding):
# (essential_error_rms, force_error_rms, sum |q|, sum |tau|, sum |contact_force|) over the whole task.
# Every default uses all its allowable degrees of freedom, so (I - F_p) P_ap = 0 and nothing may change.
BEFORE = {
    # no_force: the foot lifts off at the first step and stays off; since the feedback acts on every
    # joint off contact (control's "Contact lost"), the arm hovers there (joint rates under 0.3 rad/s).
    ("jig_hand", "no_force"): (0.00015960967696541562, 19.990306610212706, 16829.529909670313,
                               166455.06916225376, 31.102880627596722),
    ("jig_hand", "p_ap"): (0.0578419369743873, 0.0005080097433937317, 17168.218335545076, 38526.82521921133,
                           69980.00003491002),
    ("jig_hand", "west_asada"): (0.00010297802098596741, 0.0007710645886550577, 16878.19543179204,
                                 40796.51592861733, 69980.00001079321),
    ("peg_in_hole", "no_force"): (7.627610823150831e-05, 0.36200145194132105, 9785.64461786118,
                                  113334.26992331001, 1678.8147297762248),
    ("peg_in_hole", "p_ap"): (0.00985658722144964, 0.0013668696963361473, 9770.844578707514,
                              113959.44302531419, 595.8455342061516),
    ("peg_in_hole", "selection"): (7.62745724008277e-05, 0.0019191602878046892, 9785.644734983856,
                                   113953.50093770082, 597.301845447652),
    ("peg_in_hole", "west_asada"): (7.627457239941893e-05, 0.0019191602878317672, 9785.644734983853,
                                    113953.50093770091, 597.3018454476171),
    # The grasp's wrench is read from both robots' inverse dynamics at once (least squares over their six
    # joints; Plant._prepare_dynamics), not from the right robot's three alone: its force figures moved by
    # 0.4 % and, through the force loop, its torques by 5e-5 (issue 18).
    ("two_robot_grasp", "no_force"): (0.00011426615214326943, 10.005347693584447, 26814.410298500974,
                                      167627.1354649649, 863.5341373428489),
    ("two_robot_grasp", "p_ap"): (0.09956525929666189, 0.00035453755931099995, 27558.82658570013,
                                  193493.63406595992, 64965.22176221454),
    ("two_robot_grasp", "west_asada"): (0.00011428524547174519, 0.00042948408720951787, 26814.409943143037,
                                        208395.06783741736, 65885.25345707686),
}


def _assert_same_runs(fast: list, reference: list, what: str) -> None:
    """Every step's vectors agree to REL of the run's scale; flags and warnings are equal."""
    assert len(fast) == len(reference)
    for name in SERIES:
        a = np.array([getattr(r, name) for r in fast])
        b = np.array([getattr(r, name) for r in reference])
        scale = max(float(np.max(np.abs(b))), 1e-3)
        assert np.max(np.abs(a - b)) <= REL * scale, (
            f"{what}: {name} differs by {np.max(np.abs(a - b)):.3g} (scale {scale:.3g})")
    a = np.array([r.ee_angle for r in fast])
    b = np.array([r.ee_angle for r in reference])
    assert np.max(np.abs(a - b)) <= REL, f"{what}: ee_angle differs"
    for name in ("t", "in_contact", "torque_saturated", "warnings"):
        assert [getattr(r, name) for r in fast] == [getattr(r, name) for r in reference], f"{what}: {name}"


def _assert_same_summaries(s_fast: dict, s_ref: dict) -> None:
    assert s_fast.keys() == s_ref.keys()
    for key, value in s_ref.items():
        if isinstance(value, float):
            assert s_fast[key] == pytest.approx(value, rel=1e-6, abs=1e-12), key
        elif isinstance(value, dict):
            assert s_fast[key] == pytest.approx(value, rel=1e-6), key
        else:
            assert s_fast[key] == value, key


LOCKSTEP = "lock-step, compiled"


def _lockstep_path(sim: Simulation) -> None:
    """Assert that ``sim.step`` runs the compiled lock-step (which these tests need built)."""
    assert compiled.lockstep is not None, "hybridviz.sim._lockstep is not built (python setup.py build_ext --inplace)"
    assert sim.path == LOCKSTEP, sim.path


@pytest.mark.parametrize("scene_name,mode", CASES)
def test_lockstep_reproduces_the_reference_path(scene_name, mode):
    """The default step (``Simulation.step``: the lock-step of one simulation, compiled loops, lean plant)
    against the reference loop (fast=False: Pinocchio kinematics, SVD/QR filters, numpy), over the whole
    task, and the run's figures as they were."""
    scene = load_scene(scene_name)
    steps = int(round((scene.task.duration + scene.task.settle) / scene.dt))
    fast = Simulation(scene, mode, record_seconds=steps * scene.dt, record_every=1)
    reference = Simulation(scene, mode, record_seconds=steps * scene.dt, fast=False, record_every=1)
    _lockstep_path(fast)
    assert reference.path == "reference: the reference path (fast=False)", reference.path
    fast.step(steps)  # one call: records kept as tuples, built on demand
    reference.step(steps)
    _assert_same_runs(fast.records, reference.records, f"{scene_name}/{mode}")
    _assert_same_summaries(fast.summary(), reference.summary())
    assert np.allclose(fast.q, reference.q, rtol=0, atol=1e-12)
    for sim in (fast, reference):
        summary, records = sim.summary(), sim.records
        now = (summary["essential_error_rms"], summary["force_error_rms"],
               *(float(np.abs([getattr(r, name) for r in records]).sum()) for name in ("q", "tau", "contact_force")))
        assert now == pytest.approx(BEFORE[scene_name, mode], rel=1e-9), f"the default run changed ({sim.path})"


def test_lockstep_on_a_tilted_surface_reproduces_the_reference_path():
    """A surface at 0.1 rad: the wrenches that load no passive joint mix the contact's x and y rows and
    the essential fy is not along the normal."""
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    controller = Controller(mechanism, fast=False)
    controller.measure(mechanism.q_start[:3], np.zeros(3))
    foot = controller.data.oMf[controller._fa[0]].translation[:2]
    surface = dataclasses.replace(scene.features[0], point=(float(foot[0]), float(foot[1])),
                                  direction=(math.cos(0.1), math.sin(0.1)))
    tilted = dataclasses.replace(scene, features=(surface,))
    fast = Simulation(tilted, record_every=1)
    reference = Simulation(tilted, fast=False, record_every=1)
    _lockstep_path(fast)
    fast.step(800)
    reference.step(800)
    _assert_same_runs(fast.records, reference.records, "jig_hand on a tilted surface")
    assert fast.summary()["time_without_contact"] == 0.0


def test_lockstep_follows_mode_switches_and_drags_like_the_reference():
    """theta_d's virtual entries, the applied offset and the force integral carry over identically."""
    runs = []
    for fast in (True, False):
        sim = Simulation(load_scene("jig_hand"), fast=fast, record_every=1)
        sim.step(300)
        sim.set_target_offset([0.02, 0.0, 0.01])
        sim.step(200)
        sim.set_mode("p_ap")
        sim.step(200)
        sim.set_mode("no_force")
        sim.step(100)
        sim.set_mode("west_asada")
        sim.step(200)
        runs.append(sim.records)
    _assert_same_runs(*runs, "jig_hand with switches")


def test_ill_conditioned_steps_fall_back_to_the_reference_path(monkeypatch):
    """Past FAST_COND_LIMIT the lock-step hands the step to the reference step (SVD, rank tolerance)."""
    scene = load_scene("peg_in_hole")
    reference = Simulation(scene, fast=False, record_every=1)
    reference.step(300)
    monkeypatch.setattr(control, "FAST_COND_LIMIT", 0.0)  # every closed form counts as ill-conditioned
    sim = Simulation(scene, record_every=1)
    _lockstep_path(sim)
    calls = []
    original = sim._controller._update_reference
    sim._controller._update_reference = lambda *a: calls.append(1) or original(*a)
    sim.step(300)
    assert len(calls) == 300
    _assert_same_runs(sim.records, reference.records, "fallback")


def test_update_is_the_reference_step_and_an_overridden_filters_takes_every_step():
    """Controller.update returns the reference step's ControlOutput; an instance-level ``filters`` (as the
    benchmark's naive reference installs) is what it calls, and the lock-step then leaves the simulation
    to the reference loop that calls it."""
    mechanism = Mechanism(load_scene("jig_hand"))
    theta, rate = mechanism.q_start[:3], np.zeros(3)
    force = np.array([0.0, -20.0, 0.0])
    out = Controller(mechanism).update(0.1, theta, rate, force, True)
    assert isinstance(out.tau, np.ndarray) and out.tau.shape == (mechanism.n,)
    assert out.essential_error.shape == (2,) and out.force_target.shape == (3,)
    patched = Controller(mechanism)
    seen = []
    patched.filters = lambda J_t, J_c: seen.append(1) or Controller.filters(patched, J_t, J_c)
    again = patched.update(0.1, theta, rate, force, True)
    assert seen == [1] and np.array_equal(again.tau, out.tau)
    sim = Simulation(load_scene("jig_hand"))
    calls = []
    sim._controller.filters = lambda J_t, J_c: calls.append(1) or Controller.filters(sim._controller, J_t, J_c)
    assert sim.path == "reference: its filters are overridden", sim.path
    sim.step(5)
    assert calls == [1] * 5


# ------------------------------------------------------------------ the student's essential variables
CHOICES = [  # (scene, essential position, essential force)
    ("jig_hand", ("x",), None),  # one essential motion, two allowable: B is 1 x 2
    ("jig_hand", None, ()),  # no essential force: F_f = 0
    ("peg_in_hole", None, ("fx",)),  # one essential force, two active allowable ones
    ("two_robot_grasp", None, ("fx", "fy")),  # the grasp's Gram form with two rows
]


def _chosen(scene, position, force) -> Settings:
    return Settings.from_scene(scene).with_names(scene, position=position, force=force)


@pytest.mark.parametrize("scene_name,position,force", CHOICES)
def test_chosen_essential_variables_run_alike_on_both_paths(scene_name, position, force):
    """A feasible non-default choice: the lock-step (or its fallback) against the reference path, and the
    error is measured along the chosen essential directions."""
    scene = load_scene(scene_name)
    settings = _chosen(scene, position, force)
    checks = analyze(Mechanism(scene), Mechanism(scene).q_start, np.zeros(3), settings).checks
    assert checks.position_feasible and checks.force_feasible, checks.verdict
    steps = 800
    fast = Simulation(scene, settings=settings, record_seconds=steps * scene.dt, record_every=1)
    reference = Simulation(scene, settings=settings, record_seconds=steps * scene.dt, fast=False,
                           record_every=1)
    _lockstep_path(fast)
    fast.step(steps)
    reference.step(steps)
    _assert_same_runs(fast.records, reference.records, f"{scene_name} with {settings}")
    E_p = np.array(settings.essential_position).reshape(-1, 3).T
    record = fast.records[-1]
    error = record.ee_target - np.array([*record.ee_position, record.ee_angle])
    assert np.allclose(record.essential_error, E_p.T @ error, atol=1e-12)
    names = position if position is not None else scene.essential_position
    assert tuple(fast.summary()["essential_error_rms_axes"]) == names
    _assert_same_summaries(fast.summary(), reference.summary())


def test_the_scene_settings_given_explicitly_change_nothing():
    scene = load_scene("jig_hand")
    default, explicit = Simulation(scene), Simulation(scene, settings=Settings.from_scene(scene))
    a, b = default.step(500), explicit.step(500)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.tau, b.tau)
    assert default.summary() == explicit.summary()


def test_an_impossible_choice_is_refused_with_the_analysis_reason():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = _chosen(scene, ("x", "y", "phi"), None)
    reason = analyze(mechanism, mechanism.q_start, np.zeros(3), settings).checks.position_reason
    with pytest.raises(InfeasibleTaskError, match="Position task impossible") as caught:
        Simulation(scene, settings=settings)
    assert isinstance(caught.value, HybridvizError) and reason in str(caught.value)
    sim, untouched = Simulation(scene), Simulation(scene)
    sim.step(200)
    untouched.step(200)
    with pytest.raises(InfeasibleTaskError):
        sim.set_settings(settings)
    with pytest.raises(InfeasibleTaskError, match="Force task impossible"):
        sim.set_settings(_chosen(scene, None, ("fx",)))  # the frictionless surface takes no fx
    assert sim.settings == Settings.from_scene(scene)
    a, b = sim.step(200), untouched.step(200)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.tau, b.tau), "a refused choice changed the run"


def test_settings_changed_mid_run_apply_alike_on_both_paths():
    """Dropping the essential force, then giving it back: the filters follow from the next step."""
    scene = load_scene("jig_hand")
    runs = []
    for fast in (True, False):
        sim = Simulation(scene, fast=fast, record_every=1)
        sim.step(300)
        sim.set_settings(_chosen(scene, None, ()))
        sim.step(200)
        sim.set_settings(_chosen(scene, ("x",), ("fy",)))
        sim.step(100)
        assert sim.records[-1].essential_error.shape == (1,)
        sim.set_settings(Settings.from_scene(scene))
        sim.step(200)
        runs.append(sim)
    records, other = runs[0].records, runs[1].records
    for part in (slice(0, 500), slice(500, 600), slice(600, 800)):  # alpha 2, 1, 2
        _assert_same_runs(records[part], other[part], f"jig_hand with settings changes, steps {part}")
    assert [r.essential_error.shape for r in records[599:601]] == [(1,), (2,)]
    summary = runs[0].summary()
    _assert_same_summaries(summary, runs[1].summary())
    x = np.array([r.essential_error[0] for r in records])
    y = np.array([r.essential_error[1] for r in records[:500] + records[600:]])
    assert summary["essential_error_rms_axes"]["x"] == pytest.approx(np.sqrt(np.mean(x**2)), rel=1e-9)
    assert summary["essential_error_rms_axes"]["y"] == pytest.approx(np.sqrt(np.mean(y**2)), rel=1e-9)


def test_arbitrary_directions_are_held_loosely():
    """Jig hand with only x essential: one allowable direction is arbitrary (the arm turning about its
    foot). Unheld, the foot lifted off after about 1 s and the run went wild; held at K_a = 0.05 K_p the
    hand stays on the surface for the whole task, x tracks, and y and phi stay within a loose range."""
    scene = load_scene("jig_hand")
    settings = _chosen(scene, ("x",), None)
    steps = int(round((scene.task.duration + scene.task.settle) / scene.dt))
    sim = Simulation(scene, settings=settings, record_seconds=steps * scene.dt, record_every=1)
    controller = sim._controller
    assert controller.n_allowable == 2 and controller.E_p.shape[1] == 1
    sim.step(steps)
    summary, records = sim.summary(), sim.records
    assert summary["time_without_contact"] == 0.0 and all(r.in_contact for r in records)
    assert summary["essential_error_rms"] < 0.002, "x tracks within 2 mm RMS"
    error = np.array([r.ee_target - np.array([*r.ee_position, r.ee_angle]) for r in records])
    # Loose, not free: y within 5 mm of the path and phi within 20 mrad (about 1 degree, which tilts the
    # 0.3 m leg's top by 6 mm), a range a 20 times softer loop keeps with margin; a runaway leaves it in
    # well under a second (it reached metres).
    assert np.max(np.abs(error[:, 1])) < 0.005, f"y drifted {np.max(np.abs(error[:, 1])) * 1000:.2f} mm"
    assert np.max(np.abs(error[:, 2])) < 0.02, f"phi drifted {np.max(np.abs(error[:, 2])) * 1000:.2f} mrad"
    normal = np.array([-r.contact_force[1] for r in records if r.t >= 0.5])
    assert np.all(np.abs(normal - 20.0) < 1.0), "the 20 N push is still regulated"
    # The projector itself: idempotent, annihilates F_p, moves no essential variable.
    q, _, J_t, J_c = controller.measure(np.array(records[-1].q[:3]), np.zeros(3))
    F = controller.filters(J_t, J_c)[0]
    A = controller.arbitrary_filter(J_c, F)
    assert np.allclose(A @ A, A, atol=1e-9) and np.allclose(A @ F, 0.0, atol=1e-9)
    assert np.allclose(controller.E_p.T @ J_t @ A, 0.0, atol=1e-9) and np.linalg.matrix_rank(A, 1e-9) == 1
    # Every scene's default uses all its allowable directions: no arbitrary term at all.
    for name in ("jig_hand", "peg_in_hole", "two_robot_grasp"):
        c = Controller(Mechanism(load_scene(name)))
        assert c.arbitrary_filter(*c.mechanism.jacobians(c.mechanism.q_start)[1:], None) is None
