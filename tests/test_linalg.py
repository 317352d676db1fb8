"""Property tests for hybridviz.linalg: generalized inverses, ranks and subspace projectors.

Matrices are built with a chosen rank as U diag(s) V^T from random orthonormal factors and scaled,
graded singular values (condition up to 1e6), so the expected rank and subspaces are known. Expected
values come from numpy directly or from the defining equations, never from the code under test.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridviz import linalg
from hybridviz.errors import SettingsError

FAST = settings(deadline=None, max_examples=60)


def _orthonormal(rng, n, k):
    """Return k random orthonormal columns in R^n."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q[:, :k]


def _matrix(m, n, r, seed, log_scale, log_cond):
    """Return an m x n matrix of rank r with singular values from 10^log_scale down by 10^log_cond."""
    rng = np.random.default_rng(seed)
    s = 10.0**log_scale * np.logspace(0.0, -log_cond, r)
    return (_orthonormal(rng, m, r) * s) @ _orthonormal(rng, n, r).T


@st.composite
def ranked_matrices(draw, min_dim=0, max_dim=6, max_log_cond=6.0, rank="any"):
    """Draw (A, r): any shape, rank 0 to full ("any"), full rank ("full"), or 1 <= r < min(m, n)."""
    m = draw(st.integers(min_dim, max_dim))
    n = draw(st.integers(min_dim, max_dim))
    k = min(m, n)
    r = {"any": lambda: draw(st.integers(0, k)), "full": lambda: k,
         "deficient": lambda: draw(st.integers(1, k - 1))}[rank]()
    seed = draw(st.integers(0, 2**32 - 1))
    log_scale = draw(st.floats(-2.0, 2.0))
    log_cond = draw(st.floats(0.0, max_log_cond))
    return _matrix(m, n, r, seed, log_scale, log_cond), r


def _cond(A):
    """Return the ratio of the largest to the smallest nonzero singular value (1 for rank 0)."""
    s = np.linalg.svd(A, compute_uv=False)
    s = s[s > 1e-9 * max(s.max(initial=0.0), 1e-300)]
    return s.max() / s.min() if s.size else 1.0


@FAST
@given(ranked_matrices())
def test_rank_equals_the_constructed_rank(case):
    A, r = case
    assert linalg.rank(A) == r


@FAST
@given(ranked_matrices(min_dim=1), st.integers(0, 2**32 - 1))
def test_rank_ignores_rounding_noise(case, seed):
    A, r = case
    noise = 1e-14 * np.random.default_rng(seed).standard_normal(A.shape)
    assert linalg.rank(A + noise) == r
    assert linalg.rank(noise) == 0, "a matrix of pure noise must count as zero (absolute tolerance)"


@FAST
@given(ranked_matrices(min_dim=1, max_log_cond=3.0), st.integers(0, 2**32 - 1))
def test_rank_tolerance_is_relative_for_large_matrices(case, seed):
    A, r = case
    big = 1e8 * A  # singular values up to 1e10: rounding noise of 1e-13 relative is far above ATOL
    noise = 1e-13 * np.abs(big).max(initial=0) * np.random.default_rng(seed).standard_normal(A.shape)
    assert linalg.rank(big + noise) == r


@FAST
@given(ranked_matrices())
def test_pinv_satisfies_the_four_penrose_conditions(case):
    A, _ = case
    X = linalg.pinv(A)
    assert X.shape == A.shape[::-1]
    scale = 1e-9 * _cond(A)
    assert np.allclose(A @ X @ A, A, rtol=0, atol=scale * max(1.0, np.abs(A).max(initial=0)))
    assert np.allclose(X @ A @ X, X, rtol=0, atol=scale * max(1.0, np.abs(X).max(initial=0)))
    assert np.allclose((A @ X).T, A @ X, rtol=0, atol=scale)
    assert np.allclose((X @ A).T, X @ A, rtol=0, atol=scale)


