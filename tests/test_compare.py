"""The four controllers side by side: each row is the headless `simulate` run, and on the jig hand they
come out in the paper's order. Short runs: under a second of simulated time per mode."""

from __future__ import annotations

import numpy as np
import pytest

from hybridviz.analysis import Settings
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene
from hybridviz.sim.compare import MODES, compare
from hybridviz.tools.simulate import simulate

DURATION = {"jig_hand": 0.8}  # long enough for the force to be judged after settle = 0.5 s
DEFAULT_DURATION = 0.6


_RUNS: dict = {}


def _run(scene_id: str):
    """One comparison per scene for the whole module (the simulated time is the test's cost)."""
    if scene_id not in _RUNS:
        scene = load_scene(scene_id)
        progress = []
        result = compare(scene, duration=DURATION.get(scene.id, DEFAULT_DURATION),
                         on_progress=lambda f, mode: progress.append((f, mode)))
        _RUNS[scene_id] = scene, result, progress
    return _RUNS[scene_id]


@pytest.fixture(scope="module", params=sorted(discover()))
def run(request):
    return _run(request.param)


def test_each_row_is_the_headless_simulate_run(run):
    scene, result, _ = run
    assert tuple(r.mode for r in result.runs) == MODES
    for row in result.runs:
        if not row.ran:
            assert row.summary is None and row.trace is None
            with pytest.raises(HybridvizError) as info:
                simulate(scene.id, row.mode, result.duration)
            assert row.sentence == f"cannot run: {info.value}"
            continue
        expected = simulate(scene.id, row.mode, result.duration)[0]["summary"]
        assert set(row.summary) == set(expected)
        for key, value in expected.items():  # sums to rounding: the lock-step adds up each call's steps first
            if isinstance(value, (float, dict)):
                assert row.summary[key] == pytest.approx(value, rel=1e-9, abs=1e-15), (row.mode, key)
            else:
                assert row.summary[key] == value, (row.mode, key)


def test_the_traces_are_the_runs(run):
    scene, result, progress = run
    mechanism = Mechanism(scene)
    for row in result.runs:
        if not row.ran:
            continue
        trace = row.trace
        m = len(trace.t)
        steps = int(round(result.duration / scene.dt))
        assert m == -(-steps // 10) + 1  # every 10th step from t = 0, then the last one
        np.testing.assert_allclose(np.diff(trace.t[:-1]), 10 * scene.dt, rtol=1e-9)
        assert trace.t[-1] == pytest.approx((steps - 1) * scene.dt)
        assert trace.q.shape == (m, mechanism.n) and trace.contact_force.shape == (m, 3 * len(scene.contacts))
        np.testing.assert_allclose(trace.essential_error_norm, np.linalg.norm(trace.essential_error, axis=1))
        if row.mode == "west_asada":
            # The paper's controller: the loop stays closed and the essential force is on target.
            for q in trace.q[::10]:
                assert np.abs(mechanism.closure_residual(q)).max() < 1e-4
            settled = trace.t >= scene.task.settle
            np.testing.assert_allclose(trace.essential_force[settled], trace.essential_force_target[settled],
                                       atol=0.01 * max(1.0, np.abs(scene.task.force).max()))
            assert trace.in_contact.all() and row.motion_ok and row.force_ok
            assert row.sentence.startswith("Succeeds: ")
    fractions = [f for f, _ in progress]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)


