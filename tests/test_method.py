"""Tests for hybridviz.method: the projectors, filters and diagnostics of West & Asada (1985).

Random Jacobians have chosen ranks and singular values in [1, 10]; the planar mechanisms (a 2-link arm
whose tip slides on a line, a 3-link arm braced by a jig hand, a peg in a hole) are built here from
their joint positions, independently of the code under test. Expected subspaces come from numpy's SVD.
"""

import itertools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hybridviz import method
from hybridviz.errors import SettingsError

FAST = settings(deadline=None, max_examples=40)
INVERSES = ["moore_penrose", "one_two"]
E_X, E_Y, E_PHI = np.eye(3)


# --- independent helpers ------------------------------------------------------------------------------


def _orthonormal(rng, n, k):
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q[:, :k]


def _random_matrix(rng, m, n, r):
    """Return an m x n matrix of rank r with singular values in [1, 10]."""
    return (_orthonormal(rng, m, r) * rng.uniform(1.0, 10.0, r)) @ _orthonormal(rng, n, r).T


def _null_basis(A, n):
    """Return an orthonormal basis of null(A) by numpy's SVD (A may have no rows)."""
    if A.shape[0] == 0:
        return np.eye(n)
    _, s, Vt = np.linalg.svd(A)
    return Vt[np.count_nonzero(s > 1e-8 * max(1.0, s.max())) :].T


def _projector_onto(B):
    """Return the orthogonal projector onto range(B) by numpy's SVD."""
    if B.size == 0:
        return np.zeros((B.shape[0], B.shape[0]))
    U, s, _ = np.linalg.svd(B, full_matrices=False)
    U = U[:, s > 1e-8 * max(1.0, s.max())]
    return U @ U.T


def _nonzero_singular_values(A):
    """Return the singular values of A above the documented cut-off max(1e-10, 1e-10 s_max)."""
    s = np.linalg.svd(A, compute_uv=False)
    return s[s > max(1e-10, 1e-10 * s.max(initial=0.0))]


def _chain(q, lengths):
    """Return the joint positions (k, 2) and the tip position of a planar revolute chain at the origin."""
    positions, p, angle = [], np.zeros(2), 0.0
    for q_i, l_i in zip(q, lengths):
        positions.append(p)
        angle += q_i
        p = p + l_i * np.array([np.cos(angle), np.sin(angle)])
    return np.array(positions), p


def _point_columns(joint_positions, point):
    """Return the planar twist columns (v_x, v_y, w_z) of revolute joints moving a point: (-dy, dx, 1)."""
    d = point - joint_positions
    return np.vstack([-d[:, 1], d[:, 0], np.ones(len(d))])


def _essential_projectors(J_t, E):
    """Return jP_ep of the whole of E and of each column alone (work-space E of shape (3, alpha))."""
    whole = method.joint_essential_motion(J_t, method.essential_projector(E))
    single = [method.joint_essential_motion(J_t, method.essential_projector(E[:, [i]])) for i in range(E.shape[1])]
    return whole, single


# --- allowable projectors, eqs. (11), (12) -------------------------------------------------------------


