"""The load test: a class of simulated students against a live server, all on 127.0.0.1.

``python app.py load --clients 30 --duration 60`` starts the app's server and, in a second process,
students speaking viser's websocket protocol that drag, toggle, press buttons and play the simulation;
it reports latencies, real time and every worker frame (docs/performance.md). Every loop is bounded by
the duration, and every process is ended before the command returns.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import multiprocessing as mp
import os
import resource
import sys
import threading
import time

import numpy as np

from hybridviz.errors import HybridvizError
from hybridviz.ui import protocol
from hybridviz.ui.protocol import HOST, decode as _decode, encode as _encode
from hybridviz.sim.pool import LAG_LIMIT, WARMUP, WORKER_NICE

DRAG_HZ = 20.0  # viser sends about one drag update every 50 ms
STUDENTS_NICE = 10  # the simulated students run below the server (a class's browsers are not on its machine)
MAX_CLIENTS = 100
MAX_DURATION = 600.0
CAPACITY_LIMIT = 256  # the capacity probe tries up to 8 simulations a student, at most this many
DRAIN_TIMEOUT = 60.0  # [s] the probe waits at most this for the class's simulations to be closed
BUILD_TIMEOUT = 60.0  # [s] the class starts at the latest this long after its students connect
LAG_PROBE = 0.005  # [s] the period of the students' event-loop lag probe (_loop_lag)
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100  # /proc/stat's unit: 1/s
LOOP_STALL = 0.05  # [s] a lag of the students' event loop this long is dated in the report (a stall of
# the machine shows there and in the simulations' losses of real time at the same moment)
ANSWER_TYPES = frozenset({"SceneNodeUpdateMessage", "NotificationShowMessage"})
"""What answers a drag or a toggle: its redraw's scene-node updates (``drawing.set_props``: the dr
arrows, the twist inset, the ghosts), which a streamed simulation frame never sends (it poses the arm's
frames with SetPosition/SetOrientation and updates the status and the plots), or a notification saying
why it was not applied. So a playing tab's frames never pass for a drag's answer."""


# --------------------------------------------------------------------------------------------------
# The capacity probe (the app's own worker processes, simulations only)


PROBE_RETRIES = 2  # a try that lost real time at a stall of the host is run again this many times
STALL = 0.05  # [s] a worker frame whose wall time exceeds its CPU time by this much waited for its core


def probe_capacity(pool, scene_id: str, seconds: float, limit: int) -> dict:
    """Return the largest number of simultaneous simulations (up to `limit`) that all keep real time.

    Runs them in the app's pool (``hybridviz.sim.pool.SimPool``, the processes that step the tabs'
    simulations), paced as a playing tab's. Doubling from 1 until one falls behind, then bisection;
    each try runs `seconds`. Each try also reads the workers' own frame logs: their busy fraction
    (CPU over the try's wall time: above 1 the work does not fit) and their stalls (frames that took
    STALL longer than their CPU: the worker waited for its core, the host's or another process's
    doing, not the simulations'). A try that lost real time at a stall is run again, up to
    PROBE_RETRIES times, so that one pause of the machine does not decide the figure; the report
    says how many stalls each try saw, and what the CPU alone would allow (``by_cpu``).
    """
    from hybridviz.scene import load_scene

    scene = load_scene(scene_id)
    tries = {}

    def run(k: int) -> dict:
        sims = [pool.create(scene) for _ in range(k)]
        try:
            t0 = time.perf_counter()
            for sim in sims:
                sim.play(1.0)
            time.sleep(seconds)
            # The runs' pacing from their last frames, read without a round trip per simulation: a
            # worker far behind serves little between its frames, and k pauses in turn (one answer a
            # frame) took longer than a request may (REQUEST_TIMEOUT), failing the whole load run.
            infos = [dict(sim.info) if sim.info else {"max_lag": float("inf"), "cpu_per_step_us": float("nan")}
                     for sim in sims]
            logs = pool.frame_logs(t0)
        finally:
            for sim in sims:
                sim.close()
        frames = [log["frames"] for log in logs if log is not None and len(log["frames"])]
        rows = np.vstack(frames) if frames else np.zeros((0, 6))
        busy = float(rows[:, 2].sum()) / (seconds * max(len(logs), 1))
        stalls = int(np.count_nonzero(rows[:, 1] - rows[:, 2] > STALL))
        return {"all_kept_real_time": all(r["max_lag"] <= LAG_LIMIT for r in infos),
                "worst_max_lag_s": max(r["max_lag"] for r in infos),
                "cpu_per_step_us": float(np.median([r["cpu_per_step_us"] for r in infos])),
                "worker_busy_fraction": busy, "worker_stalls": stalls}

    def ok(k: int) -> bool:
        if k not in tries:
            res, runs = run(k), 1
            while not res["all_kept_real_time"] and res["worker_stalls"] and runs <= PROBE_RETRIES:
                res, runs = run(k), runs + 1  # lost at a stall of the machine: once more
            tries[k] = {**res, "runs": runs}
        return tries[k]["all_kept_real_time"]

    good, bad, k = 0, None, 1
    while k <= limit:
        if ok(k):
            good, k = k, k * 2
        else:
            bad = k
            break
    if bad is None and good < limit:
        if ok(limit):
            good = limit
        else:
            bad = limit
    if bad is not None:
        while bad - good > 1:
            mid = (good + bad) // 2
            if ok(mid):
                good = mid
            else:
                bad = mid
    # What the workers' CPU alone allows: the simulations of the largest try that fitted in its
    # workers' time (busy fraction under 1), scaled to a whole worker.
    fitted = [(k, t) for k, t in tries.items() if t["worker_busy_fraction"] < 1.0]
    k_fit, t_fit = max(fitted, default=(0, None))
    by_cpu = int(k_fit / t_fit["worker_busy_fraction"]) if t_fit and t_fit["worker_busy_fraction"] > 0 else None
    return {"largest_real_time": good, "limit": limit, "seconds_per_try": seconds,
            "by_cpu": by_cpu, "stalls": sum(t["worker_stalls"] for t in tries.values()),
            "tries": {str(k): v for k, v in sorted(tries.items())}}


# --------------------------------------------------------------------------------------------------
# Simulated students (one asyncio process, speaking viser's websocket protocol)


def _track(messages: list[dict], ui: dict) -> None:
    """Keep what a student needs from its session's messages: gizmo, checkboxes and their values,
    buttons (they may be rebuilt, with new names, when the session rebuilds a view)."""
    gizmo = ui["gizmo"]
    for m in messages:
        kind = m["type"]
        if kind == "TransformControlsMessage":
            gizmo["name"], gizmo["owner"] = m["name"], m.get("owner", "")
            gizmo["built"] += 1
        elif kind == "SetPositionMessage" and m["name"] == gizmo["name"]:
            gizmo["position"] = tuple(m["position"])
        elif kind == "SetOrientationMessage" and m["name"] == gizmo["name"]:
            gizmo["wxyz"] = tuple(m["wxyz"])
        elif kind == "GuiCheckboxMessage":
            ui["checkboxes"][m["props"]["label"]] = [m["uuid"], bool(m["value"])]
        elif kind == "GuiUpdateMessage" and "value" in m.get("updates", {}):
            for box in ui["checkboxes"].values():  # Reset ticks the scene's own choice again
                if box[0] == m["uuid"]:
                    box[1] = bool(m["updates"]["value"])
        elif kind == "GuiButtonMessage":
            ui["buttons"][m["props"]["label"]] = m["uuid"]
        elif kind == "GuiButtonGroupMessage":
            ui["groups"][m["props"]["label"]] = (m["uuid"], tuple(m["props"]["options"]))


async def _student(index: int, port: int, seconds: float, start, play: bool, out: dict) -> None:
    """One student: connect, find the gizmo and toggles, then (from the class's start, `start`: an
    awaitable of the wall time) drag, toggle and apply until the end."""
    vm = protocol.messages()

    rec = {"index": index, "drag_latency_s": [], "toggle_latency_s": [], "button_latency_s": [],
           "drags_sent": 0, "ticks_skipped": 0, "unanswered": 0, "played": False, "errors": [],
           "notifications": {}}
    out[index] = rec
    ui = {"gizmo": {"name": None, "owner": "", "position": None, "wxyz": (1.0, 0.0, 0.0, 0.0), "built": 0},
          "checkboxes": {}, "buttons": {}, "groups": {}}
    try:
        async with protocol.connect(port, 30) as ws:
            # As the browser does: the server builds the session after the first camera message.
            await ws.send(_encode(protocol.camera_message()))
            deadline = time.time() + BUILD_TIMEOUT
            quiet_since = None
            while time.time() < deadline:  # until the session has been built and has gone quiet
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.3)
                except asyncio.TimeoutError:
                    if ui["gizmo"]["position"] is not None and ui["checkboxes"]:
                        quiet_since = quiet_since or time.time()
                        if time.time() - quiet_since > 0.5:
                            break
                    continue
                quiet_since = None
                _track(_decode(frame), ui)
            if ui["gizmo"]["position"] is None:
                raise HybridvizError("the session never sent its gizmo")
            start_at = await asyncio.shield(start)
            await _drive(ws, vm, ui, seconds, start_at, play, rec, index)
    except Exception as exc:  # recorded, not raised: one student's failure must not hide the others
        rec["errors"].append(f"{type(exc).__name__}: {exc}")


async def _drive(ws, vm, ui, seconds, start_at, play, rec, index) -> None:
    """Drag at DRAG_HZ (stop-and-wait), tick a toggle every 3 s, apply and reset every 10 s."""
    answered = asyncio.Event()
    answered.set()
    pending = {"t": None, "kind": None}

    async def reader():
        async for frame in ws:
            received = time.perf_counter()  # before this frame's decoding, which is the student's own work
            messages = _decode(frame)
            _track(messages, ui)
            if pending["t"] is None:
                continue
            kinds = {m["type"] for m in messages}
            for m in messages:
                if m["type"] == "NotificationShowMessage":
                    title = m.get("props", {}).get("title", "?")
                    rec["notifications"][title] = rec["notifications"].get(title, 0) + 1
            # A drag or a toggle is answered by its redraw or a notification (ANSWER_TYPES); a button
            # by whatever the session sends (Play may change only the status line).
            if kinds & ANSWER_TYPES or (pending["kind"] == "button" and kinds):
                rec[f"{pending['kind']}_latency_s"].append(received - pending["t"])
                pending["t"] = None
                answered.set()

    async def send(message, kind):
        if not answered.is_set():
            try:
                await asyncio.wait_for(answered.wait(), 2.0)
            except asyncio.TimeoutError:
                rec["unanswered"] += 1
                pending["t"] = None
                answered.set()
        answered.clear()
        pending["t"], pending["kind"] = time.perf_counter(), kind
        await ws.send(_encode(message))

    task = asyncio.create_task(reader())
    try:
        while time.time() < start_at:
            await asyncio.sleep(0.01)
        t0 = time.perf_counter()
        gizmo, checkboxes, buttons = ui["gizmo"], ui["checkboxes"], ui["buttons"]
        x0, y0, z0 = gizmo["position"]
        rng = np.random.default_rng(index)
        phase = rng.uniform(0.0, 2.0 * math.pi)
        toggle = [label for label in ("x", "y", "phi") if label in checkboxes][:1]
        next_toggle = min(3.0, 0.3 * seconds) + rng.uniform(0, 1)
        next_apply = min(10.0, 0.6 * seconds) + rng.uniform(0, 1)
        run = ui["groups"].get("Run")
        if play and run is not None and "Play" in run[1]:
            await send(vm.GuiUpdateMessage(uuid=run[0], updates={"value": "Play"}), "button")
            rec["played"] = True
        tick, period = 0, 1.0 / DRAG_HZ
        await ws.send(_encode(vm.TransformControlsDragStartMessage(name=gizmo["name"], owner=gizmo["owner"])))
        while True:
            now = time.perf_counter() - t0
            if now >= seconds:
                break
            if now >= next_toggle and toggle:
                uuid, value = checkboxes[toggle[0]]
                checkboxes[toggle[0]][1] = not value
                await send(vm.GuiUpdateMessage(uuid=uuid, updates={"value": not value}), "toggle")
                next_toggle += 3.0
            elif now >= next_apply and "Apply motion" in buttons and "Reset arm" in buttons:
                # The student lets go of the gizmo to press the buttons, and grabs it again after: Reset
                # rebuilds the gizmo, and viser routes the updates of a drag that is still open to the
                # gizmo it started on (removed), so without this every later drag would change nothing.
                await ws.send(_encode(vm.TransformControlsDragEndMessage(name=gizmo["name"], owner=gizmo["owner"])))
                await send(vm.GuiUpdateMessage(uuid=buttons["Apply motion"], updates={"value": True}), "button")
                built = gizmo["built"]
                await send(vm.GuiUpdateMessage(uuid=buttons["Reset arm"], updates={"value": True}), "button")
                next_apply += 10.0
                run = ui["groups"].get("Run")
                if rec["played"] and run is not None:  # Reset rebuilds the Simulation folder: play again
                    await send(vm.GuiUpdateMessage(uuid=run[0], updates={"value": "Play"}), "button")
                for _ in range(200):  # the new gizmo is on the page (at most 2 s)
                    if gizmo["built"] > built:
                        break
                    await asyncio.sleep(0.01)
                await ws.send(_encode(vm.TransformControlsDragStartMessage(name=gizmo["name"], owner=gizmo["owner"])))
            elif answered.is_set():
                a = phase + 2.0 * math.pi * 0.25 * now  # a slow circle, 4 s a turn, 5 cm radius
                position = (x0 + 0.05 * math.cos(a), y0 + 0.05 * math.sin(a), z0)
                await send(vm.TransformControlsUpdateMessage(name=gizmo["name"], wxyz=gizmo["wxyz"],
                                                            position=position, owner=gizmo["owner"]), "drag")
                rec["drags_sent"] += 1
            else:
                rec["ticks_skipped"] += 1
            tick += 1
            await asyncio.sleep(max(0.0, t0 + tick * period - time.perf_counter()))
        await ws.send(_encode(vm.TransformControlsDragEndMessage(name=gizmo["name"], owner=gizmo["owner"])))
        await asyncio.sleep(0.2)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def _students_process(port: int, clients: int, seconds: float, play: bool, conn) -> None:
    """Run every student in one asyncio loop; send back their records and this process's CPU time.

    The class's clock starts when the server says (the wall time it sends once every session is
    built): a class of 30 took longer to build than a fixed head start gave it, and the late builds
    ran on the server's core during the first seconds of the class, counted as drag latency.

    The students run where the server does (a spawned process inherits its cores) and below it
    (STUDENTS_NICE): a class's browsers take no time from the simulations' core, and here they take
    only what the server leaves of its own.
    """
    try:
        os.nice(STUDENTS_NICE)
    except OSError:
        pass

    async def main():
        out, lags, stalls = {}, [], []
        start = asyncio.get_running_loop().run_in_executor(None, lambda: conn.recv()["start_at"])

        async def lag_probe():
            start_at = await asyncio.shield(start)
            await _loop_lag(start_at, start_at + seconds, lags, stalls)

        probe = asyncio.create_task(lag_probe())
        await asyncio.gather(*(_student(i, port, seconds, start, play, out) for i in range(clients)))
        probe.cancel()
        await asyncio.gather(probe, return_exceptions=True)
        return out, lags, stalls

    out, lags, stalls = asyncio.run(main())
    usage = resource.getrusage(resource.RUSAGE_SELF)
    conn.send({"students": [out[i] for i in sorted(out)], "cpu_s": usage.ru_utime + usage.ru_stime,
               "loop_lag_s": lags, "loop_stalls_at_s": stalls})


async def _loop_lag(start: float, end: float, lags: list, stalls: list) -> None:
    """Record how late the students' event loop wakes a LAG_PROBE timer between wall times start and
    end: every latency a student measures includes up to that much of this process's own delay (its
    turn on a core, the other students' frames decoded first), which a class's browsers, each on its
    own machine, do not add. A lag of LOOP_STALL or more is also dated (s after start, at its end)."""
    while time.time() < start:
        await asyncio.sleep(0.05)
    while time.time() < end:
        t = time.perf_counter()
        await asyncio.sleep(LAG_PROBE)
        lag = time.perf_counter() - t - LAG_PROBE
        lags.append(lag)
        if lag >= LOOP_STALL:
            stalls.append(time.time() - start)


# --------------------------------------------------------------------------------------------------
# The command


def _thread_cpu() -> dict[str, float]:
    """CPU time so far [s] of each live thread of this process, by name (threads of one name summed):
    where the server's core goes (the drag thread, the motion thread, the frame drawer, viser's event
    loop, the session builds)."""
    out: dict[str, float] = {}
    for thread in threading.enumerate():
        try:
            seconds = time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
        except (AttributeError, OSError, TypeError):  # not on this platform, or the thread has ended
            continue
        name = thread.name.split("-")[0] if thread.name.startswith("Thread-") else thread.name
        name = "ThreadPoolExecutor" if name.startswith("ThreadPoolExecutor") else name.rstrip("_0123456789")
        out[name] = out.get(name, 0.0) + seconds
    return out


def _cpu_by_thread(before: dict[str, float], after: dict[str, float], top: int = 8) -> list:
    """[name, CPU seconds between `before` and `after`] of the busiest thread names, busiest first."""
    spent = {name: after[name] - before.get(name, 0.0) for name in after}
    return [[name, seconds] for name, seconds in sorted(spent.items(), key=lambda kv: -kv[1])[:top] if seconds > 0]


def _stats(values) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"n": 0, "median_ms": None, "p95_ms": None, "max_ms": None}
    return {"n": int(a.size), "median_ms": float(np.median(a) * 1e3),
            "p95_ms": float(np.percentile(a, 95) * 1e3), "max_ms": float(a.max() * 1e3)}


class _AppSimulationWatch:
    """Follow the app's own simulations (each session's Simulation folder) against the wall clock.

    A run is one Play of one simulation. Where the app steps it in a worker process, the worker's own
    pacing figures are used (its lag behind the wall clock, measured where it is stepped); in the
    thread fallback, the wall time since it started playing minus the simulated time since then.
    """

    def __init__(self, start: float):
        self.runs = {}  # key -> {"wall", "simulated", "max_lag", "cpu", "lost_at"}
        self.start = start  # perf_counter s at the start of the class's clock (lost_at counts from it)

    def sample(self, sessions) -> None:
        now = time.perf_counter()
        for session in sessions:
            panel = getattr(session, "simulation", None)
            sim = getattr(panel, "sim", None)
            if sim is None or not getattr(panel, "playing", False):
                continue
            info = getattr(sim, "info", None)
            if hasattr(sim, "play"):
                if info is not None:
                    run = self.runs.setdefault((id(sim), info["run"]), {"lost_at": None})
                    run.update(wall=info["wall"], simulated=info["simulated"], max_lag=info["max_lag"],
                               cpu=info["cpu_per_step_us"])
                    self._date_loss(run, now)
                continue
            t = sim.t
            run = self.runs.get(id(sim))
            if run is None or t < run["t0"] + run["simulated"] - 1e-9:  # new, or reset and played again
                self.runs[id(sim)] = {"wall0": now, "t0": t, "wall": 0.0, "simulated": 0.0, "max_lag": 0.0,
                                      "cpu": None, "lost_at": None}
                continue
            run["wall"], run["simulated"] = now - run["wall0"], t - run["t0"]
            if run["wall"] > WARMUP:
                run["max_lag"] = max(run["max_lag"], run["wall"] - run["simulated"])
                self._date_loss(run, now)

    def _date_loss(self, run: dict, now: float) -> None:
        """Date the run's loss of real time (s into the class) at the first sample past LAG_LIMIT."""
        if run["lost_at"] is None and run["max_lag"] > LAG_LIMIT:
            run["lost_at"] = now - self.start

    def results(self) -> list[dict]:
        return [{"simulated_s": r["simulated"], "wall_s": r["wall"],
                 "real_time_fraction": r["simulated"] / max(r["wall"], 1e-9), "max_lag_s": r["max_lag"],
                 "cpu_per_step_us": r["cpu"], "kept_real_time": bool(r["max_lag"] <= LAG_LIMIT),
                 "lost_real_time_at_s": r["lost_at"]}
                for r in self.runs.values() if r["wall"] > WARMUP]