@FAST
@given(ranked_matrices(min_dim=1, max_log_cond=3.0, rank="full"))
def test_pinv_agrees_with_numpy_on_well_conditioned_full_rank_input(case):
    A, _ = case
    expected = np.linalg.pinv(A)
    assert np.allclose(linalg.pinv(A), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


@FAST
@given(ranked_matrices(min_dim=2, max_log_cond=3.0, rank="deficient"))
def test_pinv_agrees_with_numpy_given_a_rank_cut_off(case):
    A, _ = case
    expected = np.linalg.pinv(A, rcond=1e-8)
    assert np.allclose(linalg.pinv(A), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


@FAST
@given(ranked_matrices())
def test_inverse_12_satisfies_d1_and_d2_with_the_a4_structure(case):
    A, r = case
    X = linalg.inverse_12(A)
    assert X.shape == A.shape[::-1]
    scale = 1e-9 * _cond(A) ** 2
    assert np.allclose(A @ X @ A, A, rtol=0, atol=scale * max(1.0, np.abs(A).max(initial=0)))
    assert np.allclose(X @ A @ X, X, rtol=0, atol=scale * max(1.0, np.abs(X).max(initial=0)))
    # (A4): X = Q [A11^-1 0; 0 0] P is nonzero on exactly r rows and r columns.
    assert np.count_nonzero(np.any(X != 0, axis=1)) == r
    assert np.count_nonzero(np.any(X != 0, axis=0)) == r


@FAST
@given(ranked_matrices(min_dim=2, max_log_cond=2.0, rank="deficient"))
def test_inverse_12_is_not_the_moore_penrose_inverse_of_a_rank_deficient_matrix(case):
    A, _ = case
    X = linalg.inverse_12(A)
    d3_error = np.abs(A @ X - (A @ X).T).max()
    d4_error = np.abs(X @ A - (X @ A).T).max()
    assert max(d3_error, d4_error) > 1e-6
    assert not np.allclose(X, np.linalg.pinv(A, rcond=1e-8), atol=1e-6)


def test_inverse_12_pivots_past_zero_leading_entries():
    A = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [3.0, 6.0, 0.0]])
    X = linalg.inverse_12(A)
    assert np.allclose(A @ X @ A, A)
    assert np.allclose(X @ A @ X, X)
    # complete pivoting picks the largest entries: A[2, 1] = 6 first, then A[1, 2] = 2
    expected = np.zeros((3, 3))
    expected[1, 2], expected[2, 1] = 1 / 6, 1 / 2
    assert np.allclose(X, expected)


def test_inverse_12_of_a_nonsingular_matrix_is_its_inverse():
    A = np.array([[1e-12, 1.0], [1.0, 1.0]])
    assert np.allclose(linalg.inverse_12(A), np.linalg.inv(A))


def test_generalized_inverse_dispatches_and_rejects_unknown_names():
    A = np.array([[1.0, 2.0], [2.0, 4.0]])
    assert np.array_equal(linalg.generalized_inverse(A, "moore_penrose"), linalg.pinv(A))
    assert np.array_equal(linalg.generalized_inverse(A, "one_two"), linalg.inverse_12(A))
    with pytest.raises(SettingsError, match="'moore_penrose', 'one_two'"):
        linalg.generalized_inverse(A, "pseudo")


@FAST
@given(ranked_matrices())
def test_range_and_null_space_bases_are_orthonormal_and_complementary(case):
    A, r = case
    m, n = A.shape
    B, N = linalg.range_basis(A), linalg.null_space_basis(A)
    assert B.shape == (m, r) and N.shape == (n, n - r)
    assert np.allclose(B.T @ B, np.eye(r)) and np.allclose(N.T @ N, np.eye(n - r))
    assert np.allclose(A @ N, 0, atol=1e-12 * max(1.0, np.abs(A).max(initial=0)))
    assert np.allclose(B @ (B.T @ A), A, atol=1e-12 * max(1.0, np.abs(A).max(initial=0)))
    P = linalg.range_projector(A)
    assert np.allclose(P, P.T) and np.allclose(P @ P, P) and np.allclose(P @ A, A, atol=1e-9)


def test_null_space_of_a_matrix_with_no_rows_is_everything():
    N = linalg.null_space_basis(np.zeros((0, 3)))
    assert np.allclose(N @ N.T, np.eye(3))


