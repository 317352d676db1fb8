"""Generalized inverses and projectors for West & Asada (1985), Appendix, with one rank tolerance.

Pure numpy, no I/O; this module only sees matrices. A singular value ``s`` counts as zero when
``s <= max(ATOL, rtol * s_max)``: why the absolute part matters is in docs/design.md ("The math").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hybridviz.errors import SettingsError

RTOL = 1e-10
"""Relative part of the rank tolerance: singular values below ``RTOL * s_max`` are zero."""

ATOL = 1e-10
"""Absolute part of the rank tolerance: singular values below ``ATOL`` are zero, whatever ``s_max``."""

PIVOT_TIE = 1e-9
"""Complete pivoting in ``inverse_12`` treats entries within this relative distance of the largest as
tied and takes the first in row order. The matrices of the method often have exactly equal entries
(identical rows of a rank-1 product, say); without the rule, rounding at the 1e-16 level decides
which one is chosen, and with it the 1,2-inverse, which is not unique."""

INVERSES = ("moore_penrose", "one_two")
"""Names accepted by ``generalized_inverse`` (and by the ``inverse`` setting of the app)."""


def rank(A: np.ndarray, rtol: float | None = None) -> int:
    """Return the numerical rank of ``A`` under the module's rank tolerance.

    A: shape (m, n), any m, n >= 0. rtol: relative part of the tolerance (default ``RTOL``); the
    absolute part ``ATOL`` always applies.

    >>> rank(np.array([[1.0, 2.0], [2.0, 4.0]]))
    1
    >>> rank(1e-13 * np.ones((3, 3)))  # pure noise: the absolute tolerance zeroes it
    0
    """
    s = np.linalg.svd(np.asarray(A, dtype=float), compute_uv=False)
    return int(np.count_nonzero(s > _cutoff(s, rtol)))


def pinv(A: np.ndarray, rtol: float | None = None) -> np.ndarray:
    """Return the Moore-Penrose inverse of ``A`` by the SVD with the module's rank tolerance.

    A: shape (m, n). Returns shape (n, m), the unique X with (D1)-(D4) of the Appendix.

    >>> print(np.round(pinv(np.array([[1.0, 2.0], [2.0, 4.0]])), 2) + 0.0)
    [[0.04 0.08]
     [0.08 0.16]]
    """
    U, s, Vt = _svd(A)
    r = int(np.count_nonzero(s > _cutoff(s, rtol)))
    return (Vt[:r].T / s[:r]) @ U[:, :r].T


def inverse_12(A: np.ndarray, rtol: float | None = None) -> np.ndarray:
    """Return a 1,2-inverse of ``A`` by West & Asada (1985), eqs. (A3)/(A4).

    With r = rank(A), Gaussian elimination with complete pivoting (the largest remaining entry at each
    of r steps, ties within ``PIVOT_TIE`` going to the first in row order) picks r rows and r columns; A11 is that r x r block of A, nonsingular, and
    X = Q [A11^-1 0; 0 0] P. X satisfies (D1) A X A = A and (D2) X A X = X, generally not (D3), (D4).

    A: shape (m, n). Returns shape (n, m), nonzero only on the r chosen columns and rows.

    >>> A = np.array([[1.0, 2.0], [2.0, 4.0]])
    >>> X = inverse_12(A)
    >>> print(X)
    [[0.   0.  ]
     [0.   0.25]]
    >>> bool(np.allclose(A @ X @ A, A)), bool(np.allclose(X @ A @ X, X))
    (True, True)
    """
    A = np.asarray(A, dtype=float)
    m, n = A.shape
    rows, cols = _complete_pivoting(A, rank(A, rtol))
    X = np.zeros((n, m))
    X[np.ix_(cols, rows)] = np.linalg.inv(A[np.ix_(rows, cols)])
    return X


def generalized_inverse(A: np.ndarray, inverse: str, rtol: float | None = None) -> np.ndarray:
    """Return the generalized inverse of ``A`` named by ``inverse``.

    A: shape (m, n). inverse: ``"moore_penrose"`` (``pinv``) or ``"one_two"`` (``inverse_12``).
    Returns shape (n, m). An unknown name raises ``SettingsError`` naming the allowed values.

    >>> generalized_inverse(np.eye(2), "gauss")
    Traceback (most recent call last):
    ...
    hybridviz.errors.SettingsError: unknown inverse 'gauss': choose one of 'moore_penrose', 'one_two'
    """
    if inverse == "moore_penrose":
        return pinv(A, rtol)
    if inverse == "one_two":
        return inverse_12(A, rtol)
    allowed = ", ".join(repr(name) for name in INVERSES)
    raise SettingsError(f"unknown inverse {inverse!r}: choose one of {allowed}")


def range_basis(A: np.ndarray, rtol: float | None = None) -> np.ndarray:
    """Return orthonormal columns spanning range(A).

    A: shape (m, n). Returns shape (m, r), r = rank(A).
    """
    U, s, _ = _svd(A)
    return U[:, : int(np.count_nonzero(s > _cutoff(s, rtol)))]


def null_space_basis(A: np.ndarray, rtol: float | None = None) -> np.ndarray:
    """Return orthonormal columns spanning the null space of ``A``.

    A: shape (m, n), m may be 0. Returns shape (n, n - r), r = rank(A).

    >>> N = null_space_basis(np.array([[1.0, 1.0, 0.0]]))
    >>> N.shape
    (3, 2)
    >>> print(np.round(N @ N.T, 6) + 0.0)
    [[ 0.5 -0.5  0. ]
     [-0.5  0.5  0. ]
     [ 0.   0.   1. ]]
    """
    A = np.asarray(A, dtype=float)
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    r = int(np.count_nonzero(s > _cutoff(s, rtol)))
    return Vt[r:].T.copy()


def range_projector(A: np.ndarray, rtol: float | None = None) -> np.ndarray:
    """Return the orthogonal projector onto range(A), A A^+ of the Appendix.

    A: shape (m, n). Returns shape (m, m), symmetric and idempotent. Applied to an oblique projector it
    gives the orthogonal projector onto the same subspace.

    >>> print(range_projector(np.array([[1.0], [1.0]])))
    [[0.5 0.5]
     [0.5 0.5]]
    """
    B = range_basis(A, rtol)
    return B @ B.T


def union_projector(P_L: np.ndarray, P_M: np.ndarray) -> np.ndarray:
    """Return the orthogonal projector onto L + M by West & Asada (1985), eq. (A6).

    P_L, P_M: shape (n, n), projectors (orthogonal or oblique) onto L and M; only their ranges are used.
    (A6) holds for orthogonal projectors, so each input is first replaced by the orthogonal projector
    onto its range (the sum of two oblique projectors can lose rank). With S = P_L + P_M, positive
    semi-definite with range L + M, the result S S^+ is evaluated as U_r U_r^T from one SVD of S.
    Returns shape (n, n), symmetric and idempotent.

    >>> P_x, P_y = np.diag([1.0, 0.0, 0.0]), np.diag([0.0, 1.0, 0.0])
    >>> print(union_projector(P_x, P_y))
    [[1. 0. 0.]
     [0. 1. 0.]
     [0. 0. 0.]]
    """
    return range_projector(range_projector(P_L) + range_projector(P_M))


def intersection_projector(P_L: np.ndarray, P_M: np.ndarray) -> np.ndarray:
    """Return the orthogonal projector onto L ∩ M by West & Asada (1985), eq. (A7).

    P_L, P_M: shape (n, n), projectors (orthogonal or oblique) onto L and M; only their ranges are used.
    (A7), 2 P_L (P_L + P_M)^+ P_M, holds only for orthogonal projectors, so each input is first replaced
    by the orthogonal projector onto its range. The formula's result is then rounded to the nearest
    orthogonal projector: the eigenvalues of its symmetric part (1 on L ∩ M, 0 elsewhere, up to rounding
    that grows as the subspaces approach each other) are rounded to 1 above 0.5 and to 0 below.
    Returns shape (n, n), symmetric and idempotent.

    >>> P_xy, P_yz = np.diag([1.0, 1.0, 0.0]), np.diag([0.0, 1.0, 1.0])
    >>> print(intersection_projector(P_xy, P_yz) + 0.0)
    [[0. 0. 0.]
     [0. 1. 0.]
     [0. 0. 0.]]
    """
    P_L, P_M = range_projector(P_L), range_projector(P_M)
    two_way = 2.0 * P_L @ pinv(P_L + P_M) @ P_M
    eigenvalues, V = np.linalg.eigh(0.5 * (two_way + two_way.T))
    V_in = V[:, eigenvalues > 0.5]
    return V_in @ V_in.T



# --------------------------------------------------------------------------------------------------
# Factorizations shared by several results (the fast path of ``analysis``). Same tolerance as above.


def pinv_and_rank(matrices: Sequence[np.ndarray]) -> list[tuple[np.ndarray, int, float, np.ndarray]]:
    """Return (A^+, rank, condition, V_r) for each matrix A, from one thin SVD each.

    matrices: a sequence of (m, n) arrays; those of one shape share one stacked SVD call. condition is
    s_max / s_r over the kept singular values (1 for rank 0); V_r (n, r) is an orthonormal basis of the
    row space. A^+ and the rank are those of ``pinv`` and ``rank``.
    """
    shapes = {A.shape for A in matrices}
    if len(shapes) == 1 and matrices[0].shape[0] > 0 and matrices[0].shape[1] > 0:
        U, s, Vt = np.linalg.svd(np.stack(matrices), full_matrices=False)
        factors = list(zip(U, s, Vt))
    else:
        factors = [_svd(A) if A.size else None for A in matrices]
    out = []
    for A, f in zip(matrices, factors):
        if f is None:
            out.append((np.zeros(A.T.shape), 0, 1.0, np.zeros((A.shape[1], 0))))
            continue
        U, s, Vt = f
        r = int(np.count_nonzero(s > _cutoff(s, None)))
        V_r = Vt[:r].T
        out.append(((V_r / s[:r]) @ U[:, :r].T, r, float(s[0] / s[r - 1]) if r else 1.0, V_r))
    return out


def ranks(stacked: np.ndarray) -> list[int]:
    """Return ``rank`` of each matrix of `stacked` (p, m, n), by one stacked SVD call.

    >>> ranks(np.stack([np.eye(2), np.zeros((2, 2)), [[1.0, 2.0], [2.0, 4.0]]]))
    [2, 0, 1]
    """
    s = np.linalg.svd(stacked, compute_uv=False)
    cut = np.maximum(ATOL, RTOL * s[:, :1])
    return (s > cut).sum(axis=1).tolist()


def pinv_stacked(stacked: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """Return ``pinv`` and ``rank`` of each matrix of `stacked` (p, m, n), by one stacked SVD call.

    Returns an array (p, n, m) of inverses and a list of p ranks.
    """
    U, s, Vt = np.linalg.svd(stacked, full_matrices=False)
    keep = s > np.maximum(ATOL, RTOL * s[:, :1])
    inv_s = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    X = np.matmul(Vt.transpose(0, 2, 1) * inv_s[:, None, :], U.transpose(0, 2, 1))
    return X, keep.sum(axis=1).tolist()


def intersection_basis(P_L: np.ndarray, P_M: np.ndarray) -> np.ndarray:
    """Return orthonormal columns spanning L ∩ M for orthogonal projectors P_L, P_M (n, n), by (A7).

    ``intersection_projector`` evaluates 2 P_L (P_L + P_M)^+ P_M with the rank tolerance and keeps the
    eigenvectors of its symmetric part above 1/2. For orthogonal inputs that takes one
    eigendecomposition of S = P_L + P_M: two principal vectors at angle theta give S the eigenvalues
    1 + cos(theta) and 1 - cos(theta); where the tolerance cuts the second, (A7) keeps the first
    eigenvector (with (1 + cos(theta)) / 2 > 1/2), and elsewhere (A7) gives 0. So L ∩ M is spanned by
    the eigenvectors whose eigenvalue w has 2 - w at or below S's cut-off. Returns shape (n, d).

    >>> B = intersection_basis(np.diag([1.0, 1.0, 0.0]), np.diag([0.0, 1.0, 1.0]))
    >>> print(np.abs(B.T))
    [[0. 1. 0.]]
    """
    w, Q = np.linalg.eigh(P_L + P_M)
    cut = max(ATOL, RTOL * float(w[-1])) if w.size else ATOL
    return Q[:, 2.0 - w <= cut]


def _cutoff(s: np.ndarray, rtol: float | None) -> float:
    """Return the threshold below which the singular values ``s`` (descending) count as zero."""
    s_max = float(s[0]) if s.size else 0.0
    return max(ATOL, (RTOL if rtol is None else rtol) * s_max)


def _svd(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the thin SVD (U, s, Vt) of ``A`` as floats; empty shapes give empty factors."""
    return np.linalg.svd(np.asarray(A, dtype=float), full_matrices=False)


def _complete_pivoting(A: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the r row and r column indices chosen by Gaussian elimination with complete pivoting."""
    W = A.copy()
    m, n = W.shape
    rows, cols = np.arange(m), np.arange(n)
    for k in range(r):
        block = np.abs(W[k:, k:])
        i, j = np.unravel_index(np.argmax(block >= (1.0 - PIVOT_TIE) * block.max()), (m - k, n - k))
        i, j = i + k, j + k
        W[[k, i]], rows[[k, i]] = W[[i, k]], rows[[i, k]]
        W[:, [k, j]], cols[[k, j]] = W[:, [j, k]], cols[[j, k]]
        W[k + 1 :, k:] -= np.outer(W[k + 1 :, k] / W[k, k], W[k, k:])
    return rows[:r], cols[:r]