def _losses(times: list[float], window: float = 1.0) -> list[list]:
    """Times (s into the class run) grouped as [start of the window, how many] for each stretch of
    `window` seconds with some: when runs lost real time (many runs in one window is one stall of the
    worker that steps them all, not as many slow simulations), or when the students' loop stalled."""
    out: list[list] = []
    for t in sorted(times):
        if out and t - out[-1][0] < window:
            out[-1][1] += 1
        else:
            out.append([t, 1])
    return out


def _class_run(app, clients: int, seconds: float, scene_id: str, simulations: str) -> dict:
    """Run `clients` students for `seconds` against `app`.

    simulations: ``"none"``, or ``"app"``: each student presses Play in its tab's Simulation folder,
    and the app runs it where it runs every tab's (its worker processes, or threads without them).
    """
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    before = set(app.sessions)  # the tabs of an earlier run, perhaps still closing
    proc = ctx.Process(target=_students_process,
                       args=(app.port, clients, seconds, simulations == "app", child), daemon=True)
    cpu0 = time.process_time()
    threads0 = None  # each server thread's CPU at the start of the class's clock
    proc.start()
    try:
        # The students connect first (the server builds a session for each); the clock of dragging
        # and simulating starts for everyone at once, when every session is built (or BUILD_TIMEOUT).
        built_by = time.time() + BUILD_TIMEOUT
        while time.time() < built_by and proc.is_alive():
            new = set(app.sessions) - before
            if len(new) >= clients and app.session_count() == len(app.sessions):
                break
            time.sleep(0.1)
        start_at = time.time() + 1.0 + 0.02 * clients  # the last students see their page go quiet
        parent.send({"start_at": start_at})
        watch = _AppSimulationWatch(time.perf_counter() + start_at - time.time())
        seen = {}  # every session seen: a session leaves app.sessions when its student disconnects
        deadline = start_at + seconds + 90.0
        steal = []  # (s into the run, each CPU's steal time so far [s])
        while not parent.poll(0.1):
            for session in list(app.sessions.values()):
                seen[id(session)] = session
            now = time.time()
            if start_at < now < start_at + seconds:
                if threads0 is None:
                    threads0, cpu_at_start = _thread_cpu(), time.process_time()
                threads1, cpu_at_end = _thread_cpu(), time.process_time()
                steal.append((now - start_at, _steal_seconds()))
                if simulations == "app":
                    watch.sample(list(seen.values()))
            if time.time() > deadline or not proc.is_alive():
                raise HybridvizError("the simulated students did not finish in time")
        students = parent.recv()
        server_cpu = time.process_time() - cpu0
        sims = watch.results()
        proc.join(timeout=10.0)
    finally:
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)
    records = students["students"]
    drag = [t for s in records for t in s["drag_latency_s"]]
    errors = [f"student {s['index']}: {e}" for s in records for e in s["errors"]]
    kept = sum(r["kept_real_time"] for r in sims)
    # Round trips to the simulation worker made holding a tab's lock: that tab's drags waited on them.
    waits = [w for s in seen.values() for w in getattr(s, "worker_waits_locked", [])]
    out = {
        "clients": clients, "seconds": seconds, "simulations_run_by": simulations,
        "simulations_in": ("worker processes" if app.sim_pool is not None else "server threads")
        if simulations == "app" else None,
        "drags_dropped_by_server": sum(getattr(s, "drags_dropped", 0) for s in seen.values()),
        "worker_waits_under_lock": {"count": len(waits), "seconds": sum(w[1] for w in waits),
                                    "max_s": max((w[1] for w in waits), default=0.0),
                                    "requests": sorted({w[0] for w in waits})},
        "sessions_seen_by_server": len(seen), "students_pressed_play": sum(s["played"] for s in records),
        "drag_latency": _stats(drag),
        "toggle_latency": _stats([t for s in records for t in s["toggle_latency_s"]]),
        "button_latency": _stats([t for s in records for t in s["button_latency_s"]]),
        "server_refresh": _stats([t for s in seen.values() for t in s.timings]),
        "drags_sent": sum(s["drags_sent"] for s in records),
        "drag_ticks_skipped": sum(s["ticks_skipped"] for s in records),
        "unanswered": sum(s["unanswered"] for s in records),
        "notifications": {k: sum(s["notifications"].get(k, 0) for s in records)
                          for k in sorted({k for s in records for k in s["notifications"]})},
        "cpu_seconds": {"server_process": server_cpu, "students_process": students["cpu_s"],
                        "server_while_students_worked": cpu_at_end - cpu_at_start if threads0 else None,
                        "server_threads": _cpu_by_thread(threads0, threads1) if threads0 else []},
        "students_loop_lag": _stats(students["loop_lag_s"]),
        "students_loop_stalls_at": _losses(students["loop_stalls_at_s"]),
        "errors": errors[:20], "error_count": len(errors),
        "simulations": len(sims), "simulations_kept_real_time": kept,
        "every_simulation_kept_real_time": bool(sims) and kept == len(sims),
        "simulation_worst_max_lag_s": max((r["max_lag_s"] for r in sims), default=0.0),
        "simulation_min_real_time_fraction": min((r["real_time_fraction"] for r in sims), default=1.0),
    }
    per_step = [r["cpu_per_step_us"] for r in sims if r["cpu_per_step_us"] is not None]
    out["simulation_cpu_per_step_us"] = float(np.median(per_step)) if per_step else None
    out["simulations_lost_real_time_at"] = _losses([r["lost_real_time_at_s"] for r in sims
                                                    if r["lost_real_time_at_s"] is not None])
    losses = [t for t, _ in out["simulations_lost_real_time_at"]]
    logs = app.sim_pool.frame_logs(watch.start) if simulations == "app" and app.sim_pool is not None else []
    out["worker_frames"] = _frames_report(logs, watch.start, seconds, losses)
    out["steal"] = _steal_report(steal, losses)
    return out


