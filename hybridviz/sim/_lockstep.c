/* The lock-step's controller step and the plants' contact sensors, compiled.

   Stepper: the lock-step's one fast path (hybridviz.sim.batch._Group), for one simulation as for a
   class: the whole controller step of Figure 7 (West & Asada 1985) for each simulation of a group, from
   the plants' readings to the torques and the step's row, in one call: the planar kinematics' features
   and affine map (batch_kinematics), the virtual rates, the target, the motion loop (eq. (29) in the
   closed forms of batch.py's docstring, the loose hold, or P_ap, or Raibert and Craig's J_t^+ (I - S)
   J_t), the force loop (a constant F_f from the map or per simulation, eq. (30) otherwise, or J_t^T S),
   gravity and the torque limits. Built once per group; it holds the constants and the state arrays and
   allocates nothing per step. tests/test_fast_path.py and tests/test_lockstep.py check it against the
   reference controller (hybridviz.sim.control.Controller._update_reference) on random scenes and states,
   guards and padding included.

   surface_sensors: a shared chipmunk space's contact sensors (hybridviz.sim.shared_space), one Python
   callback per plant and step there, read here with chipmunk's own functions (their addresses come
   from pymunk's cffi library, pinned): bit for bit the same sums, in the same order (compiled with
   -ffp-contract=off, as everything here), checked in tests/test_shared_space.py.

   Arrays are C-contiguous buffers, float64 but for the flags (bool) and the counts and indices
   (int64), their sizes checked against the dimensions given. Matrices here are at most MAXD x MAXD. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_chipmunk.h"

#define MAXD 24 /* two robots of 7 joints with two surfaces: 18 joints; 3k + 3 rows up to 7 contacts */
#define ABI 8 /* hybridviz.sim.compiled refuses a build whose ABI differs (a stale extension after an update) */
#define FLOOR (1.0 - 1e-9) /* tr(G) tr(G^-1) >= k^2 for a Gram matrix G, less rounding: below it, G^-1 is
                              that of a numerically singular G (its trace small or negative) */

/* Inverse of a symmetric positive definite k x k matrix G by Cholesky; 0 where a pivot is not
   positive (singular, indefinite or not finite). */
static int spd_inverse(const double *G, int k, double *inv)
{
    double L[MAXD * MAXD], Li[MAXD * MAXD];
    for (int j = 0; j < k; j++) {
        double s = G[j * k + j];
        for (int p = 0; p < j; p++)
            s -= L[j * k + p] * L[j * k + p];
        if (!(s > 0.0))
            return 0;
        double d = sqrt(s);
        L[j * k + j] = d;
        for (int i = j + 1; i < k; i++) {
            double t = G[i * k + j];
            for (int p = 0; p < j; p++)
                t -= L[i * k + p] * L[j * k + p];
            L[i * k + j] = t / d;
        }
    }
    for (int j = 0; j < k; j++) { /* Li = L^-1, lower triangular */
        Li[j * k + j] = 1.0 / L[j * k + j];
        for (int i = j + 1; i < k; i++) {
            double t = 0.0;
            for (int p = j; p < i; p++)
                t -= L[i * k + p] * Li[p * k + j];
            Li[i * k + j] = t / L[i * k + i];
        }
    }
    for (int i = 0; i < k; i++) /* G^-1 = Li^T Li */
        for (int j = i; j < k; j++) {
            double t = 0.0;
            for (int p = j; p < k; p++)
                t += Li[p * k + i] * Li[p * k + j];
            inv[i * k + j] = inv[j * k + i] = t;
        }
    return 1;
}

/* Inverse of a square k x k matrix K by Gauss-Jordan elimination with partial pivoting; 0 where a
   pivot is zero or not finite. */
static int square_inverse(const double *K, int k, double *inv)
{
    double a[MAXD * MAXD];
    memcpy(a, K, sizeof(double) * k * k);
    for (int i = 0; i < k * k; i++)
        inv[i] = 0.0;
    for (int i = 0; i < k; i++)
        inv[i * k + i] = 1.0;
    for (int c = 0; c < k; c++) {
        int p = c;
        for (int r = c + 1; r < k; r++)
            if (fabs(a[r * k + c]) > fabs(a[p * k + c]))
                p = r;
        double pivot = a[p * k + c];
        if (pivot == 0.0 || !isfinite(pivot))
            return 0;
        if (p != c)
            for (int j = 0; j < k; j++) {
                double t = a[c * k + j]; a[c * k + j] = a[p * k + j]; a[p * k + j] = t;
                t = inv[c * k + j]; inv[c * k + j] = inv[p * k + j]; inv[p * k + j] = t;
            }
        for (int j = 0; j < k; j++) {
            a[c * k + j] /= pivot;
            inv[c * k + j] /= pivot;
        }
        for (int r = 0; r < k; r++) {
            double f = a[r * k + c];
            if (r == c || f == 0.0)
                continue;
            for (int j = 0; j < k; j++) {
                a[r * k + j] -= f * a[c * k + j];
                inv[r * k + j] -= f * inv[c * k + j];
            }
        }
    }
    return 1;
}

/* The largest column sum of |M| (k x k): the 1-norm. */
static double norm1(const double *M, int k)
{
    double best = 0.0;
    for (int j = 0; j < k; j++) {
        double s = 0.0;
        for (int i = 0; i < k; i++)
            s += fabs(M[i * k + j]);
        if (!(s <= best)) /* NaN propagates */
            best = s;
    }
    return best;
}

/* Release the buffers an entry point took; return None, or NULL where it failed (the error set). */
/* y[i] = sum_j M[i rs + j cs] x[j] for i < rows, j < cols, summed in j's order: a matrix times a vector,
   or its transpose (rs = 1, cs = the row length), or a block of rows or columns of one. */
static inline void mat_vec(const double *M, int rows, int cols, int rs, int cs, const double *x, double *y)
{
    for (int i = 0; i < rows; i++) {
        double t = 0.0;
        for (int j = 0; j < cols; j++)
            t += M[i * rs + j * cs] * x[j];
        y[i] = t;
    }
}

/* C[a cb + c] = sum_i X[a xr + i xc] Y[i yr + c yc] for a < ra, c < cb, i < inner, summed in i's order:
   a product of two matrices, either of them transposed by its strides. */
static inline void mat_mat(const double *X, int xr, int xc, const double *Y, int yr, int yc, int ra, int inner,
                           int cb, double *C)
{
    for (int a = 0; a < ra; a++)
        for (int c = 0; c < cb; c++) {
            double t = 0.0;
            for (int i = 0; i < inner; i++)
                t += X[a * xr + i * xc] * Y[i * yr + c * yc];
            C[a * cb + c] = t;
        }
}

static PyObject *release(Py_buffer **all, size_t count, int failed)
{
    for (size_t i = 0; i < count; i++)
        PyBuffer_Release(all[i]);
    if (failed)
        return NULL;
    Py_RETURN_NONE;
}

