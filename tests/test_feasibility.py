"""The feasibility table and map against independent computations on every shipped scene."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from hybridviz import feasibility, snapshot
from hybridviz.analysis import Settings, analyze, force_columns, position_columns
from hybridviz.errors import SettingsError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import POSITION_AXES, SCENES_DIR, discover, load_scene, parse_scene

SCENES = sorted(discover())


@pytest.fixture(scope="module", params=SCENES)
def setup(request):
    scene = load_scene(request.param)
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene)
    table = feasibility.feasibility_table(mechanism, mechanism.q_start, settings)
    return scene, mechanism, settings, table


def _null_basis(A: np.ndarray) -> np.ndarray:
    """Null space of A by a complete QR of A^T (not the SVD the core uses)."""
    Q, R = np.linalg.qr(A.T, mode="complete")
    r = int(np.sum(np.abs(np.diag(R)) > 1e-9))
    return Q[:, r:]


def test_every_choice_is_listed_once(setup):
    scene, _, _, table = setup
    k3 = 3 * len(scene.contacts)
    assert len(table.rows) == 2 ** 3 * 2 ** k3
    pairs = {(r.position, r.force) for r in table.rows}
    assert len(pairs) == len(table.rows)
    assert ((), ()) in pairs and (POSITION_AXES, tuple(scene.force_axis_names())) in pairs


def test_verdicts_are_the_analysis_checks(setup):
    scene, mechanism, settings, table = setup
    for row in table.rows:
        s = Settings(position_columns(row.position), force_columns(scene, row.force), settings.contact_force)
        assert row.settings == s
        checks = analyze(mechanism, mechanism.q_start, np.zeros(3), s).checks
        assert (row.position_feasible, row.force_feasible) == (checks.position_feasible, checks.force_feasible)
        assert row.feasible == (checks.position_feasible and checks.force_feasible)


def test_verdicts_agree_with_the_rank_conditions_computed_independently(setup):
    """rank(jP_ep P_ap) = rank(jP_ep) iff E_p^T J_t N has full row rank (N a basis of null(J_c));
    for forces, iff E_f^T W does (W a basis of the wrenches that load no passive joint)."""
    scene, mechanism, _, table = setup
    J_t, J_c = mechanism.jacobians(mechanism.q_start)
    N = _null_basis(J_c)
    W = _null_basis(J_c.T[~mechanism.active])
    axes = list(scene.force_axis_names())
    for row in table.rows:
        E_p = np.eye(3)[:, [POSITION_AXES.index(a) for a in row.position]]
        E_f = np.eye(len(axes))[:, [axes.index(a) for a in row.force]]
        motion_ok = np.linalg.matrix_rank(E_p.T @ J_t @ N, tol=1e-8) == E_p.shape[1] if row.position else True
        force_ok = np.linalg.matrix_rank(E_f.T @ W, tol=1e-8) == E_f.shape[1] if row.force else True
        assert (row.position_feasible, row.force_feasible) == (motion_ok, force_ok), row


def test_the_current_row_is_the_scene_default(setup):
    scene, _, _, table = setup
    row = table.rows[table.current]
    assert (row.position, row.force) == (scene.essential_position, scene.essential_force)
    assert row.feasible and row.reason.startswith("feasible:")


def test_each_reason_is_one_line_naming_the_equation(setup):
    _, _, _, table = setup
    for row in table.rows:
        assert "\n" not in row.reason
        if not row.position_feasible:
            assert "(27)" in row.reason
        if not row.force_feasible:
            assert "(30)" in row.reason


def test_jig_hand_reasons_name_the_cause():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    table = feasibility.feasibility_table(mechanism, mechanism.q_start, Settings.from_scene(scene))
    rows = {(r.position, r.force): r for r in table.rows}
    phi = rows[(("x", "y", "phi"), ("fy",))]
    assert not phi.position_feasible and phi.force_feasible
    assert "3 essential motions" in phi.reason and "2 degrees of freedom" in phi.reason
    assert "eq. (27) has no solution" in phi.reason
    fx = rows[(("x", "y"), ("fx",))]
    assert fx.position_feasible and not fx.force_feasible
    assert "passive joints" in fx.reason and "fx" in fx.reason and "(30)" in fx.reason
    # The foot can be pushed on only along the normal: every force choice with fx or mz fails.
    for (position, force), row in rows.items():
        assert row.force_feasible == (set(force) <= {"fy"})


# --------------------------------------------------------------------------------------------------
# The map


def _independent_value(J_t: np.ndarray, P_ap: np.ndarray, axes: tuple[str, ...]) -> float:
    """sigma_min(E^T J_t N)^2 = lambda_min(E^T J_t P_ap J_t^T E) for the orthogonal P_ap = N N^T."""
    E = np.eye(3)[:, [POSITION_AXES.index(a) for a in axes]]
    return float(np.sqrt(max(np.linalg.eigvalsh(E.T @ J_t @ P_ap @ J_t.T @ E)[0], 0.0)))


def test_map_value_at_the_current_configuration_is_the_figure_from_the_snapshot(setup):
    scene, mechanism, settings, _ = setup
    a = analyze(mechanism, mechanism.q_start, scene.dr, settings)
    m = snapshot.to_dict(mechanism, a)["matrices"]
    expected = _independent_value(np.array(m["J_t"]), np.array(m["P_ap"]), scene.essential_position)
    first = next(feasibility.explore(Mechanism(scene), mechanism.q_start, settings))
    assert first.count == 1
    assert first.sample.value == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert expected > 0.01  # the default task is well conditioned at the start
    np.testing.assert_allclose(first.sample.q, mechanism.q_start, atol=1e-12)


def test_map_value_is_zero_where_eq_27_has_no_solution():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene).with_names(scene, position=("x", "y", "phi"))
    first = next(feasibility.explore(mechanism, mechanism.q_start, settings))
    assert first.sample.value == 0.0


def test_map_samples_hold_the_contact_and_match_the_formula(setup):
    scene, mechanism, settings, _ = setup
    own = Mechanism(scene)
    result = feasibility.feasibility_map(own, mechanism.q_start, settings, cell=0.05, max_samples=40)
    assert len(result.samples) > 1
    cells = set()
    for sample in result.samples[::3]:
        assert np.abs(mechanism.closure_residual(sample.q)).max() < 1e-9
        J_t, J_c = mechanism.jacobians(sample.q)
        N = _null_basis(J_c)
        assert sample.value == pytest.approx(_independent_value(J_t, N @ N.T, scene.essential_position),
                                             rel=1e-7, abs=1e-10)
        p, angle = mechanism.end_effector_pose(sample.q)
        np.testing.assert_allclose(sample.position, p, atol=1e-12)
    for sample in result.samples:
        cells.add(tuple(np.floor(sample.position / 0.05 + 0.5).astype(int)))
    assert len(cells) == len(result.samples)  # one sample a cell
    for sample in result.samples:  # nothing passes through a surface the mechanism rests on
        points = np.vstack([mechanism.joint_positions(sample.q)[[not j.virtual for j in mechanism.joints]],
                            mechanism.end_effector_pose(sample.q)[0]])
        for contact in scene.contacts:
            if contact.type == "surface":
                feature = scene.feature(contact.feature)
                d = np.array(feature.direction)
                rel = points - np.array(feature.point)
                on = np.abs(rel @ d) <= feature.length / 2
                assert np.all(rel[on] @ np.array([-d[1], d[0]]) >= -1e-6)
    for contact, points in zip(scene.contacts, np.transpose([mechanism.contact_points(s.q)
                                                             for s in result.samples], (1, 0, 2))):
        if contact.type == "grasp":
            continue
        feature = scene.feature(contact.feature)
        d = np.array(feature.direction)
        rel = points - np.array(feature.point)
        across = rel @ np.array([-d[1], d[0]])
        np.testing.assert_allclose(across, 0.0, atol=1e-9)  # the contact point stays on its line
        along = rel @ d
        if contact.type == "surface":
            assert np.all(np.abs(along) <= feature.length / 2 + 1e-12)
        else:
            assert np.all((along >= -1e-12) & (along <= feature.depth + 1e-12))


def test_the_peg_map_is_the_insertion_line():
    scene = load_scene("peg_in_hole")
    mechanism = Mechanism(scene)
    result = feasibility.feasibility_map(mechanism, mechanism.q_start, Settings.from_scene(scene))
    assert result.complete and not result.stopped
    P = np.array([s.position for s in result.samples])
    hole = scene.feature("hole")
    np.testing.assert_allclose(P[:, 0], hole.point[0], atol=1e-9)  # only along the hole's axis
    assert P[:, 1].max() <= hole.point[1] + 1e-9
    assert P[:, 1].min() >= hole.point[1] - hole.depth - 1e-9
    assert P[:, 1].max() - P[:, 1].min() > hole.depth * 0.7  # most of the depth is sampled


def test_the_map_is_bounded_and_cancellable():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene)
    seen = []
    result = feasibility.feasibility_map(mechanism, mechanism.q_start, settings, on_progress=seen.append,
                                         cancel=lambda: len(seen) >= 3)
    assert len(result.samples) == 3 and result.stopped == "cancelled" and not result.complete
    assert [p.count for p in seen] == [1, 2, 3]
    assert all(0 < a.fraction <= b.fraction <= 1 for a, b in itertools.pairwise(seen))
    result = feasibility.feasibility_map(mechanism, mechanism.q_start, settings, max_samples=5)
    assert len(result.samples) == 5 and "budget" in result.stopped
    result = feasibility.feasibility_map(mechanism, mechanism.q_start, settings, time_limit=0.0)
    assert len(result.samples) == 1 and "stopped after" in result.stopped
    assert result.current == result.samples[0].value


def test_the_map_refuses_what_it_cannot_compute():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    none = Settings.from_scene(scene).with_names(scene, position=())
    with pytest.raises(SettingsError, match="at least one essential position"):
        feasibility.feasibility_map(mechanism, mechanism.q_start, none)
    with pytest.raises(SettingsError, match="cell"):
        next(feasibility.explore(mechanism, mechanism.q_start, Settings.from_scene(scene), cell=-1.0))
    with pytest.raises(SettingsError, match="sample budget"):
        feasibility.feasibility_map(mechanism, mechanism.q_start, Settings.from_scene(scene), max_samples=0)


def test_the_map_leaves_alone_what_starts_under_a_surface():
    """A table above the arm's base: the base is under the line from the start, which blocks nothing."""
    text = (SCENES_DIR / "jig_hand.toml").read_text(encoding="utf-8")
    raised = text.replace('point = [0.0, 0.0]\ndirection = [1.0, 0.0]', 'point = [0.0, 0.05]\ndirection = [1.0, 0.0]')
    assert raised != text
    scene = parse_scene(raised, "raised_table")
    mechanism = Mechanism(scene)
    assert mechanism.contact_points(mechanism.q_start)[0, 1] == pytest.approx(0.05, abs=1e-9)
    result = feasibility.feasibility_map(mechanism, mechanism.q_start, Settings.from_scene(scene),
                                         cell=0.05, max_samples=20)
    assert len(result.samples) == 20


