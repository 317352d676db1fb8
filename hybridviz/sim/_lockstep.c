/* The lock-step's inner loops compiled: the controller's step and the plants' contact sensors.

   essential_motion: hybridviz.sim.batch._Group._essential_motion computes it as some forty numpy calls on
   stacks (B, k, k) of a class's tabs; each call costs microseconds of overhead on matrices of 3 to 5
   rows. This is the same arithmetic, West & Asada (1985) eq. (29) in the closed forms of batch.py's
   module docstring, as one loop over the simulations: the numpy path stays the reference, and
   tests/test_lockstep.py checks the two against each other to rounding (guards, padding, contact lost,
   the loose hold).

   control: batch._Group._control from the affine map's output on (the kinematics' unpacking, the
   virtual rates, the target, the motion loop above, a constant force filter, gravity, the torque
   limits and the step's row), for the groups it covers (batch._Group._compiled_constants); checked
   against the numpy _control in tests/test_lockstep.py, and whole runs in tests/test_batch.py.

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

#define MAXD 16
#define ABI 3 /* hybridviz.sim.compiled refuses a build whose ABI differs (a stale extension after an update) */
#define FLOOR (1.0 - 1e-9) /* batch.SPD_BOUND_FLOOR: tr(G) tr(G^-1) >= k^2 for a Gram matrix G */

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
        PyErr_Format(PyExc_ValueError, "_lockstep.essential_motion: %s has %zd bytes, expected %zd", name,
                     b->len, count * item);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------- the motion controller */
typedef struct {
    int n, nr, k3, u, a0, k0, lj0, t0, m, everyone, mixed;
    double dt, kp, kd, k_a, d_a, limit;
} Motion;

/* batch._Group._essential_motion for one simulation: theta_new (n), tau (nr); returns ok.
   o: its row of the affine map's output; keep: its own rows of A (k3 + u) or NULL (one choice);
   theta_d (n) the reference; th, thd (nr) the joints' angles and rates; q, qd (n); e_v (u) = E_p^T v_r;
   err, vr (3): the pose error and the reference twist (for the hold); hold: this one holds its
   arbitrary directions loosely. */
static int motion_one(const Motion *p, const double *o, const double *keep, const double *theta_d,
                      const double *th, const double *thd, double contact, const double *q, const double *qd,
                      const double *e_v, const double *err, const double *vr, int hold, double *theta_new,
                      double *tau)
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
    for (int j = 0; j < n; j++)
        theta_new[j] = (q[j] + y0[j]) + y1[j] * p->dt; /* the reference path's association */
    double w[MAXD];
    for (int i = 0; i < u; i++) {
        const double *M = A + (k3 + i) * n;
        double s = 0.0;
        for (int j = 0; j < nr; j++)
            s += M[j] * (theta_new[j] - th[j]);
        w[i] = p->kp * s + p->kd * (e_v[i] - u1[i]);
    }
    for (int j = 0; j < nr; j++) {
        double s = 0.0;
        for (int i = 0; i < u; i++)
            s += H[j * u + i] * w[i];
        tau[j] = s;
    }
    if (!p->everyone && !(contact > 0.5)) /* contact lost: the feedback on every joint */
        for (int j = 0; j < nr; j++)
            tau[j] = p->kp * (theta_new[j] - th[j]) + p->kd * (y1[j] - thd[j]);
    if (hold) { /* (I - F_p) P of the loose hold */
        const double *Jt = o + p->t0;
        double Gt[9], Gt_inv[9], r3[3], s3[3], x[MAXD], Ax[MAXD], g[MAXD], trace = 0.0, inv_trace = 0.0;
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < 3; k++) {
                double t = 0.0;
                for (int j = 0; j < n; j++)
                    t += Jt[i * n + j] * Jt[k * n + j];
                Gt[i * 3 + k] = t;
            }
        int good = spd_inverse(Gt, 3, Gt_inv);
        for (int i = 0; i < 3; i++) {
            trace += Gt[i * 3 + i];
            inv_trace += Gt_inv[i * 3 + i];
            r3[i] = p->k_a * err[i] + p->d_a * vr[i];
        }
        good = good && trace * inv_trace <= p->limit / 3 && trace * inv_trace >= 9 * FLOOR;
        for (int i = 0; i < 3; i++)
            s3[i] = Gt_inv[i * 3] * r3[0] + Gt_inv[i * 3 + 1] * r3[1] + Gt_inv[i * 3 + 2] * r3[2];
        for (int j = 0; j < n; j++)
            x[j] = (Jt[j] * s3[0] + Jt[n + j] * s3[1] + Jt[2 * n + j] * s3[2]) - p->d_a * qd[j];
        for (int r = 0; r < R; r++) {
            double t = 0.0;
            for (int j = 0; j < n; j++)
                t += A[r * n + j] * x[j];
            Ax[r] = t;
        }
        for (int r = 0; r < R; r++) {
            double t = 0.0;
            for (int s = 0; s < R; s++)
                t += Ginv[r * R + s] * Ax[s];
            g[r] = t;
        }
        for (int j = 0; j < nr; j++) {
            double t = 0.0;
            for (int r = 0; r < R; r++)
                t += A[r * n + j] * g[r];
            tau[j] += x[j] - t;
        }
        ok = ok && good;
    }
    return ok;
}

