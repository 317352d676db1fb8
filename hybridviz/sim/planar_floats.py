"""Planar kinematics and small linear algebra on Python floats, for the per-step paths.

At these sizes per-call overhead, not arithmetic, is a step's cost (docs/design.md); matrices are lists
of rows, and every inverse reports its 1-norm condition number so its caller can fall back.
"""

from __future__ import annotations

import math
from operator import mul

import pinocchio as pin


# ------------------------------------------------------------------------------------- algebra
def inverse3(a, b, c, d, e, f, g, h, i) -> tuple[tuple | None, float]:
    """Return (the 9 entries of A^-1 row by row, 1-norm condition) of A = [[a, b, c], [d, e, f], [g, h, i]];
    (None, inf) when singular.

    >>> inverse3(2.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0, 1.0)
    ((0.5, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.0, 1.0), 4.0)
    """
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b * c1 + c * c2
    if det == 0.0:
        return None, math.inf
    r = 1.0 / det
    X = (c0 * r, (c * h - b * i) * r, (b * f - c * e) * r,
         c1 * r, (a * i - c * g) * r, (c * d - a * f) * r,
         c2 * r, (b * g - a * h) * r, (a * e - b * d) * r)
    u, v, w, x, y, z, o, p, s = X
    cond = (max(abs(a) + abs(d) + abs(g), abs(b) + abs(e) + abs(h), abs(c) + abs(f) + abs(i))
            * max(abs(u) + abs(x) + abs(o), abs(v) + abs(y) + abs(p), abs(w) + abs(z) + abs(s)))
    return X, (cond if cond == cond else math.inf)


def inverse(A: list) -> tuple[list | None, float]:
    """Return (A^-1, 1-norm condition number) of a small square matrix given as a list of rows.

    Closed forms up to 3 x 3, Gauss-Jordan with partial pivoting above; (None, inf) when singular.
    """
    n = len(A)
    if n == 1:
        a = A[0][0]
        return ([[1.0 / a]], 1.0) if a != 0.0 else (None, math.inf)
    if n == 2:
        (a, b), (c, d) = A
        det = a * d - b * c
        if det == 0.0:
            return None, math.inf
        X = [[d / det, -b / det], [-c / det, a / det]]
        cond = (max(abs(a) + abs(c), abs(b) + abs(d)) * max(abs(d) + abs(c), abs(b) + abs(a)) / abs(det))
        return X, (cond if cond == cond else math.inf)
    if n == 3:
        X, cond = inverse3(*A[0], *A[1], *A[2])
        return (None, cond) if X is None else ([list(X[0:3]), list(X[3:6]), list(X[6:9])], cond)
    W = [list(row) + [1.0 if j == k else 0.0 for j in range(n)] for k, row in enumerate(A)]
    for k in range(n):
        p, best = k, abs(W[k][k])
        for r in range(k + 1, n):
            v = abs(W[r][k])
            if v > best:
                p, best = r, v
        if best == 0.0:
            return None, math.inf
        W[k], W[p] = W[p], W[k]
        inv = 1.0 / W[k][k]
        pivot = [v * inv for v in W[k][k:]]  # columns before k are zero in the pivot row
        W[k][k:] = pivot
        for r in range(n):
            if r != k:
                row = W[r]
                m = row[k]
                if m != 0.0:
                    row[k:] = [v - m * pv for v, pv in zip(row[k:], pivot)]
    X = [row[n:] for row in W]
    cond = max(sum(map(abs, col)) for col in zip(*A)) * max(sum(map(abs, col)) for col in zip(*X))
    return X, (cond if cond == cond else math.inf)


def gram_inverse(J: list) -> tuple[list | None, float]:
    """Return ((J J^T)^-1, its condition number) for J given as a list of rows."""
    G = [[0.0] * len(J) for _ in J]
    for i, ri in enumerate(J):
        for j in range(i + 1):
            G[i][j] = G[j][i] = sum(map(mul, ri, J[j]))
    return inverse(G)


def matvec(A: list, x: list) -> list:
    """Return A x for A given as a list of rows."""
    return [sum(map(mul, row, x)) for row in A]


