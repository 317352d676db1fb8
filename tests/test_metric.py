"""The joint-space metric: the paper's identity and the mass-weighted (dynamically consistent) one.

Checked against independent computations: Modern Robotics 11.6's projector
``I - M^-1 J_c^T (J_c M^-1 J_c^T)^-1 J_c`` with M from a fresh Pinocchio ``crba`` and a plain matrix
inverse; M against the kinetic energy Pinocchio computes on its own; the projector's defining
properties (idempotent, M-self-adjoint, range null(J_c), the identity one's range); the essential
part of dr'' against the request's.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pinocchio as pin
import pytest

from hybridviz import linalg, snapshot
from hybridviz.analysis import Settings, analyze, mass_matrix
from hybridviz.errors import SettingsError, SnapshotError
from hybridviz.mechanism import Mechanism
from hybridviz.method import weighted_allowable_projectors
from hybridviz.motion import follow_allowable
from hybridviz.scene import load_scene
from hybridviz.sim.control import MODES

SCENES = ("jig_hand", "peg_in_hole", "two_robot_grasp")


def _configurations(mechanism: Mechanism, count: int = 4, seed: int = 3) -> list[np.ndarray]:
    """The start and a few closed configurations near it (random allowable steps, the loop re-closed)."""
    rng = np.random.default_rng(seed)
    out = [mechanism.q_start]
    q = mechanism.q_start
    while len(out) < count:
        _, J_c = mechanism.jacobians(q)
        N = linalg.null_space_basis(J_c)
        q = mechanism.close(q + N @ rng.normal(scale=0.05, size=N.shape[1]))
        out.append(q)
    return out


def _modern_robotics(J_c: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Modern Robotics (11.6): the velocity projector onto null(J_c) consistent with M, by plain inverses."""
    M_inv = np.linalg.inv(M)
    return np.eye(M.shape[0]) - M_inv @ J_c.T @ np.linalg.inv(J_c @ M_inv @ J_c.T) @ J_c


@pytest.mark.parametrize("scene_id", SCENES)
def test_mass_weighted_p_ap_is_modern_robotics_projector_with_the_identity_ones_range(scene_id):
    mechanism = Mechanism(load_scene(scene_id))
    settings = Settings.from_scene(mechanism.scene)
    mass = dataclasses.replace(settings, metric="mass")
    model = mechanism.model
    data = model.createData()  # an independent M: a fresh data, Pinocchio's crba, symmetrised by hand
    for q in _configurations(mechanism):
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        a_id = analyze(mechanism, q, np.zeros(3), settings)
        a_m = analyze(mechanism, q, np.zeros(3), mass)
        P, P_id = a_m.P_ap, a_id.P_ap
        n = mechanism.n
        assert np.allclose(P, _modern_robotics(a_m.J_c, M), atol=1e-7)
        assert np.abs(P @ P - P).max() < 1e-9  # idempotent
        assert np.abs(M @ P - P.T @ M).max() < 1e-9 * np.abs(M).max()  # M-self-adjoint
        assert np.abs(a_m.J_c @ P).max() < 1e-9  # onto null(J_c) ...
        assert linalg.rank(P) == n - linalg.rank(a_m.J_c)  # ... all of it
        assert np.allclose(P_id @ P, P, atol=1e-9) and np.allclose(P @ P_id, P_id, atol=1e-9)  # same range
        assert np.allclose(a_m.P_af, (np.eye(n) - P).T, atol=1e-12)  # (12) with the same inverse
        assert np.abs(a_m.P_af.T @ P).max() < 1e-9  # eq. (10) as read
        if not np.allclose(M, M[0, 0] * np.eye(n)):
            assert not np.allclose(P, P_id, atol=1e-6)  # the metric does change P_ap


@pytest.mark.parametrize("scene_id", SCENES)
def test_mass_matrix_is_the_kinetic_energy_pinocchio_computes(scene_id):
    mechanism = Mechanism(load_scene(scene_id))
    rng = np.random.default_rng(7)
    data = mechanism.model.createData()
    for q in _configurations(mechanism, count=2):
        M = mass_matrix(mechanism, q)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0
        v = rng.normal(size=mechanism.n)
        energy = pin.computeKineticEnergy(mechanism.model, data, q, v)
        assert abs(0.5 * v @ M @ v - energy) <= 1e-10 * (1.0 + energy)


