/* The plant's step compiled: joint torques, chipmunk's step, the joint state, the contact sensors.

   A hole's or a grasp's wrench is read from the robots' inverse dynamics (hybridviz.sim.plant,
   Plant._prepare_dynamics): J_c^T w = tau - RNEA(q, qd, qdd), the surfaces' arbiter readings moved to the
   right-hand side, solved in the least-squares sense for w = W y (W a constant basis of the wrench
   components the contacts carry, the identity where the joints determine all three). In Python that is
   a Pinocchio rnea, computeJointJacobians, two getFrameJacobian a contact, an hstack and a lstsq each
   step, some 100 us of per-call overhead on matrices of 3 to 6 rows. Here it is the planar chain's
   inverse dynamics and contact Jacobians in closed form (the robots' joints are revolute about z, so
   every quantity is in the plane), and the least-squares problem by Householder QR: the same wrench to
   rounding, which tests/test_plant_sensor.py checks against Pinocchio's rnea and frame Jacobians and
   numpy's lstsq (the path that runs without a compiler, hybridviz.sim.plant). A solve whose triangular
   factor is near singular (|R_ii| under GUARD of the largest) is refused, and the caller takes the
   reference solve for that step.

   A Plant capsule holds the structure (built once by Plant._prepare_compiled from the Pinocchio model)
   and, for the lean step, the chipmunk pointers (the space, the link bodies, the feet) and chipmunk's
   own functions, whose addresses come from pymunk's cffi library (pymunk is pinned). step() does what
   Plant.step_values did through cffi, call by call and bit for bit (compiled with -ffp-contract=off):
   each body's net torque tau_i - tau_child, cpSpaceStep, joint angle = body angle - parent's (the base
   angle at a base), the feet's arbiters summed in chipmunk's order. rows() is the inverse-dynamics
   sensor of many plants of one structure stepped in a shared space (hybridviz.sim.shared_space). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_chipmunk.h"

#define ABI 2 /* hybridviz.sim.compiled refuses a build whose ABI differs (a stale extension after an update) */
#define MAXJ 32 /* robot joints */
#define MAXK 8  /* contacts */
#define GUARD 1e-6

typedef void (*SetTorque)(void *body, double t);
typedef double (*GetDouble)(const void *body);
typedef void (*SpaceStep)(void *space, double dt);

typedef struct {
    /* the structure: nr robot joints (revolute about z) in Pinocchio's order, parents first */
    int nr, k;
    int parent[MAXJ];                      /* -1 at a base */
    double px[MAXJ], py[MAXJ], pa[MAXJ];   /* the joint's placement in its parent's frame (the world's at a base) */
    double m[MAXJ], cx[MAXJ], cy[MAXJ], I[MAXJ]; /* mass, centre of mass (joint frame), moment about it */
    double gx, gy;
    int kind[MAXK];                        /* 0 surface (read from the arbiters), 1 inverse dynamics */
    int fj[MAXK][2];                       /* the joint of each contact's frame a and b, -1 off the robots */
    double fx[MAXK][2], fy[MAXK][2];       /* the frame's origin in its joint's frame */
    int nd, dyn[MAXK];                     /* the inverse-dynamics contacts, in order */
    int rr;                                /* W: (3 nd) x rr, row-major */
    double W[3 * MAXK * 3 * MAXK];
    /* the lean step (absent: lean == 0) */
    int lean;
    double dt;
    void *space, *bodies[MAXJ];
    int child[MAXJ];                       /* -1: none */
    double base_angle[MAXJ];
    int ns, s_ci[MAXK], s_single[MAXK];
    void *s_body[MAXK], *s_foot[MAXK];
    double s_nx[MAXK], s_ny[MAXK];
    SetTorque set_torque;
    SpaceStep space_step;
    GetDouble get_angle, get_rate;
    EachArbiter each_arbiter;
    TotalImpulse total_impulse;
    GetShapes get_shapes;
} Plant;

static const char *CAPSULE = PLANT_CAPSULE;