static int check(Py_buffer *b, Py_ssize_t count, Py_ssize_t item, const char *name)
{
    if (b->len != count * item) {
        PyErr_Format(PyExc_ValueError, "_lockstep: %s has %zd bytes, expected %zd", name,
                     b->len, count * item);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------- the motion controller */
typedef struct {
    int n, nr, k3, u, a0, k0, lj0, t0, m, mixed, ntc;
    double dt, kp, kd, k_a, d_a, limit;
    const long long *tc; /* the columns of J_t's columns' form (jt_pinv), ntc of them (0: its rows' form) */
} Motion;

static int jt_pinv(const double *Jt, int n, const long long *tc, int ntc, double limit, double *Jp);
static void gram(const double *X, int r, int n, double *G);

/* The motion loop of eq. (29) for one simulation (west_asada, no_force): theta_new (n), tau (nr); returns ok.
   o: its row of the affine map's output; keep: its own rows of A (k3 + u) or NULL (one choice);
   theta_d (n) the reference; th, thd (nr) the joints' angles and rates; q, qd (n); e_v (u) = E_p^T v_r;
   err, vr (3): the pose error and the reference twist (for the hold); hold: this one holds its
   arbitrary directions loosely; y_c (n): J_c^+ v_c of a moving constraint, or NULL (the feedforward
   J_c^+ v_c - F J_c^+ v_c added to the reference rate, as Controller._update_reference adds it). */
static int motion_one(const Motion *p, const double *o, const double *keep, const double *theta_d,
                      const double *th, const double *thd, double contact, const double *q, const double *qd,
                      const double *e_v, const double *err, const double *vr, int hold, const double *y_c,
                      double *theta_new, double *tau)
{
    const int n = p->n, nr = p->nr, k3 = p->k3, u = p->u, R = k3 + u, square = p->k0 >= 0;
    double A[MAXD * MAXD], Ginv[MAXD * MAXD], H[MAXD * MAXD], u0[MAXD], u1[MAXD], y0[MAXD], y1[MAXD];
    for (int r = 0; r < R; r++) /* A = [J_c; M], a mixed group's padded rows zeroed */
        for (int j = 0; j < n; j++)
            A[r * n + j] = keep ? o[p->a0 + r * n + j] * keep[r] : o[p->a0 + r * n + j];
    for (int i = 0; i < u; i++) { /* M (theta_d - q), M qd on the robot joints */
        const double *M = A + (k3 + i) * n;
        double s0 = 0.0, s1 = 0.0;
        for (int j = 0; j < nr; j++) {
            s0 += M[j] * (theta_d[j] - th[j]);
            s1 += M[j] * thd[j];
        }
        u0[i] = s0;
        u1[i] = s1;
    }
    int ok;
    if (square) { /* H_r = K^-1 [0; I], the virtual rows -L_v J_cr H_r */
        double Kinv[MAXD * MAXD];
        ok = square_inverse(o + p->k0, nr, Kinv) && norm1(o + p->k0, nr) * norm1(Kinv, nr) <= p->limit;
        for (int j = 0; j < nr; j++)
            for (int i = 0; i < u; i++)
                H[j * u + i] = Kinv[j * nr + p->m + i];
    } else { /* H = A^T (A A^T)^-1 [0; I], A A^T padded with the identity */
        double G[MAXD * MAXD], trace = 0.0, inv_trace = 0.0, padded = 0.0;
        G[0] = 0.0; /* R = 0 (no rows at all) reads nothing; this keeps the compiler sure of it */
        for (int r = 0; r < R; r++)
            for (int s = r; s < R; s++) {
                double t = 0.0;
                for (int j = 0; j < n; j++)
                    t += A[r * n + j] * A[s * n + j];
                G[r * R + s] = G[s * R + r] = t;
            }
        for (int r = 0; r < R; r++) {
            trace += G[r * R + r];
            if (keep) {
                padded += 1.0 - keep[r];
                G[r * R + r] += 1.0 - keep[r];
            }
        }
        ok = spd_inverse(G, R, Ginv);
        for (int r = 0; r < R; r++)
            inv_trace += Ginv[r * R + r];
        const double kept = R - padded, bound = keep ? kept * trace * (inv_trace - padded) : trace * inv_trace;
        ok = ok && (keep ? bound <= p->limit && bound >= kept * kept * kept * FLOOR
                         : bound <= p->limit / R && bound >= (double)R * R * FLOOR);
        for (int j = 0; j < n; j++)
            for (int i = 0; i < u; i++) {
                double t = 0.0;
                for (int r = 0; r < R; r++)
                    t += A[r * n + j] * Ginv[r * R + k3 + i];
                H[j * u + i] = t;
            }
    }
    const int rows = square ? nr : n; /* H's rows computed above */
    for (int j = 0; j < rows; j++) {
        double s0 = 0.0, s1 = 0.0;
        for (int i = 0; i < u; i++) {
            s0 += H[j * u + i] * u0[i];
            s1 += H[j * u + i] * e_v[i];
        }
        y0[j] = s0;
        y1[j] = s1;
    }
    if (square && p->lj0 >= 0)
        for (int v = 0; v < n - nr; v++) {
            const double *LJ = o + p->lj0 + v * nr;
            double s0 = 0.0, s1 = 0.0;
            for (int j = 0; j < nr; j++) {
                s0 += LJ[j] * y0[j];
                s1 += LJ[j] * y1[j];
            }
            y0[nr + v] = s0;
            y1[nr + v] = s1;
        }
    double ff[MAXD];
    for (int j = 0; j < n; j++)
        ff[j] = 0.0;
    if (y_c) { /* the constraint's feedforward with no essential part: y_c - F y_c, F y_c = H M y_c */
        double uy[MAXD], Fy[MAXD];
        mat_vec(A + k3 * n, u, nr, n, 1, y_c, uy); /* M y_c on the robot joints */
        mat_vec(H, rows, u, u, 1, uy, Fy);
        if (square && p->lj0 >= 0)
            mat_vec(o + p->lj0, n - nr, nr, nr, 1, Fy, Fy + nr);
        for (int j = 0; j < n; j++)
            ff[j] = y_c[j] - Fy[j];
    }
    for (int j = 0; j < n; j++)
        theta_new[j] = (q[j] + y0[j]) + (y1[j] + ff[j]) * p->dt; /* the reference path's association */
    double w[MAXD], d[MAXD];
    for (int j = 0; j < nr; j++)
        d[j] = theta_new[j] - th[j];
    mat_vec(A + k3 * n, u, nr, n, 1, d, w); /* M (theta_new - theta) */
    for (int i = 0; i < u; i++)
        w[i] = p->kp * w[i] + p->kd * (e_v[i] - u1[i]);
    mat_vec(H, nr, u, u, 1, w, tau);
    if (!(contact > 0.5)) /* contact lost: the feedback on every joint */
        for (int j = 0; j < nr; j++)
            tau[j] = p->kp * (theta_new[j] - th[j]) + p->kd * ((y1[j] + ff[j]) - thd[j]);
    if (hold) { /* (I - F_p) P of the loose hold */
        const double *Jt = o + p->t0;
        double Gt[9], Gt_inv[9], r3[3], s3[3], x[MAXD], Ax[MAXD], g[MAXD], Atg[MAXD], trace = 0.0, inv_trace = 0.0;
        gram(Jt, 3, n, Gt);
        for (int i = 0; i < 3; i++)
            r3[i] = p->k_a * err[i] + p->d_a * vr[i];
        int good;
        if (p->ntc) { /* fewer joints than task coordinates: J_t^+ in its columns' form */
            double Jp[3 * MAXD];
            good = jt_pinv(Jt, n, p->tc, p->ntc, p->limit, Jp);
            for (int j = 0; j < n; j++)
                x[j] = (Jp[j * 3] * r3[0] + Jp[j * 3 + 1] * r3[1] + Jp[j * 3 + 2] * r3[2]) - p->d_a * qd[j];
        } else {
            good = spd_inverse(Gt, 3, Gt_inv);
            for (int i = 0; i < 3; i++) {
                trace += Gt[i * 3 + i];
                inv_trace += Gt_inv[i * 3 + i];
            }
            good = good && trace * inv_trace <= p->limit / 3 && trace * inv_trace >= 9 * FLOOR;
            for (int i = 0; i < 3; i++)
                s3[i] = Gt_inv[i * 3] * r3[0] + Gt_inv[i * 3 + 1] * r3[1] + Gt_inv[i * 3 + 2] * r3[2];
            for (int j = 0; j < n; j++)
                x[j] = (Jt[j] * s3[0] + Jt[n + j] * s3[1] + Jt[2 * n + j] * s3[2]) - p->d_a * qd[j];
        }
        mat_vec(A, R, n, n, 1, x, Ax); /* x - A^T (A A^T)^-1 A x */
        mat_vec(Ginv, R, R, R, 1, Ax, g);
        mat_vec(A, nr, R, 1, n, g, Atg);
        for (int j = 0; j < nr; j++)
            tau[j] += x[j] - Atg[j];
        ok = ok && good;
    }
    return ok;
}

/* The motion loop's dimensions; 0 (with the error set) where they do not fit. */
static int motion_checks(const Motion *p, int W, int hold_mode, const char *who)
{
    const int n = p->n, nr = p->nr, R = p->k3 + p->u, square = p->k0 >= 0;
    if (n < 1 || nr < 1 || nr > n || p->k3 < 0 || p->u < 0 || R > MAXD || n > MAXD || p->u > nr
        || (square && (p->lj0 < 0) != (n == nr)) || (square && p->m + p->u != nr) || (hold_mode && square)
        || hold_mode < 0 || hold_mode > 2) {
        PyErr_Format(PyExc_ValueError, "_lockstep.%s: inconsistent dimensions", who);
        return 0;
    }
    if (p->a0 < 0 || p->a0 + R * n > W || p->t0 < 0 || p->t0 + 3 * n > W || (square && p->k0 + nr * nr > W)
        || (p->lj0 >= 0 && p->lj0 + (n - nr) * nr > W)) {
        PyErr_Format(PyExc_ValueError, "_lockstep.%s: a block lies outside out's rows", who);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------------- the whole step */
/* max |x_i| over k values, NaN if one is (numpy's max) */
static double abs_max(const double *x, int k)
{
    double best = 0.0;
    for (int i = 0; i < k; i++) {
        if (isnan(x[i]))
            return x[i];
        if (fabs(x[i]) > best)
            best = fabs(x[i]);
    }
    return best;
}

/* The guard of a Gram matrix's inverse (batch's SPD guard): k tr(G) tr(G^-1) within [k^3 FLOOR, limit]. */
static int gram_inverse(const double *G, int k, double limit, double *inv)
{
    if (k == 0)
        return 1;
    if (!spd_inverse(G, k, inv))
        return 0;
    double trace = 0.0, inv_trace = 0.0;
    for (int i = 0; i < k; i++) {
        trace += G[i * k + i];
        inv_trace += inv[i * k + i];
    }
    const double bound = trace * inv_trace;
    return bound <= limit / k && bound >= (double)k * k * FLOOR;
}

/* G = X X^T of the r x n rows X (r x r). */
static void gram(const double *X, int r, int n, double *G)
{
    for (int i = 0; i < r; i++)
        for (int s = i; s < r; s++) {
            double t = 0.0;
            for (int j = 0; j < n; j++)
                t += X[i * n + j] * X[s * n + j];
            G[i * r + s] = G[s * r + i] = t;
        }
}

/* J_t^+ (n x 3) of J_t (3 x n) into Jp; returns ok (the guard of the Gram matrix inverted). With ntc = 0
   (J_t of rank 3) J_t^T (J_t J_t^T)^-1; with fewer joints than task coordinates (rank J_t = ntc < 3, its
   nonzero columns tc, the joints that move the end effector) the columns' form: rows tc of
   (S^T S)^-1 S^T with S = J_t[:, tc], zero elsewhere, which is the Moore-Penrose inverse of J_t
   (linalg.pinv) wherever S keeps its full column rank. */
static int jt_pinv(const double *Jt, int n, const long long *tc, int ntc, double limit, double *Jp)
{
    if (ntc == 0) {
        double Gt[9], Gt_inv[9];
        gram(Jt, 3, n, Gt);
        const int ok = gram_inverse(Gt, 3, limit, Gt_inv);
        for (int j = 0; j < n; j++)
            for (int i = 0; i < 3; i++)
                Jp[j * 3 + i] = Jt[j] * Gt_inv[i] + Jt[n + j] * Gt_inv[3 + i] + Jt[2 * n + j] * Gt_inv[6 + i];
        return ok;
    }
    double G[9] = {0.0}, G_inv[9];
    for (int a = 0; a < ntc; a++)
        for (int c = a; c < ntc; c++) {
            const long long ja = tc[a], jc = tc[c];
            G[a * ntc + c] = G[c * ntc + a]
                = Jt[ja] * Jt[jc] + Jt[n + ja] * Jt[n + jc] + Jt[2 * n + ja] * Jt[2 * n + jc];
        }
    const int ok = gram_inverse(G, ntc, limit, G_inv);
    for (int k = 0; k < 3 * n; k++)
        Jp[k] = 0.0;
    for (int a = 0; a < ntc; a++)
        for (int i = 0; i < 3; i++) {
            double t = 0.0;
            for (int c = 0; c < ntc; c++)
                t += G_inv[a * ntc + c] * Jt[i * n + tc[c]];
            Jp[tc[a] * 3 + i] = t;
        }
    return ok;
}

enum { MOTION_CLOSED = 0, MOTION_P_AP = 1, MOTION_SELECTION = 2 };
enum { FORCE_NONE = 0, FORCE_MAP = 1, FORCE_PER_SIM = 2, FORCE_GENERAL = 3, FORCE_SELECTION = 4 };

/* The arrays a Stepper holds (buffers taken once, released when it goes): their order in the
   constructor's first argument. */
enum {
    A_L, A_B, A_SC, A_PHI, A_PATH, A_EP, A_UNION, A_FT, A_LIM, A_FREE, A_WF, A_IMS, A_VCOL, /* constants */
    A_TC, A_DRIFT, A_VC, A_PCOL, /* J_t's columns, a moving feature's drift and v_c, the passive columns */
    A_THD, A_INT, A_APP, A_OFF, A_X0, A_FIRST, A_STEPS, /* the group's state */
    A_KEEP, A_AXES, A_HOLD, A_MFT, A_V, A_EFT, A_KEEPF, /* per simulation */
    A_THD_NEW, A_INT_NEW, A_APP_NEW, A_X0_NEW, A_TAU, A_OK, /* written each step */
    A_ACC, A_ACC_SQ, /* the running figures since the last flush */
    N_ARRAYS
};
static const char *const array_names[N_ARRAYS] = {
    "L", "b", "A_sc", "phi_sc", "path", "E_p", "union", "f_target", "limits", "free", "W", "I_minus_S", "columns",
    "task_columns", "drift", "v_c", "passive_columns",
    "theta_d", "integral", "applied", "offset", "x0", "first", "steps",
    "keep", "axes", "hold", "M_fT", "V", "E_fT", "keep_f",
    "theta_d_new", "integral_new", "applied_new", "x0_new", "tau", "ok", "figures", "squared_errors"};
static const char array_writable[N_ARRAYS] = {
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1,
    1};

/* The running figures of a simulation (figures (B, FIGURES)), as Simulation.summary's accumulators: */
enum { F_NO_CONTACT, F_LOST_AT, F_SATURATED, F_VIOLATION, F_SQ_FORCE, F_MAX_FORCE, F_N_FORCE, F_N, FIGURES };
/* F_LOST_AT: the step index of the first step without contact, -1 none. */

typedef struct {
    PyObject_HEAD
    Py_buffer views[N_ARRAYS];
    int taken; /* how many of views hold a buffer */
    Py_buffer rows;
    int has_rows;
    Py_ssize_t B, chunk;
    Motion p;
    int W, Z, RW, P, npiv, nslide, nres, s_ee, s_g, s_slide, s_res, jm0, T, force, hold_mode, width, motion;
    int nfree, k, nangles, m, beta, s_a;
    int moving, feed, npas, nw, mf; /* a drift in t; a feedforward v_c; npas passive columns, W per step (mf
                                       wide) from the first nw of them (0: W constant) */
    char robot_passive[MAXD]; /* the robot joints among them (no torque) */
    double kf, ki, off_lim, off_gain, off_snap, settle;
    double *out, *z, *raw; /* scratch: one row of the map's output and features; B rows of readings */
} Stepper;

#define BUF(w, i) ((w)->views[i].buf)

/* y = F x (n) of p_ap (F = I - J_c^T (J_c J_c^T)^-1 J_c) or selection (F = J_t^+ (I - S) J_t). */
static void filter_apply(const Stepper *w, const double *Jt, const double *Jp, const double *Jc, const double *Gc_inv,
                         const double *x, double *y)
{
    const int n = w->p.n, k3 = w->p.k3;
    if (w->motion == MOTION_SELECTION) {
        const double *IS = BUF(w, A_IMS);
        double t3[3], s3[3];
        mat_vec(Jt, 3, n, n, 1, x, t3);
        for (int i = 0; i < 3; i++)
            s3[i] = t3[0] * IS[i * 3] + t3[1] * IS[i * 3 + 1] + t3[2] * IS[i * 3 + 2];
        for (int j = 0; j < n; j++)
            y[j] = Jp[j * 3] * s3[0] + Jp[j * 3 + 1] * s3[1] + Jp[j * 3 + 2] * s3[2];
        return;
    }
    double a[MAXD], g[MAXD], Jg[MAXD]; /* x - J_c^T (J_c J_c^T)^-1 J_c x */
    mat_vec(Jc, k3, n, n, 1, x, a);
    mat_vec(Gc_inv, k3, k3, k3, 1, a, g);
    mat_vec(Jc, n, k3, 1, n, g, Jg);
    for (int j = 0; j < n; j++)
        y[j] = x[j] - Jg[j];
}

/* batch._Group._motion for p_ap and selection, one simulation: theta_new (n), tau (nr); returns ok
   (the guards of J_t J_t^T and J_c J_c^T). Off contact the feedback acts unfiltered on every joint. */
static int general_motion(const Stepper *w, const double *o, const double *theta_d, double contact,
                          const double *q, const double *qd, const double *vr, const double *y_c, double *theta_new,
                          double *tau)
{
    const Motion *p = &w->p;
    const int n = p->n, k3 = p->k3;
    const double *Jt = o + p->t0, *Jc = o + p->a0;
    double Gc[MAXD * MAXD], Gc_inv[MAXD * MAXD], Jp[3 * MAXD];
    gram(Jc, k3, n, Gc);
    Jp[0] = 0.0; /* n >= 1 (checked) */
    int ok = jt_pinv(Jt, n, p->tc, p->ntc, p->limit, Jp); /* J_t^+ (n x 3) */
    ok = gram_inverse(Gc, k3, p->limit, Gc_inv) && ok;
    double v[MAXD], d[MAXD], rate[MAXD], closed[MAXD], fb[MAXD], filtered[MAXD];
    v[0] = d[0] = 0.0;
    for (int j = 0; j < n; j++) {
        v[j] = Jp[j * 3] * vr[0] + Jp[j * 3 + 1] * vr[1] + Jp[j * 3 + 2] * vr[2];
        d[j] = theta_d[j] - q[j];
    }
    filter_apply(w, Jt, Jp, Jc, Gc_inv, v, rate); /* theta_d' = F J_t^+ v_r */
    if (y_c) { /* a moving constraint's feedforward with no essential part: y_c - F y_c */
        double Fy[MAXD];
        filter_apply(w, Jt, Jp, Jc, Gc_inv, y_c, Fy);
        for (int j = 0; j < n; j++)
            rate[j] = (rate[j] + y_c[j]) - Fy[j];
    }
    filter_apply(w, Jt, Jp, Jc, Gc_inv, d, closed);
    for (int j = 0; j < n; j++) {
        theta_new[j] = (q[j] + closed[j]) + rate[j] * p->dt; /* the reference path's association */
        fb[j] = p->kp * (theta_new[j] - q[j]) + p->kd * (rate[j] - qd[j]);
    }
    filter_apply(w, Jt, Jp, Jc, Gc_inv, fb, filtered);
    const int lost = !(contact > 0.5);
    for (int j = 0; j < p->nr; j++)
        tau[j] = lost ? fb[j] : filtered[j];
    return ok;
}

/* W (k3 x (k3 - p), row-major): an orthonormal basis of the wrenches that load none of the p passive
   columns pc of J_c (k3 x n), the last columns of Q in the Householder QR of X = J_c[:, pc] (the span
   the reference's SVD gives, Controller.filters: (30) does not depend on the basis); returns ok, the 1-norm
   condition number of R within limit (X of full column rank with margin). */
static int passive_free_wrenches(const double *Jc, int n, int k3, const long long *pc, int p, double limit, double *W)
{
    double X[MAXD * MAXD], vs[MAXD * MAXD], vvs[MAXD], R[MAXD * MAXD], R_inv[MAXD * MAXD];
    const int m = k3 - p;
    if (p < 1 || m < 1 || p > k3)
        return 0;
    for (int r = 0; r < k3; r++)
        for (int c = 0; c < p; c++)
            X[r * p + c] = Jc[r * n + pc[c]];
    int ok = 1;
    for (int c = 0; c < p; c++) { /* reflector c: v (rows c..k3-1, kept in vs[c]), X <- (I - 2 v v^T / v^T v) X */
        double norm = 0.0;
        for (int r = c; r < k3; r++)
            norm += X[r * p + c] * X[r * p + c];
        norm = sqrt(norm);
        const double alpha = X[c * p + c] > 0.0 ? -norm : norm;
        double *v = vs + c * MAXD, vv = 0.0;
        for (int r = c; r < k3; r++)
            v[r] = X[r * p + c];
        v[c] -= alpha;
        for (int r = c; r < k3; r++)
            vv += v[r] * v[r];
        if (!(vv > 0.0) || !(norm > 0.0)) {
            ok = 0;
            vv = 1.0;
        }
        for (int j = c; j < p; j++) {
            double t = 0.0;
            for (int r = c; r < k3; r++)
                t += v[r] * X[r * p + j];
            t = 2.0 * t / vv;
            for (int r = c; r < k3; r++)
                X[r * p + j] -= t * v[r];
        }
        vvs[c] = vv;
    }
    for (int i = 0; i < p; i++) /* R, and its inverse by back substitution, for the guard */
        for (int j = 0; j < p; j++)
            R[i * p + j] = j >= i ? X[i * p + j] : 0.0;
    for (int i = 0; i < p; i++)
        ok = ok && R[i * p + i] != 0.0 && isfinite(R[i * p + i]);
    for (int j = p - 1; j >= 0 && ok; j--)
        for (int i = p - 1; i >= 0; i--) {
            double t = i == j ? 1.0 : 0.0;
            for (int k = i + 1; k < p; k++)
                t -= R[i * p + k] * R_inv[k * p + j];
            R_inv[i * p + j] = i > j ? 0.0 : t / R[i * p + i];
        }
    ok = ok && norm1(R, p) * norm1(R_inv, p) <= limit;
    for (int r = 0; r < k3; r++) /* W = H_0 ... H_{p-1} [0; I] */
        for (int a = 0; a < m; a++)
            W[r * m + a] = r == p + a ? 1.0 : 0.0;
    for (int c = p - 1; c >= 0; c--) {
        const double *v = vs + c * MAXD, vv = vvs[c];
        for (int a = 0; a < m; a++) {
            double t = 0.0;
            for (int r = c; r < k3; r++)
                t += v[r] * W[r * m + a];
            t = 2.0 * t / vv;
            for (int r = c; r < k3; r++)
                W[r * m + a] -= t * v[r];
        }
    }
    return ok;
}

/* F_f J_c^T w where the force filter is not constant, eq. (30): J_c^T W Z (V^T Z)^-1 E_f^T w with
   Z = (W^T J_c J_c^T W)^-1 V, the V^T Z of a mixed group padded with the identity (keep_f); adds it to
   tau (nr); returns ok (both guards). */
static int general_force(const Stepper *w, Py_ssize_t b, const double *o, const double *wrench, double *tau)
{
    const int n = w->p.n, nr = w->p.nr, k3 = w->p.k3, m = w->mf, beta = w->beta;
    const double *Jc = o + w->p.a0, *Wf = BUF(w, A_WF), *V = (const double *)BUF(w, A_V) + b * m * beta;
    const double *EfT = (const double *)BUF(w, A_EFT) + b * beta * k3, *keep = (const double *)BUF(w, A_KEEPF) + b * beta;
    double Gc[MAXD * MAXD], CW[MAXD * MAXD], U[MAXD * MAXD], U_inv[MAXD * MAXD], Zm[MAXD * MAXD];
    double S[MAXD * MAXD], S_inv[MAXD * MAXD], e[MAXD], s[MAXD], g[MAXD], h[MAXD];
    double W_step[MAXD * MAXD], V_step[MAXD * MAXD];
    U[0] = S[0] = 0.0; /* m, beta >= 1 (checked): this keeps the compiler sure of it */
    if (m == 0)
        return 0;
    int ok = 1;
    if (w->nw) { /* a passive robot joint that moves a contact: W and V = W^T E_f at this configuration */
        ok = passive_free_wrenches(Jc, n, k3, BUF(w, A_PCOL), w->nw, w->p.limit, W_step);
        mat_mat(W_step, 1, m, EfT, 1, k3, m, k3, beta, V_step);
        Wf = W_step;
        V = V_step;
    }
    gram(Jc, k3, n, Gc);
    mat_mat(Gc, k3, 1, Wf, m, 1, k3, k3, m, CW); /* G W (k3 x m) */
    mat_mat(Wf, 1, m, CW, m, 1, m, k3, m, U); /* U = W^T G W */
    ok = gram_inverse(U, m, w->p.limit, U_inv) && ok;
    mat_mat(U_inv, m, 1, V, beta, 1, m, m, beta, Zm); /* Z = U^-1 V (m x beta) */
    double trace = 0.0, inv_trace = 0.0, padded = 0.0;
    mat_mat(V, 1, beta, Zm, beta, 1, beta, m, beta, S); /* S = V^T Z, the padding's diagonal 1 below */
    for (int a = 0; a < beta; a++) {
        trace += S[a * beta + a];
        padded += 1.0 - keep[a];
        S[a * beta + a] += 1.0 - keep[a];
    }
    int good = spd_inverse(S, beta, S_inv);
    for (int a = 0; a < beta; a++)
        inv_trace += S_inv[a * beta + a];
    const double kept = beta - padded, bound = kept * trace * (inv_trace - padded);
    ok = ok && good && bound <= w->p.limit && bound >= kept * kept * kept * FLOOR;
    double Jh[MAXD]; /* J_c^T W Z S^-1 E_f^T w */
    mat_vec(EfT, beta, k3, k3, 1, wrench, e);
    mat_vec(S_inv, beta, beta, beta, 1, e, s);
    mat_vec(Zm, m, beta, beta, 1, s, g);
    mat_vec(Wf, k3, m, m, 1, g, h);
    mat_vec(Jc, nr, k3, 1, n, h, Jh);
    for (int j = 0; j < nr; j++)
        tau[j] += Jh[j];
    return ok;
}

/* One simulation's whole control step (batch._Group._control): features and affine map, the
   kinematics' unpacking, the virtual rates, the target, the motion loop, the force loop, gravity, the
   torque limits and the step's row. th: its readings (theta, theta_dot, wrench, in_contact). */
static void step_row(Stepper *w, Py_ssize_t b, const double *th, double *row)
{
    const Motion *pp = &w->p;
    Motion p = *pp;
    const int n = p.n, nr = p.nr, k3 = p.k3, u = p.u, R = k3 + u, W = w->W, Z = w->Z, P = w->P, k = w->k;
    const int nangles = w->nangles, npiv = w->npiv, nslide = w->nslide, T = w->T;
    const double *L = BUF(w, A_L), *bv = BUF(w, A_B), *A_sc = BUF(w, A_SC), *phi = BUF(w, A_PHI);
    const double *path = BUF(w, A_PATH), *E_p = BUF(w, A_EP), *f_target = BUF(w, A_FT), *limits = BUF(w, A_LIM);
    const long long *un = BUF(w, A_UNION), *fr = BUF(w, A_FREE), *steps = BUF(w, A_STEPS), *cols = BUF(w, A_VCOL);
    const double *theta_d = (const double *)BUF(w, A_THD) + b * n, *integral = (const double *)BUF(w, A_INT) + b * k3;
    const double *applied = (const double *)BUF(w, A_APP) + 3 * b, *offset = (const double *)BUF(w, A_OFF) + 3 * b;
    const double *x0b = (const double *)BUF(w, A_X0) + 3 * b, *axes = (const double *)BUF(w, A_AXES) + b * u;
    const char first = ((const char *)BUF(w, A_FIRST))[b];
    double *theta_new = (double *)BUF(w, A_THD_NEW) + b * n, *int_new = (double *)BUF(w, A_INT_NEW) + b * k3;
    double *app_new = (double *)BUF(w, A_APP_NEW) + 3 * b, *x0_new = (double *)BUF(w, A_X0_NEW) + 3 * b;
    double *tau = (double *)BUF(w, A_TAU) + b * nr;
    char *ok = (char *)BUF(w, A_OK) + b;
    double *o = w->out, *zb = w->z;
    const double *thd = th + nr, *f_m = thd + nr, contact = th[w->RW - 1];
    for (int c = 0; c < Z; c++) { /* z = sin(theta A_sc + phi_sc): cos, then sin of the angle columns */
        double t = 0.0;
        for (int j = 0; j < nr; j++)
            t += th[j] * A_sc[j * Z + c];
        zb[c] = sin(t + phi[c]);
    }
    for (int c = 0; c < W; c++) /* out = z L + b */
        o[c] = 0.0;
    for (int r = 0; r < Z; r++) {
        const double zr = zb[r], *Lr = L + (Py_ssize_t)r * W;
        for (int c = 0; c < W; c++)
            o[c] += zr * Lr[c];
    }
    for (int c = 0; c < W; c++)
        o[c] += bv[c];
    if (w->moving) { /* a moving feature: its slides and the closure residual drift with t */
        const double t = (double)steps[b] * p.dt, *drift = BUF(w, A_DRIFT);
        for (int c = 0; c < W; c++)
            o[c] += t * drift[c];
    }
    double angles[2 * MAXD + 4], q[MAXD], qd[MAXD], pose[3], target[3], err[3], vr[3], e_v[MAXD];
    for (int c = 0; c < nangles; c++) /* ee, pivots, residuals: wrapped */
        angles[c] = atan2(zb[P + nr + c], zb[nr + c]);
    pose[0] = o[w->s_ee];
    pose[1] = o[w->s_ee + 1];
    pose[2] = angles[0];
    for (int j = 0; j < nr; j++)
        q[j] = th[j];
    for (int j = 0; j < nslide; j++) /* the virtual joints in their columns: the slides', then the pivots' */
        q[cols[j]] = o[w->s_slide + j];
    for (int j = 0; j < npiv; j++)
        q[cols[nslide + j]] = angles[1 + j];
    double violation = 0.0;
    if (k) {
        double residual[3 * MAXD];
        int count = 0;
        for (int j = 0; j < 2 * k; j++)
            residual[count++] = o[w->s_res + j];
        for (int j = 0; j < w->nfree; j++)
            residual[count++] = angles[1 + npiv + fr[j]];
        violation = abs_max(residual, count);
    }
    for (int j = 0; j < nr; j++) /* the virtual joints' rates: -L_v J_cr theta_dot */
        qd[j] = thd[j];
    mat_vec(o + p.lj0, n - nr, nr, nr, 1, thd, qd + nr);
    /* the target: x0 (a first step: the measured pose), the path, the offset followed */
    const long long at = steps[b] < T - 1 ? steps[b] : T - 1;
    const double *disp = path + 6 * at, *v_path = disp + 3;
    for (int i = 0; i < 3; i++) {
        const double x0 = isnan(x0b[0]) ? pose[i] : x0b[i], d = offset[i] - applied[i];
        double step = w->off_gain * d;
        step = step < -w->off_lim ? -w->off_lim : (step > w->off_lim ? w->off_lim : step);
        if (fabs(d) <= w->off_snap)
            step = d;
        const double app = applied[i] + step;
        vr[i] = v_path[i] + step / p.dt;
        target[i] = x0 + disp[i] + app;
        err[i] = target[i] - pose[i];
        x0_new[i] = x0;
        app_new[i] = app;
    }
    err[2] = atan2(sin(err[2]), cos(err[2]));
    for (int i = 0; i < u; i++)
        e_v[i] = p.mixed ? vr[un[i]] * axes[i] : vr[0] * E_p[i] + vr[1] * E_p[u + i] + vr[2] * E_p[2 * u + i];
    int good = 1;
    double y_c[MAXD];
    if (w->feed) { /* a moving constraint: y_c = J_c^+ v_c = J_c^T (J_c J_c^T)^-1 v_c */
        const double *Jc = o + p.a0, *v_c = BUF(w, A_VC);
        double Gc[MAXD * MAXD], Gc_inv[MAXD * MAXD], g[MAXD];
        gram(Jc, k3, n, Gc);
        good = gram_inverse(Gc, k3, p.limit, Gc_inv);
        mat_vec(Gc_inv, k3, k3, k3, 1, v_c, g);
        mat_vec(Jc, n, k3, 1, n, g, y_c);
    }
    if (w->motion == MOTION_CLOSED)
        good = motion_one(&p, o, p.mixed ? (const double *)BUF(w, A_KEEP) + b * R : NULL, theta_d, th, thd, contact,
                          q, qd, e_v, err, vr,
                          w->hold_mode == 1 || (w->hold_mode == 2 && ((const char *)BUF(w, A_HOLD))[b]),
                          w->feed ? y_c : NULL, theta_new, tau) && good;
    else
        good = general_motion(w, o, theta_d, contact, q, qd, vr, w->feed ? y_c : NULL, theta_new, tau) && good;
    if (w->force != FORCE_NONE) { /* F_f [f_c + K_f e + K_i int e dt], the integral frozen off contact */
        double wrench[MAXD];
        for (int r = 0; r < k3; r++) {
            const double error = first ? 0.0 : f_target[r] - f_m[r];
            double next = integral[r];
            if (contact > 0.5)
                next = next + error * p.dt;
            int_new[r] = next;
            wrench[r] = f_target[r] + w->kf * error + w->ki * next;
        }
        if (w->force == FORCE_MAP) { /* J_c^T M_f w, from the map */
            double JMw[MAXD];
            mat_vec(o + w->jm0, nr, k3, k3, 1, wrench, JMw);
            for (int j = 0; j < nr; j++)
                tau[j] += JMw[j];
        } else if (w->force == FORCE_PER_SIM) { /* (M_f w)^T J_cr, M_f of each simulation */
            const double *Mb = (const double *)BUF(w, A_MFT) + b * k3 * k3, *J_c = o + p.a0;
            double v[MAXD], Jv[MAXD];
            mat_vec(Mb, k3, k3, 1, k3, wrench, v);
            mat_vec(J_c, nr, k3, 1, n, v, Jv);
            for (int j = 0; j < nr; j++)
                tau[j] += Jv[j];
        } else if (w->force == FORCE_GENERAL) {
            good = general_force(w, b, o, wrench, tau) && good;
        } else { /* Raibert and Craig: J_t^T S T w, S = I - (I - S), T the wrenches carried to the end effector */
            const double *Jt = o + p.t0, *IS = BUF(w, A_IMS);
            double s3[3], we[3] = {0.0, 0.0, 0.0};
            if (w->s_a < 0) { /* one contact at the end effector's own point: T = I */
                we[0] = wrench[0];
                we[1] = wrench[1];
                we[2] = wrench[2];
            } else { /* m_ee = m_c + (p_c - p_ee) x f_c, p_c the contact's point (branch a) */
                for (int c = 0; c < k; c++) {
                    const double rx = o[w->s_a + 2 * c] - o[w->s_ee], ry = o[w->s_a + 2 * c + 1] - o[w->s_ee + 1];
                    const double *wc = wrench + 3 * c;
                    we[0] += wc[0];
                    we[1] += wc[1];
                    we[2] += -ry * wc[0] + rx * wc[1] + wc[2];
                }
            }
            for (int i = 0; i < 3; i++)
                s3[i] = we[i] - (IS[i * 3] * we[0] + IS[i * 3 + 1] * we[1] + IS[i * 3 + 2] * we[2]);
            for (int j = 0; j < nr; j++)
                tau[j] += Jt[j] * s3[0] + Jt[n + j] * s3[1] + Jt[2 * n + j] * s3[2];
        }
    } else {
        for (int r = 0; r < k3; r++)
            int_new[r] = integral[r];
    }
    for (int j = 0; j < n; j++) /* a torque or reference that is not finite: the step alone says why */
        good = good && isfinite(theta_new[j]) && (j >= nr || isfinite(tau[j]));
    *ok = (char)good;
    double bits = 0.0, bit = 1.0;
    for (int j = 0; j < nr; j++, bit *= 2.0) { /* gravity feed-forward (none on a passive joint), the limits */
        const double t = w->robot_passive[j] ? 0.0 : tau[j] + o[w->s_g + j], lim = limits[j];
        const double c = t > lim ? lim : (t < -lim ? -lim : t);
        if (c != t)
            bits += bit;
        tau[j] = c;
    }
    int at_col = 0;
    row[at_col++] = (double)steps[b];
    for (int j = 0; j < n; j++)
        row[at_col++] = q[j];
    for (int j = 0; j < n; j++)
        row[at_col++] = qd[j];
    for (int r = 0; r < k3; r++)
        row[at_col++] = f_m[r];
    for (int r = 0; r < k3; r++)
        row[at_col++] = f_target[r];
    for (int i = 0; i < 3; i++)
        row[at_col++] = pose[i];
    for (int i = 0; i < 3; i++)
        row[at_col++] = target[i];
    for (int i = 0; i < u; i++)
        row[at_col++] = p.mixed ? err[un[i]] * axes[i] : err[0] * E_p[i] + err[1] * E_p[u + i] + err[2] * E_p[2 * u + i];
    for (int j = 0; j < nr; j++)
        row[at_col++] = tau[j];
    for (int j = nr; j < n; j++)
        row[at_col++] = 0.0;
    row[at_col++] = contact;
    row[at_col++] = bits;
    row[at_col++] = violation;
}

static void Stepper_dealloc(Stepper *w)
{
    for (int i = 0; i < w->taken; i++)
        PyBuffer_Release(&w->views[i]);
    if (w->has_rows)
        PyBuffer_Release(&w->rows);
    PyMem_Free(w->out);
    PyMem_Free(w->z);
    PyMem_Free(w->raw);
    Py_TYPE(w)->tp_free((PyObject *)w);
}

/* The bytes array i must have, from the dimensions; -1 where its size is free (checked elsewhere). */
static Py_ssize_t expected_bytes(const Stepper *w, int i)
{
    const Py_ssize_t D = sizeof(double), I = sizeof(long long), B = w->B;
    const int n = w->p.n, nr = w->p.nr, k3 = w->p.k3, u = w->p.u, R = k3 + u, mixed = w->p.mixed;
    const int general = w->force == FORCE_GENERAL;
    switch (i) {
    case A_L: return (Py_ssize_t)w->Z * w->W * D;
    case A_B: return w->W * D;
    case A_SC: return (Py_ssize_t)nr * w->Z * D;
    case A_PHI: return w->Z * D;
    case A_PATH: return (Py_ssize_t)w->T * 6 * D;
    case A_EP: return mixed ? 0 : 3 * u * D;
    case A_UNION: return mixed ? u * I : 0;
    case A_FT: return k3 * D;
    case A_LIM: return nr * D;
    case A_FREE: return w->nfree * I;
    case A_WF: return general && !w->nw ? (Py_ssize_t)k3 * w->mf * D : 0;
    case A_IMS: return w->motion == MOTION_SELECTION ? 9 * D : 0;
    case A_VCOL: return (Py_ssize_t)(w->nslide + w->npiv) * I;
    case A_TC: return w->p.ntc * I;
    case A_DRIFT: return w->moving ? w->W * D : 0;
    case A_VC: return w->feed ? k3 * D : 0;
    case A_PCOL: return w->npas * I;
    case A_THD: case A_THD_NEW: return B * n * D;
    case A_INT: case A_INT_NEW: return B * k3 * D;
    case A_APP: case A_OFF: case A_X0: case A_APP_NEW: case A_X0_NEW: return B * 3 * D;
    case A_FIRST: case A_OK: return B;
    case A_STEPS: return B * I;
    case A_KEEP: return mixed ? B * R * D : 0;
    case A_AXES: return mixed ? B * u * D : 0;
    case A_HOLD: return w->hold_mode == 2 ? B : 0;
    case A_MFT: return w->force == FORCE_PER_SIM ? B * k3 * k3 * D : 0;
    case A_V: return general && !w->nw ? B * w->mf * w->beta * D : 0;
    case A_EFT: return B * w->beta * k3 * D;
    case A_KEEPF: return general ? B * w->beta * D : 0;
    case A_TAU: return B * nr * D;
    case A_ACC: return B * FIGURES * D;
    case A_ACC_SQ: return B * u * D;
    }
    return -1;
}

static int Stepper_init(Stepper *w, PyObject *args, PyObject *kwds)
{
    PyObject *arrays;
    (void)kwds;
    if (w->taken) {
        PyErr_SetString(PyExc_TypeError, "_lockstep.Stepper: already initialised");
        return -1;
    }
    int mixed;
    if (!PyArg_ParseTuple(args, "O!n" "iiiiiiiiiiiiiiiiiiiiiiiiiiiii" "iiiiii" "dddddddddddd:Stepper", &PyTuple_Type,
                          &arrays, &w->B, &w->p.n, &w->p.nr, &w->p.k3, &w->p.u, &w->W, &w->Z, &w->RW, &w->P, &w->npiv,
                          &w->nslide, &w->nres, &w->p.a0, &w->p.k0, &w->p.lj0, &w->p.t0, &w->p.m, &w->s_ee, &w->s_g,
                          &w->s_slide, &w->s_res, &w->jm0, &w->T, &w->force, &w->hold_mode, &w->width, &w->motion,
                          &mixed, &w->beta, &w->s_a, &w->p.ntc, &w->moving, &w->feed, &w->npas, &w->nw, &w->mf,
                          &w->p.dt, &w->p.kp, &w->p.kd, &w->kf, &w->ki, &w->p.k_a, &w->p.d_a, &w->p.limit,
                          &w->off_lim, &w->off_gain, &w->off_snap, &w->settle))
        return -1;
    Motion *p = &w->p;
    const int n = p->n, nr = p->nr, k3 = p->k3;
    p->mixed = mixed != 0;
    w->k = k3 / 3;
    w->nangles = w->P - nr;
    w->nfree = w->nres - 2 * w->k;
    w->m = p->m;
    if (w->B < 1 || !motion_checks(p, w->W, w->hold_mode, "Stepper"))
        return -1;
    if (w->RW != 2 * nr + k3 + 1 || nr + w->nslide + w->npiv != n || w->nangles < 1 + w->npiv || w->Z != 2 * w->P
        || w->T < 1 || k3 % 3 || w->nfree < 0 || w->nfree > w->nangles - 1 - w->npiv || w->force < FORCE_NONE
        || w->force > FORCE_SELECTION || (w->force == FORCE_MAP && (w->jm0 < 0 || w->jm0 + nr * k3 > w->W))
        || w->s_ee < 0 || w->s_ee + 2 > w->W || w->s_g < 0 || w->s_g + nr > w->W || w->s_slide < 0
        || w->s_slide + w->nslide > w->W || w->s_res < 0 || w->s_res + 2 * w->k > w->W
        || w->width != 1 + 3 * n + 2 * k3 + 6 + p->u + 3 || (p->lj0 >= 0) != (n > nr) || w->nangles > 2 * MAXD + 4
        || 2 * w->k + w->nfree > 3 * MAXD || w->motion < MOTION_CLOSED || w->motion > MOTION_SELECTION
        || (w->motion != MOTION_CLOSED && w->hold_mode) || (w->s_a >= 0 && w->s_a + 2 * w->k > w->W)
        || (w->force == FORCE_SELECTION && w->s_a < 0 && k3 != 3)
        || (w->force == FORCE_SELECTION) != (w->motion == MOTION_SELECTION)
        || w->beta < 0 || w->beta > k3 || (w->force == FORCE_GENERAL && (w->beta < 1 || w->mf > k3 || w->mf < 0))
        || w->p.ntc < 0 || w->p.ntc > 2 || w->p.ntc > nr || (w->moving != 0 && w->moving != 1)
        || (w->feed != 0 && w->feed != 1) || w->npas < 0 || w->npas > n || w->nw < 0 || w->nw > w->npas
        || (w->nw && (w->force != FORCE_GENERAL || w->mf != k3 - w->nw))) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper: inconsistent dimensions");
        return -1;
    }
    if (PyTuple_GET_SIZE(arrays) != N_ARRAYS) {
        PyErr_Format(PyExc_ValueError, "_lockstep.Stepper: %d arrays expected", N_ARRAYS);
        return -1;
    }
    for (int i = 0; i < N_ARRAYS; i++) {
        int flags = PyBUF_C_CONTIGUOUS | (array_writable[i] ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(arrays, i), &w->views[i], flags) < 0)
            return -1;
        w->taken = i + 1;
        const Py_ssize_t want = expected_bytes(w, i);
        if (w->views[i].len != want) {
            PyErr_Format(PyExc_ValueError, "_lockstep.Stepper: %s has %zd bytes, expected %zd", array_names[i],
                         w->views[i].len, want);
            return -1;
        }
    }
    const long long *un = BUF(w, A_UNION), *fr = BUF(w, A_FREE), *cols = BUF(w, A_VCOL);
    for (int j = 0; j < n - nr; j++) { /* a permutation of the virtual columns nr..n-1 */
        int seen = 0;
        for (int i = 0; i < n - nr; i++)
            seen += cols[i] == nr + j;
        if (seen != 1) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper: columns is not a permutation of the virtual joints'");
            return -1;
        }
    }
    const long long *tc = BUF(w, A_TC), *pcols = BUF(w, A_PCOL);
    for (int i = 0; i < p->ntc; i++)
        if (tc[i] < 0 || tc[i] >= nr) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper: task_columns names a column that is no robot joint's");
            return -1;
        }
    p->tc = tc;
    memset(w->robot_passive, 0, sizeof(w->robot_passive));
    for (int i = 0; i < w->npas; i++) {
        if (pcols[i] < 0 || pcols[i] >= n) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper: passive_columns names a column that is not there");
            return -1;
        }
        if (pcols[i] < nr)
            w->robot_passive[pcols[i]] = 1;
    }
    for (int i = 0; p->mixed && i < p->u; i++)
        if (un[i] < 0 || un[i] > 2) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper: union holds an axis outside 0..2");
            return -1;
        }
    for (int i = 0; i < w->nfree; i++)
        if (fr[i] < 0 || fr[i] >= w->nangles - 1 - w->npiv) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper: free names an angle column that is not there");
            return -1;
        }
    w->out = PyMem_Malloc(sizeof(double) * w->W);
    w->z = PyMem_Malloc(sizeof(double) * w->Z);
    w->raw = PyMem_Malloc(sizeof(double) * w->B * w->RW);
    if (!w->out || !w->z || !w->raw) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *Stepper_bind_rows(Stepper *w, PyObject *rows)
{
    Py_buffer view;
    if (PyObject_GetBuffer(rows, &view, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0)
        return NULL;
    const Py_ssize_t per = w->B * w->width * (Py_ssize_t)sizeof(double);
    if (view.len % per || view.len == 0) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "_lockstep.Stepper.bind_rows: rows must be (steps, %zd, %d) float64",
                     w->B, w->width);
        return NULL;
    }
    if (w->has_rows)
        PyBuffer_Release(&w->rows);
    w->rows = view;
    w->has_rows = 1;
    w->chunk = view.len / per;
    Py_RETURN_NONE;
}