def _frames_report(logs: list, start: float, seconds: float, losses: list[float]) -> dict:
    """Every frame the workers stepped in the run (their own logs, ``simpool.FrameLog``): wall time,
    CPU per control step, late starts (and the requests served before each); the slowest frames; the
    garbage collector's pauses; and the slowest frame in the second before each loss of real time (s
    into the run).

    A frame's slowdown is its CPU per control step over the run's median: the same work (a lock-step
    costs about the same at every step) taking that many times as long.
    """
    parts = [np.column_stack((np.full(len(log["frames"]), w), log["frames"]))
             for w, log in enumerate(logs) if log is not None and len(log["frames"])]
    rows = np.vstack(parts) if parts else np.zeros((0, 7))
    rows = rows[(rows[:, 1] >= start) & (rows[:, 1] < start + seconds)]
    pauses = [p for log in logs if log is not None for p in log["gc_pauses"]
              if start <= p[0] < start + seconds]
    if not len(rows):
        return {"n": 0, "wall": _stats([]), "late": _stats([]), "serving": _stats([]), "cpu_per_step_us": None,
                "slowest": [], "gc_pauses": {"n": len(pauses), "max_ms": None},
                "before_losses": [{"at_s": t, "frame": None} for t in losses]}
    worker, at, wall, cpu, steps, late, serving = rows.T
    per_step = cpu / np.maximum(steps, 1.0)
    median = float(np.median(per_step))

    def frame(i: int) -> dict:
        return {"worker": int(worker[i]), "at_s": float(at[i] - start), "wall_ms": float(wall[i] * 1e3),
                "cpu_ms": float(cpu[i] * 1e3), "steps": int(steps[i]),
                "cpu_per_step_us": float(per_step[i] * 1e6),
                "slowdown": float(per_step[i] / median) if median > 0 else None,
                "late_ms": float(late[i] * 1e3), "serving_ms": float(serving[i] * 1e3)}

    def worst_before(t: float) -> dict | None:
        near = np.flatnonzero((at - start <= t) & (at - start >= t - 1.0))
        return frame(int(near[np.argmax(wall[near])])) if len(near) else None

    return {"n": int(len(rows)), "wall": _stats(wall), "late": _stats(late), "serving": _stats(serving),
            "cpu_per_step_us": {"median": median * 1e6, "p99": float(np.percentile(per_step, 99) * 1e6),
                                "max": float(per_step.max() * 1e6)},
            "slowest": [frame(int(i)) for i in np.argsort(-wall, kind="stable")[:5]],
            "gc_pauses": {"n": len(pauses), "max_ms": max((p[1] * 1e3 for p in pauses), default=None)},
            "before_losses": [{"at_s": t, "frame": worst_before(t)} for t in losses]}


