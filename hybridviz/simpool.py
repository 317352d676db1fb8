"""Simulations off the server's GIL: a small pool of worker processes that step the tabs' simulations.

The server process keeps one core for the pages (drag updates, websocket traffic); the simulations
run in ``workers`` spawned processes (one per core, at a lower priority, ``WORKER_NICE``), each
stepping its share of :class:`~hybridviz.sim.Simulation` objects against the wall clock:

* a playing simulation is stepped once per frame (``FRAME_HZ``) by as many control steps as the wall
  clock asks for (times the speed), so it never runs ahead; after a stall it makes up the debt in the
  next frames, up to ``MAX_CATCHUP`` seconds, and drops what is older (the run then reports that it
  fell behind real time);
* per frame it streams back only what the page draws: the last step record (q for the arm, one plot
  sample per frame) and its pacing (lag behind the wall clock, the real-time fraction, whether it is
  behind), never the whole history.

:class:`RemoteSimulation` is the server-side proxy with the part of the Simulation API the panel uses
(``t``, ``settings``, ``mode``, ``dt``, ``scene``, ``last_record``, ``step``, ``reset``, ``set_mode``,
``set_settings``, ``set_target_offset``) plus ``play``/``pause``/``set_speed``. Requests that return
something wait for the worker's answer (with a timeout); a worker that exits fails its requests with
:class:`SimulationLostError` and tells every simulation it ran (``on_event("lost", reason)``) instead
of hanging. This module holds no viser code.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import threading
import time

from hybridviz.errors import HybridvizError

FRAME_HZ = 30.0  # frames streamed per second of a playing simulation
MAX_CATCHUP = 0.25  # [s] of wall clock a simulation makes up after a stall; older debt is dropped
LAG_LIMIT = 0.1  # [s] further behind the wall clock than this, a simulation has lost real time
WARMUP = 1.0  # [s] of each run not judged (first steps, process scheduling)
WORKER_NICE = 5  # scheduling priority of the workers, below the server's: drag updates come first
REQUEST_TIMEOUT = 30.0  # [s] a request's answer; a live worker answers within a frame or two


class SimulationLostError(HybridvizError):
    """The worker process that ran this simulation exited (or did not answer)."""


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# --------------------------------------------------------------------------------------------------
# The worker process


class _Run:
    """One simulation in a worker, with its pacing against the wall clock."""

    def __init__(self, sim):
        self.sim = sim
        self.playing = False
        self.speed = 1.0
        self.run = 0  # plays so far (a new run each Play)
        self.cpu = 0.0
        self.cpu_steps = 0

    def start(self, speed: float, now: float) -> None:
        self.playing, self.speed = True, max(1e-3, float(speed))
        self.run += 1
        self.anchor(now)
        self.wall0, self.steps0, self.max_lag, self.dropped, self.behind_until = now, self._steps(), 0.0, 0.0, 0.0
        self.next_frame = now

    def anchor(self, now: float) -> None:
        self.anchor_wall, self.anchor_steps = now, self._steps()

    def _steps(self) -> int:
        return int(round(self.sim.t / self.sim.dt))

    def advance(self, now: float):
        """Step what the wall clock asks for (never more); return the last record or None."""
        sim = self.sim
        due = self.anchor_steps + int(self.speed * (now - self.anchor_wall) / sim.dt + 1e-9) - self._steps()
        bound = int(MAX_CATCHUP * self.speed / sim.dt)
        if due > bound:  # a long stall: make up MAX_CATCHUP of it, drop the rest (and say so)
            self.anchor_steps -= due - bound
            self.dropped += (due - bound) * sim.dt / self.speed
            self.behind_until = now + 1.0
            due = bound
        self.next_frame += 1.0 / FRAME_HZ
        if self.next_frame < now:  # late: the next frame one period from now, no burst of frames
            self.next_frame = now + 1.0 / FRAME_HZ
        if due <= 0:
            return None
        c0 = time.perf_counter()
        record = sim.step(due)
        self.cpu += time.perf_counter() - c0
        self.cpu_steps += due
        return record

    def info(self, now: float) -> dict:
        wall = now - self.wall0
        simulated = (self._steps() - self.steps0) * self.sim.dt / self.speed
        lag = wall - simulated
        if wall > WARMUP:
            self.max_lag = max(self.max_lag, lag)
        return {"run": self.run, "wall": wall, "simulated": simulated, "lag": lag, "max_lag": self.max_lag,
                "real_time_fraction": simulated / wall if wall > 0 else 1.0, "dropped": self.dropped,
                "behind": now < self.behind_until or (wall > WARMUP and lag > LAG_LIMIT),
                "cpu_per_step_us": self.cpu / max(self.cpu_steps, 1) * 1e6}


def _state(run: _Run) -> dict:
    sim = run.sim
    return {"t": sim.t, "settings": sim.settings, "mode": sim.mode, "record": sim.last_record}


def _worker_main(conn, nice: int) -> None:
    """Serve requests and step the playing simulations until told to stop (or the server is gone)."""
    try:
        os.nice(nice)
    except OSError:
        pass
    from hybridviz.sim import Simulation

    runs: dict[int, _Run] = {}

    def handle(message) -> bool:
        op, sim_id, req, args = message
        if op == "stop":
            return False
        run = runs.get(sim_id)
        try:
            if op == "create":
                scene, mode, settings, record_seconds = args
                run = runs[sim_id] = _Run(Simulation(scene, mode, record_seconds, settings=settings))
                value = _state(run)
            elif run is None:
                value = None
            elif op == "close":
                runs.pop(sim_id, None)
                value = None
            elif op == "play":
                run.start(args[0], time.perf_counter())
                value = None
            elif op == "pause":
                run.playing = False
                value = _state(run)
            elif op == "speed":
                run.speed = max(1e-3, float(args[0]))
                if run.playing:
                    run.anchor(time.perf_counter())
                value = None
            elif op == "step":
                run.playing = False
                run.sim.step(args[0])
                value = _state(run)
            elif op == "reset":
                run.playing = False
                run.sim.reset()
                value = _state(run)
            elif op == "set_mode":
                run.sim.set_mode(args[0])
                value = _state(run)
            elif op == "set_settings":
                run.sim.set_settings(args[0])
                value = _state(run)
            elif op == "offset":
                run.sim.set_target_offset(args[0])
                value = None
            else:
                value = None
        except Exception as exc:  # noqa: BLE001 - sent back to the caller, raised there
            if req is not None:
                conn.send(("reply", sim_id, req, False, _portable(exc)))
            return True
        if req is not None:
            conn.send(("reply", sim_id, req, True, value))
        return True

    while True:
        playing = [r for r in runs.values() if r.playing]
        timeout = 0.2 if not playing else max(0.0, min(r.next_frame for r in playing) - time.perf_counter())
        try:
            if conn.poll(timeout):
                while True:
                    if not handle(conn.recv()):
                        return
                    if not conn.poll(0):
                        break
        except (EOFError, OSError):  # the server is gone
            return
        for sim_id, run in list(runs.items()):
            now = time.perf_counter()
            if not run.playing or now < run.next_frame:
                continue
            try:
                record = run.advance(now)
            except Exception as exc:  # noqa: BLE001 - the run stops; the tab says why
                run.playing = False
                conn.send(("stopped", sim_id, None, False, _portable(exc)))
                continue
            if record is not None:
                conn.send(("frame", sim_id, None, True, (record, run.info(time.perf_counter()))))


def _portable(exc: Exception) -> Exception:
    """Return `exc` if it survives pickling, else a HybridvizError with its text."""
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return HybridvizError(f"{type(exc).__name__}: {exc}")


# --------------------------------------------------------------------------------------------------
# The server side


class _Worker:
    def __init__(self, ctx, nice: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, nice), daemon=True, name="hybridviz-simworker")
        self.proc.start()
        child.close()
        self.send_lock = threading.Lock()
        self.sims: dict[int, RemoteSimulation] = {}
        self.pending: dict[int, list] = {}  # request id -> [event, ok, value]
        self.alive = True
        self.reader = threading.Thread(target=self._read, name="hybridviz-simpool-reader", daemon=True)
        self.reader.start()

    def send(self, message) -> None:
        with self.send_lock:
            if not self.alive:
                raise SimulationLostError(self.lost_reason())
            try:
                self.conn.send(message)
            except (OSError, ValueError) as exc:
                raise SimulationLostError(self.lost_reason()) from exc

    def lost_reason(self) -> str:
        code = self.proc.exitcode
        return ("the simulation process of this tab exited unexpectedly"
                + (f" (exit code {code})" if code is not None else "") + "; press Reset to start a new simulation")

    def _read(self) -> None:
        while True:
            try:
                kind, sim_id, req, ok, value = self.conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - an unpicklable message: keep reading
                continue
            if kind == "reply":
                slot = self.pending.pop(req, None)
                if slot is not None:
                    slot[1], slot[2] = ok, value
                    slot[0].set()
                continue
            sim = self.sims.get(sim_id)
            if sim is not None:
                sim._event(kind, ok, value)
        with self.send_lock:
            self.alive = False
        self.proc.join(timeout=1.0)
        for slot in list(self.pending.values()):
            slot[1], slot[2] = False, SimulationLostError(self.lost_reason())
            slot[0].set()
        self.pending.clear()
        for sim in list(self.sims.values()):
            sim._event("lost", False, self.lost_reason())

    def stop(self) -> None:
        try:
            self.send(("stop", 0, None, ()))
        except SimulationLostError:
            pass
        self.proc.join(timeout=3.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=3.0)
        try:
            self.conn.close()
        except OSError:
            pass


class SimPool:
    """Worker processes (spawned, one per core, at ``nice``) that run the tabs' simulations."""

    def __init__(self, workers: int | None = None, nice: int = WORKER_NICE):
        self._ctx = mp.get_context("spawn")
        self._nice = nice
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = False
        self._workers = [_Worker(self._ctx, nice) for _ in range(workers or default_workers())]
        for w in self._workers:  # fail here (and let the caller fall back) if a worker cannot start
            _request(w, ("ping", 0, None, ()), timeout=60.0)

    @property
    def workers(self) -> int:
        return len(self._workers)

    def pids(self) -> list[int]:
        return [w.proc.pid for w in self._workers]

    def _pick(self) -> _Worker:
        """The live worker with the fewest simulations (a dead one is replaced)."""
        with self._lock:
            if self._closed:
                raise SimulationLostError("the server is stopping")
            for i, w in enumerate(self._workers):
                if not w.alive:
                    self._workers[i] = _Worker(self._ctx, self._nice)
            return min(self._workers, key=lambda w: len(w.sims))

    def create(self, scene, mode: str = "west_asada", settings=None, record_seconds: float = 2.0,
               on_event=None) -> "RemoteSimulation":
        """Make a simulation of `scene` in a worker; `on_event(kind, value)` gets its frames and troubles."""
        worker = self._pick()
        sim = RemoteSimulation(worker, next(self._ids), scene, on_event)
        worker.sims[sim.sim_id] = sim
        try:
            sim._adopt(sim._call("create", (scene, mode, settings, record_seconds)))
        except BaseException:
            worker.sims.pop(sim.sim_id, None)
            raise
        return sim

    def close(self) -> None:
        """Stop every worker (the server stops)."""
        with self._lock:
            self._closed = True
            workers = list(self._workers)
        for w in workers:
            w.stop()