def tmatvec(A: list, x: list, n: int) -> list:
    """Return A^T x for A given as rows of length n."""
    out = [0.0] * n
    for row, xi in zip(A, x):
        if xi != 0.0:
            out = [o + a * xi for o, a in zip(out, row)]
    return out


def combine(coefficients, rows: list) -> list:
    """Return sum_k c_k rows[k] (rows of equal length) for (k, c_k) pairs, or coefficient lists."""
    out = None
    for k, c in coefficients:
        r = rows[k]
        out = [c * v for v in r] if out is None else [o + c * v for o, v in zip(out, r)]
    return out if out is not None else [0.0] * len(rows[0])


def block_h(K: list, EJ: list, ee_cols: list, rest: list) -> tuple[list | None, float]:
    """Return (H, 1-norm condition of M) for M = [K; EJ] whose EJ rows are zero off the columns ee_cols:
    H is the last alpha (= len(EJ)) columns of M^-1, as rows by joint, computed by blocks.

    With M's columns ordered (ee_cols, rest), M = [[A_e, A_r], [C, 0]] with C (alpha x alpha) and A_r
    (m x m, m = len(rest)) square, and M^-1 = [[0, C^-1], [A_r^-1, -A_r^-1 A_e C^-1]]: two small
    inverses instead of one of size alpha + m. The condition comes from the blocks of M and M^-1;
    (None, inf) when C or A_r is singular. Two 3 x 3 blocks (two three-joint arms) run unrolled, with
    the same operations in the same order.
    """
    if len(ee_cols) == len(rest) == 3:
        return _block_h33(K, EJ, ee_cols, rest)
    C_inv, _ = inverse([[row[k] for k in ee_cols] for row in EJ])
    R_inv, _ = inverse([[row[k] for k in rest] for row in K])
    if C_inv is None or R_inv is None:
        return None, math.inf
    C_cols = list(zip(*C_inv))
    AC = [[sum(map(mul, [row[k] for k in ee_cols], col)) for col in C_cols] for row in K]  # A_e C^-1
    AC_cols = list(zip(*AC))
    lower = [[-sum(map(mul, r, col)) for col in AC_cols] for r in R_inv]  # -A_r^-1 A_e C^-1
    norm = max([sum([abs(row[j]) for row in K]) for j in rest]
               + [sum([abs(row[j]) for row in K]) + sum([abs(row[j]) for row in EJ]) for j in ee_cols])
    norm_inv = max([sum(map(abs, col)) for col in zip(*R_inv)]
                   + [sum(map(abs, c)) + sum(map(abs, l)) for c, l in zip(C_cols, zip(*lower))])
    H = [None] * (len(ee_cols) + len(rest))
    for k, row in zip(ee_cols, C_inv):
        H[k] = row
    for k, row in zip(rest, lower):
        H[k] = row
    return H, norm * norm_inv