def _frame_text(f: dict) -> str:
    return (f"{f['at_s']:.1f} s: {f['wall_ms']:.0f} ms (CPU {f['cpu_ms']:.0f} ms for {f['steps']} steps, "
            f"{f['cpu_per_step_us']:.0f} us a step, {f['slowdown']:.1f}x the median; began "
            f"{f['late_ms']:.0f} ms late, after {f['serving_ms']:.0f} ms serving requests)")


def _steal_seconds() -> dict[int, float]:
    """Each CPU's steal time so far [s] from /proc/stat: time the hypervisor gave this virtual CPU's
    turn to something else (empty where the kernel does not say)."""
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    fields = line.split()
                    out[int(fields[0][3:])] = int(fields[8]) / _CLOCK_TICKS
    except (OSError, IndexError, ValueError):
        return {}
    return out


def _steal_report(samples: list, losses: list[float]) -> dict:
    """Steal time per CPU over the run, its worst second, and in the second before each loss of real
    time (when the host stalls this machine, the simulations' losses come with steal on its cores)."""
    if len(samples) < 2 or not samples[0][1]:
        return {"cpus": {}, "worst_second": None, "before_losses": []}
    t = np.array([when for when, _ in samples])
    cpus = sorted(samples[0][1])
    total = {c: samples[-1][1].get(c, 0.0) - samples[0][1].get(c, 0.0) for c in cpus}

    def window(c: int, end: float) -> float:  # steal of CPU c in the second before `end`
        i, j = np.searchsorted(t, end - 1.0), np.searchsorted(t, end, side="right") - 1
        return samples[j][1].get(c, 0.0) - samples[min(i, j)][1].get(c, 0.0) if j >= 0 else 0.0

    worst = max(((window(c, end), c, end) for c in cpus for end in t), default=None)
    return {"cpus": total,
            "worst_second": {"cpu": worst[1], "steal_s": worst[0], "at_s": float(worst[2])} if worst else None,
            "before_losses": [{"at_s": at, "steal_s": {c: window(c, at + 0.2) for c in cpus}} for at in losses]}