/* The dimensions shared by essential_motion and control; 0 (with the error set) where they do not fit. */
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

PyDoc_STRVAR(essential_motion_doc,
"essential_motion(out, keep, theta_d, raw, q, qd, e_v, error_pose, v_r, hold, theta_d_new, tau, ok,\n"
"                 B, n, nr, k3, u, W, RW, a0, k0, lj0, t0, m, dt, kp, kd, k_a, d_a, cond_limit,\n"
"                 everyone_in_contact, hold_mode)\n\n"
"theta_d_new (B, n), tau (B, nr) and ok (B,) of batch._Group._essential_motion, filled in place.\n\n"
"out (B, W): the affine map's output (A = [J_c; M] (k3 + u, n) at column a0, K (nr, nr) at k0 or -1\n"
"for the Gram form, -L_v J_cr (n - nr, nr) at lj0 or -1, J_t (3, n) at t0); keep (B, k3 + u): a mixed\n"
"group's own rows (1.0, padding 0.0) or empty; raw (B, RW): theta, theta_dot, ..., in_contact last;\n"
"e_v (B, u) = E_p^T v_r; hold (B,) bool, read where hold_mode is 2 (per simulation; 1: all, 0: none);\n"
"m: the columns of W (the square K's first rows).");

static PyObject *essential_motion(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer b_out, b_keep, b_thd, b_raw, b_q, b_qd, b_ev, b_err, b_vr, b_hold, b_new, b_tau, b_ok;
    Py_ssize_t B;
    Motion p;
    int W, RW, hold_mode;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*y*w*w*w*niiiiiiiiiiidddddd" "ii:essential_motion",
                          &b_out, &b_keep, &b_thd, &b_raw, &b_q, &b_qd, &b_ev, &b_err, &b_vr, &b_hold,
                          &b_new, &b_tau, &b_ok, &B, &p.n, &p.nr, &p.k3, &p.u, &W, &RW, &p.a0, &p.k0, &p.lj0,
                          &p.t0, &p.m, &p.dt, &p.kp, &p.kd, &p.k_a, &p.d_a, &p.limit, &p.everyone, &hold_mode))
        return NULL;
    Py_buffer *all[] = {&b_out, &b_keep, &b_thd, &b_raw, &b_q, &b_qd, &b_ev, &b_err, &b_vr, &b_hold,
                        &b_new, &b_tau, &b_ok};
    const int n = p.n, nr = p.nr, u = p.u, R = p.k3 + u;
    const Py_ssize_t D = sizeof(double);
    p.mixed = b_keep.len > 0;
    if (B < 0 || !motion_checks(&p, W, hold_mode, "essential_motion"))
        goto done;
    if (RW < 2 * nr + 1) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.essential_motion: raw is narrower than theta, theta_dot, contact");
        goto done;
    }
    if (!check(&b_out, B * W, D, "out") || (p.mixed && !check(&b_keep, B * R, D, "keep"))
        || !check(&b_thd, B * n, D, "theta_d") || !check(&b_raw, B * RW, D, "raw")
        || !check(&b_q, B * n, D, "q") || !check(&b_qd, B * n, D, "qd") || !check(&b_ev, B * u, D, "e_v")
        || !check(&b_err, B * 3, D, "error_pose") || !check(&b_vr, B * 3, D, "v_r")
        || (hold_mode == 2 && !check(&b_hold, B, 1, "hold")) || !check(&b_new, B * n, D, "theta_d_new")
        || !check(&b_tau, B * nr, D, "tau") || !check(&b_ok, B, 1, "ok"))
        goto done;
    const double *out = b_out.buf, *keep = b_keep.buf, *theta_d = b_thd.buf, *raw = b_raw.buf;
    const double *q = b_q.buf, *qd = b_qd.buf, *e_v = b_ev.buf, *err = b_err.buf, *vr = b_vr.buf;
    const char *hold = b_hold.buf;
    double *theta_new = b_new.buf, *tau = b_tau.buf;
    char *ok = b_ok.buf;
    for (Py_ssize_t b = 0; b < B; b++) {
        const double *th = raw + b * RW;
        ok[b] = (char)motion_one(&p, out + b * W, p.mixed ? keep + b * R : NULL, theta_d + b * n, th, th + nr,
                                 th[RW - 1], q + b * n, qd + b * n, e_v + b * u, err + 3 * b, vr + 3 * b,
                                 hold_mode == 1 || (hold_mode == 2 && hold[b]), theta_new + b * n, tau + b * nr);
    }
    return release(all, sizeof(all) / sizeof(all[0]), 0);
