"""A scene's dt and gains against its closed loops (hybridviz.gains): the modal masses against an
independent kinetic energy, the loops' bounds against iterating the discrete loops, and the audit's
cases (i23c) refused in one line or noted before the run, the note deserved by the run it describes."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from hybridviz import gains
from hybridviz.errors import SceneError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import SCENES_DIR, load_scene, parse_scene

HERE = Path(__file__).resolve().parent / "scenes"


def test_a_light_arm_runs_on_default_gains_scaled_to_its_lightest_mode():
    """The 2 mm arm is far too light for the default kd at its dt: the controller it simulates with has
    kd dt / m at KD_STEP_LIMIT on the lightest mode (m from the kinetic energy test's modal masses), the
    defaults' kd / kp, and a run of it stays finite (the unscaled defaults are past the explicit step's
    bound)."""
    from hybridviz.sim.control import Controller
    from hybridviz.sim.plant import Simulation

    scene = load_scene(HERE / "audit_tiny.toml")
    mechanism = Mechanism(scene)
    m = gains.modal_masses(mechanism)[0]
    assert gains.position_loop_bound(gains.DEFAULT_GAINS["kp"], gains.DEFAULT_GAINS["kd"], m, scene.dt) > 1.0
    controller = Controller(mechanism)
    assert controller.kd * scene.dt / m == pytest.approx(gains.KD_STEP_LIMIT, rel=1e-9)
    assert controller.kd / controller.kp == pytest.approx(gains.DEFAULT_GAINS["kd"] / gains.DEFAULT_GAINS["kp"])
    record = Simulation(scene).step(300)
    assert np.all(np.isfinite(record.q)) and np.all(np.isfinite(record.tau))


def _mass_matrix_from_kinetic_energy(mechanism: Mechanism, q: np.ndarray, nr: int, h: float = 1e-6) -> np.ndarray:
    """M (nr, nr) from T = sum 1/2 m |v_c|^2 + 1/2 I w^2 of the links (rods, centre half way), with the
    velocities of each centre and angle by central differences of the link poses (no Pinocchio dynamics)."""
    links = [(r.name, link) for r in mechanism.scene.robots for link in r.links]

    def centres(qq):
        poses = mechanism.link_poses(qq)
        out = []
        for robot, link in links:
            p, a = poses[(robot, link.name)]
            out.append((p + 0.5 * link.length * np.array([math.cos(a), math.sin(a)]), a))
        return out

    J = []  # per joint: the (x, y, angle) rates of each link
    for j in range(nr):
        dq = np.zeros(mechanism.n)
        dq[j] = h
        plus, minus = centres(q + dq), centres(q - dq)
        J.append([(np.append(cp, ap) - np.append(cm, am)) / (2 * h) for (cp, ap), (cm, am) in zip(plus, minus)])
    M = np.zeros((nr, nr))
    for k, (_, link) in enumerate(links):
        W = np.diag([link.mass, link.mass, link.inertia])
        V = np.array([J[j][k] for j in range(nr)])  # (nr, 3)
        M += V @ W @ V.T
    return M


@pytest.mark.parametrize("path", [SCENES_DIR / "jig_hand.toml", HERE / "audit_arm7.toml",
                                  HERE / "arm4_jig.toml"])
def test_modal_masses_are_the_rayleigh_quotients_of_the_kinetic_energy_on_the_allowable_motions(path):
    mechanism = Mechanism(load_scene(path))
    assert not any(a.mass for a in mechanism.scene.attachments)  # the energy above has rods only
    nr = sum(len(r.links) for r in mechanism.scene.robots)
    q = mechanism.q_start
    M = _mass_matrix_from_kinetic_energy(mechanism, q, nr)
    _, J_c = mechanism.jacobians(q)
    _, s, vt = np.linalg.svd(J_c)
    null = vt[np.sum(s > 1e-9):].T[:nr]  # allowable motions, their robot joints
    Q, _ = np.linalg.qr(null)
    expected = np.sort(np.linalg.eigvalsh(Q.T @ M @ Q))
    assert np.allclose(gains.modal_masses(mechanism), expected, rtol=1e-5), (gains.modal_masses(mechanism), expected)


def _grows(step, state, n=4000) -> bool:
    """Iterate a linear step from `state`; True if it has grown a hundredfold."""
    x = np.array(state, dtype=float)
    for _ in range(n):
        x = step(x)
        if not np.all(np.abs(x) < 100.0):  # grown (or overflowed)
            return True
    return False


@pytest.mark.parametrize("a, b", [(0.1, 0.1), (1.0, 1.0), (1.9, 1.0), (2.1, 1.0), (3.9, 0.01), (4.1, 0.01),
                                  (0.01, 1.95), (0.01, 2.05), (3.0, 0.4), (3.0, 0.6)])
def test_the_position_bound_separates_the_explicit_step_that_grows_from_the_one_that_settles(a, b):
    m, dt = 0.3, 1e-3
    kp, kd = a * m / dt**2, b * m / dt

    def step(x):  # the plant's semi-implicit Euler under the controller's torque read at the step's start
        pos, vel = x
        vel = vel + dt * (-kp * pos - kd * vel) / m
        return np.array([pos + dt * vel, vel])

    assert _grows(step, [1e-3, 0.0]) == (gains.position_loop_bound(kp, kd, m, dt) >= 1.0)


@pytest.mark.parametrize("kf, ki_dt", [(0.5, 0.2), (0.5, 0.9), (0.5, 1.1), (0.9, 0.15), (0.9, 0.25),
                                       (0.0, 1.9), (0.0, 2.1), (0.999, 0.001), (0.999, 0.003)])
def test_the_force_bound_separates_the_force_loop_that_grows_from_the_one_that_settles(kf, ki_dt):
    dt, target = 1e-3, 20.0
    ki = ki_dt / dt

    def step(x):  # reading f, integral I: the controller asks f_t + kf e + ki I, the rigid contact returns it
        f, integral = x
        error = target - f
        integral = integral + error * dt
        return np.array([target + kf * error + ki * integral, integral])

    def error_grows(state):
        x = np.array(state, dtype=float)
        for _ in range(20000):
            x = step(x)
            if not abs(x[0] - target) < 100.0:
                return True
        return False

    assert error_grows([target + 1.0, 0.0]) == (gains.force_loop_bound(kf, ki, dt) >= 1.0)


def _scene(scene_id: str, top: str = "", control: str = ""):
    text = (SCENES_DIR / f"{scene_id}.toml").read_text()
    if top:
        text = text.replace("[[robots]]", f"{top}\n\n[[robots]]", 1)
    if control:
        text += f"\n[control]\n{control}\n"
    return parse_scene(text, scene_id, source=f"{scene_id}.toml")


def _run(scene):
    from hybridviz.sim.plant import Simulation

    sim = Simulation(scene, "west_asada")
    sim.step(int(round((scene.task.duration + scene.task.settle) / scene.dt)))
    return sim.summary()


def _holds(s) -> bool:
    """The run holds its task: contact kept, essential error within 2 mm, force within 5 %, no saturation."""
    relative = s["force_error_max_relative"]
    force = relative < 0.05 if relative is not None else s["force_error_max"] < 0.5
    return (s["time_without_contact"] == 0.0 and s["essential_error_rms"] < 0.002 and force
            and s["torque_limit_hits"] == 0)


REFUSED = [  # the audit's diverging cases: (scene, top-level line, [control] lines, field, a fix in the message)
    ("jig_hand", "dt = 0.01", "", "dt", "control.ki = 75"),
    ("two_robot_grasp", "dt = 0.0075", "", "dt", "control.ki = 100"),
    ("jig_hand", "", "kp = 1e6", "control.kp", "control.kp = 27000"),
    ("jig_hand", "", "kd = 1e4", "control.kd", "control.kd = 54"),
    ("jig_hand", "", "kf = 0.999\nki = 1e4", "control.ki", "control.ki = 1.5"),
]


@pytest.mark.parametrize("scene_id, top, control, field, fix", REFUSED)
def test_a_loop_that_diverges_is_refused_in_one_line_and_its_fix_holds_the_task(scene_id, top, control, field, fix):
    with pytest.raises(SceneError) as info:
        Mechanism(_scene(scene_id, top, control))
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"{scene_id}.toml: field '{field}': the "), text
    assert "diverges" in text and fix in text, text
    # The fix, typed into the file: it loads with no note and the run holds its task.
    key, value = fix.split(" = ")
    fixed_control = "\n".join(line for line in control.splitlines() if not line.startswith(key.split(".")[1]))
    fixed = _scene(scene_id, top, f"{fixed_control}\n{key.split('.')[1]} = {value}")
    notes = Mechanism(fixed).gain_notes
    assert notes == () or (len(notes) == 1 and "kf = 0.999 puts the force loop's pole" in notes[0]), notes
    summary = _run(fixed)
    assert _holds(summary), summary


def test_the_diverging_cases_do_diverge():
    """What the refusals protect from: each run, forced past the check, loses its task."""
    for scene_id, top, control, *_ in REFUSED:
        scene = _scene(scene_id, top, control)
        with pytest.raises(SceneError):
            Mechanism(scene)
        check = gains.check_gains  # the verdict as it is, but for its refusal
        with mock.patch.object(gains, "check_gains", lambda m: dataclasses.replace(check(m), refusal=None)):
            summary = _run(scene)
        lost = summary["time_without_contact"] > 0.3 or summary["essential_error_rms"] > 0.05
        assert not _holds(summary) and lost, (scene_id, top, control, summary)


NOTED = [  # the audit's degrading cases: (scene, top-level line, [control] lines, words of the note)
    ("peg_in_hole", "dt = 0.002", "", "the force loop is at 40% of its stability bound"),
    ("peg_in_hole", "dt = 0.0015", "", "rings sooner than a rigid contact's"),
    ("jig_hand", "", "iterations = 1", "1 solver iteration for 1 contact is too few"),
    ("peg_in_hole", "", "iterations = 10", "too few for a hole"),
    ("jig_hand", "", "kp = 1e5", "kp = 1e+05 is stiff for dt = 0.001 s"),
    ("jig_hand", "", "kd = 1", "damped only zeta = 0.012"),
    ("two_robot_grasp", "", "kf = 0.999\nki = 0", "near -1"),
]


@pytest.mark.parametrize("scene_id, top, control, says", NOTED)
def test_a_run_that_degrades_is_noted_before_it_and_does_degrade(scene_id, top, control, says):
    scene = _scene(scene_id, top, control)
    notes = Mechanism(scene).gain_notes
    assert len(notes) >= 1 and any(says in n for n in notes), notes
    assert all("\n" not in n for n in notes)
    summary = _run(scene)
    assert not _holds(summary), summary
    assert summary["notes"][:len(notes)] == list(notes), "the run's summary says it too (simulate prints it)"


@pytest.mark.parametrize("name, says", [("audit_arm7", "control.kp = 980 tracks it"),
                                        ("audit_huge_light", "damped only zeta = 0.0043")])
def test_an_arm_the_default_gains_do_not_suit_is_noted_and_does_lag(name, says):
    scene = load_scene(HERE / f"{name}.toml")
    notes = Mechanism(scene).gain_notes
    assert any(says in n for n in notes), notes
    summary = _run(scene)
    assert summary["essential_error_rms"] > 0.002, summary


def test_the_30_m_arm_notes_fixes_within_the_format_track_its_30_cm_move_within_2_cm():
    """Both notes' values (kd at the format's largest, 1e4): 185 mm RMS at the defaults, 7 mm with them."""
    notes = Mechanism(load_scene(HERE / "audit_huge_light.toml")).gain_notes
    assert len(notes) == 2 and "control.kd = 3400 damps it" in notes[0] and "control.kp = 400000 tracks it" in notes[1]
    text = (HERE / "audit_huge_light.toml").read_text() + "\n[control]\nkp = 400000\nkd = 10000\n"
    scene = parse_scene(text, "huge")
    assert Mechanism(scene).gain_notes == ()
    summary = _run(scene)
    assert summary["essential_error_rms"] < 0.02 and _holds({**summary, "essential_error_rms": 0.0}), summary


def test_the_arm7_note_fix_tracks_within_2_mm():
    text = (HERE / "audit_arm7.toml").read_text() + "\n[control]\nkp = 980\n"
    scene = parse_scene(text, "arm7")
    assert Mechanism(scene).gain_notes == ()
    summary = _run(scene)
    assert summary["essential_error_rms"] < 0.002 and summary["time_without_contact"] == 0.0, summary


NOTED_FILES = {"audit_arm7", "audit_huge_light"}


def test_every_scene_file_that_loads_has_no_gain_note_unless_its_gains_do_not_suit_it():
    seen = set()
    for path in sorted(SCENES_DIR.glob("*.toml")) + sorted(HERE.glob("*.toml")):
        try:
            mechanism = Mechanism(load_scene(path))
        except SceneError as exc:
            assert "diverges" not in str(exc), exc  # refused for another reason, never for its gains
            continue
        if mechanism.gain_notes:
            seen.add(path.stem)
    assert seen == NOTED_FILES


@pytest.mark.parametrize("scene_id", ["jig_hand", "peg_in_hole", "two_robot_grasp"])
def test_the_shipped_scenes_hold_their_task_at_dts_the_check_lets_through_quietly(scene_id):
    """The criterion's quiet side: a dt that loads with no note holds the task (the sweep's largest)."""
    for dt in (0.0005, 0.0012):
        scene = _scene(scene_id, f"dt = {dt}")
        assert Mechanism(scene).gain_notes == (), dt
        summary = _run(scene)
        assert _holds(summary), (dt, summary)


def test_the_session_shows_the_gain_note_under_the_scene_description():
    from hybridviz.ui.session import _gain_notes

    mechanism = Mechanism(load_scene(HERE / "audit_arm7.toml"))
    notes = _gain_notes(mechanism)
    assert len(notes) == 1 and notes[0].startswith("Simulation: kp = 98.7 is soft") and notes[0].endswith(".")
    assert _gain_notes(Mechanism(load_scene("jig_hand"))) == ()


def test_a_value_to_type_is_rounded_down_to_two_figures():
    assert [gains._round_down(x) for x in (27365.0, 0.6666, 54.9)] == [27000.0, 0.66, 54.0]
    assert re.fullmatch(r"[0-9.]+", f"{gains._round_down(0.0015):g}")


def test_a_surface_that_slides_out_from_under_the_foot_is_noted_with_the_time_it_leaves():
    """The audit's surface at 10 m/s (the format's largest speed) along itself: the frictionless foot
    stays with the arm and the 6.4 m segment slides on; the run loses contact when the foot is past its
    end. The note's time is the plant's first contact loss."""
    text = (SCENES_DIR / "jig_hand.toml").read_text().replace("length = 3.2", "length = 3.2\nvelocity = [10.0, 0.0]", 1)
    scene = parse_scene(text, "fast", source="fast.toml")
    notes = Mechanism(scene).gain_notes
    assert len(notes) == 1 and "runs off its end at about t = 0.45 s" in notes[0], notes
    summary = _run(scene)
    assert summary["first_contact_loss"] == pytest.approx(0.45, abs=0.01), summary
    slow = parse_scene(text.replace("[10.0, 0.0]", "[1.0, 0.0]"), "slow")
    assert Mechanism(slow).gain_notes == () and _holds(_run(slow))


@pytest.mark.parametrize("scene_id, bad_dt", [("jig_hand", 0.01), ("two_robot_grasp", 0.0075)])
def test_the_dt_a_refusal_names_loads_quietly_and_holds_the_task(scene_id, bad_dt):
    with pytest.raises(SceneError) as info:
        Mechanism(_scene(scene_id, f"dt = {bad_dt}"))
    dt = re.search(r"try dt = ([0-9.e-]+) or", str(info.value)).group(1)
    scene = _scene(scene_id, f"dt = {dt}")
    assert Mechanism(scene).gain_notes == ()
    summary = _run(scene)
    assert _holds(summary), (dt, summary)


@pytest.mark.parametrize("velocity, says", [("[0.0, 0.1]", None), ("[0.0, -0.01]", None),
                                            ("[0.0, 0.2]", "strikes contact 'foot' at 0.2 m/s"),
                                            ("[0.0, 10.0]", "strikes contact 'foot' at 10 m/s"),
                                            ("[0.0, -0.1]", "faster than the 20 N push can bring the arm")])
def test_a_surface_moving_along_its_normal_is_noted_when_it_loses_the_foot_at_the_start(velocity, says):
    """Receding faster than the push accelerates the arm in a step (20 N dt / 0.92 kg = 0.022 m/s), or
    striking it with an impulse reading over IMPACT_RATIO times the force asked: contact lost at once."""
    text = (SCENES_DIR / "jig_hand.toml").read_text().replace("length = 3.2", f"length = 3.2\nvelocity = {velocity}", 1)
    scene = parse_scene(text, "moving")
    notes = Mechanism(scene).gain_notes
    summary = _run(scene)
    if says is None:
        assert notes == () and _holds(summary), (notes, summary)
    else:
        assert len(notes) == 1 and says in notes[0], notes
        assert summary["first_contact_loss"] is not None and summary["first_contact_loss"] < 0.01, summary