@st.composite
def contact_jacobians(draw, max_n=6):
    n = draw(st.integers(1, max_n))
    m = draw(st.integers(0, 6))
    r = draw(st.integers(0, min(m, n)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return _random_matrix(rng, m, n, r), r


@FAST
@given(contact_jacobians(), st.sampled_from(INVERSES))
def test_allowable_projectors_are_complementary_projectors(case, inverse):
    J_c, r = case
    n = J_c.shape[1]
    P_ap, P_af = method.allowable_projectors(J_c, inverse)
    assert P_ap.shape == P_af.shape == (n, n)
    assert method.idempotence_error(P_ap) < 1e-9
    assert method.idempotence_error(P_af) < 1e-9
    assert np.allclose(J_c @ P_ap, 0, atol=1e-9), "allowable motions must not move the contact, eq. (6)"
    assert np.allclose(P_af.T @ P_ap, 0, atol=1e-9), "allowable forces do no work on allowable motions"
    N = _null_basis(J_c, n)
    assert N.shape[1] == n - r
    assert np.allclose(P_ap @ N, N, atol=1e-9), "range(P_ap) must be all of null(J_c)"
    assert np.linalg.matrix_rank(P_ap, tol=1e-8) == n - r


@FAST
@given(contact_jacobians())
def test_only_moore_penrose_gives_a_symmetric_p_ap_but_both_span_null_jc(case):
    J_c, r = case
    P_mp, _ = method.allowable_projectors(J_c, "moore_penrose")
    P_12, _ = method.allowable_projectors(J_c, "one_two")
    assert np.allclose(P_mp, P_mp.T, atol=1e-12)
    if 0 < r < J_c.shape[1]:
        assert np.abs(P_12 - P_12.T).max() > 1e-6, "a 1,2-inverse generically gives an oblique P_ap"
    assert np.allclose(_projector_onto(P_mp), _projector_onto(P_12), atol=1e-8)


@pytest.mark.parametrize("inverse", INVERSES)
def test_no_contact_rows_leave_every_motion_allowed_and_no_force(inverse):
    P_ap, P_af = method.allowable_projectors(np.zeros((0, 4)), inverse)
    assert np.array_equal(P_ap, np.eye(4)) and np.array_equal(P_af, np.zeros((4, 4)))


# --- the 2-link arm whose tip slides on a horizontal line ----------------------------------------------


def _tip_on_line(q1, q2, l1=1.0, l2=0.7):
    """Return (J_t, J_c) by hand: joints (q1, q2, s, psi), s prismatic along x, psi revolute at the tip."""
    c1, s1, c12, s12 = np.cos(q1), np.sin(q1), np.cos(q1 + q2), np.sin(q1 + q2)
    x, y = l1 * c1 + l2 * c12, l1 * s1 + l2 * s12
    J_tip = np.array([[-y, -l2 * s12], [x, l2 * c12], [1.0, 1.0]])
    J_t = np.hstack([J_tip, np.zeros((3, 2))])
    J_c = np.hstack([J_tip, -np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])])
    return J_t, J_c


@pytest.mark.parametrize("q", [(0.0, np.pi / 2), (0.3, 1.1), (-0.4, 2.0), (1.2, -0.7)])
def test_tip_on_line_p_ap_matches_the_hand_derived_null_space(q):
    q1, q2, l1, l2 = *q, 1.0, 0.7
    _, J_c = _tip_on_line(q1, q2, l1, l2)
    c1, s1, c12, s12 = np.cos(q1), np.sin(q1), np.cos(q1 + q2), np.sin(q1 + q2)
    # v_y = 0: l1 c1 dq1 + l2 c12 (dq1 + dq2) = 0  ->  dq1 = l2 c12, dq2 = -(l1 c1 + l2 c12)
    dq1, dq2 = l2 * c12, -(l1 * c1 + l2 * c12)
    ds = -(l1 * s1 + l2 * s12) * dq1 - l2 * s12 * dq2  # v_x of the tip equals the slider's
    dpsi = dq1 + dq2  # the tip's rotation equals the virtual revolute's
    v = np.array([dq1, dq2, ds, dpsi])
    P_ap, _ = method.allowable_projectors(J_c)
    assert np.allclose(P_ap, np.outer(v, v) / (v @ v), atol=1e-12)
    P_12, _ = method.allowable_projectors(J_c, "one_two")
    assert np.allclose(P_12 @ v, v) and np.linalg.matrix_rank(P_12) == 1


def test_tip_on_line_cannot_move_along_y():
    J_t, J_c = _tip_on_line(0.3, 1.1)
    P_ap, _ = method.allowable_projectors(J_c)
    jP_y, singles = _essential_projectors(J_t, E_Y[:, None])
    result = method.motion_feasibility(jP_y, P_ap, 1, ["y"], singles)
    assert not result.feasible and (result.required, result.achieved) == (1, 0)
    assert result.reason == (
        "the constraint blocks the essential motion: no allowable joint motion moves the end effector along y"
    )
    generic = method.motion_feasibility(jP_y, P_ap, 1, ["y"])
    assert not generic.feasible and "only 0 independent combination" in generic.reason