done:
    return release(all, sizeof(all) / sizeof(all[0]), 1);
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

PyDoc_STRVAR(control_doc,
"control(out, z, raw, theta_d, integral, applied, offset, x0, first, steps, keep, axes, hold, M_fT,\n"
"        path, E_p, union, f_target, limits, free, theta_d_new, integral_new, applied_new, x0_new, tau,\n"
"        ok, row, B, n, nr, k3, u, W, Z, RW, P, npiv, nslide, nres, a0, k0, lj0, t0, m, s_ee, s_g,\n"
"        s_slide, s_res, jm0, T, force, fresh, dragging, hold_mode, everyone, width, dt, kp, kd, kf, ki,\n"
"        k_a, d_a, cond_limit, offset_limit, offset_gain, offset_snap)\n\n"
"batch._Group._control after the affine map, one simulation at a time: the kinematics' unpacking, the\n"
"virtual rates, the target, the motion loop (essential_motion), the force loop, gravity, torque\n"
"clipping and the step's row, for groups whose q is (theta, slides, pivot angles) in that order and\n"
"whose force filter is constant (force 0: no force loop, 1: J_c^T M_f from the map at jm0, 2: M_fT\n"
"(B, k3, k3) per simulation). out (B, W), z (B, Z); the state arrays (B, ...), first bool, steps int64;\n"
"keep, axes: a mixed group's masks or empty (then E_p (3, u)); union (u,) int64; free (nres - 2k) int64:\n"
"the residual angles among the angle columns after the pivots; path (T, 2, 3). Writes the new state,\n"
"tau (B, nr), ok (B,) and row (B, width).");