def _block_h33(K: list, EJ: list, ee_cols: list, rest: list) -> tuple[list | None, float]:
    """:func:`block_h` for 3 x 3 blocks, unrolled."""
    e0, e1, e2 = ee_cols
    r0, r1, r2 = rest
    (k0, k1, k2), (j0, j1, j2) = K, EJ
    C_inv, _ = inverse3(j0[e0], j0[e1], j0[e2], j1[e0], j1[e1], j1[e2], j2[e0], j2[e1], j2[e2])
    R_inv, _ = inverse3(k0[r0], k0[r1], k0[r2], k1[r0], k1[r1], k1[r2], k2[r0], k2[r1], k2[r2])
    if C_inv is None or R_inv is None:
        return None, math.inf
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = C_inv
    s00, s01, s02, s10, s11, s12, s20, s21, s22 = R_inv
    a00, a01, a02 = k0[e0], k0[e1], k0[e2]  # A_e
    a10, a11, a12 = k1[e0], k1[e1], k1[e2]
    a20, a21, a22 = k2[e0], k2[e1], k2[e2]
    p00, p01, p02 = (a00 * c00 + a01 * c10 + a02 * c20, a00 * c01 + a01 * c11 + a02 * c21,
                     a00 * c02 + a01 * c12 + a02 * c22)  # A_e C^-1
    p10, p11, p12 = (a10 * c00 + a11 * c10 + a12 * c20, a10 * c01 + a11 * c11 + a12 * c21,
                     a10 * c02 + a11 * c12 + a12 * c22)
    p20, p21, p22 = (a20 * c00 + a21 * c10 + a22 * c20, a20 * c01 + a21 * c11 + a22 * c21,
                     a20 * c02 + a21 * c12 + a22 * c22)
    l0 = (-(s00 * p00 + s01 * p10 + s02 * p20), -(s00 * p01 + s01 * p11 + s02 * p21),
          -(s00 * p02 + s01 * p12 + s02 * p22))  # -A_r^-1 A_e C^-1
    l1 = (-(s10 * p00 + s11 * p10 + s12 * p20), -(s10 * p01 + s11 * p11 + s12 * p21),
          -(s10 * p02 + s11 * p12 + s12 * p22))
    l2 = (-(s20 * p00 + s21 * p10 + s22 * p20), -(s20 * p01 + s21 * p11 + s22 * p21),
          -(s20 * p02 + s21 * p12 + s22 * p22))
    norm = max(abs(k0[r0]) + abs(k1[r0]) + abs(k2[r0]), abs(k0[r1]) + abs(k1[r1]) + abs(k2[r1]),
               abs(k0[r2]) + abs(k1[r2]) + abs(k2[r2]),
               abs(a00) + abs(a10) + abs(a20) + (abs(j0[e0]) + abs(j1[e0]) + abs(j2[e0])),
               abs(a01) + abs(a11) + abs(a21) + (abs(j0[e1]) + abs(j1[e1]) + abs(j2[e1])),
               abs(a02) + abs(a12) + abs(a22) + (abs(j0[e2]) + abs(j1[e2]) + abs(j2[e2])))
    norm_inv = max(abs(s00) + abs(s10) + abs(s20), abs(s01) + abs(s11) + abs(s21),
                   abs(s02) + abs(s12) + abs(s22),
                   abs(c00) + abs(c10) + abs(c20) + (abs(l0[0]) + abs(l1[0]) + abs(l2[0])),
                   abs(c01) + abs(c11) + abs(c21) + (abs(l0[1]) + abs(l1[1]) + abs(l2[1])),
                   abs(c02) + abs(c12) + abs(c22) + (abs(l0[2]) + abs(l1[2]) + abs(l2[2])))
    H = [None] * 6
    H[e0], H[e1], H[e2] = (c00, c01, c02), (c10, c11, c12), (c20, c21, c22)
    H[r0], H[r1], H[r2] = l0, l1, l2
    return H, norm * norm_inv


# ---------------------------------------------------------------------------------- kinematics
class NotPlanar(Exception):
    """A Pinocchio model or placement that is not planar (RZ/PX joints in column order, z-axis rotations)."""


def se2_of(M: pin.SE3) -> tuple[float, float, float, float]:
    """Return (x, y, cos, sin) of a planar placement; raise NotPlanar for any other."""
    t, R = M.translation, M.rotation
    if abs(t[2]) > 1e-12 or abs(R[2, 2] - 1.0) > 1e-12 or max(abs(R[0, 2]), abs(R[1, 2]), abs(R[2, 0]),
                                                            abs(R[2, 1])) > 1e-12:
        raise NotPlanar("a placement is not planar")
    return float(t[0]), float(t[1]), float(R[0, 0]), float(R[1, 0])


