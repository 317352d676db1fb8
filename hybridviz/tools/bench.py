"""The benchmark command, and the naive reference it measures the product against.

``python app.py bench`` times analysis refreshes, control steps and a class's lock-step against the
paper's formulas applied literally (:func:`naive_analysis`); ``python app.py soak`` (memory growth; tabs that come
and go) lives in :mod:`hybridviz.tools.soak`.
What each figure means: docs/performance.md.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import platform
import resource
import sys
import time
import tracemalloc

import numpy as np

from hybridviz import linalg
from hybridviz.analysis import Settings, analyze
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import SCENES_DIR, discover, load_scene

MATRIX_FIELDS = ("J_t", "J_c", "J_t_pinv", "P_ap", "P_af", "P_af_active", "E_p", "E_f", "wP_ep", "jP_ep",
                 "F_p", "wP_ef", "jP_ef", "F_f", "wP_ap", "wP_af", "wF_p")
VECTOR_FIELDS = ("dr_allowable", "dr_filtered", "dtheta_requested", "dtheta_allowable", "dtheta_filtered",
                 "tau_requested", "tau_filtered")
PIVOT_TIE = 1e-9  # relative tie in complete pivoting, as linalg.inverse_12
RANK_NAMES = ("J_t", "J_c", "P_ap", "P_af", "P_af_active", "J_t P_ap", "jP_ep", "jP_ep P_ap", "jP_ef",
              "jP_ef P_af_active")


# --------------------------------------------------------------------------------------------------
# The naive reference: the paper's formulas, literally


def naive_pinv(A: np.ndarray) -> np.ndarray:
    """Return ``numpy.linalg.pinv(A)`` with the product's rank tolerance, max(ATOL, RTOL s_max)."""
    A = np.asarray(A, dtype=float)
    s_max = np.linalg.norm(A, 2) if A.size else 0.0
    if s_max <= linalg.ATOL:
        return np.zeros(A.T.shape)
    return np.linalg.pinv(A, rcond=max(linalg.RTOL, linalg.ATOL / s_max))


def naive_rank(A: np.ndarray) -> int:
    """Return ``numpy.linalg.matrix_rank(A)`` with the product's rank tolerance."""
    A = np.asarray(A, dtype=float)
    if A.size == 0:
        return 0
    return int(np.linalg.matrix_rank(A, tol=max(linalg.ATOL, linalg.RTOL * np.linalg.norm(A, 2))))


def naive_inverse_12(A: np.ndarray) -> np.ndarray:
    """Return the 1,2-inverse of (A3)/(A4): complete pivoting picks r rows and columns, X = Q [A11^-1 0; 0 0] P.

    The pivot is the largest remaining entry; entries within a relative ``PIVOT_TIE`` of it count as
    tied and the first in row order wins, so rounding cannot flip the choice between equal entries.
    """
    A = np.asarray(A, dtype=float)
    m, n = A.shape
    r = naive_rank(A)
    W = A.copy()
    rows, cols = list(range(m)), list(range(n))
    for k in range(r):
        block = np.abs(W[k:, k:])
        i, j = divmod(int(np.argmax(block >= (1.0 - PIVOT_TIE) * block.max())), n - k)
        i, j = i + k, j + k
        W[[k, i]] = W[[i, k]]
        rows[k], rows[i] = rows[i], rows[k]
        W[:, [k, j]] = W[:, [j, k]]
        cols[k], cols[j] = cols[j], cols[k]
        for row in range(k + 1, m):
            W[row, k:] -= W[row, k] / W[k, k] * W[k, k:]
    X = np.zeros((n, m))
    A11 = A[np.ix_(rows[:r], cols[:r])]
    X[np.ix_(cols[:r], rows[:r])] = np.linalg.inv(A11)
    return X


def naive_inverse(A: np.ndarray, inverse: str) -> np.ndarray:
    """Return the generalized inverse named by `inverse`, computed afresh."""
    return naive_pinv(A) if inverse == "moore_penrose" else naive_inverse_12(A)