static PyObject *control(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer b_out, b_z, b_raw, b_thd, b_int, b_app, b_off, b_x0, b_first, b_steps, b_keep, b_axes, b_hold,
        b_MfT, b_path, b_Ep, b_union, b_ft, b_lim, b_free, b_thd_new, b_int_new, b_app_new, b_x0_new, b_tau,
        b_ok, b_row;
    Py_ssize_t B;
    Motion p;
    int W, Z, RW, P, npiv, nslide, nres, s_ee, s_g, s_slide, s_res, jm0, T, force, fresh, dragging, hold_mode,
        width;
    double kf, ki, off_lim, off_gain, off_snap;
    if (!PyArg_ParseTuple(args,
                          "y*y*y*y*y*y*y*y*y*y*y*y*y*y*y*y*y*y*y*y*w*w*w*w*w*w*w*"
                          "niiiiiiiiiiiiiiiiiiiiiiiiiiii" "ddddddddddd:control",
                          &b_out, &b_z, &b_raw, &b_thd, &b_int, &b_app, &b_off, &b_x0, &b_first, &b_steps,
                          &b_keep, &b_axes, &b_hold, &b_MfT, &b_path, &b_Ep, &b_union, &b_ft, &b_lim, &b_free,
                          &b_thd_new, &b_int_new, &b_app_new, &b_x0_new, &b_tau, &b_ok, &b_row,
                          &B, &p.n, &p.nr, &p.k3, &p.u, &W, &Z, &RW, &P, &npiv, &nslide, &nres, &p.a0, &p.k0,
                          &p.lj0, &p.t0, &p.m, &s_ee, &s_g, &s_slide, &s_res, &jm0, &T, &force, &fresh, &dragging,
                          &hold_mode, &p.everyone, &width,
                          &p.dt, &p.kp, &p.kd, &kf, &ki, &p.k_a, &p.d_a, &p.limit, &off_lim, &off_gain, &off_snap))
        return NULL;
    Py_buffer *all[] = {&b_out, &b_z, &b_raw, &b_thd, &b_int, &b_app, &b_off, &b_x0, &b_first, &b_steps,
                        &b_keep, &b_axes, &b_hold, &b_MfT, &b_path, &b_Ep, &b_union, &b_ft, &b_lim, &b_free,
                        &b_thd_new, &b_int_new, &b_app_new, &b_x0_new, &b_tau, &b_ok, &b_row};
    const int n = p.n, nr = p.nr, k3 = p.k3, u = p.u, R = k3 + u, nangles = P - nr;
    const int nfree = nres - 2 * (k3 / 3), k = k3 / 3;
    const Py_ssize_t D = sizeof(double), I = sizeof(long long);
    p.mixed = b_keep.len > 0;
    if (B < 0 || !motion_checks(&p, W, hold_mode, "control"))
        goto done;
    if (RW != 2 * nr + k3 + 1 || nr + nslide + npiv != n || nangles < 1 + npiv || Z < 2 * P || T < 1
        || k3 % 3 || nfree < 0 || nfree > nangles - 1 - npiv || force < 0 || force > 2
        || (force == 1 && (jm0 < 0 || jm0 + nr * k3 > W)) || s_ee < 0 || s_ee + 2 > W || s_g < 0
        || s_g + nr > W || s_slide < 0 || s_slide + nslide > W || s_res < 0 || s_res + 2 * k > W
        || width != 1 + 3 * n + 2 * k3 + 6 + u + 3 || (p.lj0 >= 0) != (n > nr) || nangles > 2 * MAXD + 4
        || 2 * k + nfree > 3 * MAXD) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.control: inconsistent dimensions");
        goto done;
    }
    if (!check(&b_out, B * W, D, "out") || !check(&b_z, B * Z, D, "z") || !check(&b_raw, B * RW, D, "raw")
        || !check(&b_thd, B * n, D, "theta_d") || !check(&b_int, B * k3, D, "integral")
        || !check(&b_app, B * 3, D, "applied") || !check(&b_off, B * 3, D, "offset") || !check(&b_x0, B * 3, D, "x0")
        || !check(&b_first, B, 1, "first") || !check(&b_steps, B, I, "steps")
        || (p.mixed && (!check(&b_keep, B * R, D, "keep") || !check(&b_axes, B * u, D, "axes")))
        || (!p.mixed && !check(&b_Ep, 3 * u, D, "E_p")) || (hold_mode == 2 && !check(&b_hold, B, 1, "hold"))
        || (force == 2 && !check(&b_MfT, B * k3 * k3, D, "M_fT")) || !check(&b_path, T * 6, D, "path")
        || !check(&b_union, p.mixed ? u : 0, I, "union") || !check(&b_ft, k3, D, "f_target")
        || !check(&b_lim, nr, D, "limits") || !check(&b_free, nfree, I, "free")
        || !check(&b_thd_new, B * n, D, "theta_d_new") || !check(&b_int_new, B * k3, D, "integral_new")
        || !check(&b_app_new, B * 3, D, "applied_new") || !check(&b_x0_new, B * 3, D, "x0_new")
        || !check(&b_tau, B * nr, D, "tau") || !check(&b_ok, B, 1, "ok") || !check(&b_row, B * width, D, "row"))
        goto done;
    const long long *un = b_union.buf, *fr = b_free.buf, *steps = b_steps.buf;
    for (int i = 0; p.mixed && i < u; i++)
        if (un[i] < 0 || un[i] > 2) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.control: union holds an axis outside 0..2");
            goto done;
        }
    for (int i = 0; i < nfree; i++)
        if (fr[i] < 0 || fr[i] >= nangles - 1 - npiv) {
            PyErr_SetString(PyExc_ValueError, "_lockstep.control: free names an angle column that is not there");
            goto done;
        }
    const double *out = b_out.buf, *z = b_z.buf, *raw = b_raw.buf, *theta_d = b_thd.buf, *integral = b_int.buf;
    const double *applied = b_app.buf, *offset = b_off.buf, *x0 = b_x0.buf, *keep = b_keep.buf, *axes = b_axes.buf;
    const double *M_fT = b_MfT.buf, *path = b_path.buf, *E_p = b_Ep.buf, *f_target = b_ft.buf, *limits = b_lim.buf;
    const char *first = b_first.buf, *hold = b_hold.buf;
    double *theta_new_all = b_thd_new.buf, *int_new = b_int_new.buf, *app_new = b_app_new.buf;
    double *x0_new = b_x0_new.buf, *tau_all = b_tau.buf, *row_all = b_row.buf;
    char *ok = b_ok.buf;
    for (Py_ssize_t b = 0; b < B; b++) {
        const double *o = out + b * W, *zb = z + b * Z, *th = raw + b * RW, *thd = th + nr, *f_m = thd + nr;
        const double contact = th[RW - 1];
        double angles[2 * MAXD + 4], q[MAXD], qd[MAXD], pose[3], target[3], err[3], vr[3], e_v[MAXD];
        for (int c = 0; c < nangles; c++) /* ee, pivots, residuals: wrapped */
            angles[c] = atan2(zb[P + nr + c], zb[nr + c]);
        pose[0] = o[s_ee];
        pose[1] = o[s_ee + 1];
        pose[2] = angles[0];
        for (int j = 0; j < nr; j++)
            q[j] = th[j];
        for (int j = 0; j < nslide; j++)
            q[nr + j] = o[s_slide + j];
        for (int j = 0; j < npiv; j++)
            q[nr + nslide + j] = angles[1 + j];
        double violation = 0.0;
        if (k) {
            double residual[3 * MAXD];
            int count = 0;
            for (int j = 0; j < 2 * k; j++)
                residual[count++] = o[s_res + j];
            for (int j = 0; j < nfree; j++)
                residual[count++] = angles[1 + npiv + fr[j]];
            violation = abs_max(residual, count);
        }
        for (int j = 0; j < nr; j++) /* the virtual joints' rates: -L_v J_cr theta_dot */
            qd[j] = thd[j];
        for (int v = 0; v < n - nr; v++) {
            const double *LJ = o + p.lj0 + v * nr;
            double t = 0.0;
            for (int j = 0; j < nr; j++)
                t += LJ[j] * thd[j];
            qd[nr + v] = t;
        }
        /* the target: x0 (a first step: the measured pose), the path, the offset followed */
        const double *x0b = x0 + 3 * b;
        double x0v[3], app[3];
        for (int i = 0; i < 3; i++) {
            x0v[i] = (fresh && isnan(x0b[0])) ? pose[i] : x0b[i];
            app[i] = applied[3 * b + i];
        }
        const long long at = steps[b] < T - 1 ? steps[b] : T - 1;
        const double *disp = path + 6 * at, *v_path = disp + 3;
        for (int i = 0; i < 3; i++) {
            vr[i] = v_path[i];
            if (dragging) {
                const double d = offset[3 * b + i] - app[i];
                double step = off_gain * d;
                step = step < -off_lim ? -off_lim : (step > off_lim ? off_lim : step);
                if (fabs(d) <= off_snap)
                    step = d;
                app[i] = app[i] + step;
                vr[i] = vr[i] + step / p.dt;
            }
            target[i] = x0v[i] + disp[i] + app[i];
            err[i] = target[i] - pose[i];
            x0_new[3 * b + i] = x0v[i];
            app_new[3 * b + i] = app[i];
        }
        err[2] = atan2(sin(err[2]), cos(err[2]));
        for (int i = 0; i < u; i++) {
            if (p.mixed) {
                e_v[i] = vr[un[i]] * axes[b * u + i];
            } else {
                e_v[i] = vr[0] * E_p[i] + vr[1] * E_p[u + i] + vr[2] * E_p[2 * u + i];
            }
        }
        double *tau = tau_all + b * nr, *theta_new = theta_new_all + b * n;
        ok[b] = (char)motion_one(&p, o, p.mixed ? keep + b * R : NULL, theta_d + b * n, th, thd, contact, q, qd,
                                 e_v, err, vr, hold_mode == 1 || (hold_mode == 2 && hold[b]), theta_new, tau);
        if (force) { /* F_f [f_c + K_f e + K_i int e dt], the integral frozen off contact */
            double wrench[MAXD];
            for (int r = 0; r < k3; r++) {
                const double error = (fresh && first[b]) ? 0.0 : f_target[r] - f_m[r];
                double next = integral[b * k3 + r];
                if (p.everyone || contact > 0.5)
                    next = next + error * p.dt;
                int_new[b * k3 + r] = next;
                wrench[r] = f_target[r] + kf * error + ki * next;
            }
            if (force == 1) {
                const double *JM = o + jm0;
                for (int j = 0; j < nr; j++) {
                    double t = 0.0;
                    for (int r = 0; r < k3; r++)
                        t += JM[j * k3 + r] * wrench[r];
                    tau[j] += t;
                }
            } else {
                const double *Mb = M_fT + b * k3 * k3, *J_c = o + p.a0;
                double v[MAXD];
                for (int c = 0; c < k3; c++) {
                    double t = 0.0;
                    for (int r = 0; r < k3; r++)
                        t += wrench[r] * Mb[r * k3 + c];
                    v[c] = t;
                }
                for (int j = 0; j < nr; j++) {
                    double t = 0.0;
                    for (int c = 0; c < k3; c++)
                        t += v[c] * J_c[c * n + j];
                    tau[j] += t;
                }
            }
        } else {
            for (int r = 0; r < k3; r++)
                int_new[b * k3 + r] = integral[b * k3 + r];
        }
        double bits = 0.0, bit = 1.0;
        for (int j = 0; j < nr; j++, bit *= 2.0) { /* gravity feed-forward, then the joints' limits */
            const double t = tau[j] + o[s_g + j], L = limits[j];
            const double c = t > L ? L : (t < -L ? -L : t);
            if (c != t)
                bits += bit;
            tau[j] = c;
        }
        double *row = row_all + b * width;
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
            row[at_col++] = p.mixed ? err[un[i]] * axes[b * u + i]
                                    : err[0] * E_p[i] + err[1] * E_p[u + i] + err[2] * E_p[2 * u + i];
        for (int j = 0; j < nr; j++)
            row[at_col++] = tau[j];
        for (int j = nr; j < n; j++)
            row[at_col++] = 0.0;
        row[at_col++] = contact;
        row[at_col++] = bits;
        row[at_col++] = violation;
    }
    return release(all, sizeof(all) / sizeof(all[0]), 0);