@pytest.mark.parametrize("scene_id", SCENES)
def test_the_metric_changes_dr_prime_but_not_the_essential_part_of_dr_double_prime(scene_id):
    mechanism = Mechanism(load_scene(scene_id))
    settings = Settings.from_scene(mechanism.scene)
    rng = np.random.default_rng(11)
    changed = 0
    for q in _configurations(mechanism, count=3):
        for _ in range(3):
            dr = rng.normal(scale=(0.03, 0.03, 0.1))
            a_id = analyze(mechanism, q, dr, settings)
            a_m = analyze(mechanism, q, dr, dataclasses.replace(settings, metric="mass"))
            assert a_m.checks.position_feasible == a_id.checks.position_feasible
            P_e = a_id.wP_ep
            if a_id.checks.position_feasible:
                assert np.allclose(P_e @ a_m.dr_filtered, P_e @ dr, atol=1e-9)
                assert np.allclose(P_e @ a_id.dr_filtered, P_e @ dr, atol=1e-9)
            changed += not np.allclose(a_m.dr_allowable, a_id.dr_allowable, atol=1e-6)
            # dr' = J_t P_ap J_t+ dr with the mass-weighted P_ap, computed here from the matrices
            assert np.allclose(a_m.dr_allowable, a_m.J_t @ a_m.P_ap @ a_m.J_t_request @ dr, atol=1e-12)
    assert changed > 0  # on every shipped scene the metric moves dr'


def test_x_alone_on_the_jig_hand_leaves_a_freedom_the_metric_chooses():
    """With fewer essential motions than allowable freedoms, the metric changes dr'' outside the
    essential part too (it chooses the allowable motion nearest the request), never inside it."""
    mechanism = Mechanism(load_scene("jig_hand"))
    settings = Settings.from_scene(mechanism.scene).with_names(mechanism.scene, position=("x",))
    q, dr = mechanism.q_start, np.array([0.04, 0.02, 0.1])
    a_id = analyze(mechanism, q, dr, settings)
    a_m = analyze(mechanism, q, dr, dataclasses.replace(settings, metric="mass"))
    assert a_id.checks.position_feasible
    assert a_m.dr_filtered[0] == pytest.approx(0.04, abs=1e-9) and a_id.dr_filtered[0] == pytest.approx(0.04, abs=1e-9)
    assert not np.allclose(a_m.dr_filtered[1:], a_id.dr_filtered[1:], atol=1e-6)


def test_the_allowable_ghost_follows_the_metric():
    mechanism = Mechanism(load_scene("jig_hand"))
    q, dr = mechanism.q_start, np.array([0.002, 0.0, 0.004])
    a_m = analyze(mechanism, q, dr, dataclasses.replace(Settings.from_scene(mechanism.scene), metric="mass"))
    end = follow_allowable(mechanism, q, dr, metric="mass")
    identity = follow_allowable(mechanism, q, dr)
    # A small request: the followed motion's end-effector change is dr' to first order (a second-order
    # error), far nearer the mass-weighted dr' than the identity's ghost is.
    error = np.linalg.norm(end.moved - a_m.dr_allowable)
    assert error < 2e-5
    assert np.linalg.norm(identity.moved - a_m.dr_allowable) > 50 * error


def test_weighted_projector_refuses_a_metric_that_is_not_positive_definite():
    J_c = np.array([[1.0, 1.0, 0.0]])
    with pytest.raises(SettingsError, match="positive definite"):
        weighted_allowable_projectors(J_c, np.diag([1.0, 0.0, 1.0]))
    with pytest.raises(SettingsError, match="symmetric"):
        weighted_allowable_projectors(J_c, np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))


def test_bad_metric_settings_are_one_line_errors():
    mechanism = Mechanism(load_scene("jig_hand"))
    settings = Settings.from_scene(mechanism.scene)
    with pytest.raises(SettingsError, match="unknown joint-space metric 'kinetic'"):
        analyze(mechanism, mechanism.q_start, np.zeros(3), dataclasses.replace(settings, metric="kinetic"))
    with pytest.raises(SettingsError, match="Moore-Penrose"):
        analyze(mechanism, mechanism.q_start, np.zeros(3),
                dataclasses.replace(settings, metric="mass", inverse="one_two"))


def _snapshot_dict(metric: str = "mass", comparison=None) -> dict:
    mechanism = Mechanism(load_scene("jig_hand"))
    settings = dataclasses.replace(Settings.from_scene(mechanism.scene), metric=metric)
    analysis = analyze(mechanism, mechanism.q_start, np.array([0.02, 0.01, 0.05]), settings)
    return mechanism, snapshot.to_dict(mechanism, analysis, comparison)