def load_test(clients: int, seconds: float, scene_id: str = "jig_hand", probe: bool = True) -> dict:
    """Run the load test and return its figures (see the module docstring).

    Runs of the class: dragging only (a third of the duration, to separate the costs), then dragging
    while every student plays the app's own simulation (the whole duration); then the capacity probe
    on the app's simulation workers.
    """
    from hybridviz.sim import compiled
    from hybridviz.ui.server import App

    app = None
    runs = {}
    try:
        app = App(host=HOST, port=0, scene=scene_id, pin_cores=True)
        workers = app.sim_pool.workers if app.sim_pool is not None else 0
        runs["drag_only"] = _class_run(app, clients, max(1.0, seconds / 3.0), scene_id, "none")
        runs["drag_and_app_simulations"] = _class_run(app, clients, seconds, scene_id, "app")
        main = runs["drag_and_app_simulations"]
        p95 = main["drag_latency"]["p95_ms"]
        report = {
            "command": f"python app.py load --clients {clients} --duration {seconds:g}",
            "host": HOST, "scene": scene_id, "clients": clients, "seconds": seconds, "workers": workers,
            "worker_nice": WORKER_NICE, "lag_limit_s": LAG_LIMIT, "lockstep_loops": compiled.loops(), "runs": runs,
            "server_cores": sorted(app.server_cores) if app.server_cores else None,
            "worker_cores": ([sorted(c) if c else None for c in app.sim_pool.worker_cores]
                             if app.sim_pool is not None else []),
            "targets": {"run": "drag_and_app_simulations",
                        "p95_drag_latency_below_50_ms": bool(p95 is not None and p95 < 50.0),
                        "every_simulation_kept_real_time": main["every_simulation_kept_real_time"]},
            "error_count": sum(r["error_count"] for r in runs.values()),
        }
        if probe and app.sim_pool is not None:
            try_seconds = 3.0 if seconds >= 20 else 1.5
            limit = max(8 * clients, 8) if seconds >= 20 else max(clients, 4)
            # The class's tabs close after their students leave, and their simulations with them; a
            # worker far behind takes a while to serve the closes. Until then it still steps them,
            # and the probe measured the class, not itself (its 1 or 2 "simultaneous simulations").
            waited, left = _wait_for_no_simulations(app, DRAIN_TIMEOUT)
            report["capacity"] = probe_capacity(app.sim_pool, scene_id, try_seconds, min(limit, CAPACITY_LIMIT))
            report["capacity"].update(waited_for_the_class_s=waited, class_simulations_left=left)
        return report
    finally:
        if app is not None:
            app.stop()