done:
    return release(all, sizeof(all) / sizeof(all[0]), 1);
}

/* ---------------------------------------------------------------- the plants' contact sensors */
typedef struct { double x, y; } Vect; /* chipmunk's cpVect (cpFloat is double in pymunk) */
typedef void (*ArbiterFunc)(void *body, void *arbiter, void *data);
typedef void (*EachArbiter)(void *body, ArbiterFunc func, void *data);
typedef Vect (*TotalImpulse)(const void *arbiter);
typedef void (*GetShapes)(const void *arbiter, void **a, void **b);

typedef struct {
    double x, y;
    long count;
    int single;
    void *foot;
    TotalImpulse impulse;
    GetShapes shapes;
} Reading;

/* Plant._lean_sensors' read(): the foot's arbiters' total impulses, summed in chipmunk's order. */
static void read_arbiter(void *body, void *arbiter, void *data)
{
    (void)body;
    Reading *r = data;
    if (!r->single) {
        void *a, *b;
        r->shapes(arbiter, &a, &b);
        if (a != r->foot && b != r->foot)
            return;
    }
    Vect v = r->impulse(arbiter);
    r->x += v.x;
    r->y += v.y;
    r->count += 1;
}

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

static PyMethodDef methods[] = {
    {"essential_motion", essential_motion, METH_VARARGS, essential_motion_doc},
    {"surface_sensors", surface_sensors, METH_VARARGS, surface_sensors_doc},
    {"control", control, METH_VARARGS, control_doc},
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
    PyObject *mod = PyModule_Create(&module);
    if (mod && PyModule_AddIntConstant(mod, "ABI", ABI) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