def naive_analysis(mechanism: Mechanism, q: np.ndarray, dr, settings: Settings) -> dict:
    """Return every matrix, vector, rank and check of an Analysis by the literal formulas.

    West & Asada (1985), eqs. (11), (12), (15)-(20), (22)-(25), (29), (30), (A7); (15)/(16) as
    E (E^T E)^-1 E^T, (18) as (J_c^T)^+ P_af J_c^T, (20) as J_c^T wP_ef (J_c^T)^+ (README). No result is
    reused: each formula recomputes the inverses it writes.
    """
    inv = settings.inverse
    dr = np.asarray(dr, dtype=float)
    k3 = 3 * mechanism.n_contacts
    n = mechanism.n
    f_c = np.asarray(settings.contact_force, dtype=float)
    E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
    E_f = np.array(settings.essential_force, dtype=float).reshape(-1, k3).T
    J_t, J_c = mechanism.jacobians(np.asarray(q, dtype=float))
    I = np.eye(n)
    P_ap = I - naive_inverse(J_c, inv) @ J_c  # (11)
    P_af = (naive_inverse(J_c, inv) @ J_c).T  # (12)
    # Passive joints: span(A) ∩ range(P_af) by (A7) on orthogonal projectors A A^+ of the inputs.
    A = np.diag(mechanism.active.astype(float))
    P_L = A @ naive_pinv(A)
    P_M = P_af @ naive_pinv(P_af)
    two_way = 2.0 * P_L @ naive_pinv(P_L + P_M) @ P_M
    eigenvalues, V = np.linalg.eigh(0.5 * (two_way + two_way.T))
    P_af_active = V[:, eigenvalues > 0.5] @ V[:, eigenvalues > 0.5].T
    wP_ep = E_p @ np.linalg.inv(E_p.T @ E_p) @ E_p.T if E_p.size else np.zeros((3, 3))  # (15)
    wP_ef = E_f @ np.linalg.inv(E_f.T @ E_f) @ E_f.T if E_f.size else np.zeros((k3, k3))  # (16)
    jP_ep = naive_pinv(J_t) @ wP_ep @ J_t  # (19)
    jP_ef = J_c.T @ wP_ef @ naive_pinv(J_c.T)  # (20)
    F_p = P_ap @ naive_inverse(jP_ep @ P_ap, inv) @ jP_ep  # (29)
    F_f = P_af_active @ naive_inverse(jP_ef @ P_af_active, inv) @ jP_ef  # (30)
    wP_ap = J_t @ P_ap @ naive_pinv(J_t)  # (17)
    wP_af = naive_pinv(J_c.T) @ P_af @ J_c.T  # (18)
    wF_p = J_t @ F_p @ naive_pinv(J_t)
    dtheta_r = naive_pinv(J_t) @ dr
    dtheta_a = P_ap @ dtheta_r
    dtheta_f = F_p @ dtheta_r
    tau_r = J_c.T @ f_c
    tau_f = F_f @ tau_r
    ranks = {"J_t": naive_rank(J_t), "J_c": naive_rank(J_c), "P_ap": naive_rank(P_ap),
             "P_af": naive_rank(P_af), "P_af_active": naive_rank(P_af_active),
             "J_t P_ap": naive_rank(J_t @ P_ap), "jP_ep": naive_rank(jP_ep),
             "jP_ep P_ap": naive_rank(jP_ep @ P_ap), "jP_ef": naive_rank(jP_ef),
             "jP_ef P_af_active": naive_rank(jP_ef @ P_af_active)}

    def residuals(F, P_a, P_e, x):  # (22)-(25)
        t = F @ x
        return {"eq22": float(np.linalg.norm(P_a @ t - t)), "eq23": float(np.linalg.norm(P_e @ t - P_e @ x)),
                "eq24": float(np.max(np.abs(P_a @ F - F))), "eq25": float(np.max(np.abs(P_e @ F - P_e)))}

    return {
        "J_t": J_t, "J_c": J_c, "J_t_pinv": naive_pinv(J_t), "P_ap": P_ap, "P_af": P_af,
        "P_af_active": P_af_active, "E_p": E_p, "E_f": E_f, "wP_ep": wP_ep, "jP_ep": jP_ep, "F_p": F_p,
        "wP_ef": wP_ef, "jP_ef": jP_ef, "F_f": F_f, "wP_ap": wP_ap, "wP_af": wP_af, "wF_p": wF_p,
        "dtheta_requested": dtheta_r, "dtheta_allowable": dtheta_a, "dtheta_filtered": dtheta_f,
        "dr_allowable": J_t @ dtheta_a, "dr_filtered": J_t @ dtheta_f,
        "tau_requested": tau_r, "tau_filtered": tau_f, "ranks": ranks,
        "position_feasible": ranks["jP_ep P_ap"] == ranks["jP_ep"],
        "force_feasible": ranks["jP_ef P_af_active"] == ranks["jP_ef"],
        "idempotence": {name: float(np.max(np.abs(P @ P - P)))
                        for name, P in (("P_ap", P_ap), ("P_af", P_af), ("F_p", F_p), ("F_f", F_f))},
        "residuals_position": residuals(F_p, P_ap, jP_ep, dtheta_r),
        "residuals_force": residuals(F_f, P_af_active, jP_ef, tau_r),
        "work": float(tau_f @ dtheta_f),
        "T_world_ee": mechanism.end_effector_pose(np.asarray(q, dtype=float)),
    }


