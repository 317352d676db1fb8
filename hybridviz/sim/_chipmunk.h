/* What _lockstep.c and _plant.c share of chipmunk: the types of the functions they call (their addresses
   come from pymunk's cffi library, pinned) and the surface sensor's arbiter read. */
#ifndef HYBRIDVIZ_CHIPMUNK_H
#define HYBRIDVIZ_CHIPMUNK_H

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

/* The compiled plant's step as the lock-step's whole-call loop calls it (_plant.c exports it as the
   capsule _plant.STEP_ROW, _lockstep.run_steps takes it): step(plant, tau, row) steps a Plant capsule's
   pointer from the reading row (theta, theta_dot, wrench, in contact) in place and returns whether its
   inverse-dynamics solve held; ready(plant, nr, k) whether a pointer is set up for it. */
typedef struct {
    int (*step)(void *plant, const double *tau, double *row);
    int (*ready)(void *plant, int nr, int k);
} PlantRowStep;
#define PLANT_ROW_STEP "hybridviz.sim._plant.STEP_ROW"
#define PLANT_CAPSULE "hybridviz.sim._plant.Plant"

#endif