def test_tip_on_line_has_one_degree_of_freedom_for_two_essential_motions():
    J_t, J_c = _tip_on_line(0.3, 1.1)
    P_ap, _ = method.allowable_projectors(J_c)
    jP_ep, _ = _essential_projectors(J_t, np.column_stack([E_X, E_Y]))
    result = method.motion_feasibility(jP_ep, P_ap, 1, ["x", "y"])
    assert not result.feasible and result.required == 2
    assert result.reason == (
        "2 essential motions (x, y) but the constraint leaves only 1 degree of freedom at the end effector"
    )


# --- the filter on random feasible and infeasible tasks, eqs. (22)-(29) --------------------------------


@st.composite
def tasks(draw, max_dof=3):
    """Draw (J_t, J_c, dof, rng): full-row-rank J_t (3, n), J_c of rank n - dof or less,
    dof = min(3, n - rank J_c) between 1 and max_dof."""
    n = draw(st.integers(3, 7))
    r_c = draw(st.integers(max(0, n - max_dof), n - 1))
    m = draw(st.integers(r_c, r_c + 2))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return _random_matrix(rng, 3, n, 3), _random_matrix(rng, m, n, r_c), min(3, n - r_c), rng


@FAST
@given(tasks(), st.sampled_from(INVERSES), st.sampled_from(INVERSES), st.data())
def test_filter_keeps_the_essential_motion_on_feasible_tasks(task, allowable_inverse, filter_inverse, data):
    J_t, J_c, dof, rng = task
    alpha = data.draw(st.integers(0, dof))
    E = _orthonormal(rng, 3, alpha) @ (_orthonormal(rng, alpha, alpha) * rng.uniform(0.5, 2.0, alpha))
    P_ap, _ = method.allowable_projectors(J_c, allowable_inverse)
    jP_ep, _ = _essential_projectors(J_t, E)
    result = method.motion_feasibility(jP_ep, P_ap, dof, [f"e{i}" for i in range(alpha)])
    assert result.feasible and result.required == result.achieved == alpha
    assert result.reason.startswith("feasible")
    F = method.filter_matrix(P_ap, jP_ep, filter_inverse)
    dtheta_r = rng.standard_normal(J_t.shape[1])
    scale = 1e-9 * (1.0 + np.abs(F).max()) * (1.0 + np.linalg.norm(dtheta_r))
    assert all(value < scale for value in method.filter_residuals(F, P_ap, jP_ep, dtheta_r).values())
    # the end effector's essential components are those requested (checked in work space)
    wP_ep = _projector_onto(E) if alpha else np.zeros((3, 3))
    assert np.allclose(wP_ep @ J_t @ F @ dtheta_r, wP_ep @ J_t @ dtheta_r, atol=scale)
    assert np.allclose(J_c @ F @ dtheta_r, 0, atol=scale)


@FAST
@given(tasks(max_dof=2))
def test_more_essential_motions_than_degrees_of_freedom_is_infeasible(task):
    J_t, J_c, dof, _ = task
    names = ["x", "y", "phi"][: dof + 1]
    P_ap, _ = method.allowable_projectors(J_c)
    jP_ep, _ = _essential_projectors(J_t, np.eye(3)[:, : dof + 1])
    result = method.motion_feasibility(jP_ep, P_ap, dof, names)
    assert not result.feasible and (result.required, result.achieved) == (dof + 1, dof)
    plural = "degree of freedom" if dof == 1 else "degrees of freedom"
    assert result.reason == (
        f"{dof + 1} essential motions ({', '.join(names)}) but the constraint leaves only {dof} {plural} "
        f"at the end effector"
    )