def test_the_jig_hand_orders_the_controllers_as_the_paper_says():
    _, result, _ = _run("jig_hand")
    wa, p_ap, selection, no_force = (result.run(m) for m in MODES)
    assert wa.ran and p_ap.ran and no_force.ran
    ran = [r for r in result.runs if r.ran]
    assert min(ran, key=lambda r: r.summary["essential_error_rms"]) is wa  # west_asada best
    assert wa.summary["time_without_contact"] == 0.0
    assert wa.summary["force_error_rms"] < 0.01 * 20.0

    def loses(row):
        """Worse by at least 5x in the essential motion, or losing the task (the contact)."""
        s = row.summary
        return (s["essential_error_rms"] >= 5 * wa.summary["essential_error_rms"]
                or s["time_without_contact"] > 0)

    assert loses(p_ap) and not p_ap.motion_ok and p_ap.sentence.startswith("Fails the motion")
    if selection.ran:  # Raibert-Craig on every scene (branch i18b)
        assert loses(selection) and not (selection.motion_ok and selection.force_ok)
    else:  # today: only where the constraint is at the end effector
        assert "end effector" in selection.sentence and selection.sentence.startswith("cannot run: ")
    # no_force does not regulate the force: the 20 N it should press with are missing.
    assert no_force.summary["force_error_rms"] > 10.0 and not no_force.force_ok
    assert "force" in no_force.sentence.split(":")[0]
    # lessons/jig_hand.toml, step 8: P_ap keeps the foot down; without the force loop the foot lifts off.
    assert p_ap.summary["time_without_contact"] == 0.0 and no_force.summary["time_without_contact"] > 0.0


def test_an_impossible_task_is_a_row_in_every_mode_not_an_exception():
    scene = load_scene("jig_hand")
    settings = Settings.from_scene(scene).with_names(scene, position=("x", "y", "phi"))
    result = compare(scene, duration=0.1, settings=settings)
    for row in result.runs:
        assert not row.ran and row.sentence.startswith("cannot run: ")
        assert "3 essential motions" in row.sentence or "selection" in row.sentence


def test_a_cancelled_comparison_says_so():
    scene = load_scene("peg_in_hole")
    result = compare(scene, duration=0.5, cancel=lambda: True)
    assert [r.sentence for r in result.runs] == ["not run: the comparison was cancelled"] * len(MODES)
    calls, seen = [], []
    result = compare(scene, modes=("west_asada", "no_force"), duration=0.3,
                     on_step=lambda mode, record: seen.append((mode, record.t)),
                     cancel=lambda: calls.append(1) or len(calls) >= 2)
    assert not any(r.ran for r in result.runs) and len(calls) == 2
    # The modes advanced together, a chunk each in turn, until the second round asked to stop.
    assert [m for m, _ in seen] == ["west_asada", "no_force"] * 2
    assert [t for _, t in seen] == pytest.approx([0.099, 0.099, 0.199, 0.199])
    result = compare(scene, modes=("west_asada", "no_force"), duration=0.2, cancel=lambda: False)
    assert result.run("west_asada").ran and result.run("no_force").ran


def test_bad_arguments_are_one_clear_error():
    scene = load_scene("peg_in_hole")
    with pytest.raises(HybridvizError, match="duration must be seconds"):
        compare(scene, duration=float("nan"))
    with pytest.raises(HybridvizError, match="duration must be seconds"):
        compare(scene, duration=1e9)
    with pytest.raises(HybridvizError, match="record_every must be a whole number"):
        compare(scene, record_every=0)
    with pytest.raises(HybridvizError, match="unknown controller mode 'pid'"):
        compare(scene, modes=("pid",))


def test_a_mode_that_fails_unexpectedly_is_a_row_and_the_others_run(monkeypatch):
    from hybridviz.sim import plant

    original = plant.Simulation.step

    def step(self, n=1):
        if self.mode == "p_ap":
            raise ZeroDivisionError("boom")
        return original(self, n)

    monkeypatch.setattr(plant.Simulation, "step", step)
    result = compare(load_scene("peg_in_hole"), modes=("p_ap", "west_asada"), duration=0.05)
    assert not result.run("p_ap").ran
    assert result.run("p_ap").sentence == ("cannot run: the simulation failed (ZeroDivisionError: boom); "
                                           "this is a bug in hybridviz, please report it")
    assert result.run("west_asada").ran and result.run("west_asada").summary["steps"] == 50
