"""The four controllers side by side: the same task run headless in every mode (the lesson's step 8).

Each mode is one :class:`~hybridviz.sim.plant.Simulation` of the scene, built as ``python app.py
simulate`` builds it and stepped as far (in chunks, the modes in turn: the same steps), so its summary
is that command's; the traces are every ``record_every``-th step. A mode the scene cannot run is a row that says why. The sentences compare each
mode with ``west_asada``, the paper's controller, and give the paper's reason for what they show.
"""

from __future__ import annotations

import math
import os
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hybridviz.analysis import Settings
from hybridviz.errors import HybridvizError
from hybridviz.scene import Scene
from hybridviz.sim.control import MODES
from hybridviz.sim.plant import Simulation, StepRecord

MAX_DURATION = 600.0  # [s] of simulated time, as for `simulate`
TRACE_EVERY = 10  # steps between trace points
CHUNK = 100  # steps between progress reports (and chances to cancel)
WORSE = 5.0
"""A mode whose essential error (or force error) is this many times west_asada's fails that part."""
FORCE_FLOOR = 0.01
"""A force error below this share of the essential force target (or 0.01 N with a zero target) is
regulated whatever west_asada's is."""

WHY = {
    "west_asada": "the filters F_p (29) and F_f (30) keep the essential motion and force within what the "
                  "constraint allows",
    "p_ap": "P_ap (11) keeps the motion on the constraint but changes its essential part (the paper's "
            "Figures 5 and 6), while its force loop still acts",
    "selection": "Raibert and Craig's selection matrix splits directions at the end effector, which "
                 "matches the constraint only where the constraint is at the end effector",
    "no_force": "without the force loop nothing regulates the contact force; only gravity and incidental "
                "coupling press on the contact",
}


@dataclass(frozen=True)
class Trace:
    """Every ``record_every``-th step of a run, as arrays: m points, n joints, k contacts."""

    t: np.ndarray  # (m,) [s]
    q: np.ndarray  # (m, n) configurations (for the mode's ghost arm)
    essential_error: np.ndarray  # (m, alpha) E_p^T (target - actual)
    essential_error_norm: np.ndarray  # (m,)
    contact_force: np.ndarray  # (m, 3k) measured wrench, robot on environment
    essential_force: np.ndarray  # (m, beta) E_f^T of the measured wrench
    essential_force_target: np.ndarray  # (m, beta)
    in_contact: np.ndarray  # (m,) bool


@dataclass(frozen=True)
class ModeRun:
    """One row of the comparison."""

    mode: str
    ran: bool
    summary: dict | None  # Simulation.summary() of the whole run, None when it did not run
    trace: Trace | None
    sentence: str  # why it fails or succeeds (or why it did not run), one sentence
    motion_ok: bool = False  # essential error within WORSE times west_asada's (and the contact held)
    force_ok: bool = False  # essential force regulated (within WORSE times west_asada's, or FORCE_FLOOR)


@dataclass(frozen=True)
class Comparison:
    scene_id: str
    duration: float  # [s] simulated in each mode
    runs: tuple[ModeRun, ...]

    def run(self, mode: str) -> ModeRun:
        return next(r for r in self.runs if r.mode == mode)