@FAST
@given(st.integers(3, 7), st.integers(0, 2**32 - 1), st.sampled_from(INVERSES))
def test_an_essential_direction_no_allowable_motion_reaches_is_named(n, seed, inverse):
    rng = np.random.default_rng(seed)
    J_t, J_c = _random_matrix(rng, 3, n, 3), _random_matrix(rng, n - 2, n, n - 2)
    U, _, _ = np.linalg.svd(J_t @ _null_basis(J_c, n))  # work-space allowable plane: U[:, :2]
    E = np.column_stack([U[:, 2], U[:, :2] @ rng.standard_normal(2)])
    P_ap, _ = method.allowable_projectors(J_c, inverse)
    jP_ep, singles = _essential_projectors(J_t, E)
    result = method.motion_feasibility(jP_ep, P_ap, 2, ["normal", "along"], singles)
    assert not result.feasible and (result.required, result.achieved) == (2, 1)
    assert result.reason.endswith("no allowable joint motion moves the end effector along normal")


# --- the jig hand: 3 active revolute joints, a passive slider and a passive revolute at the contact ----


def _jig_hand(q, lengths=(1.0, 1.0, 0.4)):
    """Return (J_t, J_c) with joints (q1, q2, q3, s, psi); the jig leg's foot C is fixed to link 2."""
    joints, tip = _chain(q, lengths)
    angle_2 = q[0] + q[1]
    along, normal = np.array([np.cos(angle_2), np.sin(angle_2)]), np.array([np.sin(angle_2), -np.cos(angle_2)])
    foot = joints[1] + 0.8 * along + 0.3 * normal
    J_t = np.hstack([_point_columns(joints, tip), np.zeros((3, 2))])
    J_foot = np.hstack([_point_columns(joints[:2], foot), np.zeros((3, 1))])
    J_c = np.hstack([J_foot, -np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])])
    return J_t, J_c


ACTIVE = [True, True, True, False, False]
CONFIGURATIONS = st.tuples(*[st.floats(-np.pi, np.pi)] * 3)


@settings(deadline=None, max_examples=25)
@given(CONFIGURATIONS, st.sampled_from(INVERSES))
@example((0.5, -1.2, 0.8), "moore_penrose")
@example((0.5, -1.2, 0.8), "one_two")
def test_jig_hand_active_forces_are_the_normal_force(q, inverse):
    J_t, J_c = _jig_hand(q)
    _, P_af = method.allowable_projectors(J_c, inverse)
    P = method.active_force_projector(P_af, ACTIVE)
    v = J_c.T @ E_Y  # torques that press the foot on the surface
    assert np.allclose(P, np.outer(v, v) / (v @ v), atol=1e-9)
    assert round(np.trace(P)) == 1


@settings(deadline=None, max_examples=15)
@given(CONFIGURATIONS, st.sampled_from(INVERSES))
@example((0.4, 0.0, 0.0), "moore_penrose")  # stretched arm: J_t loses rank
@example((0.4, 0.0, 0.0), "one_two")
@example((0.5, -1.2, 0.8), "one_two")
def test_jig_hand_feasibility_agrees_with_the_filter_for_every_essential_choice(q, inverse):
    J_t, J_c = _jig_hand(q)
    P_ap, P_af = method.allowable_projectors(J_c, inverse)
    P_af_active = method.active_force_projector(P_af, ACTIVE)
    dof_motion = np.linalg.matrix_rank(J_t @ _null_basis(J_c, 5), tol=1e-9)
    cases = []
    for k in range(1, 4):
        for axes in itertools.combinations(range(3), k):
            E = np.eye(3)[:, axes]
            jP_ep = method.joint_essential_motion(J_t, method.essential_projector(E))
            names = [("x", "y", "phi")[i] for i in axes]
            cases.append((jP_ep, P_ap, method.motion_feasibility(jP_ep, P_ap, dof_motion, names)))
            jP_ef = method.joint_essential_force(J_c, method.essential_projector(E))
            names = [("f_x", "f_y", "m_z")[i] for i in axes]
            cases.append((jP_ef, P_af_active, method.force_feasibility(jP_ef, P_af_active, 1, names)))
    for P_e, P_a, result in cases:
        F = method.filter_matrix(P_a, P_e, inverse)
        # near a singularity P_e P_a is ill-conditioned and P_e large: bound the error relatively
        s = _nonzero_singular_values(P_e @ P_a)
        tol = (1e-9 + 1e-15 * (s.max() / s.min() if s.size else 1.0)) * (1.0 + np.abs(F).max())
        assert method.idempotence_error(F) < tol * (1.0 + np.abs(F).max()), result.reason
        residuals = method.filter_residuals(F, P_a, P_e, np.ones(5))
        assert residuals["eq24"] < tol, result.reason
        if result.feasible:
            assert residuals["eq25"] < tol * (1.0 + np.abs(P_e).max()), result.reason
        else:  # P_e F has rank < rank(P_e), so ||P_e F - P_e||_2 >= the smallest singular value of P_e
            assert residuals["eq25"] > 0.1 * _nonzero_singular_values(P_e).min(), result.reason
    force_results = [result for _, _, result in cases[1::2]]
    assert [r.feasible for r in force_results] == [False, True, False, False, False, False, False]