def _request(worker: _Worker, message, timeout: float = REQUEST_TIMEOUT):
    req = next(_REQUESTS)
    slot = [threading.Event(), False, None]
    worker.pending[req] = slot
    op, sim_id, _, args = message
    try:
        worker.send((op, sim_id, req, args))
    except SimulationLostError:
        worker.pending.pop(req, None)
        raise
    if not slot[0].wait(timeout):
        worker.pending.pop(req, None)
        raise SimulationLostError(f"the simulation process did not answer within {timeout:g} s")
    if not slot[1]:
        raise slot[2]
    return slot[2]


_REQUESTS = itertools.count(1)


class RemoteSimulation:
    """The server's handle on one simulation in a worker (the Simulation API the panel uses)."""

    def __init__(self, worker: _Worker, sim_id: int, scene, on_event):
        self._worker, self.sim_id, self.scene = worker, sim_id, scene
        self.dt = scene.dt
        self.on_event = on_event
        self.t, self.mode, self.settings, self.last_record = 0.0, "west_asada", None, None
        self.info: dict | None = None  # pacing of the current run (from the last frame)
        self.lost: str | None = None  # why the worker is gone, once it is
        self.closed = False
        self._discard = False  # frames sent before a reset are not drawn

    def _call(self, op: str, args=()):
        if self.lost is not None:
            raise SimulationLostError(self.lost)
        return _request(self._worker, (op, self.sim_id, None, args))

    def _cast(self, op: str, args=()) -> None:
        if self.lost is not None:
            raise SimulationLostError(self.lost)
        self._worker.send((op, self.sim_id, None, args))

    def _adopt(self, state: dict) -> None:
        self.t, self.settings, self.mode, self.last_record = (state["t"], state["settings"], state["mode"],
                                                             state["record"])

    def _event(self, kind: str, ok: bool, value) -> None:  # the reader thread
        if kind == "frame":
            record, info = value
            if self._discard:
                return
            self.t, self.last_record, self.info = record.t, record, info
        elif kind == "lost":
            self.lost = value
        if self.on_event is not None and not self.closed:
            self.on_event(kind, value if kind != "stopped" else str(value))

    # The Simulation API ------------------------------------------------------------------------
    def step(self, n: int = 1):
        self._adopt(self._call("step", (int(n),)))
        return self.last_record

    def reset(self) -> None:
        self._discard = True
        try:
            self._adopt(self._call("reset"))
        finally:
            self._discard = False
        self.info = None

    def set_mode(self, mode: str) -> None:
        self._adopt(self._call("set_mode", (mode,)))

    def set_settings(self, settings) -> None:
        self._adopt(self._call("set_settings", (settings,)))

    def set_target_offset(self, offset) -> None:
        self._cast("offset", (offset,))

    # Running in the worker ---------------------------------------------------------------------
    def play(self, speed: float = 1.0) -> None:
        self._cast("play", (float(speed),))

    def set_speed(self, speed: float) -> None:
        self._cast("speed", (float(speed),))

    def pause(self) -> None:
        self._adopt(self._call("pause"))

    def close(self) -> None:
        """Forget this simulation (the tab closed or rebuilt it)."""
        if self.closed:
            return
        self.closed = True
        self._worker.sims.pop(self.sim_id, None)
        if self.lost is None:
            try:
                self._cast("close")
            except SimulationLostError:
                pass