def _wait_for_no_simulations(app, timeout: float) -> tuple[float, int]:
    """Wait (at most `timeout` s) until the app has no session and its workers no simulation; return
    (seconds waited, simulations the workers still held)."""
    t0 = time.perf_counter()
    while True:
        left = app.sim_pool.worker_simulation_count() if app.sim_pool is not None else 0
        if (left == 0 and app.session_count() == 0) or time.perf_counter() - t0 > timeout:
            return time.perf_counter() - t0, left
        time.sleep(0.2)


_TITLES = {"drag_only": "dragging only",
           "drag_and_app_simulations": "dragging, every student playing the app's simulation"}


def format_report(r: dict) -> str:
    def ms(s):
        if not s["n"]:
            return "none"
        return f"median {s['median_ms']:.1f} ms, p95 {s['p95_ms']:.1f} ms, max {s['max_ms']:.1f} ms (n = {s['n']})"

    def cores(c):
        return "any core" if not c else "core " + ",".join(map(str, c))

    placement = (f"; the server (and the students, at nice {STUDENTS_NICE}) on {cores(r['server_cores'])}, "
                 f"the worker(s) on {'; '.join(cores(c) for c in r['worker_cores'])}" if r["worker_cores"] else "")
    lines = [f"hybridviz load: {r['clients']} simulated students on {r['host']}, scene {r['scene']} "
             f"({r['workers']} simulation worker process(es) at nice {r['worker_nice']}{placement}; "
             f"lock-step {r.get('lockstep_loops', 'none')}; "
             f"a simulation keeps real time while it stays within {r['lag_limit_s'] * 1e3:.0f} ms of the wall "
             f"clock)"]
    for key, p in r["runs"].items():
        lines += [
            f"{_TITLES[key]}: {p['clients']} students for {p['seconds']:g} s "
            f"(server saw {p['sessions_seen_by_server']} sessions)",
            f"  drag refresh latency (send -> redraw received): {ms(p['drag_latency'])}",
            f"  server refresh (event -> end of atomic):         {ms(p['server_refresh'])}",
            f"  toggle latency: {ms(p['toggle_latency'])}",
            f"  apply/reset/play latency: {ms(p['button_latency'])}",
            f"  drag updates sent: {p['drags_sent']} (20 Hz ticks skipped waiting for a redraw: "
            f"{p['drag_ticks_skipped']}; unanswered after 2 s: {p['unanswered']}; stale updates dropped by "
            f"the server: {p['drags_dropped_by_server']})",
            *(["  notifications: " + ", ".join(f"{k} x{v}" for k, v in p["notifications"].items())]
              if p["notifications"] else []),
            *([_waits_line(p["worker_waits_under_lock"])] if "worker_waits_under_lock" in p else []),
            f"  CPU: server process {p['cpu_seconds']['server_process']:.1f} s (from the students' start, "
            f"{p['cpu_seconds']['server_while_students_worked'] or 0.0:.1f} s of it in the {p['seconds']:g} s "
            f"they worked), students process {p['cpu_seconds']['students_process']:.1f} s",
            "  server CPU by thread while they worked: " + ", ".join(
                f"{name} {seconds:.2f} s" for name, seconds in p["cpu_seconds"]["server_threads"]),
            f"  students' own event-loop lag (in every latency above): {ms(p['students_loop_lag'])}",
        ]
        if p["students_loop_stalls_at"]:
            lines.append(f"  students' event loop {LOOP_STALL * 1e3:.0f} ms late or more, by when (s into the "
                         "run: times): " + ", ".join(f"{t:.1f}: {n}" for t, n in p["students_loop_stalls_at"]))
        if p["simulations_run_by"] != "none":
            cpu = p["simulation_cpu_per_step_us"]
            lines.append(
                f"  simulations (in {p['simulations_in']}): {p['simulations_kept_real_time']} of "
                f"{p['simulations']} runs kept real time (worst lag "
                f"{p['simulation_worst_max_lag_s'] * 1e3:.0f} ms, lowest sim/wall "
                f"{p['simulation_min_real_time_fraction']:.3f}" + (f", {cpu:.0f} us CPU per step)" if cpu else ")"))
            frames = p["worker_frames"]
            if frames["n"]:
                gc_max = frames["gc_pauses"]["max_ms"]
                lines += [
                    f"  worker frames (every one, from the worker's log): {ms(frames['wall'])}; CPU a "
                    f"control step median {frames['cpu_per_step_us']['median']:.1f} us, p99 "
                    f"{frames['cpu_per_step_us']['p99']:.1f} us; late starts {ms(frames['late'])}; requests "
                    f"served between frames {ms(frames['serving'])}; garbage collector pauses "
                    f"{frames['gc_pauses']['n']}" + (f", longest {gc_max:.1f} ms" if gc_max else ""),
                    "  slowest frames, at " + "; ".join(_frame_text(f) for f in frames["slowest"][:3])]
            if p["simulations_lost_real_time_at"]:
                lines.append("  runs that lost real time, by when (s into the run: runs): " + ", ".join(
                    f"{t:.1f}: {n}" for t, n in p["simulations_lost_real_time_at"]))
                for loss in frames["before_losses"]:
                    if loss["frame"] is not None:
                        lines.append(f"    the slowest frame in the second before the loss at "
                                     f"{loss['at_s']:.1f} s, at {_frame_text(loss['frame'])}")
        steal = p["steal"]
        if steal["cpus"]:
            w = steal["worst_second"]
            lines.append("  host steal time (the hypervisor ran something else): " + ", ".join(
                f"CPU {c} {v:.2f} s" for c, v in steal["cpus"].items()) + f" over the run; worst second "
                f"{w['steal_s'] * 1e3:.0f} ms on CPU {w['cpu']} at {w['at_s']:.1f} s")
            for loss in steal["before_losses"]:
                lines.append(f"    in the second before the loss at {loss['at_s']:.1f} s: " + ", ".join(
                    f"CPU {c} {v * 1e3:.0f} ms" for c, v in loss["steal_s"].items()))
        if p["error_count"]:
            lines.append(f"  errors ({p['error_count']}): " + "; ".join(p["errors"][:3]))
    t = r["targets"]
    lines.append(f"targets ({_TITLES[t['run']]}): p95 drag latency < 50 ms: "
                 f"{'met' if t['p95_drag_latency_below_50_ms'] else 'NOT met'}; every simulation kept real time: "
                 f"{'met' if t['every_simulation_kept_real_time'] else 'NOT met'}")
    if "capacity" in r:
        lines.append(_capacity_line(r["capacity"], r["workers"]))
    return "\n".join(lines) + "\n"