def test_jig_hand_force_diagnostics_speak_plainly():
    J_t, J_c = _jig_hand((0.5, -1.2, 0.8))
    _, P_af = method.allowable_projectors(J_c)
    P_af_active = method.active_force_projector(P_af, ACTIVE)
    E = np.column_stack([E_X, E_Y])
    whole = method.joint_essential_force(J_c, method.essential_projector(E))
    singles = [method.joint_essential_force(J_c, method.essential_projector(E[:, [i]])) for i in range(2)]
    both = method.force_feasibility(whole, P_af_active, 1, ["f_x", "f_y"], singles)
    assert both.reason == (
        "2 essential forces (f_x, f_y) but the constraint and the passive joints leave only "
        "1 controllable force direction at the contact"
    )
    only_x = method.force_feasibility(singles[0], P_af_active, 1, ["f_x"], singles[:1])
    assert not only_x.feasible and only_x.reason.endswith("exerts a contact force along f_x")
    F_f = method.filter_matrix(P_af_active, singles[0])
    assert np.abs(F_f).max() < 1e-9, "a force no active joint can exert must give a zero filter"
    only_y = method.force_feasibility(singles[1], P_af_active, 1, ["f_y"], singles[1:])
    assert only_y.feasible and only_y.reason.startswith("feasible")


def test_jig_hand_motion_with_three_essential_motions_names_the_counts():
    J_t, J_c = _jig_hand((0.5, -1.2, 0.8))
    P_ap, _ = method.allowable_projectors(J_c)
    jP_ep = method.joint_essential_motion(J_t, np.eye(3))
    result = method.motion_feasibility(jP_ep, P_ap, 2, ["x", "y", "phi"])
    assert result.reason == (
        "3 essential motions (x, y, phi) but the constraint leaves only 2 degrees of freedom at the end effector"
    )


# --- multiple constraints, (A6) and (A7) ---------------------------------------------------------------


@FAST
@given(st.integers(2, 6), st.integers(0, 2**32 - 1), st.booleans(), st.sampled_from(INVERSES))
def test_combined_constraints_equal_the_stacked_jacobian(n, seed, shared, inverse):
    rng = np.random.default_rng(seed)
    J_1 = _random_matrix(rng, 3, n, rng.integers(0, min(3, n) + 1))
    J_2 = _random_matrix(rng, 3, n, rng.integers(0, min(3, n) + 1))
    if shared:  # the second contact also blocks some of what the first blocks
        J_2 = np.vstack([J_2, rng.standard_normal((2, 3)) @ J_1])
    pairs = [method.allowable_projectors(J, inverse) for J in (J_1, J_2)]
    P_ap, P_af = method.combine_constraints(pairs)
    N = _null_basis(np.vstack([J_1, J_2]), n)
    assert np.allclose(P_ap, N @ N.T, atol=1e-8)
    assert np.allclose(P_af, np.eye(n) - N @ N.T, atol=1e-8)
    P_ap_stacked, P_af_stacked = method.allowable_projectors(np.vstack([J_1, J_2]))
    assert np.allclose(P_ap, P_ap_stacked, atol=1e-8) and np.allclose(P_af, P_af_stacked, atol=1e-8)


# --- essential projectors, eqs. (15), (16) -------------------------------------------------------------