def random_configurations(mechanism: Mechanism, count: int, seed: int = 0, size: float = 0.15) -> list:
    """Return `count` closed configurations reached by random allowable moves from the start."""
    rng = np.random.default_rng(seed)
    q = mechanism.q_start
    out = [q]
    while len(out) < count:
        _, J_c = mechanism.jacobians(q)
        _, s, Vt = np.linalg.svd(J_c)
        N = Vt[int(np.sum(s > 1e-10 * max(1.0, s[0] if s.size else 1.0))):].T
        try:
            q = mechanism.close(q + N @ (size * rng.standard_normal(N.shape[1])))
        except HybridvizError:
            q = out[int(rng.integers(len(out)))]
            continue
        out.append(q)
    return out


# --------------------------------------------------------------------------------------------------
# Timing


def _stats(ns: list[int]) -> dict:
    """Return median and 95th percentile of per-call times in nanoseconds, in microseconds."""
    a = np.asarray(ns, dtype=float) / 1e3
    return {"median_us": float(np.median(a)), "p95_us": float(np.percentile(a, 95)), "n": int(a.size)}


def _interleaved(fast, naive, repetitions: int, warmup: int = 20) -> tuple[dict, dict]:
    """Time fast(i) and naive(i) alternately, call by call, so both see the same machine."""
    for i in range(min(warmup, repetitions)):
        fast(i)
        naive(i)
    t_fast, t_naive = [], []
    clock = time.perf_counter_ns
    for i in range(repetitions):
        t0 = clock()
        fast(i)
        t1 = clock()
        naive(i)
        t2 = clock()
        t_fast.append(t1 - t0)
        t_naive.append(t2 - t1)
    return _stats(t_fast), _stats(t_naive)


def _peak_traced_kib(work, calls: int) -> float:
    """Return the peak Python memory (KiB) traced while `work(i)` runs `calls` times."""
    gc.collect()
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        for i in range(calls):
            work(i)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return (peak - base) / 1024.0


def _figure(fast: dict, naive: dict | None) -> dict:
    out = {"fast": fast, "naive": naive}
    if naive is not None:
        out["ratio_median"] = naive["median_us"] / fast["median_us"]
        out["ratio_p95"] = naive["p95_us"] / fast["p95_us"]
    return out