/* ------------------------------------------------------------------------- inverse dynamics */
/* tau_out = tau - RNEA(q, v, a) on the robot joints, and each joint's world origin and angle. */
static void residual_torques(const Plant *p, const double *q, const double *v, const double *a, const double *tau,
                             double *out, double *ox, double *oy, double *phi)
{
    double w[MAXJ], al[MAXJ], ax[MAXJ], ay[MAXJ], Fx[MAXJ], Fy[MAXJ], N[MAXJ];
    for (int j = 0; j < p->nr; j++) {
        const int u = p->parent[j];
        double rx, ry, ph0 = 0.0, w0 = 0.0, al0 = 0.0, ax0, ay0;
        if (u < 0) {
            rx = p->px[j];
            ry = p->py[j];
            ox[j] = rx;
            oy[j] = ry;
            ax0 = -p->gx; /* gravity as an acceleration of the base, as RNEA takes it */
            ay0 = -p->gy;
        } else {
            ph0 = phi[u];
            w0 = w[u];
            al0 = al[u];
            const double c = cos(ph0), s = sin(ph0);
            rx = c * p->px[j] - s * p->py[j];
            ry = s * p->px[j] + c * p->py[j];
            ox[j] = ox[u] + rx;
            oy[j] = oy[u] + ry;
            ax0 = ax[u] - al0 * ry - w0 * w0 * rx;
            ay0 = ay[u] + al0 * rx - w0 * w0 * ry;
        }
        ax[j] = ax0;
        ay[j] = ay0;
        phi[j] = ph0 + p->pa[j] + q[j];
        w[j] = w0 + v[j];
        al[j] = al0 + a[j];
        const double c = cos(phi[j]), s = sin(phi[j]);
        const double sx = c * p->cx[j] - s * p->cy[j], sy = s * p->cx[j] + c * p->cy[j];
        const double fx = p->m[j] * (ax0 - al[j] * sy - w[j] * w[j] * sx);
        const double fy = p->m[j] * (ay0 + al[j] * sx - w[j] * w[j] * sy);
        Fx[j] = fx;
        Fy[j] = fy;
        N[j] = p->I[j] * al[j] + sx * fy - sy * fx; /* about the joint's origin */
    }
    for (int j = p->nr - 1; j >= 0; j--) { /* children come after their parents */
        out[j] = tau[j] - N[j];
        const int u = p->parent[j];
        if (u >= 0) {
            N[u] += N[j] + (ox[j] - ox[u]) * Fy[j] - (oy[j] - oy[u]) * Fx[j];
            Fx[u] += Fx[j];
            Fy[u] += Fy[j];
        }
    }
}

/* J (3 x nr, row-major): the planar twist (v_x, v_y, w_z) of contact ci's frame a less frame b's, robot
   columns only. */
static void contact_jacobian(const Plant *p, int ci, const double *ox, const double *oy, const double *phi,
                             double *J)
{
    memset(J, 0, sizeof(double) * 3 * p->nr);
    for (int side = 0; side < 2; side++) {
        int j = p->fj[ci][side];
        if (j < 0)
            continue;
        const double sign = side ? -1.0 : 1.0;
        const double c = cos(phi[j]), s = sin(phi[j]);
        const double Px = ox[j] + c * p->fx[ci][side] - s * p->fy[ci][side];
        const double Py = oy[j] + s * p->fx[ci][side] + c * p->fy[ci][side];
        for (; j >= 0; j = p->parent[j]) {
            J[j] += sign * -(Py - oy[j]);
            J[p->nr + j] += sign * (Px - ox[j]);
            J[2 * p->nr + j] += sign;
        }
    }
}

/* Fill wrench's inverse-dynamics entries (its surface entries are the arbiters' readings already), from
   the state before the step (theta, theta_dot), the rates after it and the applied torques. Returns 0
   where the least-squares factor is near singular (wrench's dynamic entries then untouched). */
