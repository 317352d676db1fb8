"""Each scene's physical facts, and the paper's identities on random configurations of every scene."""

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hybridviz.analysis import Settings, analyze
from hybridviz.errors import SettingsError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import POSITION_AXES, discover, load_scene, parse_scene

SCENES = list(discover())


@pytest.fixture(scope="module")
def mechanisms():
    return {sid: Mechanism(load_scene(sid)) for sid in SCENES}


def _random_closed_configurations(mech, count, seed=0, size=0.15):
    """Closed configurations reached by random allowable moves from the start."""
    rng = np.random.default_rng(seed)
    q = mech.q_start
    out = [q]
    while len(out) < count:
        _, J_c = mech.jacobians(q)
        N = _null_basis(J_c)
        q = mech.close(q + N @ (size * rng.standard_normal(N.shape[1])))
        out.append(q)
    return out


def _null_basis(A, tol=1e-10):
    """Orthonormal basis of null(A) by SVD, written here independently of hybridviz.linalg."""
    _, s, Vt = np.linalg.svd(A)
    r = int(np.sum(s > tol * max(1.0, s[0] if s.size else 1.0)))
    return Vt[r:].T


def _settings(scene, position, force, inverse="moore_penrose"):
    chosen = Settings.from_scene(scene).with_names(scene, position=position, force=force)
    return replace(chosen, inverse=inverse)


# ---------------------------------------------------------------------------------------- jig hand


def test_jig_hand_allowable_spaces(mechanisms):
    mech = mechanisms["jig_hand"]
    scene = mech.scene
    a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
    assert a.checks.ranks["P_ap"] == 2, "the jig hand leaves 2 degrees of freedom"
    assert a.checks.ranks["P_af_active"] == 1, "the active joints can only press along the normal"
    normal_torque = a.J_c.T @ np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(a.P_af_active @ normal_torque, normal_torque, atol=1e-10)
    np.testing.assert_allclose(a.P_af_active, np.outer(normal_torque, normal_torque) / (normal_torque @ normal_torque),
                               atol=1e-10)


@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_jig_hand_filter_keeps_x_and_y_and_stays_on_surface(mechanisms, inverse):
    mech = mechanisms["jig_hand"]
    scene = mech.scene
    settings = _settings(scene, ("x", "y"), ("fy",), inverse)
    rng = np.random.default_rng(1)
    changed = 0
    for q in _random_closed_configurations(mech, 6, seed=2):
        dr = 0.02 * rng.standard_normal(3)
        a = analyze(mech, q, dr, settings)
        assert a.checks.position_feasible
        np.testing.assert_allclose(a.dr_filtered[:2], dr[:2], atol=1e-12,
                                   err_msg="dr'' must keep the essential x and y of dr exactly")
        changed += np.linalg.norm(a.dr_allowable[:2] - dr[:2]) > 1e-4
        # A step eps along dtheta'' leaves the foot on the surface to second order in eps.
        r1 = np.abs(mech.closure_residual(q + 1e-3 * a.dtheta_filtered / np.linalg.norm(a.dtheta_filtered)))
        r2 = np.abs(mech.closure_residual(q + 5e-4 * a.dtheta_filtered / np.linalg.norm(a.dtheta_filtered)))
        assert r1.max() < 1e-5
        assert 3.0 < r1.max() / r2.max() < 5.0, "the residual must shrink as eps^2"
    assert changed == 6, "dr' = J_t P_ap J_t+ dr changes the essential x or y of a generic dr"


def test_jig_hand_dr_filtered_is_the_same_for_both_inverses(mechanisms):
    mech = mechanisms["jig_hand"]
    scene = mech.scene
    a = analyze(mech, mech.q_start, scene.dr, _settings(scene, ("x", "y"), ("fy",), "moore_penrose"))
    b = analyze(mech, mech.q_start, scene.dr, _settings(scene, ("x", "y"), ("fy",), "one_two"))
    np.testing.assert_allclose(a.dr_filtered, b.dr_filtered, atol=1e-12)
    assert not np.allclose(a.P_ap, b.P_ap), "the 1,2-inverse gives an oblique P_ap"