def bench_scene(scene_id: str, repetitions: int, seed: int = 0) -> dict:
    """Return the figures of one scene: refreshes (drag, fresh configuration), control step, memory."""
    mechanism = Mechanism(load_scene(scene_id))
    settings = Settings.from_scene(mechanism.scene)
    configurations = random_configurations(mechanism, 32, seed=seed)  # more than the memo keeps
    rng = np.random.default_rng(seed + 1)
    drs = [0.02 * rng.standard_normal(3) for _ in range(64)]
    q0 = configurations[0]

    def drag(i):
        analyze(mechanism, q0, drs[i % 64], settings)

    def fresh(i):
        analyze(mechanism, configurations[i % 32], drs[i % 64], settings)

    def naive_drag(i):
        naive_analysis(mechanism, q0, drs[i % 64], settings)

    def naive_fresh(i):
        naive_analysis(mechanism, configurations[i % 32], drs[i % 64], settings)

    drag_fast, drag_naive = _interleaved(drag, naive_drag, repetitions)
    fresh_fast, fresh_naive = _interleaved(fresh, naive_fresh, repetitions)
    calls = min(repetitions, 200)
    memory = {"analysis_fast_kib": _peak_traced_kib(fresh, calls),
              "analysis_naive_kib": _peak_traced_kib(naive_fresh, calls)}
    result = {
        "scene": scene_id,
        "joints": mechanism.n,
        "contacts": mechanism.n_contacts,
        "refresh_drag": _figure(drag_fast, drag_naive),
        "refresh_fresh_configuration": _figure(fresh_fast, fresh_naive),
    }
    control = bench_control(scene_id, repetitions)
    result.update(control)
    if control.get("control_step") is not None:
        memory["simulation_kib"] = control.pop("_simulation_kib")
        result.pop("_simulation_kib", None)
    memory["process_peak_rss_mib"] = _peak_rss_mib()
    result["peak_memory"] = memory
    return result


def naive_filters(controller, J_t: np.ndarray, J_c: np.ndarray):
    """Return the controller's (F, J_t^+, J_c^+, force_map) by the literal formulas, for west_asada.

    F = F_p = P_ap (jP_ep P_ap)^+ jP_ep (29) and force_map = F_f J_c^T with F_f of (30) on
    span(A) ∩ range(P_af) (A7), every inverse by ``numpy.linalg.pinv`` and computed afresh.
    """
    n = J_c.shape[1]
    E_p, E_f = controller.E_p, controller.E_f
    P_ap = np.eye(n) - naive_pinv(J_c) @ J_c
    P_af = (naive_pinv(J_c) @ J_c).T
    jP_ep = naive_pinv(J_t) @ (E_p @ np.linalg.inv(E_p.T @ E_p) @ E_p.T) @ J_t
    F_p = P_ap @ naive_pinv(jP_ep @ P_ap) @ jP_ep
    A = np.diag(controller.active.astype(float))
    P_L, P_M = A @ naive_pinv(A), P_af @ naive_pinv(P_af)
    two_way = 2.0 * P_L @ naive_pinv(P_L + P_M) @ P_M
    eigenvalues, V = np.linalg.eigh(0.5 * (two_way + two_way.T))
    P_af_active = V[:, eigenvalues > 0.5] @ V[:, eigenvalues > 0.5].T
    if E_f.size:
        jP_ef = J_c.T @ (E_f @ np.linalg.inv(E_f.T @ E_f) @ E_f.T) @ naive_pinv(J_c.T)
        F_f = P_af_active @ naive_pinv(jP_ef @ P_af_active) @ jP_ef
    else:
        F_f = np.zeros((n, n))
    return F_p, naive_pinv(J_t), naive_pinv(J_c), F_f @ J_c.T


def _control_loop(scene_id: str, naive: bool):
    """Return a function that runs one control step (sensors, controller, plant) of a fresh plant.

    The product's ``Controller`` or, with `naive`, the same controller whose filters are
    :func:`naive_filters`; both on the product's ``Plant``, as ``Simulation.step`` drives them.
    """
    from hybridviz.sim.control import Controller
    from hybridviz.sim.plant import Plant

    scene = load_scene(scene_id)
    mechanism = Mechanism(scene)
    plant = Plant(scene, mechanism)
    controller = Controller(mechanism, "west_asada")
    if naive:
        controller.filters = lambda J_t, J_c: naive_filters(controller, J_t, J_c)
    state = {"steps": 0}

    def step(_i=None):
        t = state["steps"] * plant.dt
        theta, theta_dot = plant.joint_state()
        out = controller.update(t, theta, theta_dot, plant.wrench.copy(), plant.in_contact)
        plant.step(out.tau[:plant.n_robot])
        state["steps"] += 1
        return out

    return step