def compare(scene: Scene, *, modes: tuple[str, ...] = MODES, duration: float | None = None,
            settings: Settings | None = None, record_every: int = TRACE_EVERY,
            on_progress: Callable[[float, str], None] | None = None,
            on_step: Callable[[str, StepRecord], None] | None = None,
            cancel: Callable[[], bool] | None = None) -> Comparison:
    """Run the scene's task in each of `modes` for `duration` seconds (default: the task's duration plus
    its settling time) and return the rows, with the traces and a sentence each.

    `settings` (None: the scene's) gives the essential variables every mode uses. The modes advance
    together, CHUNK steps each in turn: after each chunk `on_step(mode, record)` gets the mode's last
    StepRecord (to draw its ghost arm while the comparison runs) and `on_progress(fraction, mode)` the
    share done. When `cancel()` returns True (asked after every round) every row says it was cancelled. A mode that cannot run (the scene does not allow it, the task is impossible, the run
    diverged or failed) is a row whose sentence says why. Raises HybridvizError only for a bad
    `duration` or `record_every`, or an unknown mode name.
    """
    if duration is None:
        duration = scene.task.duration + scene.task.settle
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and 0 < duration <= MAX_DURATION):
        raise HybridvizError(f"the comparison's duration must be seconds in (0, {MAX_DURATION:g}], got {duration!r}")
    if isinstance(record_every, bool) or not isinstance(record_every, int) or record_every < 1:
        raise HybridvizError(f"record_every must be a whole number >= 1, got {record_every!r}")
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise HybridvizError(f"unknown controller mode {unknown[0]!r}: choose from {', '.join(MODES)}")
    steps = max(1, int(round(duration / scene.dt)))
    sims: dict[str, Simulation] = {}
    why: dict[str, str] = {}  # mode -> why it has no result
    for mode in modes:
        try:
            sims[mode] = Simulation(scene, mode, record_seconds=steps * scene.dt + scene.dt, settings=settings,
                                    record_every=record_every)
        except Exception as exc:
            why[mode] = _cannot_run(exc)
    done = 0
    while done < steps:  # the modes in turn, CHUNK steps each, so that all of them advance together
        n = min(CHUNK, steps - done)
        running = [mode for mode in sims if mode not in why]
        if not running:
            break
        for j, mode in enumerate(running):
            try:
                record = sims[mode].step(n)
            except Exception as exc:
                why[mode] = _cannot_run(exc)
                continue
            if on_step is not None:
                on_step(mode, record)
            if on_progress is not None:
                on_progress((done + n * (j + 1) / len(running)) / steps, mode)
        done += n
        if done < steps and cancel is not None and cancel():
            for mode in sims:
                why.setdefault(mode, "not run: the comparison was cancelled")
            break
    results = [(mode, None, None, why[mode]) if mode in why else
               (mode, sims[mode].summary(), _trace(sims[mode]), "") for mode in modes]
    return Comparison(scene.id, steps * scene.dt, _judge(scene, results, settings))


def _cannot_run(exc: Exception) -> str:
    """Say why a mode has no result: the error's own words, or that a bug stopped it."""
    if isinstance(exc, HybridvizError):
        return f"cannot run: {exc}"
    # A bug in one mode's run must not take the other rows with it.
    return (f"cannot run: the simulation failed ({type(exc).__name__}: {exc}); this is a bug in hybridviz, "
            "please report it")


def _trace(sim: Simulation) -> Trace:
    records = sim.records
    k3 = 3 * sim.mechanism.n_contacts
    E_f = np.array(sim.settings.essential_force, dtype=float).reshape(-1, k3).T
    alpha = len(sim.settings.essential_position)
    force = np.array([r.contact_force for r in records]).reshape(len(records), k3)
    target = np.array([r.force_target for r in records]).reshape(len(records), k3)
    error = np.array([r.essential_error for r in records]).reshape(len(records), alpha)
    return Trace(
        t=np.array([r.t for r in records]), q=np.array([r.q for r in records]), essential_error=error,
        essential_error_norm=np.linalg.norm(error, axis=1), contact_force=force, essential_force=force @ E_f,
        essential_force_target=target @ E_f, in_contact=np.array([r.in_contact for r in records], dtype=bool),
    )