@FAST
@given(st.integers(0, 3), st.integers(0, 2**32 - 1))
def test_essential_projector_is_the_orthogonal_projector_onto_the_columns(alpha, seed):
    E = np.random.default_rng(seed).standard_normal((3, alpha))
    expected = E @ np.linalg.pinv(E) if alpha else np.zeros((3, 3))
    assert np.allclose(method.essential_projector(E), expected, atol=1e-9)


def test_dependent_essential_columns_are_refused_with_a_fix():
    E = np.column_stack([E_X, E_Y, E_X + 2 * E_Y])
    with pytest.raises(SettingsError, match=r"dependent: column 2 \(x\+2y\).*remove one"):
        method.essential_projector(E, names=["x", "y", "x+2y"])
    with pytest.raises(SettingsError, match="dependent"):
        method.essential_projector(np.zeros((3, 1)))


# --- transforms (17)-(20), feedforward, load sharing (31), the Raibert-Craig case ----------------------


@FAST
@given(st.integers(3, 7), st.integers(0, 2**32 - 1), st.integers(0, 3))
def test_essential_transforms_round_trip_through_full_rank_jacobians(n, seed, alpha):
    rng = np.random.default_rng(seed)
    J_t, J_c = _random_matrix(rng, 3, n, 3), _random_matrix(rng, 3, n, 3)
    wP = _projector_onto(rng.standard_normal((3, alpha)))
    jP_ep = method.joint_essential_motion(J_t, wP)
    assert np.allclose(J_t @ jP_ep @ np.linalg.pinv(J_t), wP, atol=1e-9)
    jP_ef = method.joint_essential_force(J_c, wP)
    assert np.allclose(np.linalg.pinv(J_c.T) @ jP_ef @ J_c.T, wP, atol=1e-9)
    P_ap, P_af = method.allowable_projectors(J_c)
    assert np.allclose(method.work_allowable_force(J_c, P_af), np.eye(3), atol=1e-9)
    wP_ap = method.work_allowable_motion(J_t, P_ap)
    assert np.allclose(_projector_onto(wP_ap), _projector_onto(J_t @ _null_basis(J_c, n)), atol=1e-8)


@pytest.mark.parametrize("inverse", INVERSES)
def test_peg_in_hole_filter_is_raibert_and_craigs_selection(inverse):
    joints, tip = _chain((0.3, 0.9, -0.6), (1.0, 1.0, 0.5))
    J_tip = _point_columns(joints, tip)
    J_t = np.hstack([J_tip, np.zeros((3, 1))])
    J_c = np.hstack([J_tip, -E_Y[:, None]])  # the peg slides along the hole's axis, y
    P_ap, _ = method.allowable_projectors(J_c, inverse)
    jP_ep = method.joint_essential_motion(J_t, method.essential_projector(E_Y[:, None]))
    F_p = method.filter_matrix(P_ap, jP_ep, inverse)
    I_minus_S = np.diag([0.0, 1.0, 0.0])
    assert np.allclose(J_t @ F_p @ np.linalg.pinv(J_t), I_minus_S, atol=1e-9)
    wP_ap = method.work_allowable_motion(J_t, P_ap)
    assert np.allclose(_projector_onto(wP_ap), I_minus_S, atol=1e-9)
    assert not np.allclose(wP_ap, I_minus_S, atol=1e-3), "P_ap alone has the wrong magnitude along y"


@FAST
@given(contact_jacobians(), st.sampled_from(INVERSES), st.integers(0, 2**32 - 1))
def test_constraint_feedforward_follows_the_moving_constraint(case, inverse, seed):
    J_c, _ = case
    rng = np.random.default_rng(seed)
    v_c = J_c @ rng.standard_normal(J_c.shape[1])  # a twist the joints can produce
    dtheta = method.constraint_feedforward(J_c, v_c, inverse)
    assert np.allclose(J_c @ dtheta, v_c, atol=1e-9)
    if inverse == "moore_penrose":
        N = _null_basis(J_c, J_c.shape[1])
        assert np.allclose(N.T @ dtheta, 0, atol=1e-9), "Moore-Penrose gives the minimum-norm motion"