def test_jig_hand_with_phi_essential_is_infeasible(mechanisms):
    mech = mechanisms["jig_hand"]
    scene = mech.scene
    a = analyze(mech, mech.q_start, scene.dr, _settings(scene, ("x", "y", "phi"), ("fy",)))
    assert not a.checks.position_feasible
    assert "3 essential motions" in a.checks.position_reason and "2" in a.checks.position_reason
    assert "impossible" in a.checks.verdict


def test_jig_hand_tangential_force_is_infeasible(mechanisms):
    """The passive slide takes the tangential force: no active torque can control f_x."""
    mech = mechanisms["jig_hand"]
    a = analyze(mech, mech.q_start, mech.scene.dr, _settings(mech.scene, ("x", "y"), ("fx",)))
    assert not a.checks.force_feasible
    assert "fx" in a.checks.force_reason


# ----------------------------------------------------------------------------------------- peg


def test_peg_allows_only_motion_along_the_hole_axis(mechanisms):
    mech = mechanisms["peg_in_hole"]
    a = analyze(mech, mech.q_start, mech.scene.dr, Settings.from_scene(mech.scene))
    assert a.checks.ranks["P_ap"] == 1
    # Every allowable joint motion moves the peg along the axis (world y) without turning it.
    U, s, _ = np.linalg.svd(a.J_t @ a.P_ap)
    assert s[0] > 1e-3 and s[1] < 1e-10
    np.testing.assert_allclose(np.abs(U[:, 0]), [0.0, 1.0, 0.0], atol=1e-10)


def test_peg_filter_equals_raibert_craig_selection(mechanisms):
    """Constraint at the end effector: J_t F_p J_t+ = I - S, S = diag(1, 0, 1) for a vertical hole."""
    mech = mechanisms["peg_in_hole"]
    I_minus_S = np.eye(3) - np.diag([1.0, 0.0, 1.0])
    for q in _random_closed_configurations(mech, 4, seed=3, size=0.03):
        a = analyze(mech, q, mech.scene.dr, Settings.from_scene(mech.scene))
        np.testing.assert_allclose(a.wF_p, I_minus_S, atol=1e-10)
        np.testing.assert_allclose(a.selection_I_minus_S, I_minus_S, atol=1e-12)
        # P_ap alone has the right range but not the right magnitude along it.
        assert abs(a.wP_ap[1, 1] - 1.0) > 1e-3 or abs(a.wP_ap[1, 0]) > 1e-3


# ----------------------------------------------------------------------------------- two robots


def test_two_robots_move_the_object_freely_and_squeeze_it(mechanisms):
    mech = mechanisms["two_robot_grasp"]
    scene = mech.scene
    a = analyze(mech, mech.q_start, scene.dr, Settings.from_scene(scene))
    assert a.checks.ranks["P_ap"] == mech.n - 3
    assert a.checks.position_feasible
    np.testing.assert_allclose(a.dr_filtered, a.dr, atol=1e-12)
    _, angle = mech.end_effector_pose(mech.q_start)
    squeeze = np.array([np.cos(angle), np.sin(angle), 0.0]) * 10.0
    tau = a.J_c.T @ squeeze
    np.testing.assert_allclose(a.P_af_active @ tau, tau, atol=1e-10)
    assert a.checks.force_feasible


# ------------------------------------------------------------------- identities on every scene


def _subsets(names):
    return [c for r in range(len(names) + 1) for c in itertools.combinations(names, r)]