def _judge(scene: Scene, results, settings: Settings | None) -> tuple[ModeRun, ...]:
    """Turn the raw results into rows with a sentence each, judged against west_asada (or the best)."""
    ran = {mode: summary for mode, summary, _, _ in results if summary is not None}
    if not ran:
        return tuple(ModeRun(mode, False, None, None, why) for mode, _, _, why in results)
    reference = "west_asada" if "west_asada" in ran else min(ran, key=lambda m: ran[m]["essential_error_rms"])
    ref = ran[reference]
    chosen = settings or Settings.from_scene(scene)
    force_names = chosen.essential_force
    angles = any(col[2] != 0.0 for col in chosen.essential_position)
    moments = any(v != 0.0 for col in chosen.essential_force for v in col[2::3])
    target = _force_target(scene, settings)
    rows = []
    for mode, summary, trace, why in results:
        if summary is None:
            rows.append(ModeRun(mode, False, None, None, why))
            continue
        error, ref_error = summary["essential_error_rms"], ref["essential_error_rms"]
        lost = summary["time_without_contact"] > 0
        motion_ok = error <= WORSE * max(ref_error, 1e-12) and not lost
        measured = summary["steps"] * scene.dt > scene.task.settle
        floor = FORCE_FLOOR * target if target > 0 else 0.01
        force_ok = (not force_names or not measured
                    or summary["force_error_rms"] <= max(WORSE * ref["force_error_rms"], floor))
        rows.append(ModeRun(mode, True, summary, trace,
                            _sentence(mode, reference, summary, ref, motion_ok, force_ok, bool(force_names),
                                      measured, target, angles, moments),
                            motion_ok, force_ok))
    return tuple(rows)


def _force_target(scene: Scene, settings: Settings | None) -> float:
    k3 = 3 * len(scene.contacts)
    E_f = np.array((settings or Settings.from_scene(scene)).essential_force, dtype=float).reshape(-1, k3).T
    return float(np.linalg.norm(E_f.T @ np.array(scene.task.force)))


def _sentence(mode: str, reference: str, s: dict, ref: dict, motion_ok: bool, force_ok: bool, has_force: bool,
              measured: bool, target: float, angles: bool, moments: bool) -> str:
    """One sentence: the verdict, the figures that decide it, the paper's reason."""
    if motion_ok and force_ok:
        verdict = "Succeeds"
    elif not motion_ok and not force_ok:
        verdict = "Fails the motion and the force"
    else:
        verdict = "Fails the motion" if not motion_ok else "Fails the force"
    error = s["essential_error_rms"]
    figures = [f"{error * 1000:.3g} mm RMS essential error" + (" (angles in mrad)" if angles else "")]
    if mode != reference and ref["essential_error_rms"] > 0:
        ratio = error / ref["essential_error_rms"]
        figures[0] += f" ({ratio:.3g}x {reference}'s)" if ratio < 1000 else f" ({ratio:,.0f}x {reference}'s)"
    if has_force and measured:
        force = f"{s['force_error_rms']:.3g} {'N and N m' if moments else 'N'} RMS force error"
        if target > 0:
            force += f" ({s['force_error_rms'] / target * 100:.3g} % of the target)"
        figures.append(force)
    elif has_force:
        figures.append("force not judged (the run ends before the task's settling time)")
    if s["time_without_contact"] > 0:
        figures.append(f"contact lost at {s['first_contact_loss']:.3g} s "
                       f"({s['time_without_contact']:.3g} s without contact)")
    else:
        figures.append("contact held")
    return f"{verdict}: {', '.join(figures)}; {WHY[mode]}."


# --------------------------------------------------------------------------------------------------
# A process for the lesson's long computations (the comparison, the feasibility map)

NICE = 10  # the job process yields the cores to the server and the simulation workers
PROGRESS_INTERVAL = 0.2  # [s] between progress messages of one job
COMPARE_TIME_LIMIT = 180.0  # [s] of wall time a comparison may take in the job process (the class waits)