static int count_arg(PyObject *obj, Py_ssize_t most, const char *what, Py_ssize_t *value)
{
    const Py_ssize_t v = PyLong_AsSsize_t(obj);
    if (v == -1 && PyErr_Occurred())
        return 0;
    if (v < 0 || v >= most) {
        PyErr_Format(PyExc_ValueError, "_lockstep.Stepper: %s = %zd outside 0..%zd", what, v, most - 1);
        return 0;
    }
    *value = v;
    return 1;
}

/* control(raw, b, s): the whole step of simulations 0..b-1 (their readings raw: a (b, RW) float64
   buffer or a flat sequence of b * RW numbers), their rows into row s of the bound rows; True where
   every one's guards hold. */
static PyObject *Stepper_control(Stepper *w, PyObject *const *args, Py_ssize_t nargs)
{
    Py_ssize_t b, s;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "_lockstep.Stepper.control(raw, b, s)");
        return NULL;
    }
    if (!w->has_rows) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper.control: bind_rows first");
        return NULL;
    }
    if (!count_arg(args[1], w->B + 1, "b", &b) || !count_arg(args[2], w->chunk, "s", &s))
        return NULL;
    const Py_ssize_t count = b * w->RW;
    const double *raw;
    Py_buffer view;
    int viewed = 0;
    if (PyObject_CheckBuffer(args[0])) {
        if (PyObject_GetBuffer(args[0], &view, PyBUF_C_CONTIGUOUS) < 0)
            return NULL;
        viewed = 1;
        if (view.len != count * (Py_ssize_t)sizeof(double) && view.len != w->B * w->RW * (Py_ssize_t)sizeof(double)) {
            PyBuffer_Release(&view);
            PyErr_Format(PyExc_ValueError, "_lockstep.Stepper.control: raw has %zd bytes, expected %zd", view.len,
                         count * (Py_ssize_t)sizeof(double));
            return NULL;
        }
        raw = view.buf;
    } else {
        PyObject *seq = PySequence_Fast(args[0], "_lockstep.Stepper.control: raw is neither a buffer nor a sequence");
        if (!seq)
            return NULL;
        if (PySequence_Fast_GET_SIZE(seq) != count) {
            PyErr_Format(PyExc_ValueError, "_lockstep.Stepper.control: raw has %zd numbers, expected %zd",
                         PySequence_Fast_GET_SIZE(seq), count);
            Py_DECREF(seq);
            return NULL;
        }
        PyObject **items = PySequence_Fast_ITEMS(seq);
        for (Py_ssize_t i = 0; i < count; i++) {
            PyObject *item = items[i];
            w->raw[i] = PyFloat_CheckExact(item) ? PyFloat_AS_DOUBLE(item) : PyFloat_AsDouble(item);
        }
        Py_DECREF(seq);
        if (PyErr_Occurred())
            return NULL;
        raw = w->raw;
    }
    double *rows = (double *)w->rows.buf + s * w->B * w->width;
    const char *ok = BUF(w, A_OK);
    int all = 1;
    for (Py_ssize_t i = 0; i < b; i++) {
        step_row(w, i, raw + i * w->RW, rows + i * w->width);
        all = all && ok[i];
    }
    if (viewed)
        PyBuffer_Release(&view);
    return PyBool_FromLong(all);
}