class PlanarKinematics:
    """Forward kinematics and frame Jacobians of a planar Pinocchio model (RZ and PX joints) on floats.

    Joint j's world pose is (x, y, cos, sin) after its motion; an RZ column at point p is
    ``(-(p_y - y_j), p_x - x_j, 1)``, a PX column its world axis ``(cos, sin, 0)``: Pinocchio's
    ``LOCAL_WORLD_ALIGNED`` rows [0, 1, 5].
    """

    def __init__(self, model: pin.Model):
        self.joints = []  # (parent index or -1, x, y, cos, sin, revolute)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            kind = jm.shortname()
            if kind not in ("JointModelRZ", "JointModelPX") or jm.idx_q != j - 1 or jm.idx_v != j - 1:
                raise NotPlanar(f"joint {model.names[j]} is not a planar RZ/PX joint in column order")
            self.joints.append((model.parents[j] - 1, *se2_of(model.jointPlacements[j]),
                                kind == "JointModelRZ"))
        self.model = model

    def frame(self, fid: int) -> tuple[int, tuple[float, float, float, float], list[int]]:
        """Return (parent joint index, placement (x, y, cos, sin), support joints from the root)."""
        f = self.model.frames[fid]
        j = f.parentJoint - 1
        chain = []
        k = j
        while k >= 0:
            chain.append(k)
            k = self.joints[k][0]
        return j, se2_of(f.placement), chain[::-1]

    def poses(self, q: list, lo: int, hi: int, out: list) -> None:
        """Fill out[j] = (x, y, cos, sin) for joints lo <= j < hi (parents already done)."""
        joints = self.joints
        cos, sin = math.cos, math.sin
        for j in range(lo, hi):
            p, px, py, pc, ps, revolute = joints[j]
            if p < 0:
                x, y, c, s = px, py, pc, ps
            else:
                X, Y, C, S = out[p]
                x, y = X + C * px - S * py, Y + S * px + C * py
                c, s = C * pc - S * ps, S * pc + C * ps
            v = q[j]
            if revolute:
                cq, sq = cos(v), sin(v)
                c, s = c * cq - s * sq, s * cq + c * sq
            else:
                x, y = x + v * c, y + v * s
            out[j] = (x, y, c, s)