def serve_jobs(conn) -> None:
    """Run comparisons and feasibility maps sent over `conn` (a multiprocessing Connection), one at a time.

    Requests: ``("compare", job, scene, settings, duration)``, ``("map", job, scene, q, settings, cell,
    max_samples, time_limit)``,
    ``("cancel", job)`` (between or during jobs), ``("stop",)``. Replies: ``("progress", job, fraction,
    payload)`` at most every PROGRESS_INTERVAL (a map's payload: the new samples as (positions (m, 2),
    values (m,))), then ``("done", job, result)`` or ``("error", job, one-line message)``. A compare's
    result is its :class:`Comparison`; a map's ``(positions, values, current, complete, stopped,
    cell)``. The process runs at a lower priority (NICE): a class's presses never slow its live runs.
    """
    try:
        os.nice(NICE)
    except (AttributeError, OSError):
        pass
    cancelled: set[int] = set()
    mechanisms: dict[bytes, object] = {}
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message[0] == "stop":
            return
        if message[0] == "cancel":
            cancelled.add(message[1])
            continue
        job = message[1]
        if job in cancelled:
            cancelled.discard(job)
            continue

        def cancel(job=job) -> bool:
            while conn.poll():
                request = conn.recv()
                if request[0] == "cancel":
                    cancelled.add(request[1])
            return job in cancelled

        try:
            if message[0] == "compare":
                result = _compare_job(conn, job, *message[2:], cancel)
            elif message[0] == "map":
                result = _map_job(conn, job, *message[2:], cancel, mechanisms)
            else:
                raise HybridvizError(f"unknown job {message[0]!r}")
            conn.send(("done", job, result))
        except HybridvizError as exc:
            conn.send(("error", job, str(exc)))
        except Exception as exc:  # noqa: BLE001 - a bug in one job must not end the process
            conn.send(("error", job, f"the computation failed ({type(exc).__name__}: {exc}); this is a bug in "
                                     "hybridviz, please report it"))
        cancelled.discard(job)


def _compare_job(conn, job: int, scene: Scene, settings: Settings | None, duration: float | None, cancel):
    last = [0.0]
    deadline = time.monotonic() + COMPARE_TIME_LIMIT
    late = [False]

    def stop() -> bool:
        late[0] = time.monotonic() > deadline
        return late[0] or cancel()

    def progress(fraction: float, mode: str) -> None:
        now = time.monotonic()
        if now - last[0] >= PROGRESS_INTERVAL:
            last[0] = now
            conn.send(("progress", job, fraction, mode))

    result = compare(scene, settings=settings, duration=duration, on_progress=progress, cancel=stop)
    if late[0]:
        raise HybridvizError(f"the comparison was stopped after {COMPARE_TIME_LIMIT:g} s of the server's time; "
                             "a shorter task (task.duration in the scene file) runs in time")
    return result


def _map_job(conn, job: int, scene: Scene, q: np.ndarray, settings: Settings, cell: float, max_samples: int,
             time_limit: float, cancel, mechanisms: dict):
    from hybridviz.feasibility import feasibility_map
    from hybridviz.mechanism import Mechanism

    key = pickle.dumps(scene)
    mechanism = mechanisms.get(key)
    if mechanism is None:
        mechanisms.clear()  # one scene at a time is enough: a tab's map follows its scene
        mechanism = mechanisms[key] = Mechanism(scene)
    batch: list = []
    last = [time.monotonic()]

    def progress(p) -> None:
        batch.append((p.sample.position, p.sample.value))
        now = time.monotonic()
        if now - last[0] >= PROGRESS_INTERVAL:
            last[0] = now
            conn.send(("progress", job, p.fraction, _samples(batch)))
            batch.clear()

    result = feasibility_map(mechanism, q, settings, cell=cell, max_samples=max_samples, time_limit=time_limit,
                             on_progress=progress, cancel=cancel)
    positions, values = _samples([(s.position, s.value) for s in result.samples])
    return positions, values, result.current, result.complete, result.stopped, result.cell


def _samples(pairs) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([p for p, _ in pairs], dtype=float).reshape(-1, 2),
            np.array([v for _, v in pairs], dtype=float))