@pytest.mark.parametrize("scene_id", SCENES)
@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_identities_and_feasibility_on_random_configurations(mechanisms, scene_id, inverse):
    mech = mechanisms[scene_id]
    scene = mech.scene
    force_axes = scene.force_axis_names()
    passive = ~mech.active
    rng = np.random.default_rng(4)
    for q in _random_closed_configurations(mech, 3, seed=5):
        J_t, J_c = mech.jacobians(q)
        N = _null_basis(J_c)
        B = _null_basis(J_c[:, passive].T) if passive.any() else np.eye(J_c.shape[0])
        for position in _subsets(POSITION_AXES):
            for force in _subsets(force_axes)[:8]:
                settings = _settings(scene, position, force, inverse)
                dr = 0.02 * rng.standard_normal(3)
                a = analyze(mech, q, dr, settings)
                c = a.checks
                assert c.idempotence["P_ap"] < 1e-9 and c.idempotence["P_af"] < 1e-9
                assert c.J_c_P_ap < 1e-9 and c.P_af_T_P_ap < 1e-9
                # Feasibility, decided independently: the essential components reachable by
                # allowable motions (null space of J_c), and by forces with no passive-joint torque.
                E_p = a.E_p
                want_p = np.linalg.matrix_rank(E_p.T @ J_t @ N, tol=1e-8) == E_p.shape[1] if E_p.size else True
                assert c.position_feasible == want_p, (position, c.position_reason)
                E_f = a.E_f
                want_f = np.linalg.matrix_rank(E_f.T @ B, tol=1e-8) == E_f.shape[1] if E_f.size else True
                assert c.force_feasible == want_f, (force, c.force_reason)
                if c.position_feasible:
                    for key in ("eq22", "eq23", "eq24", "eq25"):
                        assert c.residuals_position[key] < 1e-8, (key, position)
                    np.testing.assert_allclose(a.wP_ep @ a.dr_filtered, a.wP_ep @ dr, atol=1e-10)
                    assert c.idempotence["F_p"] < 1e-8
                if c.force_feasible:
                    for key in ("eq24", "eq25"):
                        assert c.residuals_force[key] < 1e-8, (key, force)
                    # The filtered torques make exactly the essential part of the requested wrench.
                    f_made = np.linalg.lstsq(J_c.T, a.tau_filtered, rcond=None)[0]
                    np.testing.assert_allclose(a.wP_ef @ f_made, a.wP_ef @ a.contact_force, atol=1e-8)
                    assert np.allclose(a.tau_filtered[passive], 0.0, atol=1e-9)
                assert abs(c.work) < 1e-9, "allowable forces do no work on allowable motions"


def test_bad_settings_are_clear_errors(mechanisms):
    mech = mechanisms["jig_hand"]
    settings = Settings.from_scene(mech.scene)
    with pytest.raises(SettingsError, match="dr must be 3 finite numbers"):
        analyze(mech, mech.q_start, [np.nan, 0, 0], settings)
    with pytest.raises(SettingsError, match="unknown essential position 'z'"):
        settings.with_names(mech.scene, position=("z",))
    with pytest.raises(SettingsError, match="unknown essential force"):
        settings.with_names(mech.scene, force=("foot.fx",))
    dependent = Settings(((1.0, 0.0, 0.0), (2.0, 0.0, 0.0)), settings.essential_force, settings.contact_force)
    with pytest.raises(SettingsError):
        analyze(mech, mech.q_start, [0.01, 0, 0], dependent)


def test_singular_configuration_is_reported_not_nan():
    """The arm stretched flat along the surface: J_t loses rank; the numbers stay finite and it says so."""
    text = Path(load_scene("jig_hand").source).read_text()
    text = text.replace("base = [0.0, 0.0]", "base = [0.0, 0.3]")
    for q in ("1.095", "-1.922", "0.827"):
        text = text.replace(f"q = {q} ", "q = 0.0 ")
    mech = Mechanism(parse_scene(text, "stretched"))
    J_t, _ = mech.jacobians(mech.q_start)
    assert np.linalg.matrix_rank(J_t) == 2, "the stretched arm cannot move its tip along itself"
    a = analyze(mech, mech.q_start, [0.01, 0.01, 0.0], Settings.from_scene(mech.scene))
    assert a.checks.singular
    assert "singular" in a.checks.verdict
    for name in ("J_t_pinv", "F_p", "F_f", "dr_filtered", "dtheta_filtered"):
        assert np.all(np.isfinite(getattr(a, name))), name


@pytest.mark.parametrize("scene_id", SCENES)
def test_twist_space_bases_span_the_allowable_and_essential_motions(mechanisms, scene_id):
    """The twist-space view draws range(J_t P_ap) and range(E_p): orthonormal bases of exactly those."""
    mech = mechanisms[scene_id]
    for q in _random_closed_configurations(mech, 3, seed=8):
        for inverse in ("moore_penrose", "one_two"):
            a = analyze(mech, q, mech.scene.dr, _settings(mech.scene, ("x", "phi"), (), inverse))
            J_t, J_c = mech.jacobians(q)
            reachable = J_t @ _null_basis(J_c)  # allowable end-effector motions, computed here
            B = a.allowable_twist_basis
            np.testing.assert_allclose(B.T @ B, np.eye(B.shape[1]), atol=1e-12)
            assert B.shape[1] == np.linalg.matrix_rank(reachable, tol=1e-9)
            np.testing.assert_allclose(B @ B.T @ reachable, reachable, atol=1e-9)
            E = a.essential_twist_basis
            np.testing.assert_allclose(E @ E.T, np.diag([1.0, 0.0, 1.0]), atol=1e-12)
            W = a.wP_ap
            idempotent = np.abs(W @ W - W).max() < 1e-9
            assert bool(a.checks.notes) == (not idempotent)