def _waits_line(w: dict) -> str:
    """Whether any tab's drags waited on a worker reply (a round trip made holding the tab's lock)."""
    line = f"  worker round trips made holding a tab's lock (its drags wait on them): {w['count']}"
    if w["count"]:
        line += (f", {w['seconds']:.2f} s in all, longest {w['max_s'] * 1e3:.0f} ms "
                 f"({', '.join(w['requests'])})")
    return line


def _capacity_line(c: dict, workers: int) -> str:
    most = (f"{c['limit']} or more (the probe's limit)" if c["largest_real_time"] >= c["limit"]
            else f"at most {c['largest_real_time']}")
    line = (f"capacity: {most} simultaneous simulations keep real time on the app's {workers} worker "
            f"process(es) (simulations only, no students; {c['seconds_per_try']:g} s per try, tried up to "
            f"{c['limit']})")
    if c.get("by_cpu") is not None:
        line += (f"; the workers' CPU alone would allow about {c['by_cpu']}; frames that waited for their "
                 f"core (the machine, not the simulations): {c['stalls']}")
    if c.get("waited_for_the_class_s") is not None:
        line += f"; it began {c['waited_for_the_class_s']:.1f} s after the class, once its simulations were closed"
        if c.get("class_simulations_left"):
            line += f" (NOT all: {c['class_simulations_left']} still in the workers)"
    return line


def run_load(args: argparse.Namespace) -> int:
    """Run ``python app.py load``; print the report (or ``--json``); return the exit code."""
    if not 1 <= args.clients <= MAX_CLIENTS:
        raise HybridvizError(f"--clients must be between 1 and {MAX_CLIENTS}, got {args.clients}")
    if not 1.0 <= args.duration <= MAX_DURATION:
        raise HybridvizError(f"--duration must be between 1 and {MAX_DURATION:g} seconds, got {args.duration:g}")
    # viser prints its banner and "Server stopped" on standard output: keep it for the report alone.
    with contextlib.redirect_stdout(sys.stderr):
        report = load_test(args.clients, float(args.duration))
    if args.json:
        sys.stdout.write(json.dumps(report, indent=1) + "\n")
    else:
        sys.stdout.write(format_report(report))
    return 0 if report["error_count"] == 0 else 1


run = run_load