def _frame_parts(sim, calls: int, steps: int) -> tuple[dict, dict, dict]:
    """Time `calls` calls of ``sim.step(steps)`` (a worker's frame), per control step: the whole, the
    plant's own step and the rest (the controller, the lock-step's readings and records), each a median
    and p95 over the calls.

    CPU time (``time.process_time_ns``, as the class figure), so the machine's other load does not count:
    on a shared host the wall time of a call is mostly waiting for the core. The whole is timed on the
    path `sim` runs (the lock-step's whole call in one C loop, or the reference loop). The plant's own
    step cannot be timed inside that loop: it is timed in calls interleaved with those, where
    ``Plant.step_values`` is timed where the step calls it (a timed plant takes the step-by-step loop,
    the same compiled plant step), and the rest is the whole less it. `sim` starts from t = 0, and again
    once its task is done.
    """
    scene = sim.scene
    end = scene.task.duration + scene.task.settle
    clock = time.process_time_ns
    t_whole, t_plant = [], []
    spent = [0]
    sim.reset()
    try:
        while len(t_whole) < calls:
            plant = sim._plant
            step_values = plant.step_values

            def timed(*args, step_values=step_values, spent=spent):
                t0 = clock()
                step_values(*args)
                spent[0] += clock() - t0

            while len(t_whole) < calls and sim.t + 2 * steps * sim.dt <= end:
                t0 = clock()
                sim.step(steps)
                t_whole.append((clock() - t0) / steps)
                plant.step_values = timed  # on this instance only: what the step calls is timed
                try:
                    spent[0] = 0
                    sim.step(steps)
                    t_plant.append(spent[0] / steps)
                finally:
                    del plant.step_values
            sim.reset()
    finally:
        sim.reset()
    t_control = [whole - own for whole, own in zip(t_whole, t_plant)]
    return _stats(t_whole), _stats(t_control), _stats(t_plant)