/* Add simulation i's step (its row) to its running figures, as Simulation.step counts them: squared
   essential errors per row column, steps without contact (the first one's index), saturated steps, the
   largest closure violation (NaN sticks, as numpy's max), and after the settling time and the first step
   the squared and largest essential force errors E_f^T (f_m - f_c). */
static void add_figures(Stepper *w, Py_ssize_t i, const double *row)
{
    const int n = w->p.n, k3 = w->p.k3, u = w->p.u, beta = w->beta;
    double *fig = (double *)BUF(w, A_ACC) + i * FIGURES, *sq = (double *)BUF(w, A_ACC_SQ) + i * u;
    const double *errors = row + 1 + 2 * n + 2 * k3 + 6, *tail = row + w->width - 3;
    const double *f_m = row + 1 + 2 * n, *f_c = f_m + k3, steps = row[0];
    for (int c = 0; c < u; c++)
        sq[c] += errors[c] * errors[c];
    if (!(tail[0] > 0.5)) {
        if (fig[F_LOST_AT] < 0.0)
            fig[F_LOST_AT] = steps;
        fig[F_NO_CONTACT] += 1.0;
    }
    if (tail[1] != 0.0)
        fig[F_SATURATED] += 1.0;
    if (k3 && (tail[2] > fig[F_VIOLATION] || isnan(tail[2])) && !isnan(fig[F_VIOLATION]))
        fig[F_VIOLATION] = tail[2];
    if (steps * w->p.dt >= w->settle && steps >= 1.0) {
        const double *EfT = (const double *)BUF(w, A_EFT) + i * beta * k3;
        double sum = 0.0, worst = 0.0;
        for (int j = 0; j < beta; j++) {
            double e = 0.0;
            for (int r = 0; r < k3; r++)
                e += (f_m[r] - f_c[r]) * EfT[j * k3 + r];
            sum += e * e;
            if (fabs(e) > worst)
                worst = fabs(e);
        }
        fig[F_SQ_FORCE] += sum;
        if (worst > fig[F_MAX_FORCE])
            fig[F_MAX_FORCE] = worst;
        fig[F_N_FORCE] += 1.0;
    }
    fig[F_N] += 1.0;
}