def test_snapshot_records_the_metric_and_check_recomputes_with_it():
    mechanism, data = _snapshot_dict("mass")
    assert data["settings"]["metric"] == "mass"
    text = snapshot._format(data, 0)
    assert snapshot.check(text) == []
    state, _, analysis = snapshot.load(text)
    assert state.settings.metric == "mass" and state.comparison is None
    # The same snapshot read with the identity metric disagrees where the metric matters (dr', P_ap).
    data["settings"]["metric"] = "identity"
    mismatches = snapshot.check(snapshot._format(data, 0))
    assert any(m.startswith("motion.dr_allowable") for m in mismatches)
    assert any(m.startswith("matrices.P_ap") for m in mismatches)
    assert not any(m.startswith("motion.dr_filtered") for m in mismatches)  # (x, y) use every freedom


def test_snapshot_without_a_metric_reads_as_the_identity_and_a_bad_one_is_named():
    _, data = _snapshot_dict("identity")
    del data["settings"]["metric"]
    state, _, _ = snapshot.load(snapshot._format(data, 0))
    assert state.settings.metric == "identity"
    data["settings"]["metric"] = "kinetic"
    with pytest.raises(SnapshotError, match=r"field 'settings.metric': expected one of identity, mass"):
        snapshot.load(snapshot._format(data, 0))


def test_snapshot_comparison_field_is_validated():
    assert snapshot.COMPARISON_MODES == MODES
    summary = {"t": 2.0, "essential_error_rms": 1e-4, "force_error_rms": 0.1, "time_without_contact": 0.5}
    comparison = snapshot.comparison_dict("jig_hand", 2.0, [("west_asada", True, summary, "Succeeds."),
                                                            ("p_ap", False, None, "cannot run: why.")])
    assert comparison["rows"][0]["time_in_contact"] == pytest.approx(1.5)
    _, data = _snapshot_dict("identity", comparison)
    text = snapshot._format(data, 0)
    assert snapshot.check(text) == []
    state, _, _ = snapshot.load(text)
    assert state.comparison == comparison
    bad = [("scene", "peg_in_hole", "comparison.scene"), ("duration", -1.0, "comparison.duration"),
           ("rows", [], "comparison.rows")]
    for key, value, field in bad:
        broken = dict(comparison, **{key: value})
        _, data = _snapshot_dict("identity", broken)
        with pytest.raises(SnapshotError, match=f"field '{field}'"):
            snapshot.load(snapshot._format(data, 0))
    rows = [dict(comparison["rows"][0], mode="west_asada"), dict(comparison["rows"][0])]
    for broken_rows, field in ((rows, "comparison.rows[1].mode"),
                               ([dict(comparison["rows"][0], essential_error_rms=-1.0)],
                                "comparison.rows[0].essential_error_rms"),
                               ([dict(comparison["rows"][1], force_error_rms=1.0)],
                                "comparison.rows[0].force_error_rms"),
                               ([dict(comparison["rows"][0], ran="yes")], "comparison.rows[0].ran")):
        _, data = _snapshot_dict("identity", dict(comparison, rows=broken_rows))
        with pytest.raises(SnapshotError, match=re.escape(f"field '{field}'")):
            snapshot.load(snapshot._format(data, 0))


def test_the_snapshot_command_takes_the_metric(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    app = Path(__file__).resolve().parent.parent / "app.py"
    out = tmp_path / "mass.json"

    def run(*args):
        return subprocess.run([sys.executable, str(app), "snapshot", *args], capture_output=True, text=True,
                              timeout=120)

    result = run("--scene", "jig_hand", "--metric", "mass", "--out", str(out))
    assert result.returncode == 0, result.stderr
    data = snapshot.parse(out.read_text())
    assert data["settings"]["metric"] == "mass"
    mechanism = Mechanism(load_scene("jig_hand"))
    M = mass_matrix(mechanism, mechanism.q_start)
    P = np.array(data["matrices"]["P_ap"])
    assert np.abs(M @ P - P.T @ M).max() < 1e-9
    check = run("--check", str(out))
    assert check.returncode == 0 and "agrees" in check.stdout
    refused = run("--scene", "jig_hand", "--metric", "mass", "--inverse", "one_two")
    assert refused.returncode != 0 and refused.stderr.count("\n") == 1 and "Moore-Penrose" in refused.stderr