def bench_control(scene_id: str, repetitions: int) -> dict:
    """Return the control-step figures of one scene, or a note when the simulation is not available.

    ``control_step``: one ``Simulation.step(1)`` (sensors, kinematics, filters, control law, pymunk
    step, records) on the path it takes (``control_path``: "lock-step, compiled" or "reference: <why>").
    ``frame_step``: the CPU time per control step of ``Simulation.step(FRAME_STEPS)`` calls, as the app
    steps a tab each frame, and its two parts ``plant_step`` (the plant's own ``Plant.step_values``, timed in
    interleaved calls: :func:`_frame_parts`) and ``controller_step`` (the rest: the controller, its readings
    and the records).
    ``control_loop``: the reference controller's loop with the plant, product against the naive filters,
    interleaved. The real-time factor is dt over the median (and p95) frame step.
    """
    try:
        from hybridviz.sim.plant import Simulation
    except ImportError as exc:
        return {"control_step": None, "real_time_factor": None,
                "control_note": f"hybridviz.sim.plant is not available ({exc})"}
    scene = load_scene(scene_id)
    sim = Simulation(scene, "west_asada")
    dt = float(sim.dt)
    steps = max(repetitions, 200)
    clock = time.perf_counter_ns
    for _ in range(20):
        sim.step(1)
    times = []
    for _ in range(steps):
        t0 = clock()
        sim.step(1)
        times.append(clock() - t0)
        if sim.t > scene.task.duration + scene.task.settle:
            sim.reset()
    fast = _stats(times)
    sim.reset()
    kib = _peak_traced_kib(lambda i: sim.step(1), min(steps, 200))
    frame, controller_part, plant_part = _frame_parts(sim, max(steps // FRAME_STEPS, 20), FRAME_STEPS)
    loop_fast, loop_naive = _interleaved(_control_loop(scene_id, False), _control_loop(scene_id, True),
                                         min(steps, 3000))
    from hybridviz.sim.batch import alone_reason

    alone = alone_reason(sim)
    return {
        "class_step": bench_class_step(scene, repetitions),
        "control_path": sim.path,
        "lockstep": "lock-step" if alone is None else f"each alone: {alone}",
        "control_step": _figure(fast, None),
        "frame_step": _figure(frame, None),
        "controller_step": _figure(controller_part, None),
        "plant_step": _figure(plant_part, None),
        "control_loop": _figure(loop_fast, loop_naive),
        "real_time_factor": {"median": dt / (frame["median_us"] * 1e-6), "p95": dt / (frame["p95_us"] * 1e-6),
                             "dt_s": dt},
        "_simulation_kib": kib,
    }


CLASS_TABS = 30  # a class's simulations, in the app's one worker on 2 cores (simpool.default_workers)
FRAME_STEPS = 33  # control steps a worker gives each tab per frame (1 ms steps, 30 frames a second)


def bench_class_step(scene, repetitions: int) -> dict:
    """Return the CPU cost of one simulation-step when a worker steps a class's tabs together.

    ``CLASS_TABS`` simulations of the scene (default settings, different target offsets) advanced
    ``FRAME_STEPS`` steps per call by :func:`hybridviz.sim.batch.step_many`, as a worker process does each
    frame: CPU microseconds per simulation-step (``time.process_time``, so the machine's other load does
    not count), median and p95 over the calls, and how many such simulations one core keeps in real time.
    """
    calls = max(5, min(repetitions // 20, 60))
    us = lockstep_times(scene, CLASS_TABS, FRAME_STEPS, calls)
    median, p95 = float(np.median(us)), float(np.percentile(us, 95))
    return {"tabs": CLASS_TABS, "steps_per_call": FRAME_STEPS, "calls": calls,
            "per_simulation_us": {"median": median, "p95": p95},
            "real_time_simulations_per_core": float(scene.dt) / (median * 1e-6)}


def lockstep_times(scene, size: int, steps: int, calls: int, settings=None) -> list[float]:
    """Return CPU microseconds per simulation-step of `calls` calls of :func:`hybridviz.sim.batch.step_many`.

    `size` simulations of the scene (settings: its essential variables, None for the scene's) start from
    different target offsets, are warmed up by one call (the group's constants), then advance `steps`
    steps a call; CPU time (``time.process_time``), so the machine's other load does not count.
    """
    from hybridviz.sim.batch import step_many
    from hybridviz.sim.plant import Simulation

    sims = [Simulation(scene, settings=settings) for _ in range(size)]
    for k, sim in enumerate(sims):
        sim.set_target_offset([0.0005 * k, 0.0, 0.0])
    counts = [steps] * size
    step_many(sims, counts)
    us = []
    for _ in range(calls):
        start = time.process_time()
        results = step_many(sims, counts)
        us.append((time.process_time() - start) / (steps * size) * 1e6)
        failed = [r for r in results if isinstance(r, Exception)]
        if failed:
            raise HybridvizError(f"a simulation of {scene.id} failed in the benchmark: {failed[0]}")
    return us


def measure_batch(scene, sizes=(1, 5, 15, 30), settings=None, steps: int = 200, repeats: int = 3) -> dict:
    """Return the median of :func:`lockstep_times` for groups of each size: {size: us per simulation-step}."""
    return {size: float(np.median(lockstep_times(scene, size, steps, repeats, settings))) for size in sizes}


def _peak_rss_mib() -> float:
    """Return the process's peak resident memory in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mib() -> float:
    """Return the process's current resident memory in MiB, after a garbage collection and after
    handing freed heap back to the system (glibc keeps freed blocks resident otherwise)."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


# --------------------------------------------------------------------------------------------------
# Commands


def _scenes(args: argparse.Namespace) -> list[str]:
    known = list(discover())
    chosen = args.scene or known
    for sid in chosen:
        if sid not in known:
            raise HybridvizError(f"unknown scene {sid!r} for --scene: choose from {', '.join(known)}")
    return chosen


STRUCTURES = (("4-link arm braced by a jig hand", "arm4_jig.toml"),
              ("4-link arm, peg in a hole", "arm4_hole.toml"),  # an arbitrary direction, held loosely
              ("two robots of 3 and 2 links", "two_robots_3_2.toml"))
"""Scenes beyond the shipped ones whose control step the bench times (files in ``tests/scenes/``)."""
STRUCTURES_DIR = SCENES_DIR.parent / "tests" / "scenes"
SIMULATE_SECONDS = 20.0  # the simulated seconds of the timed ``simulate`` command


def bench_structure(label: str, path, repetitions: int) -> dict:
    """Return the median and p95 of ``Simulation.step(1)`` [us] for the scene file at `path` and of a step of
    ``FRAME_STEPS``-step calls, the path that runs it ("lock-step, compiled", or "reference: <why>"), a
    class's CPU per simulation-step (as
    :func:`bench_class_step`) and whether the lock-step covers it (or why each steps alone)."""
    from hybridviz.sim.batch import alone_reason
    from hybridviz.sim.plant import Simulation

    scene = load_scene(path)
    sim = Simulation(scene, "west_asada")
    clock = time.perf_counter_ns
    for _ in range(20):
        sim.step(1)
    times = []
    for _ in range(max(repetitions, 200)):
        t0 = clock()
        sim.step(1)
        times.append(clock() - t0)
        if sim.t > scene.task.duration + scene.task.settle:
            sim.reset()
    alone = alone_reason(sim)
    frame, _, _ = _frame_parts(sim, max(repetitions // FRAME_STEPS, 20), FRAME_STEPS)
    return {"label": label, "scene": scene.id, "joints": sim.mechanism.n, "contacts": sim.mechanism.n_contacts,
            "control_step": _stats(times), "frame_step": frame, "path": sim.path,
            "class_step": bench_class_step(scene, min(repetitions, 100)),
            "lockstep": "lock-step" if alone is None else f"each alone: {alone}"}


def bench_simulate_command(seconds: float = SIMULATE_SECONDS) -> dict:
    """Return the wall time of ``python app.py simulate --duration SECONDS --out ...`` (the jig hand), start
    to files written, in a fresh interpreter, the real-time factor it makes, and the command's CPU time
    (user and system, ``cpu_s``: what the machine's other load does not change)."""
    import subprocess
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as directory:
        out = Path(directory) / "run.json"
        command = [sys.executable, str(SCENES_DIR.parent / "app.py"), "simulate", "--duration", f"{seconds:g}",
                   "--out", str(out)]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, timeout=600)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if done.returncode != 0:
            raise HybridvizError(f"the timed simulate command failed: {done.stderr.strip()}")
        sizes = {"json_kib": out.stat().st_size / 1024, "npz_kib": out.with_suffix(".npz").stat().st_size / 1024}
    return {"command": "python app.py simulate --duration " + f"{seconds:g} --out run.json", "wall_s": wall,
            "simulated_s": seconds, "real_time_factor": seconds / wall, "cpu_s": cpu,
            "real_time_factor_cpu": seconds / cpu, **sizes}


def run_bench(args: argparse.Namespace) -> int:
    """Run ``python app.py bench``: print a table per scene (or ``--json``); return the exit code.

    A scene file that does not load is skipped with its one-line message (the others are timed).
    """
    if args.repetitions < 10:
        raise HybridvizError(f"--repetitions must be at least 10, got {args.repetitions}")
    results, skipped = [], []
    for sid in _scenes(args):
        try:
            results.append(bench_scene(sid, args.repetitions))
        except HybridvizError as exc:
            skipped.append({"scene": sid, "error": str(exc)})
    structures = [bench_structure(label, STRUCTURES_DIR / name, args.repetitions)
                  for label, name in STRUCTURES if (STRUCTURES_DIR / name).is_file()]
    report = {"command": "python app.py " + " ".join(sys.argv[1:]) if sys.argv[1:] else "python app.py bench",
              "repetitions": args.repetitions, "machine": _machine(), "scenes": results, "skipped": skipped,
              "structures": structures, "simulate_command": bench_simulate_command()}
    if args.json:
        sys.stdout.write(json.dumps(report, indent=1) + "\n")
    else:
        sys.stdout.write(format_report(report))
    return 0


def _machine() -> dict:
    import os

    from hybridviz.sim import compiled

    return {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"), "lockstep_loops": compiled.loops()}


def format_report(report: dict) -> str:
    """Return the bench report as plain-text tables, one per scene."""
    lines = [f"hybridviz bench: {report['repetitions']} repetitions per figure, median and 95th "
             f"percentile; naive = the literal formulas with numpy.linalg.pinv, same run, interleaved",
             f"machine: {report['machine']}", ""]
    head = f"  {'figure':<36}{'median':>11}{'p95':>11}{'naive med':>12}{'naive p95':>12}{'ratio':>8}"
    for r in report["scenes"]:
        lines.append(f"scene {r['scene']} ({r['joints']} joints, {r['contacts']} contact(s))")
        lines.append(head)
        for label, key in (("analysis refresh, drag [us]", "refresh_drag"),
                           ("analysis refresh, new q [us]", "refresh_fresh_configuration"),
                           ("control step, Simulation.step [us]", "control_step"),
                           (f"  in {FRAME_STEPS}-step calls, a step, CPU", "frame_step"),
                           ("  of which the plant (step_values)", "plant_step"),
                           ("  of which the rest (controller...)", "controller_step"),
                           ("controller + plant loop [us]", "control_loop")):
            fig = r.get(key)
            if fig is None:
                if key == "control_step":
                    lines.append(f"  {label:<36}{'n/a':>11}   {r.get('control_note', '')}")
                continue
            f, nv = fig["fast"], fig["naive"]
            row = f"  {label:<36}{f['median_us']:>11.1f}{f['p95_us']:>11.1f}"
            if nv is not None:
                row += f"{nv['median_us']:>12.1f}{nv['p95_us']:>12.1f}{fig['ratio_median']:>7.1f}x"
            elif key == "control_step" and r.get("control_path"):
                row += f"   {r['control_path']}"
            lines.append(row)
        cls = r.get("class_step")
        if cls is not None:
            per = cls["per_simulation_us"]
            lines.append(f"  {'class: ' + str(cls['tabs']) + ' tabs in lock-step [us/sim]':<36}"
                         f"{per['median']:>11.1f}{per['p95']:>11.1f}   CPU per simulation-step, "
                         f"{cls['real_time_simulations_per_core']:.0f} real-time simulations a core"
                         + (f" ({r['lockstep']})" if r.get("lockstep") else ""))
        rtf = r.get("real_time_factor")
        if rtf is not None:
            lines.append(f"  {'real-time factor (dt/step)':<36}{rtf['median']:>11.1f}{rtf['p95']:>11.1f}"
                         f"   at dt = {rtf['dt_s'] * 1e3:g} ms, in {FRAME_STEPS}-step calls")
        m = r["peak_memory"]
        text = (f"analysis {m['analysis_fast_kib']:.0f} KiB (naive {m['analysis_naive_kib']:.0f} KiB)"
                + (f", simulation {m['simulation_kib']:.0f} KiB" if "simulation_kib" in m else "")
                + f", process peak RSS {m['process_peak_rss_mib']:.0f} MiB")
        lines.append(f"  {'peak memory (traced)':<36}{text}")
        lines.append("")
    for skipped in report.get("skipped", []):
        lines.append(f"scene {skipped['scene']} skipped: {skipped['error']}")
    if report.get("structures"):
        lines.append("other structures: control step, Simulation.step [us]; class of "
                     f"{CLASS_TABS} tabs, CPU per simulation-step [us]")
        for st in report["structures"]:
            f = st["control_step"]
            lines.append(f"  {st['label'] + ' (' + str(st['joints']) + ' joints)':<36}{f['median_us']:>11.1f}"
                         f"{f['p95_us']:>11.1f}   {st['path']}")
            frame = st.get("frame_step")
            if frame is not None:
                lines.append(f"  {'  in ' + str(FRAME_STEPS) + '-step calls, a step, CPU':<36}{frame['median_us']:>11.1f}"
                             f"{frame['p95_us']:>11.1f}")
            per = st.get("class_step", {}).get("per_simulation_us")
            if per is not None:
                lines.append(f"  {'  class':<36}{per['median']:>11.1f}{per['p95']:>11.1f}   {st['lockstep']}")
    cmd = report.get("simulate_command")
    if cmd is not None:
        lines.append(f"{cmd['command']}: {cmd['wall_s']:.2f} s from start to files written, "
                     f"{cmd['real_time_factor']:.1f}x real time; CPU {cmd['cpu_s']:.2f} s, "
                     f"{cmd['real_time_factor_cpu']:.1f}x (JSON {cmd['json_kib']:.0f} KiB, "
                     f"NPZ {cmd['npz_kib']:.0f} KiB)")
    return "\n".join(lines) + "\n"