/* Step s of simulations 0..b-1 whose ok holds (ok NULL: every one) into the state and their rows into the
   running figures; returns whether all of them were ok. */
static int commit_rows(Stepper *w, Py_ssize_t b, Py_ssize_t s, const char *ok)
{
    const int n = w->p.n, k3 = w->p.k3;
    double *theta_d = BUF(w, A_THD), *integral = BUF(w, A_INT), *applied = BUF(w, A_APP), *x0 = BUF(w, A_X0);
    const double *theta_new = BUF(w, A_THD_NEW), *int_new = BUF(w, A_INT_NEW), *app_new = BUF(w, A_APP_NEW);
    const double *x0_new = BUF(w, A_X0_NEW), *rows = (const double *)w->rows.buf + s * w->B * w->width;
    char *first = BUF(w, A_FIRST);
    long long *steps = BUF(w, A_STEPS);
    int all = 1;
    for (Py_ssize_t i = 0; i < b; i++) {
        if (ok && !ok[i]) {
            all = 0;
            continue;
        }
        memcpy(theta_d + i * n, theta_new + i * n, sizeof(double) * n);
        memcpy(integral + i * k3, int_new + i * k3, sizeof(double) * k3);
        memcpy(applied + 3 * i, app_new + 3 * i, sizeof(double) * 3);
        memcpy(x0 + 3 * i, x0_new + 3 * i, sizeof(double) * 3);
        first[i] = 0;
        steps[i] += 1;
        add_figures(w, i, rows + i * w->width);
    }
    return all;
}