class PlanarMechanism:
    """The closed-loop kinematics of a mechanism's planar Pinocchio model on floats (DESIGN.md, "The
    mechanism model"); raises NotPlanar where it does not apply.

    Robot joints come first (n_robot of them); each contact's branch a is a frame on a robot, its branch
    b a frame on another robot (a grasp) or on a virtual chain: a slide along a fixed line from the
    universe, optionally a pivot at its origin, the frame at the last joint's origin. Then the virtual
    columns of J_c, ``J_cv`` (3k, nv), do not depend on q, and :meth:`kinematics` returns only the robot
    columns. Frames are kept as specs ``(joint, x, y, cos, sin, robot chain)``: the placement on the
    joint, and the robot joints supporting it as (index, revolute) pairs, None when that is every robot
    joint, all revolute. ``virtual``: per surface or hole contact (contact index, slide column, pivot
    column or None, line point x, y, direction x, y, cos and sin of the line angle).
    """

    def __init__(self, model: pin.Model, n_robot: int, ee: int, fa: list[int], fb: list[int], virtual: list,
                 q_start: list):
        """ee, fa, fb: frame ids (the end effector, each contact's branch a and b); virtual: per virtual
        chain (contact index, slide column, pivot column or None, line point (2,), direction (2,), line
        angle [rad]); q_start (n,): where J_cv is evaluated."""
        kin = PlanarKinematics(model)
        nr, n, k3 = n_robot, len(kin.joints), 3 * len(fa)
        ee, fa, fb = kin.frame(ee), [kin.frame(f) for f in fa], [kin.frame(f) for f in fb]
        for j, _, chain in [ee, *fa]:
            if j >= nr or any(k >= nr for k in chain):
                raise NotPlanar("a robot frame hangs on a virtual joint")
        for j, (x, y, _, _), chain in fb:
            if j < nr:
                if any(k >= nr for k in chain):
                    raise NotPlanar("a grasp frame hangs on a virtual joint")
                continue
            # A virtual chain: a slide on a fixed line from the universe, optionally a pivot at its
            # origin, the contact frame at the last joint's origin. Then J_cv does not depend on q.
            revolute = [kin.joints[k][5] for k in chain]
            placements_ok = all(kin.joints[k][1] == 0.0 and kin.joints[k][2] == 0.0 for k in chain[1:])
            if (any(k < nr for k in chain) or revolute[0] or not all(revolute[1:]) or len(chain) > 2
                    or not placements_ok or (x, y) != (0.0, 0.0) or kin.joints[chain[0]][0] != -1):
                raise NotPlanar("a virtual chain is not a slide with an optional pivot")
        nv = n - nr
        poses = [None] * n
        kin.poses(q_start, 0, n, poses)
        J_cv = [[0.0] * nv for _ in range(k3)]
        for i, (j, _, chain) in enumerate(fb):
            if j < nr:
                continue
            for k in chain:
                x, y, c, s = poses[k]
                for r, v in enumerate((0.0, 0.0, -1.0) if kin.joints[k][5] else (-c, -s, 0.0)):
                    J_cv[3 * i + r][k - nr] = v

        def spec(frame):
            """(joint, x, y, cos, sin, robot chain): chain None when it is every robot joint, all RZ."""
            j, placement, chain = frame
            robot = [(k, kin.joints[k][5]) for k in chain if k < nr]
            if [k for k, _ in robot] == list(range(nr)) and all(r for _, r in robot):
                robot = None
            return (j, *placement, robot)

        self.kin, self.n_robot, self.n, self.J_cv = kin, nr, n, J_cv
        self.ee, self.fa, self.fb = spec(ee), [spec(f) for f in fa], [spec(f) for f in fb]
        self.virtual = [(ci, slide, pivot, float(p[0]), float(p[1]), float(d[0]), float(d[1]),
                         math.cos(angle), math.sin(angle)) for ci, slide, pivot, p, d, angle in virtual]

    def kinematics(self, q: list):
        """Fill the virtual joints of q (n,) from the robot joints; return (J_t, J_c, ee, residual).

        J_t (3 rows of n_robot) and J_c (3k rows of n_robot) are the robot columns (J_t has no other
        non-zero ones; J_c's virtual columns are the constant J_cv); ee = (x, y, cos, sin).
        """
        nr, n = self.n_robot, self.n
        poses = [None] * n
        poses_of = self.kin.poses
        poses_of(q, 0, nr, poses)

        def jacobian(chain, px, py):
            """Robot columns (3 rows of n_robot) of a frame's Jacobian at its origin (px, py)."""
            if chain is None:  # every robot joint, all revolute
                return ([poses[k][1] - py for k in range(nr)], [px - poses[k][0] for k in range(nr)],
                        [1.0] * nr)
            jx, jy, jw = [0.0] * nr, [0.0] * nr, [0.0] * nr
            for k, revolute in chain:
                x, y, c, s = poses[k]
                if revolute:
                    jx[k], jy[k], jw[k] = y - py, px - x, 1.0
                else:
                    jx[k], jy[k] = c, s
            return jx, jy, jw

        pa = []
        for j, fx, fy, fc, fs, _ in self.fa:
            x, y, c, s = poses[j]
            pa.append((x + c * fx - s * fy, y + s * fx + c * fy, c * fc - s * fs, s * fc + c * fs))
        for ci, slide, pivot, lx, ly, dx, dy, cl, sl in self.virtual:
            x, y, c, s = pa[ci]
            q[slide] = (x - lx) * dx + (y - ly) * dy
            if pivot is not None:  # wrap(angle_a - line angle)
                q[pivot] = math.atan2(s * cl - c * sl, c * cl + s * sl)
        if n > nr:
            poses_of(q, nr, n, poses)
        j, fx, fy, fc, fs, chain = self.ee
        x, y, c, s = poses[j]
        ee = (x + c * fx - s * fy, y + s * fx + c * fy, c * fc - s * fs, s * fc + c * fs)
        J_t = list(jacobian(chain, ee[0], ee[1]))
        J_c = []
        residual = []
        for (_, _, _, _, _, chain_a), (j, fx, fy, fc, fs, chain_b), p_a in zip(self.fa, self.fb, pa):
            x, y, c, s = poses[j]
            xb, yb, cb, sb = x + c * fx - s * fy, y + s * fx + c * fy, c * fc - s * fs, s * fc + c * fs
            xa, ya, ca, sa = p_a
            ja = jacobian(chain_a, xa, ya)
            if j < nr:  # a grasp: branch b is the other robot
                jb = jacobian(chain_b, xb, yb)
                ja = [[u - v for u, v in zip(ra, rb)] for ra, rb in zip(ja, jb)]
            J_c.extend(ja)
            residual += [xa - xb, ya - yb, math.atan2(sa * cb - ca * sb, ca * cb + sa * sb)]
        return J_t, J_c, ee, residual