static int dynamic_wrenches(const Plant *p, const double *theta, const double *thd0, const double *thd1,
                            const double *tau, double dt, double *wrench)
{
    const int nr = p->nr, rr = p->rr;
    double acc[MAXJ], rhs[MAXJ], ox[MAXJ], oy[MAXJ], phi[MAXJ], J[3 * MAXJ];
    double A[MAXJ * 3 * MAXK], B[MAXJ * 3 * MAXK];
    for (int j = 0; j < nr; j++)
        acc[j] = (thd1[j] - thd0[j]) / dt;
    residual_torques(p, theta, thd0, acc, tau, rhs, ox, oy, phi);
    const int na = 3 * p->nd;
    int d = 0;
    for (int ci = 0; ci < p->k; ci++) {
        contact_jacobian(p, ci, ox, oy, phi, J);
        if (p->kind[ci] == 0) { /* rhs -= J^T w */
            for (int j = 0; j < nr; j++)
                rhs[j] -= J[j] * wrench[3 * ci] + J[nr + j] * wrench[3 * ci + 1] + J[2 * nr + j] * wrench[3 * ci + 2];
        } else {
            for (int j = 0; j < nr; j++)
                for (int r = 0; r < 3; r++)
                    A[j * na + 3 * d + r] = J[r * nr + j];
            d++;
        }
    }
    for (int j = 0; j < nr; j++) /* B = A W, nr x rr */
        for (int c = 0; c < rr; c++) {
            double t = 0.0;
            for (int i = 0; i < na; i++)
                t += A[j * na + i] * p->W[i * rr + c];
            B[j * rr + c] = t;
        }
    /* Householder QR of B, applied to rhs; R's diagonal in diag. */
    double diag[3 * MAXK], big = 0.0, small = INFINITY;
    for (int c = 0; c < rr; c++) {
        double norm = 0.0;
        for (int i = c; i < nr; i++)
            norm += B[i * rr + c] * B[i * rr + c];
        norm = sqrt(norm);
        if (!(norm > 0.0) || !isfinite(norm))
            return 0;
        const double alpha = B[c * rr + c] > 0.0 ? -norm : norm;
        B[c * rr + c] -= alpha; /* v = B[c:, c] now; v . v = 2 norm (norm + |B_cc|) */
        double vv = 0.0;
        for (int i = c; i < nr; i++)
            vv += B[i * rr + c] * B[i * rr + c];
        for (int k = c + 1; k < rr; k++) {
            double s = 0.0;
            for (int i = c; i < nr; i++)
                s += B[i * rr + c] * B[i * rr + k];
            s = 2.0 * s / vv;
            for (int i = c; i < nr; i++)
                B[i * rr + k] -= s * B[i * rr + c];
        }
        double s = 0.0;
        for (int i = c; i < nr; i++)
            s += B[i * rr + c] * rhs[i];
        s = 2.0 * s / vv;
        for (int i = c; i < nr; i++)
            rhs[i] -= s * B[i * rr + c];
        diag[c] = alpha;
        big = fmax(big, fabs(alpha));
        small = fmin(small, fabs(alpha));
    }
    if (!(small > GUARD * big))
        return 0;
    double y[3 * MAXK];
    for (int c = rr - 1; c >= 0; c--) {
        double t = rhs[c];
        for (int k = c + 1; k < rr; k++)
            t -= B[c * rr + k] * y[k];
        y[c] = t / diag[c];
    }
    for (int i = 0; i < p->nd; i++)
        for (int r = 0; r < 3; r++) {
            double t = 0.0;
            for (int c = 0; c < rr; c++)
                t += p->W[(3 * i + r) * rr + c] * y[c];
            wrench[3 * p->dyn[i] + r] = t;
        }
    return 1;
}

/* -------------------------------------------------------------------------------- helpers */
static Plant *get_plant(PyObject *capsule)
{
    return PyCapsule_GetPointer(capsule, CAPSULE);
}

static void free_plant(PyObject *capsule)
{
    PyMem_Free(PyCapsule_GetPointer(capsule, CAPSULE));
}

/* The n floats of a Python sequence into out; 0 (an exception set) otherwise. */
static int floats(PyObject *seq, int n, double *out, const char *name)
{
    PyObject *fast = PySequence_Fast(seq, name);
    if (!fast)
        return 0;
    if (PySequence_Fast_GET_SIZE(fast) < n) {
        PyErr_Format(PyExc_ValueError, "_plant: %s has %zd values, expected %d", name, PySequence_Fast_GET_SIZE(fast), n);
        Py_DECREF(fast);
        return 0;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (int i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(items[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return 0;
        }
    }
    Py_DECREF(fast);
    return 1;
}

static PyObject *float_list(const double *v, int n)
{
    PyObject *list = PyList_New(n);
    if (!list)
        return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *x = PyFloat_FromDouble(v[i]);
        if (!x) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, x);
    }
    return list;
}

static int check_len(Py_buffer *b, Py_ssize_t count, Py_ssize_t item, const char *name)
{
    if (b->len != count * item) {
        PyErr_Format(PyExc_ValueError, "_plant: %s has %zd bytes, expected %zd", name, b->len, count * item);
        return 0;
    }
    return 1;
}