/* commit(b, s): the new state of simulations 0..b-1 whose ok is set (the step counted, first cleared,
   its row s added to its running figures); True where every one's is. */
static PyObject *Stepper_commit(Stepper *w, PyObject *const *args, Py_ssize_t nargs)
{
    Py_ssize_t b, s;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "_lockstep.Stepper.commit(b, s)");
        return NULL;
    }
    if (!w->has_rows) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.Stepper.commit: bind_rows first");
        return NULL;
    }
    if (!count_arg(args[0], w->B + 1, "b", &b) || !count_arg(args[1], w->chunk, "s", &s))
        return NULL;
    return PyBool_FromLong(commit_rows(w, b, s, BUF(w, A_OK)));
}

static PyMethodDef Stepper_methods[] = {
    {"bind_rows", (PyCFunction)Stepper_bind_rows, METH_O,
     "bind_rows(rows): the buffer (steps, B, width) the steps' rows go into."},
    {"control", (PyCFunction)(void (*)(void))Stepper_control, METH_FASTCALL,
     "control(raw, b, s) -> all ok: the whole step of simulations 0..b-1 (batch._Group._control)."},
    {"commit", (PyCFunction)(void (*)(void))Stepper_commit, METH_FASTCALL,
     "commit(b, s) -> all ok: the new state of simulations 0..b-1 whose ok is set into the state arrays,\n"
     "their rows s into their running figures."},
    {NULL, NULL, 0, NULL},
};