def test_the_current_row_is_none_for_directions_that_are_not_axes():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = Settings((tuple(np.array([1.0, 1.0, 0.0]) / np.sqrt(2)),), ((0.0, 1.0, 0.0),), (0.0, -20.0, 0.0))
    table = feasibility.feasibility_table(mechanism, mechanism.q_start, settings)
    assert table.current is None
    assert all(row.settings.contact_force == settings.contact_force for row in table.rows)


def test_a_row_is_found_by_its_axes_in_any_order(setup):
    scene, _, _, table = setup
    axes = tuple(scene.force_axis_names())
    row = table.row(("y", "x"), tuple(reversed(axes[:2])))
    assert (row.position, row.force) == (("x", "y"), axes[:2])
    with pytest.raises(KeyError):
        table.row(("x", "z"), ())
    with pytest.raises(KeyError):
        table.row(("x",), ("nope",))


def test_the_figure_along_a_path_is_the_maps(setup):
    scene, mechanism, settings, _ = setup
    result = feasibility.feasibility_map(Mechanism(scene), mechanism.q_start, settings, cell=0.05, max_samples=6)
    path = np.array([s.q for s in result.samples])
    np.testing.assert_allclose(feasibility.conditioning_along(mechanism, path, settings),
                               [s.value for s in result.samples], rtol=1e-12, atol=1e-15)


def test_the_verdicts_do_not_depend_on_the_generalized_inverse(setup):
    """range(P_ap) = null(J_c) for every 1,2-inverse (the reading notes), so feasibility is the same."""
    _, mechanism, settings, table = setup
    other = feasibility.feasibility_table(mechanism, mechanism.q_start,
                                          dataclasses.replace(settings, inverse="one_two"))
    assert [(r.position_feasible, r.force_feasible) for r in other.rows] == \
        [(r.position_feasible, r.force_feasible) for r in table.rows]
    assert all(r.settings.inverse == "one_two" for r in other.rows)