/* ---------------------------------------------------------------------------------- build */
PyDoc_STRVAR(build_doc,
"build(joints, frames, kinds, W, gravity) -> capsule\n\n"
"The inverse-dynamics sensor's structure. joints (nr, 8) float64: parent (-1 at a base), placement x, y,\n"
"angle in the parent's frame, mass, centre of mass x, y (joint frame), moment about it; frames (k, 2, 3):\n"
"contact i's frame a and b as (joint or -1, x, y); kinds (k,) int64: 0 surface, 1 inverse dynamics;\n"
"W (3 nd, rr) float64, nd the inverse-dynamics contacts; gravity (2,).");

static PyObject *build(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer bj, bf, bk, bw, bg;
    Py_ssize_t nr, k, rr;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*nnn:build", &bj, &bf, &bk, &bw, &bg, &nr, &k, &rr))
        return NULL;
    Py_buffer *all[] = {&bj, &bf, &bk, &bw, &bg};
    PyObject *result = NULL;
    Plant *p = NULL;
    if (nr < 1 || nr > MAXJ || k < 0 || k > MAXK || rr < 0 || rr > 3 * k || rr > nr) {
        PyErr_SetString(PyExc_ValueError, "_plant.build: too many joints or contacts, or rr out of range");
        goto done;
    }
    if (!check_len(&bj, nr * 8, 8, "joints") || !check_len(&bf, k * 6, 8, "frames") || !check_len(&bk, k, 8, "kinds")
        || !check_len(&bg, 2, 8, "gravity"))
        goto done;
    p = PyMem_Calloc(1, sizeof(Plant));
    if (!p) {
        PyErr_NoMemory();
        goto done;
    }
    const double *J = bj.buf, *F = bf.buf, *G = bg.buf;
    const int64_t *K = bk.buf;
    p->nr = (int)nr;
    p->k = (int)k;
    for (int j = 0; j < nr; j++) {
        const double *row = J + 8 * j;
        p->parent[j] = (int)row[0];
        if (p->parent[j] >= j || p->parent[j] < -1) {
            PyErr_SetString(PyExc_ValueError, "_plant.build: a joint's parent must come before it");
            goto done;
        }
        p->px[j] = row[1], p->py[j] = row[2], p->pa[j] = row[3];
        p->m[j] = row[4], p->cx[j] = row[5], p->cy[j] = row[6], p->I[j] = row[7];
    }
    p->gx = G[0];
    p->gy = G[1];
    for (int ci = 0; ci < k; ci++) {
        p->kind[ci] = (int)K[ci];
        for (int side = 0; side < 2; side++) {
            const double *f = F + 6 * ci + 3 * side;
            p->fj[ci][side] = (int)f[0];
            if (p->fj[ci][side] >= nr || p->fj[ci][side] < -1) {
                PyErr_SetString(PyExc_ValueError, "_plant.build: a frame's joint is out of range");
                goto done;
            }
            p->fx[ci][side] = f[1];
            p->fy[ci][side] = f[2];
        }
        if (p->kind[ci])
            p->dyn[p->nd++] = ci;
    }
    p->rr = (int)rr;
    if (!check_len(&bw, 3 * p->nd * rr, 8, "W"))
        goto done;
    memcpy(p->W, bw.buf, bw.len);
    result = PyCapsule_New(p, CAPSULE, free_plant);
    if (result)
        p = NULL;
done:
    PyMem_Free(p);
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

PyDoc_STRVAR(set_lean_doc,
"set_lean(plant, space, bodies, child, base_angle, surfaces, normals, dt, functions)\n\n"
"Make plant's step() possible: space the cpSpace pointer; bodies (nr,) uint64 the link cpBody pointers;\n"
"child (nr,) int64 each body's child joint (-1: none); base_angle (nr,) float64; surfaces (ns, 4) uint64:\n"
"contact index, cpBody, foot cpShape, whether the foot is the body's only shape; normals (ns, 2); dt;\n"
"functions: the addresses of cpBodySetTorque, cpSpaceStep, cpBodyGetAngle, cpBodyGetAngularVelocity,\n"
"cpBodyEachArbiter, cpArbiterTotalImpulse, cpArbiterGetShapes (pymunk's cffi library).");

static PyObject *set_lean(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *capsule;
    unsigned long long space;
    Py_buffer bb, bc, ba, bs, bn;
    double dt;
    unsigned long long f[7];
    if (!PyArg_ParseTuple(args, "OKy*y*y*y*y*d(KKKKKKK):set_lean", &capsule, &space, &bb, &bc, &ba, &bs, &bn, &dt,
                          &f[0], &f[1], &f[2], &f[3], &f[4], &f[5], &f[6]))
        return NULL;
    Py_buffer *all[] = {&bb, &bc, &ba, &bs, &bn};
    PyObject *result = NULL;
    Plant *p = get_plant(capsule);
    if (!p)
        goto done;
    const Py_ssize_t nr = p->nr, ns = bs.len / 32;
    if (!space || !check_len(&bb, nr, 8, "bodies") || !check_len(&bc, nr, 8, "child")
        || !check_len(&ba, nr, 8, "base_angle") || !check_len(&bs, ns * 4, 8, "surfaces")
        || !check_len(&bn, ns * 2, 8, "normals") || ns > p->k || !(dt > 0.0))
        goto bad;
    for (int i = 0; i < 7; i++)
        if (!f[i])
            goto bad;
    const unsigned long long *bodies = bb.buf, *surfaces = bs.buf;
    const int64_t *child = bc.buf;
    const double *base = ba.buf, *normals = bn.buf;
    for (int j = 0; j < nr; j++) {
        if (!bodies[j] || child[j] < -1 || child[j] >= nr)
            goto bad;
        p->bodies[j] = (void *)(uintptr_t)bodies[j];
        p->child[j] = (int)child[j];
        p->base_angle[j] = base[j];
    }
    for (int i = 0; i < ns; i++) {
        const unsigned long long *s = surfaces + 4 * i;
        if (s[0] >= (unsigned long long)p->k || p->kind[s[0]] != 0 || !s[1] || !s[2])
            goto bad;
        p->s_ci[i] = (int)s[0];
        p->s_body[i] = (void *)(uintptr_t)s[1];
        p->s_foot[i] = (void *)(uintptr_t)s[2];
        p->s_single[i] = s[3] != 0;
        p->s_nx[i] = normals[2 * i];
        p->s_ny[i] = normals[2 * i + 1];
    }
    p->ns = (int)ns;
    p->space = (void *)(uintptr_t)space;
    p->dt = dt;
    p->set_torque = (SetTorque)(uintptr_t)f[0];
    p->space_step = (SpaceStep)(uintptr_t)f[1];
    p->get_angle = (GetDouble)(uintptr_t)f[2];
    p->get_rate = (GetDouble)(uintptr_t)f[3];
    p->each_arbiter = (EachArbiter)(uintptr_t)f[4];
    p->total_impulse = (TotalImpulse)(uintptr_t)f[5];
    p->get_shapes = (GetShapes)(uintptr_t)f[6];
    p->lean = 1;
    Py_INCREF(Py_None);
    result = Py_None;
    goto done;
bad:
    PyErr_SetString(PyExc_ValueError, "_plant.set_lean: inconsistent sizes, a null pointer or a null function");
done:
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

/* ------------------------------------------------------------------------------ the step */
PyDoc_STRVAR(step_doc,
"step(plant, tau, theta, theta_dot) -> (theta, theta_dot, wrench, in_contact, solved)\n\n"
"Plant.step_values: apply tau (nr floats) for one step dt from the state (theta, theta_dot) it is in; the\n"
"state after, the wrench (3k list) and the contact flag. solved is False where the inverse-dynamics\n"
"solve was refused (its entries are then 0: the caller reads them another way).");

/* The lean step of plant p from (theta, thd) with torques tau: the state after (th1, thd1), the wrench
   (3k) and the contact flag; returns whether the inverse-dynamics solve held (its entries 0 otherwise).
   The inputs are read before any output is written (the outputs may alias them). */
static int lean_step(const Plant *p, const double *tau_in, const double *theta_in, const double *thd_in,
                     double *th1_out, double *thd1_out, double *wrench_out, int *contact_out)
{
    const int nr = p->nr;
    double tau[MAXJ], theta[MAXJ], thd[MAXJ], a[MAXJ], w[MAXJ], th1[MAXJ], thd1[MAXJ], wrench[3 * MAXK];
    memcpy(tau, tau_in, sizeof(double) * nr);
    if (p->nd) {
        memcpy(theta, theta_in, sizeof(double) * nr);
        memcpy(thd, thd_in, sizeof(double) * nr);
    }
    for (int j = 0; j < nr; j++) {
        const int c = p->child[j];
        p->set_torque(p->bodies[j], c >= 0 ? tau[j] - tau[c] : tau[j]);
    }
    p->space_step(p->space, p->dt);
    for (int j = 0; j < nr; j++) {
        a[j] = p->get_angle(p->bodies[j]);
        w[j] = p->get_rate(p->bodies[j]);
    }
    for (int j = 0; j < nr; j++) {
        const int u = p->parent[j];
        th1[j] = a[j] - (u >= 0 ? a[u] : p->base_angle[j]);
        thd1[j] = w[j] - (u >= 0 ? w[u] : 0.0);
    }
    for (int i = 0; i < 3 * p->k; i++)
        wrench[i] = 0.0;
    int contact = 1;
    for (int i = 0; i < p->ns; i++) {
        Reading r = {0.0, 0.0, 0, p->s_single[i], p->s_foot[i], p->total_impulse, p->get_shapes};
        p->each_arbiter(p->s_body[i], read_arbiter, &r);
        const double fx = r.x / p->dt, fy = r.y / p->dt;
        /* The moment about the foot (FOOT_RADIUS times the friction force) is ignored: Plant.step. */
        wrench[3 * p->s_ci[i]] = -fx;
        wrench[3 * p->s_ci[i] + 1] = -fy;
        if (!r.count || fx * p->s_nx[i] + fy * p->s_ny[i] <= 0.0)
            contact = 0;
    }
    const int solved = p->nd ? dynamic_wrenches(p, theta, thd, thd1, tau, p->dt, wrench) : 1;
    memcpy(th1_out, th1, sizeof(double) * nr);
    memcpy(thd1_out, thd1, sizeof(double) * nr);
    memcpy(wrench_out, wrench, sizeof(double) * 3 * p->k);
    *contact_out = contact;
    return solved;
}

static PyObject *step(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *capsule, *o_tau, *o_theta, *o_thd;
    if (!PyArg_ParseTuple(args, "OOOO:step", &capsule, &o_tau, &o_theta, &o_thd))
        return NULL;
    Plant *p = get_plant(capsule);
    if (!p)
        return NULL;
    if (!p->lean) {
        PyErr_SetString(PyExc_ValueError, "_plant.step: set_lean first");
        return NULL;
    }
    const int nr = p->nr;
    double tau[MAXJ], theta[MAXJ], thd[MAXJ], th1[MAXJ], thd1[MAXJ], wrench[3 * MAXK];
    if (!floats(o_tau, nr, tau, "tau") || (p->nd && (!floats(o_theta, nr, theta, "theta")
                                                    || !floats(o_thd, nr, thd, "theta_dot"))))
        return NULL;
    int contact;
    const int solved = lean_step(p, tau, theta, thd, th1, thd1, wrench, &contact);
    PyObject *l1 = float_list(th1, nr), *l2 = float_list(thd1, nr), *l3 = float_list(wrench, 3 * p->k);
    if (!l1 || !l2 || !l3) {
        Py_XDECREF(l1);
        Py_XDECREF(l2);
        Py_XDECREF(l3);
        return NULL;
    }
    return Py_BuildValue("(NNNOO)", l1, l2, l3, contact ? Py_True : Py_False, solved ? Py_True : Py_False);
}

/* The lean step on the lock-step's reading rows (batch._Group: theta, theta_dot (nr each), wrench (3k),
   in contact 1.0 or 0.0): `row` from the state it holds to the state after, in place; returns whether
   the inverse-dynamics solve held. What _lockstep.run_steps calls through STEP_ROW; `plant` a Plant
   capsule's pointer, set_lean done (run_steps checks it with plant_ready). */
static int step_row(void *plant, const double *tau, double *row)
{
    const Plant *p = plant;
    const int nr = p->nr;
    int contact;
    const int solved = lean_step(p, tau, row, row + nr, row, row + nr, row + 2 * nr, &contact);
    row[2 * nr + 3 * p->k] = contact ? 1.0 : 0.0;
    return solved;
}

/* Whether a Plant capsule's pointer is ready for step_row, with nr robot joints and k contacts. */
static int plant_ready(void *plant, int nr, int k)
{
    const Plant *p = plant;
    return p && p->lean && p->nr == nr && p->k == k;
}

static const PlantRowStep ROW_STEP = {step_row, plant_ready};

PyDoc_STRVAR(wrenches_doc,
"wrenches(plant, theta, theta_dot, theta_dot_after, tau, wrench, dt) -> bool\n\n"
"The inverse-dynamics sensor alone (Plant.step): fill wrench (a float64 buffer of 3k, its surface entries\n"
"read already) from the state before the step, the rates after it and the applied torques (nr each,\n"
"float64 buffers); False where the solve was refused (wrench untouched).");

static PyObject *wrenches(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *capsule;
    Py_buffer b0, b1, b2, b3, bw;
    double dt;
    if (!PyArg_ParseTuple(args, "Oy*y*y*y*w*d:wrenches", &capsule, &b0, &b1, &b2, &b3, &bw, &dt))
        return NULL;
    Py_buffer *all[] = {&b0, &b1, &b2, &b3, &bw};
    PyObject *result = NULL;
    Plant *p = get_plant(capsule);
    if (p && check_len(&b0, p->nr, 8, "theta") && check_len(&b1, p->nr, 8, "theta_dot")
        && check_len(&b2, p->nr, 8, "theta_dot_after") && check_len(&b3, p->nr, 8, "tau")
        && check_len(&bw, 3 * p->k, 8, "wrench")) {
        result = dynamic_wrenches(p, b0.buf, b1.buf, b2.buf, b3.buf, dt, bw.buf) ? Py_True : Py_False;
        Py_INCREF(result);
    }
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

PyDoc_STRVAR(rows_doc,
"rows(plant, before, after, tau, solved, H, RW, dt)\n\n"
"The inverse-dynamics sensor of H plants of plant's structure in a shared space: rows (RW wide) of\n"
"theta, theta_dot (nr each), wrench (3k), in contact; before the state the step started from, after the\n"
"state it left (its surface entries read already), whose inverse-dynamics entries are written; tau (H, nr)\n"
"the applied torques; solved (H,) bool, written: False where a solve was refused (the row untouched).");

static PyObject *rows(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *capsule;
    Py_buffer bb, ba, bt, bs;
    Py_ssize_t H, RW;
    double dt;
    if (!PyArg_ParseTuple(args, "Oy*w*y*w*nnd:rows", &capsule, &bb, &ba, &bt, &bs, &H, &RW, &dt))
        return NULL;
    Py_buffer *all[] = {&bb, &ba, &bt, &bs};
    PyObject *result = NULL;
    Plant *p = get_plant(capsule);
    if (!p)
        goto done;
    const int nr = p->nr;
    if (H < 0 || RW != 2 * nr + 3 * p->k + 1) {
        PyErr_SetString(PyExc_ValueError, "_plant.rows: H < 0 or RW is not 2 nr + 3 k + 1");
        goto done;
    }
    if (!check_len(&bb, H * RW, 8, "before") || !check_len(&ba, H * RW, 8, "after")
        || !check_len(&bt, H * nr, 8, "tau") || !check_len(&bs, H, 1, "solved"))
        goto done;
    const double *before = bb.buf, *tau = bt.buf;
    double *after = ba.buf;
    char *solved = bs.buf;
    for (Py_ssize_t i = 0; i < H; i++) {
        const double *b = before + i * RW;
        double *a = after + i * RW;
        solved[i] = (char)dynamic_wrenches(p, b, b + nr, a + nr, tau + i * nr, dt, a + 2 * nr);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"build", build, METH_VARARGS, build_doc},
    {"set_lean", set_lean, METH_VARARGS, set_lean_doc},
    {"step", step, METH_VARARGS, step_doc},
    {"wrenches", wrenches, METH_VARARGS, wrenches_doc},
    {"rows", rows, METH_VARARGS, rows_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    .m_base = PyModuleDef_HEAD_INIT,
    .m_name = "_plant",
    .m_doc = "The plant's step and its inverse-dynamics wrench sensor compiled (hybridviz.sim.compiled).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__plant(void)
{
    PyObject *mod = PyModule_Create(&module);
    PyObject *row_step = mod ? PyCapsule_New((void *)&ROW_STEP, PLANT_ROW_STEP, NULL) : NULL;
    const int added = row_step && PyModule_AddObjectRef(mod, "STEP_ROW", row_step) == 0;
    Py_XDECREF(row_step);
    if (mod && (PyModule_AddIntConstant(mod, "ABI", ABI) < 0 || !added)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