PyDoc_STRVAR(Stepper_doc,
"Stepper(arrays, B, n, nr, k3, u, W, Z, RW, P, npiv, nslide, nres, a0, k0, lj0, t0, m, s_ee, s_g, s_slide,\n"
"        s_res, jm0, T, force, hold_mode, width, motion, mixed, beta, s_a, ntc, moving, feed, npas, nw, mf, dt,\n"
"        kp, kd, kf, ki, k_a, d_a, cond_limit, offset_limit, offset_gain, offset_snap, settle)\n\n"
"A lock-step group's whole controller step compiled (batch._Group._stepper): built once per group, it\n"
"holds its constants and its state arrays (arrays: the tuple in the order of batch.STEPPER_ARRAYS) and\n"
"steps them with the plants' readings, one call a step (control, then commit), allocating nothing;\n"
"commit keeps each simulation's running figures (figures, squared_errors) until batch's flush takes them.\n"
"motion: 0 the closed forms of eq. (29) (west_asada, no_force), 1 p_ap, 2 selection; force: 0 none,\n"
"1 J_c^T M_f from the map at jm0, 2 M_fT (B, k3, k3), 3 eq. (30) with W (k3, m), V (B, m, beta) and\n"
"keep_f (B, beta), 4 Raibert and Craig's J_t^T S T w (T the identity, or from the contact points at s_a\n"
"when s_a >= 0). E_fT (B, beta, k3): the essential force directions\n"
"(zero columns padding each to beta), for eq. (30) and the force error's figures.\n"
"ntc > 0: fewer joints than task coordinates, J_t^+ from its task_columns (ntc of them); moving: out drifts\n"
"by t drift (a moving feature's slides and closure residual); feed: the feedforward J_c^+ v_c - F J_c^+ v_c;\n"
"npas: the passive columns (passive_columns) where a robot joint is passive, its torque zero; nw > 0:\n"
"under eq. (30), W (k3, mf) computed each step from the first nw of them, J_c's passive columns (W and V\n"
"then empty).");

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hybridviz.sim._lockstep.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = Stepper_doc,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Stepper_init,
    .tp_dealloc = (destructor)Stepper_dealloc,
    .tp_methods = Stepper_methods,
};

