/* The lock-step's inner loops compiled: the motion controller and the plants' contact sensors.

   essential_motion: hybridviz.batch._Group._essential_motion computes it as some forty numpy calls on
   stacks (B, k, k) of a class's tabs; each call costs microseconds of overhead on matrices of 3 to 5
   rows. This is the same arithmetic, West & Asada (1985) eq. (29) in the closed forms of batch.py's
   module docstring, as one loop over the simulations: the numpy path stays the reference, and
   tests/test_lockstep.py checks the two against each other to rounding (guards, padding, contact lost,
   the loose hold).

   surface_sensors: a shared chipmunk space's contact sensors (hybridviz.shared_space), one Python
   callback per plant and step there, read here with chipmunk's own functions (their addresses come
   from pymunk's cffi library, pinned): bit for bit the same sums, in the same order (compiled with
   -ffp-contract=off, as everything here), checked in tests/test_shared_space.py.

   Arrays are C-contiguous float64 buffers (bool for ok and hold), sizes checked against the
   dimensions given. Matrices here are at most MAXD x MAXD. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAXD 16
#define ABI 2 /* hybridviz.compiled refuses a build whose ABI differs (a stale extension after an update) */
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

static int check(Py_buffer *b, Py_ssize_t count, Py_ssize_t item, const char *name)
{
    if (b->len != count * item) {
        PyErr_Format(PyExc_ValueError, "_lockstep.essential_motion: %s has %zd bytes, expected %zd", name,
                     b->len, count * item);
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
    int n, nr, k3, u, W, RW, a0, k0, lj0, t0, m, everyone, hold_mode;
    double dt, kp, kd, k_a, d_a, limit;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*y*w*w*w*niiiiiiiiiiidddddd" "ii:essential_motion",
                          &b_out, &b_keep, &b_thd, &b_raw, &b_q, &b_qd, &b_ev, &b_err, &b_vr, &b_hold,
                          &b_new, &b_tau, &b_ok, &B, &n, &nr, &k3, &u, &W, &RW, &a0, &k0, &lj0, &t0, &m,
                          &dt, &kp, &kd, &k_a, &d_a, &limit, &everyone, &hold_mode))
        return NULL;
    Py_buffer *all[] = {&b_out, &b_keep, &b_thd, &b_raw, &b_q, &b_qd, &b_ev, &b_err, &b_vr, &b_hold,
                        &b_new, &b_tau, &b_ok};
    PyObject *result = NULL;
    const int R = k3 + u, mixed = b_keep.len > 0, square = k0 >= 0;
    const Py_ssize_t D = sizeof(double);
    if (B < 0 || n < 1 || nr < 1 || nr > n || k3 < 0 || u < 0 || R > MAXD || n > MAXD || u > nr
        || (square && (lj0 < 0) != (n == nr)) || (square && m + u != nr) || (hold_mode && square)) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.essential_motion: inconsistent dimensions");
        goto done;
    }
    if (a0 < 0 || a0 + R * n > W || t0 < 0 || t0 + 3 * n > W || (square && k0 + nr * nr > W)
        || (lj0 >= 0 && lj0 + (n - nr) * nr > W) || RW < 2 * nr + 1) {
        PyErr_SetString(PyExc_ValueError, "_lockstep.essential_motion: a block lies outside out's rows");
        goto done;
    }
    if (!check(&b_out, B * W, D, "out") || (mixed && !check(&b_keep, B * R, D, "keep"))
        || !check(&b_thd, B * n, D, "theta_d") || !check(&b_raw, B * RW, D, "raw")
        || !check(&b_q, B * n, D, "q") || !check(&b_qd, B * n, D, "qd") || !check(&b_ev, B * u, D, "e_v")
        || !check(&b_err, B * 3, D, "error_pose") || !check(&b_vr, B * 3, D, "v_r")
        || (hold_mode == 2 && !check(&b_hold, B, 1, "hold")) || !check(&b_new, B * n, D, "theta_d_new")
        || !check(&b_tau, B * nr, D, "tau") || !check(&b_ok, B, 1, "ok"))
        goto done;

    const double *out = b_out.buf, *keep = b_keep.buf, *theta_d = b_thd.buf, *raw = b_raw.buf;
    const double *q_all = b_q.buf, *qd_all = b_qd.buf, *ev_all = b_ev.buf, *err_all = b_err.buf;
    const double *vr_all = b_vr.buf;
    const char *hold = b_hold.buf;
    double *new_all = b_new.buf, *tau_all = b_tau.buf;
    char *ok_all = b_ok.buf;
    for (Py_ssize_t b = 0; b < B; b++) {
        const double *o = out + b * W, *th = raw + b * RW, *thd = th + nr, *q = q_all + b * n;
        const double *e_v = ev_all + b * u;
        double *theta_new = new_all + b * n, *tau = tau_all + b * nr;
        double A[MAXD * MAXD], Ginv[MAXD * MAXD], H[MAXD * MAXD], u0[MAXD], u1[MAXD], y0[MAXD], y1[MAXD];
        for (int r = 0; r < R; r++) /* A = [J_c; M], a mixed group's padded rows zeroed */
            for (int j = 0; j < n; j++)
                A[r * n + j] = mixed ? o[a0 + r * n + j] * keep[b * R + r] : o[a0 + r * n + j];
        for (int i = 0; i < u; i++) { /* M (theta_d - q), M qd on the robot joints */
            const double *M = A + (k3 + i) * n;
            double s0 = 0.0, s1 = 0.0;
            for (int j = 0; j < nr; j++) {
                s0 += M[j] * (theta_d[b * n + j] - th[j]);
                s1 += M[j] * thd[j];
            }
            u0[i] = s0;
            u1[i] = s1;
        }
        int ok;
        if (square) { /* H_r = K^-1 [0; I], the virtual rows -L_v J_cr H_r */
            double Kinv[MAXD * MAXD];
            ok = square_inverse(o + k0, nr, Kinv) && norm1(o + k0, nr) * norm1(Kinv, nr) <= limit;
            for (int j = 0; j < nr; j++)
                for (int i = 0; i < u; i++)
                    H[j * u + i] = Kinv[j * nr + m + i];
        } else { /* H = A^T (A A^T)^-1 [0; I], A A^T padded with the identity */
            double G[MAXD * MAXD], trace = 0.0, inv_trace = 0.0, padded = 0.0;
            for (int r = 0; r < R; r++)
                for (int s = r; s < R; s++) {
                    double t = 0.0;
                    for (int j = 0; j < n; j++)
                        t += A[r * n + j] * A[s * n + j];
                    G[r * R + s] = G[s * R + r] = t;
                }
            for (int r = 0; r < R; r++) {
                trace += G[r * R + r];
                if (mixed) {
                    padded += 1.0 - keep[b * R + r];
                    G[r * R + r] += 1.0 - keep[b * R + r];
                }
            }
            ok = spd_inverse(G, R, Ginv);
            for (int r = 0; r < R; r++)
                inv_trace += Ginv[r * R + r];
            const double kept = R - padded, bound = mixed ? kept * trace * (inv_trace - padded)
                                                          : trace * inv_trace;
            ok = ok && (mixed ? bound <= limit && bound >= kept * kept * kept * FLOOR
                              : bound <= limit / R && bound >= (double)R * R * FLOOR);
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
        if (square && lj0 >= 0)
            for (int v = 0; v < n - nr; v++) {
                const double *LJ = o + lj0 + v * nr;
                double s0 = 0.0, s1 = 0.0;
                for (int j = 0; j < nr; j++) {
                    s0 += LJ[j] * y0[j];
                    s1 += LJ[j] * y1[j];
                }
                y0[nr + v] = s0;
                y1[nr + v] = s1;
            }
        for (int j = 0; j < n; j++)
            theta_new[j] = (q[j] + y0[j]) + y1[j] * dt; /* the reference path's association */
        double w[MAXD];
        for (int i = 0; i < u; i++) {
            const double *M = A + (k3 + i) * n;
            double s = 0.0;
            for (int j = 0; j < nr; j++)
                s += M[j] * (theta_new[j] - th[j]);
            w[i] = kp * s + kd * (e_v[i] - u1[i]);
        }
        for (int j = 0; j < nr; j++) {
            double s = 0.0;
            for (int i = 0; i < u; i++)
                s += H[j * u + i] * w[i];
            tau[j] = s;
        }
        if (!everyone && !(th[RW - 1] > 0.5)) /* contact lost: the feedback on every joint */
            for (int j = 0; j < nr; j++)
                tau[j] = kp * (theta_new[j] - th[j]) + kd * (y1[j] - thd[j]);
        if (hold_mode == 1 || (hold_mode == 2 && hold[b])) { /* (I - F_p) P of the loose hold */
            const double *Jt = o + t0, *err = err_all + b * 3, *vr = vr_all + b * 3, *qd = qd_all + b * n;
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
                r3[i] = k_a * err[i] + d_a * vr[i];
            }
            good = good && trace * inv_trace <= limit / 3 && trace * inv_trace >= 9 * FLOOR;
            for (int i = 0; i < 3; i++)
                s3[i] = Gt_inv[i * 3] * r3[0] + Gt_inv[i * 3 + 1] * r3[1] + Gt_inv[i * 3 + 2] * r3[2];
            for (int j = 0; j < n; j++)
                x[j] = (Jt[j] * s3[0] + Jt[n + j] * s3[1] + Jt[2 * n + j] * s3[2]) - d_a * qd[j];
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
        ok_all[b] = (char)ok;
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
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
    PyObject *result = NULL;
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
    result = Py_None;
    Py_INCREF(result);
done:
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"essential_motion", essential_motion, METH_VARARGS, essential_motion_doc},
    {"surface_sensors", surface_sensors, METH_VARARGS, surface_sensors_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_lockstep",
    "The lock-step's motion controller and contact sensors compiled (hybridviz.compiled).", -1, methods,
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