@FAST
@given(contact_jacobians(), st.sampled_from(INVERSES), st.integers(0, 2**32 - 1))
def test_load_sharing_torque_does_no_work_on_allowable_motion(case, inverse, seed):
    J_c, _ = case
    rng = np.random.default_rng(seed)
    J_t, f_t = rng.standard_normal((3, J_c.shape[1])), rng.standard_normal(3)
    P_ap, P_af = method.allowable_projectors(J_c, inverse)
    tau = method.load_sharing_torque(P_af, J_t, f_t)
    assert np.allclose(tau @ P_ap, 0, atol=1e-9)
    if inverse == "moore_penrose":
        N = _null_basis(J_c, J_c.shape[1])
        assert np.allclose(tau, J_t.T @ f_t - N @ (N.T @ (J_t.T @ f_t)), atol=1e-9)


def test_filter_residuals_and_idempotence_error_on_known_matrices():
    residuals = method.filter_residuals(np.eye(2), np.diag([1.0, 0.0]), np.diag([0.0, 1.0]), np.array([3.0, 4.0]))
    assert residuals == pytest.approx({"eq22": 4.0, "eq23": 0.0, "eq24": 1.0, "eq25": 0.0})
    assert method.idempotence_error(2 * np.eye(3)) == pytest.approx(2.0)
    assert method.idempotence_error(np.array([[1.0, 5.0], [0.0, 0.0]])) == 0.0


# --- fewer independent end-effector motions than task coordinates (issue 18, item 2) -----------------


@FAST
@given(seed=st.integers(0, 2**32 - 1), rank_t=st.sampled_from([1, 2, 3]), n=st.integers(3, 7),
       alpha=st.integers(0, 3), inverse=st.sampled_from(INVERSES))
def test_motion_filter_keeps_the_essential_part_of_dr_whatever_the_rank_of_J_t(seed, rank_t, n, alpha, inverse):
    """dr'' = J_t F_p J_t_request dr keeps wP_ep dr whenever rank(E^T J_t N) = alpha (N: null(J_c)).

    Independent reference: the minimum-norm allowable joint motion with the essential part of dr,
    N pinv(E^T J_t N) E^T dr, from numpy's SVD; Moore-Penrose gives exactly it.
    """
    rng = np.random.default_rng(seed)
    J_t = _random_matrix(rng, 3, n, rank_t)
    k = int(rng.integers(0, n - 1))
    J_c = _random_matrix(rng, k, n, k) if k else np.zeros((0, n))
    E = _orthonormal(rng, 3, alpha)
    wP_ep = E @ E.T
    P_ap, _ = method.allowable_projectors(J_c, inverse)
    f = method.motion_filter(J_t, P_ap, wP_ep, inverse)
    assert f.workspace == (rank_t < 3)
    N = _null_basis(J_c, n)
    reach = E.T @ J_t @ N
    feasible = np.linalg.matrix_rank(reach, tol=1e-8) == alpha if alpha else True
    dr = rng.standard_normal(3)
    dtheta = f.F_p @ f.J_t_request @ dr
    np.testing.assert_allclose(J_c @ dtheta, 0.0, atol=1e-9)  # allowable
    if rank_t == 3:  # the paper's joint-space form, eq. (19), unchanged
        np.testing.assert_allclose(f.J_t_request, np.linalg.pinv(J_t), atol=1e-10)
        np.testing.assert_allclose(f.jP_ep, np.linalg.pinv(J_t) @ wP_ep @ J_t, atol=1e-10)
    if not feasible:
        return
    np.testing.assert_allclose(E.T @ J_t @ dtheta, E.T @ dr, atol=1e-8)  # the essential part of dr
    if inverse == "moore_penrose":
        want = N @ np.linalg.pinv(reach) @ (E.T @ dr) if alpha else np.zeros(n)
        np.testing.assert_allclose(dtheta, want, atol=1e-8)
    # The conditions (24), (25) of F_p on the jP_ep it was built from.
    np.testing.assert_allclose(P_ap @ f.F_p, f.F_p, atol=1e-8)
    np.testing.assert_allclose(f.jP_ep @ f.F_p, f.jP_ep, atol=1e-8)