/* ---------------------------------------------------------------- the plants' contact sensors */

PyDoc_STRVAR(surface_sensors_doc,
"surface_sensors(bodies, feet, single, normals, raw, H, c0, RW, dt, each_arbiter, total_impulse,\n"
"                get_shapes)\n\n"
"The surface contact sensor of H plants in a shared space, as shared_space.SharedSpace.step reads it\n"
"through Plant._lean_sensors' callbacks: raw[i, c0:c0 + 4] = (-f_x, -f_y, 0, in contact) with f the\n"
"foot's arbiters' total impulse over dt and in contact where it has one pressing along the normal.\n\n"
"bodies, feet (H,) uint64: the cpBody and foot cpShape pointers; single (H,) bool: the body has one\n"
"shape (every arbiter is the foot's); normals (H, 2); raw (H, RW) float64, written; each_arbiter,\n"
"total_impulse, get_shapes: the addresses of chipmunk's cpBodyEachArbiter, cpArbiterTotalImpulse and\n"
"cpArbiterGetShapes (pymunk's cffi library).");

static PyObject *surface_sensors(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer b_bodies, b_feet, b_single, b_normals, b_raw;
    Py_ssize_t H;
    int c0, RW;
    double dt;
    unsigned long long f_each, f_impulse, f_shapes;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*niidKKK:surface_sensors", &b_bodies, &b_feet, &b_single, &b_normals,
                          &b_raw, &H, &c0, &RW, &dt, &f_each, &f_impulse, &f_shapes))
        return NULL;
    Py_buffer *all[] = {&b_bodies, &b_feet, &b_single, &b_normals, &b_raw};
    if (H < 0 || c0 < 0 || c0 + 4 > RW || !f_each || !f_impulse || !f_shapes) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.surface_sensors: inconsistent dimensions or a null function");
        goto done;
    }
    if (!check(&b_bodies, H, 8, "bodies") || !check(&b_feet, H, 8, "feet") || !check(&b_single, H, 1, "single")
        || !check(&b_normals, 2 * H, sizeof(double), "normals") || !check(&b_raw, H * RW, sizeof(double), "raw"))
        goto done;
    const unsigned long long *bodies = b_bodies.buf, *feet = b_feet.buf;
    const char *single = b_single.buf;
    const double *normals = b_normals.buf;
    double *raw = b_raw.buf;
    EachArbiter each = (EachArbiter)(uintptr_t)f_each;
    for (Py_ssize_t i = 0; i < H; i++) {
        if (!bodies[i]) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.surface_sensors: a null body");
            goto done;
        }
        Reading r = {0.0, 0.0, 0, single[i], (void *)(uintptr_t)feet[i], (TotalImpulse)(uintptr_t)f_impulse,
                     (GetShapes)(uintptr_t)f_shapes};
        each((void *)(uintptr_t)bodies[i], read_arbiter, &r);
        const double fx = r.x / dt, fy = r.y / dt;
        double *row = raw + i * RW + c0;
        row[0] = -fx;
        row[1] = -fy;
        row[2] = 0.0; /* the moment about the foot is ignored, as in Plant.step_values */
        row[3] = (r.count && fx * normals[2 * i] + fy * normals[2 * i + 1] > 0.0) ? 1.0 : 0.0;
    }
    return release(all, sizeof(all) / sizeof(all[0]), 0);
done:
    return release(all, sizeof(all) / sizeof(all[0]), 1);
}

/* ----------------------------------------------------- the whole call: controller and plants in one loop */
#define MAXB_RUN 1024 /* simulations of one run_steps call */

PyDoc_STRVAR(run_steps_doc,
"run_steps(stepper, plants, row_step, raw, before, unsolved, b, s, count) -> done\n\n"
"Up to `count` whole steps of simulations 0..b-1 of a Stepper's group in one call (batch._Group.run):\n"
"each step is control (rows s, s + 1, ...), each plant's compiled step (row_step: the capsule\n"
"_plant.STEP_ROW; plants: b Plant capsules, set_lean done), commit, as Stepper.control, Plant.step_values\n"
"and Stepper.commit one call each. raw (B, RW) float64: the plants' readings, stepped in place; before\n"
"(B, RW): the readings each plant's last step started from; unsolved (B,) bool, written. It stops before\n"
"a step where a guard fails (not committed: the caller takes that step its own way) and after a step\n"
"where a plant's inverse-dynamics solve was refused (unsolved set: the caller reads those wrenches);\n"
"done is the number of steps committed.");

static PyObject *run_steps(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 9 || !PyObject_TypeCheck(args[0], &StepperType) || !PyTuple_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError,
                        "_lockstep.run_steps(stepper, plants (tuple), row_step, raw, before, unsolved, b, s, count)");
        return NULL;
    }
    Stepper *w = (Stepper *)args[0];
    if (!w->has_rows) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.run_steps: bind_rows first");
        return NULL;
    }
    const PlantRowStep *plant = PyCapsule_GetPointer(args[2], PLANT_ROW_STEP);
    if (!plant)
        return NULL;
    Py_ssize_t b, s, count;
    if (!count_arg(args[6], w->B + 1, "b", &b) || !count_arg(args[7], w->chunk, "s", &s)
        || !count_arg(args[8], w->chunk - s + 1, "count", &count))
        return NULL;
    if (PyTuple_GET_SIZE(args[1]) != b) {
        PyErr_Format(PyExc_ValueError, "_lockstep.run_steps: %zd plants for b = %zd", PyTuple_GET_SIZE(args[1]), b);
        return NULL;
    }
    const int nr = w->p.nr, RW = w->RW;
    void *ptr[MAXB_RUN];
    if (b > MAXB_RUN) {
        PyErr_Format(PyExc_ValueError, "_lockstep.run_steps: b = %zd above %d", b, MAXB_RUN);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < b; i++) {
        ptr[i] = PyCapsule_GetPointer(PyTuple_GET_ITEM(args[1], i), PLANT_CAPSULE);
        if (!ptr[i])
            return NULL;
        if (!plant->ready(ptr[i], nr, w->k)) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.run_steps: a plant without the lean step or of another size");
            return NULL;
        }
    }
    Py_buffer v_raw, v_before, v_unsolved;
    if (PyObject_GetBuffer(args[3], &v_raw, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0)
        return NULL;
    if (PyObject_GetBuffer(args[4], &v_before, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&v_raw);
        return NULL;
    }
    if (PyObject_GetBuffer(args[5], &v_unsolved, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&v_raw);
        PyBuffer_Release(&v_before);
        return NULL;
    }
    Py_buffer *all[] = {&v_raw, &v_before, &v_unsolved};
    const Py_ssize_t bytes = w->B * RW * (Py_ssize_t)sizeof(double);
    if (v_raw.len != bytes || v_before.len != bytes || v_unsolved.len != w->B) {
        PyErr_Format(PyExc_ValueError, "_lockstep.run_steps: raw and before must be (%zd, %d) float64, unsolved (%zd,) bool",
                     w->B, RW, w->B);
        return release(all, 3, 1);
    }
    double *raw = v_raw.buf, *before = v_before.buf;
    char *unsolved = v_unsolved.buf;
    const char *ok = BUF(w, A_OK);
    const double *tau = BUF(w, A_TAU);
    Py_ssize_t done = 0;
    for (Py_ssize_t i = 0; i < b; i++)
        unsolved[i] = 0;
    while (done < count) {
        double *rows = (double *)w->rows.buf + (s + done) * w->B * w->width;
        int every = 1, refused = 0;
        for (Py_ssize_t i = 0; i < b; i++) {
            step_row(w, i, raw + i * RW, rows + i * w->width);
            every = every && ok[i];
        }
        if (!every)
            break;
        for (Py_ssize_t i = 0; i < b; i++) {
            memcpy(before + i * RW, raw + i * RW, sizeof(double) * RW);
            if (!plant->step(ptr[i], tau + i * nr, raw + i * RW)) {
                unsolved[i] = 1;
                refused = 1;
            }
        }
        commit_rows(w, b, s + done, NULL);
        done++;
        if (refused)
            break;
    }
    for (int i = 0; i < 3; i++)
        PyBuffer_Release(all[i]);
    return PyLong_FromSsize_t(done);
}

static PyMethodDef methods[] = {
    {"surface_sensors", surface_sensors, METH_VARARGS, surface_sensors_doc},
    {"run_steps", (PyCFunction)(void (*)(void))run_steps, METH_FASTCALL, run_steps_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    .m_base = PyModuleDef_HEAD_INIT,
    .m_name = "_lockstep",
    .m_doc = "The lock-step's controller and contact sensors compiled (hybridviz.sim.compiled).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__lockstep(void)
{
    if (PyType_Ready(&StepperType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (mod && (PyModule_AddIntConstant(mod, "ABI", ABI) < 0 || PyModule_AddIntConstant(mod, "MAXD", MAXD) < 0
                || PyModule_AddObjectRef(mod, "Stepper", (PyObject *)&StepperType) < 0)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