def _projector(B, rng, oblique):
    """Return a projector onto range(B) (columns independent): orthogonal, or oblique along a random
    complement."""
    n, k = B.shape
    if k == 0:
        return np.zeros((n, n))
    W = B + (oblique * 0.8) * (np.eye(n) - B @ np.linalg.pinv(B)) @ rng.standard_normal((n, k))
    return B @ np.linalg.solve(B.T @ B, W.T)


@st.composite
def subspace_pairs(draw):
    """Draw (n, common, B_L, B_M, P_L, P_M): L = range(B_L), M = range(B_M), dim(L ∩ M) = common."""
    n = draw(st.integers(1, 6))
    c = draw(st.integers(0, n))
    only_l = draw(st.integers(0, n - c))
    only_m = draw(st.integers(0, n - c - only_l))
    oblique = draw(st.booleans())
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    Q = _orthonormal(rng, n, n)
    Q_c, Q_l, Q_m = Q[:, :c], Q[:, c : c + only_l], Q[:, c + only_l : c + only_l + only_m]
    tilt = 0.5 * rng.standard_normal((only_l, only_m))

    def mix(k):
        return _orthonormal(rng, k, k) * rng.uniform(0.5, 2.0, k)

    B_L = np.hstack([Q_c, Q_l]) @ mix(c + only_l)
    B_M = np.hstack([Q_c, Q_m + Q_l @ tilt]) @ mix(c + only_m)
    return n, c, B_L, B_M, _projector(B_L, rng, oblique), _projector(B_M, rng, oblique)


def _orthogonal_projector_from_svd(U, s, tol=1e-8):
    """Return U_k U_k^T for the singular values above tol."""
    U_k = U[:, s > tol]
    return U_k @ U_k.T


@FAST
@given(subspace_pairs())
def test_intersection_projector_matches_the_null_space_of_stacked_complements(pair):
    n, c, _, _, P_L, P_M = pair
    assert np.allclose(P_L @ P_L, P_L) and np.allclose(P_M @ P_M, P_M)
    # independent route: x is in L ∩ M exactly when (I - P_L) x = 0 and (I - P_M) x = 0
    _, s, Vt = np.linalg.svd(np.vstack([np.eye(n) - P_L, np.eye(n) - P_M]))
    null = Vt[np.count_nonzero(s > 1e-8) :].T
    P = linalg.intersection_projector(P_L, P_M)
    assert null.shape[1] == c
    assert np.allclose(P, null @ null.T, atol=1e-8)
    assert np.allclose(P, P.T) and np.allclose(P @ P, P)


@FAST
@given(subspace_pairs())
def test_union_projector_matches_the_range_of_stacked_bases(pair):
    n, c, B_L, B_M, P_L, P_M = pair
    U, s, _ = np.linalg.svd(np.hstack([B_L, B_M, np.zeros((n, 1))]))
    expected = _orthogonal_projector_from_svd(U, np.concatenate([s, np.zeros(n - s.size)]))
    P = linalg.union_projector(P_L, P_M)
    assert np.allclose(P, expected, atol=1e-8)
    assert round(np.trace(P)) == B_L.shape[1] + B_M.shape[1] - c
    assert np.allclose(P, P.T) and np.allclose(P @ P, P)


def test_oblique_inputs_are_really_oblique():
    rng = np.random.default_rng(7)
    P = _projector(_orthonormal(rng, 4, 2), rng, oblique=True)
    assert np.allclose(P @ P, P) and not np.allclose(P, P.T)


def test_union_and_intersection_of_oblique_projectors_whose_sum_loses_rank():
    # L = span(e1) and M = span(e2), projected obliquely so that P_L + P_M = [[1, 1], [1, 1]] has rank 1:
    # the formulas of the Appendix, fed these directly, would report L + M as a line and L ∩ M as nonzero.
    P_L = np.array([[1.0, 1.0], [0.0, 0.0]])
    P_M = np.array([[0.0, 0.0], [1.0, 1.0]])
    assert np.allclose(linalg.union_projector(P_L, P_M), np.eye(2))
    assert np.allclose(linalg.intersection_projector(P_L, P_M), np.zeros((2, 2)))