def test_blocked_direction_is_named_in_the_reason(mechanisms):
    mech = mechanisms["peg_in_hole"]
    a = analyze(mech, mech.q_start, mech.scene.dr, _settings(mech.scene, ("x",), ("fx",)))
    assert not a.checks.position_feasible
    assert a.checks.position_reason.endswith("moves the end effector along x"), a.checks.position_reason


# ------------------------------------------------- fewer joints than task coordinates (issue 18)

TEST_SCENES = Path(__file__).resolve().parent / "scenes"


@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_two_joint_arm_keeps_the_essential_part_of_dr_in_workspace_coordinates(inverse):
    """A 2-joint arm (J_t of rank 2 everywhere) held by a second robot, x and y essential.

    J_t^+ dr keeps only the part of dr that J_t can make; the analysis works in workspace coordinates, so
    dr'' keeps the requested x and y exactly, like the minimum-norm allowable joint motion computed here.
    The rank 2 is the structure's: no singular-configuration warning.
    """
    scene = load_scene(TEST_SCENES / "two_link_arm_holds_bar.toml")
    mech = Mechanism(scene)
    assert mech.structural_ranks == {"J_t": 2, "J_c": 3}
    settings = _settings(scene, ("x", "y"), (), inverse)
    rng = np.random.default_rng(11)
    lost = 0
    for q in _random_closed_configurations(mech, 5, seed=12, size=0.1):
        J_t, J_c = mech.jacobians(q)
        dr = 0.02 * rng.standard_normal(3)
        a = analyze(mech, q, dr, settings)
        assert a.checks.position_feasible and not a.checks.singular, a.checks.warnings
        assert not a.checks.warnings and any("workspace coordinates" in note for note in a.checks.notes)
        np.testing.assert_allclose(a.dr_filtered[:2], dr[:2], atol=1e-12)
        np.testing.assert_allclose(J_c @ a.dtheta_filtered, 0.0, atol=1e-12)
        np.testing.assert_allclose(a.dr_filtered, a.wF_p @ dr, atol=1e-12)
        np.testing.assert_allclose(a.dtheta_filtered, a.F_p @ a.dtheta_requested, atol=1e-12)
        if inverse == "moore_penrose":
            N = _null_basis(J_c)
            E = np.eye(3)[:, :2]
            want = N @ np.linalg.pinv(E.T @ J_t @ N) @ (E.T @ dr)
            np.testing.assert_allclose(a.dtheta_filtered, want, atol=1e-12)
        lost += np.linalg.norm((J_t @ np.linalg.pinv(J_t) @ dr)[:2] - dr[:2]) > 1e-4
    assert lost == 5, "J_t J_t+ dr loses part of the essential x, y of a generic dr"


def test_two_joint_arm_cannot_have_three_essential_motions():
    scene = load_scene(TEST_SCENES / "two_link_arm_holds_bar.toml")
    mech = Mechanism(scene)
    a = analyze(mech, mech.q_start, scene.dr, _settings(scene, ("x", "y", "phi"), ()))
    assert not a.checks.position_feasible
    assert "3 essential motions" in a.checks.position_reason


def test_friction_and_a_moving_surface_are_named_as_outside_the_papers_model():
    text = Path(load_scene("jig_hand").source).read_text().replace(
        "length = 3.2", "length = 3.2\nfriction = 0.4\nvelocity = [0.05, 0.0]")
    mech = Mechanism(parse_scene(text, "rough", source="rough.toml"))
    a = analyze(mech, mech.q_start, mech.scene.dr, Settings.from_scene(mech.scene))
    assert any("friction 0.4: the paper's model is frictionless" in note for note in a.checks.notes)
    assert any("moves at (0.05, 0) m/s" in note for note in a.checks.notes)
    plain = Mechanism(load_scene("jig_hand"))
    notes = analyze(plain, plain.q_start, plain.scene.dr, Settings.from_scene(plain.scene)).checks.notes
    assert not any("friction" in note or "moves at" in note for note in notes)
