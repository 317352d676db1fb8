"""Simulations off the server's GIL: a small pool of worker processes that step the tabs' simulations.

Each worker steps its simulations against the wall clock, all due ones in one
:func:`hybridviz.sim.batch.step_many` call a frame, and streams one message a frame back;
:class:`RemoteSimulation` is the server-side proxy. The frame clock, pacing, pinning and request
budget: docs/design.md. This module holds no viser code.
"""

from __future__ import annotations

import collections
import gc
import itertools
import math
import multiprocessing as mp
import os
import pickle
import threading
import time

import numpy as np

from hybridviz.errors import HybridvizError

FRAME_HZ = 30.0  # frames streamed per second of a playing simulation
MAX_CATCHUP = 0.25  # [s] of wall clock a simulation makes up after a stall; older debt is dropped
LAG_LIMIT = 0.1  # [s] further behind the wall clock than this, a simulation has lost real time
WARMUP = 1.0  # [s] of each run not judged (first steps, process scheduling)
WORKER_NICE = 0  # the workers' scheduling priority: the server's (at nice 5 a class kept 63 and 0 of ~178
# simulation runs in real time, at 0 89-179, with the same drag latency: README, Performance)
REQUEST_TIMEOUT = 30.0  # [s] a request's answer; a live worker answers within a frame or two
SERVE_BUDGET = 0.010  # [s] a worker serves the requests waiting in its pipe for at most this between frames
MIN_SERVE = 0.002  # [s] ... and for at least this, even behind its clock (one request a frame: a class's
# drags' target offsets, a few microseconds each, waited a frame apiece and 30 Resets 30 frames)
SERVE_SHARE = 0.25  # ... or this fraction of its last frame's wall time, when more: a worker far behind
# (frames of 200 ms) served 2 ms a frame, and a class's requests waited past REQUEST_TIMEOUT
MIN_SPEED, MAX_SPEED = 1e-3, 16.0  # [x real time] a run's speed is clamped into these, whatever is asked
MAX_FRAME_STEPS = 4000  # control steps one run may take in one frame: MAX_CATCHUP at MAX_SPEED of a 1 ms
# scene; a run due more (a scene with a tiny dt) drops the rest and says it is behind
MAX_STEP_REQUEST = 1000  # control steps one "step" request may ask for (1 s of a 1 ms scene, ~20-50 ms of work)
FRAME_LOG = 1 << 15  # frames a worker's FrameLog keeps (18 minutes at FRAME_HZ; 1.3 MB)


class SimulationLostError(HybridvizError):
    """The worker process that ran this simulation exited (or did not answer)."""


def default_workers() -> int:
    """One worker per core this process may run on, less the one the server keeps (at least one).

    On this project's 2 cores that is one worker for a class's 30 simulations, not two of 15: a
    lock-step of 30 costs 15-22 us a simulation-step against 19-24 us for 15 (``step_many``'s numpy
    calls are shared by more simulations), and a second worker only competes with the server for the
    core it needs. ``python app.py load`` on the same code: p95 drag latency 52.6 ms with two workers,
    41.3 ms with one (README, Performance).
    """
    return max(1, len(usable_cores()) - 1)


def core_plan(workers: int, cores=None) -> tuple[set[int] | None, list[set[int] | None]]:
    """Return (the server's cores, each worker's cores): the first core this process may run on for
    the server, the others for the workers in turn; (None, [None, ...]) on a single core (nothing to
    separate). `cores` defaults to this process's affinity.

    A core of its own for each. The server is one GIL-bound process: with its threads free to run on
    both cores, a handoff of the GIL between the drag thread, the event loop and the drawer can cross
    cores, and those threads preempt the worker on its core. Measured in a class (30 students,
    ``python app.py load``; README, Performance): the worker waited for a core 12-18% of the time,
    pinned 1%; the server answered a drag in 6.8-9.7 ms at the median (event to the end of its redraw),
    pinned 1.8-3.9 ms; every simulation run kept real time in 10 of 12 runs pinned, in 2 of 10 free.
    """
    cores = sorted(cores if cores is not None else usable_cores())
    if len(cores) < 2:
        return None, [None] * workers
    rest = cores[1:]
    return {cores[0]}, [{rest[i % len(rest)]} for i in range(workers)]


def usable_cores() -> set[int]:
    """The cores this process may run on (its affinity; all of them where the platform cannot say)."""
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def pin_threads(cores: set[int] | None) -> bool:
    """Run every thread of this process (and those it starts later) on `cores`; None: leave it.

    Linux applies an affinity to one thread (a new thread inherits its creator's), so each thread in
    /proc/self/task is set. Return whether it was done (False where the platform cannot).
    """
    if not cores:
        return False
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    try:
        for tid in tids:
            try:
                os.sched_setaffinity(tid, cores)
            except ProcessLookupError:  # a thread that has just ended
                pass
    except (AttributeError, OSError):
        return False
    return True


# --------------------------------------------------------------------------------------------------
# The worker process


class _Run:
    """One simulation in a worker, with its pacing against the wall clock (times in perf_counter s)."""

    def __init__(self, sim):
        self.sim = sim
        self.playing = False
        self.speed = 1.0
        self.run = 0  # plays so far (a new run each Play)
        self.cpu = 0.0  # [s] of stepping charged to this run
        self.cpu_steps = 0

    def start(self, speed: float, now: float) -> None:
        self.playing, self.speed = True, bounded_speed(speed)
        self.run += 1
        self.anchor(now)
        self.wall0, self.steps0, self.max_lag, self.dropped, self.behind_until = now, self._steps(), 0.0, 0.0, 0.0

    def anchor(self, now: float) -> None:
        """Count the wall clock from the first multiple of the step period (dt / speed) at or after
        `now`: runs at one speed then cross step boundaries together, so each frame asks the same
        number of steps of each of them (one lock-step batch), and none starts ahead of the clock."""
        period = self.sim.dt / self.speed
        self.anchor_wall = math.ceil(now / period - 1e-6) * period  # - 1e-6: rounding of now / period
        self.anchor_steps = self._steps()

    def _steps(self) -> int:
        return int(round(self.sim.t / self.sim.dt))

    def due(self, now: float) -> int:
        """Return the control steps the wall clock asks for at `now` (never more; debt beyond
        MAX_CATCHUP, or beyond MAX_FRAME_STEPS in one frame, is dropped and reported)."""
        dt = self.sim.dt
        due = self.anchor_steps + int(self.speed * (now - self.anchor_wall) / dt + 1e-9) - self._steps()
        bound = min(int(MAX_CATCHUP * self.speed / dt), MAX_FRAME_STEPS)
        if due > bound:  # a long stall: make up MAX_CATCHUP of it, drop the rest (and say so)
            self.anchor_steps -= due - bound
            self.dropped += (due - bound) * dt / self.speed
            self.behind_until = now + 1.0
            due = bound
        return max(due, 0)

    def charge(self, seconds: float, steps: int) -> None:
        """Count `steps` control steps that took `seconds` of this worker's CPU time."""
        self.cpu += seconds
        self.cpu_steps += steps

    def info(self, now: float, frame: int, frame_seconds: float) -> dict:
        """The run's pacing at `now`, the end of the worker's frame number `frame` (the runs stepped
        together share it), which began `frame_seconds` earlier: its steps were due up to that start,
        so at one speed ``lag - dropped - frame_seconds`` is under two steps (dt / speed: one for the
        anchor, one for the whole steps)."""
        wall = now - self.wall0
        simulated = (self._steps() - self.steps0) * self.sim.dt / self.speed
        lag = wall - simulated
        if wall > WARMUP:
            self.max_lag = max(self.max_lag, lag)
        return {"run": self.run, "frame": frame, "frame_seconds": frame_seconds, "wall": wall,
                "simulated": simulated, "lag": lag, "max_lag": self.max_lag,
                "real_time_fraction": simulated / wall if wall > 0 else 1.0, "dropped": self.dropped,
                "behind": now < self.behind_until or (wall > WARMUP and lag > LAG_LIMIT),
                "cpu_per_step_us": self.cpu / max(self.cpu_steps, 1) * 1e6}


def bounded_speed(speed) -> float:
    """`speed` clamped into [MIN_SPEED, MAX_SPEED]: the steps a frame is due grow with the speed, and a
    worker asked for 1e9 x real time would step for good and freeze every tab it runs. Not a finite
    number: HybridvizError."""
    if isinstance(speed, bool) or not isinstance(speed, (int, float, np.floating, np.integer)) \
            or not math.isfinite(speed):
        raise HybridvizError(f"a simulation's speed must be a finite number, got {speed!r}")
    return min(max(float(speed), MIN_SPEED), MAX_SPEED)


def bounded_steps(n) -> int:
    """`n` control steps for one request, at least 1 and at most MAX_STEP_REQUEST."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise HybridvizError(f"a step request needs a whole number of steps, got {n!r}")
    return min(max(int(n), 1), MAX_STEP_REQUEST)


class _FrameClock:
    """One worker's frame ticks, FRAME_HZ apart; a late tick moves the next one a period on (no burst)."""

    def __init__(self):
        self.next = time.perf_counter()
        self.count = 0  # frames so far

    def tick(self, now: float) -> None:
        self.count += 1
        self.next += 1.0 / FRAME_HZ
        if self.next < now:
            self.next = now + 1.0 / FRAME_HZ


class FrameLog:
    """A worker's last ``size`` frames and its garbage collector's pauses, for the load report.

    A frame row: (start [perf_counter s, the same clock in every process of the machine], wall [s],
    CPU of the stepping thread [s], control steps, late [s]: how long after its tick the frame began,
    serving [s]: the time spent serving requests since the frame before).
    A pause: (start [perf_counter s], seconds, generation), the last 1000. The collector's callback
    costs one Python call per collection.
    """

    COLUMNS = ("start", "wall", "cpu", "steps", "late", "serving")

    def __init__(self, size: int = FRAME_LOG):
        self._rows = np.zeros((size, len(self.COLUMNS)))
        self.count = 0  # frames so far
        self.serving = 0.0  # [s] serving requests while playing since the last frame (the loop adds it)
        self.pauses: collections.deque = collections.deque(maxlen=1000)
        self._gc_started: float | None = None

    def add(self, start: float, wall: float, cpu: float, steps: int, late: float) -> None:
        """Log a frame, with the serving counted since the last one (and start that count again)."""
        self._rows[self.count % len(self._rows)] = (start, wall, cpu, steps, late, self.serving)
        self.count += 1
        self.serving = 0.0

    def on_gc(self, phase: str, info: dict) -> None:
        """A ``gc.callbacks`` entry."""
        if phase == "start":
            self._gc_started = time.perf_counter()
        elif self._gc_started is not None:
            now = time.perf_counter()
            self.pauses.append((self._gc_started, now - self._gc_started, info["generation"]))
            self._gc_started = None

    def since(self, start: float) -> dict:
        """The frames that began at or after `start` (oldest first, a (k, 6) array) and the pauses."""
        size = len(self._rows)
        if self.count <= size:
            rows = self._rows[:self.count]
        else:  # the ring has wrapped: its oldest row is the next to be written
            rows = np.roll(self._rows, -(self.count % size), axis=0)
        return {"frames": rows[rows[:, 0] >= start].copy(), "columns": self.COLUMNS,
                "gc_pauses": [p for p in self.pauses if p[0] >= start], "frames_logged": self.count}


def _state(run: _Run) -> dict:
    sim = run.sim
    return {"t": sim.t, "settings": sim.settings, "mode": sim.mode, "record": sim.last_record}


def _intern(scene, scenes: list):
    """Return the scene of `scenes` equal to `scene` (else `scene`): each request brings its own copy,
    and ``step_many`` compares the group keys of a frame's simulations, which an identical scene object
    passes at once (a tuple compares its items by identity first) and an equal copy only field by field."""
    for other in scenes:
        if other is scene or other == scene:
            return other
    return scene


def _handle(runs: dict, op: str, sim_id: int, args: tuple):
    """Carry out one request in the worker; return its answer (raise what the simulation raises)."""
    from hybridviz.sim.plant import Simulation

    if op == "create":
        scene, mode, settings, record_seconds = args
        scene = _intern(scene, [run.sim.scene for run in runs.values()])
        runs[sim_id] = _Run(Simulation(scene, mode, record_seconds, settings=settings))
        return _state(runs[sim_id])
    if op == "count":  # the worker's, not a simulation's
        return len(runs)
    run = runs.get(sim_id)
    if run is None:  # closed (or "ping")
        return None
    if op == "close":
        del runs[sim_id]
    elif op == "play":
        run.start(args[0], time.perf_counter())
    elif op == "pause":
        run.playing = False
        return _state(run)
    elif op == "speed":
        run.speed = bounded_speed(args[0])
        if run.playing:
            run.anchor(time.perf_counter())
    elif op == "step":
        n = bounded_steps(args[0])  # a bad request changes nothing
        run.playing = False
        run.sim.step(n)
        return _state(run)
    elif op == "reset":
        run.playing = False
        run.sim.reset()
        return _state(run)
    elif op == "set_mode":
        run.sim.set_mode(args[0])
        return _state(run)
    elif op == "set_settings":
        run.sim.set_settings(args[0])
        return _state(run)
    elif op == "offset":
        run.sim.set_target_offset(args[0])
    return None


def _step_frame(runs: dict, now: float, frame: int, step_many, log: FrameLog | None = None,
                late: float = 0.0) -> list:
    """Advance every playing run by what is due at `now` in one `step_many` call; return the events
    (kind, sim_id, None, ok, value) of frame number `frame`: ("frame", (record, info)) or
    ("stopped", error). The frame goes into `log` (`late`: how long after its tick it began)."""
    due = [(sim_id, run, run.due(now)) for sim_id, run in runs.items() if run.playing]
    due = [d for d in due if d[2] > 0]
    if not due:
        return []
    c0 = time.thread_time()  # CPU, not wall: a worker that waits for a core is not charged the wait
    try:
        results = step_many([run.sim for _, run, _ in due], [count for _, _, count in due])
    except Exception as exc:  # noqa: BLE001 - not step_many's contract; every run of the batch says why
        results = [exc] * len(due)
    seconds = time.thread_time() - c0
    total = sum(count for _, _, count in due)
    events, done = [], time.perf_counter()
    if log is not None:
        log.add(now, done - now, seconds, total, late)
    for (sim_id, run, count), result in zip(due, results):
        run.charge(seconds * count / total, count)
        if isinstance(result, Exception):
            run.playing = False
            events.append(("stopped", sim_id, None, False, _portable(result)))
        elif result is not None:
            events.append(("frame", sim_id, None, True, (result, run.info(done, frame, done - now))))
    return events


def _worker_main(conn, nice: int, cores: set[int] | None = None) -> None:
    """Serve requests and step the playing simulations until told to stop (or the server is gone).

    Receives lists of (op, sim_id, req, args); sends lists of (kind, sim_id, req, ok, value): the
    replies to requests, or the events of one frame. Between two frames it serves the requests
    waiting in its pipe until the next tick, for SERVE_BUDGET at most, one request at least (the rest
    waits, in order, for the next gap), so a stream of requests cannot hold the frames up, nor the pipe
    back up behind the frames. (Serving one list a frame, 30 a second, a class's drags outran it: the
    pipe filled, the server's sender blocked on it, and every request behind waited seconds, up to
    REQUEST_TIMEOUT. Serving whole lists, the second a class pressed Reset held frames up by 13-15
    ms: a list then holds several rebuilt simulations.)
    """
    try:
        os.nice(nice)
    except OSError:
        pass
    pin_threads(cores)
    from hybridviz.sim.batch import step_many

    runs: dict[int, _Run] = {}
    clock = _FrameClock()
    frame_wall = 0.0  # [s] the last frame's wall time
    log = FrameLog()
    gc.callbacks.append(log.on_gc)
    backlog: collections.deque = collections.deque()  # requests received, not served yet (in order)
    try:
        while True:
            playing = any(run.playing for run in runs.values())
            now = time.perf_counter()
            if playing and now >= clock.next:
                late = now - clock.next
                clock.tick(now)
                events = _step_frame(runs, now, clock.count, step_many, log, late)
                frame_wall = time.perf_counter() - now
                if events:
                    conn.send(events)
            timeout = max(0.0, clock.next - time.perf_counter()) if playing else 0.2
            if backlog or conn.poll(timeout):
                began = time.perf_counter()
                # Up to the next tick, SERVE_BUDGET at most; behind the clock, MIN_SERVE or
                # SERVE_SHARE of the last frame (and the request that runs past it).
                budget = (max(min(SERVE_BUDGET, clock.next - began), MIN_SERVE, SERVE_SHARE * frame_wall)
                          if playing else SERVE_BUDGET)
                served = _serve_waiting(conn, runs, backlog, budget, log)
                if playing:  # time a frame may have waited for
                    log.serving += time.perf_counter() - began
                if not served:
                    return
    except (EOFError, OSError):  # the server is gone
        return


def _serve_waiting(conn, runs: dict, backlog: collections.deque, budget: float = SERVE_BUDGET,
                   log: FrameLog | None = None) -> bool:
    """Serve the requests waiting, in order: those left in `backlog` by the last call, then the lists
    in the pipe, until none is left or `budget` seconds have gone (one request at least); a list cut
    short leaves its rest in `backlog`. False when told to stop.

    The budget holds within a list: the server's sender thread sends what queued up as one list, and
    in the second a class presses Reset that is several rebuilt simulations (2-4 ms each), which
    served at once held a frame up by 13-15 ms."""
    end = time.perf_counter() + budget
    while True:
        if not backlog:
            if not conn.poll(0):
                return True
            backlog.extend(conn.recv())
        if not _serve(conn, backlog, runs, log, end):
            return False
        if time.perf_counter() >= end:
            return True


def _serve(conn, messages: collections.deque, runs: dict, log: FrameLog | None = None,
           end: float = math.inf) -> bool:
    """Carry out requests from the front of `messages` (one at least, then until the clock passes
    `end`) and send their answers at once; False when told to stop."""
    replies = []
    while messages:
        op, sim_id, req, args = messages.popleft()
        if op == "stop":
            return False
        try:
            if op == "frame_log":  # the worker's, not a simulation's
                value, ok = (log.since(*args) if log is not None else None), True
            else:
                value, ok = _handle(runs, op, sim_id, args), True
        except Exception as exc:  # noqa: BLE001 - sent back to the caller, raised there
            value, ok = _portable(exc), False
        if req is not None:  # casts are not answered
            replies.append(("reply", sim_id, req, ok, value))
        if time.perf_counter() >= end:
            break
    if replies:
        conn.send(replies)
    return True


def _portable(exc: Exception) -> Exception:
    """Return `exc` if it survives pickling, else a HybridvizError with its text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return HybridvizError(f"{type(exc).__name__}: {exc}")


# --------------------------------------------------------------------------------------------------
# The server side


class _Outbox:
    """The messages for one worker, in order, until its sender thread takes them all at once.

    A target offset replaces its simulation's unsent offset unless another message of that simulation
    was queued after it: the latest offset wins and every simulation's messages keep their order.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._messages: list = []  # (op, sim_id, req, args)
        self._offset_at: dict[int, int] = {}  # sim_id -> index of its unsent, replaceable offset
        self.closed = False

    def put(self, message, lost_reason) -> None:
        """Queue `message`; raise SimulationLostError(lost_reason()) once the worker is gone."""
        op, sim_id = message[0], message[1]
        with self._cond:
            if self.closed:
                raise SimulationLostError(lost_reason())
            at = self._offset_at.pop(sim_id, None)
            if op == "offset":
                if at is not None:
                    self._messages[at] = message
                    self._offset_at[sim_id] = at
                    return
                self._offset_at[sim_id] = len(self._messages)
            self._messages.append(message)
            self._cond.notify()

    def take(self) -> list | None:
        """Wait for messages and return them all (None once closed)."""
        with self._cond:
            while not self._messages and not self.closed:
                self._cond.wait()
            if self.closed:
                return None
            messages, self._messages = self._messages, []
            self._offset_at.clear()
            return messages

    def close(self) -> bool:
        """Refuse further messages; return whether this call closed it."""
        with self._cond:
            was, self.closed = self.closed, True
            self._messages.clear()
            self._offset_at.clear()
            self._cond.notify_all()
            return not was


class _Worker:
    """One worker process, its outbox, and two threads: the sender (outbox to pipe) and the reader
    (pipe to the waiting requests and to each simulation's ``on_event``)."""

    def __init__(self, ctx, nice: int, cores: set[int] | None = None, on_lost=None):
        self.cores = cores
        self.on_lost = on_lost  # called with this worker once it is gone (the pool replaces it)
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, nice, cores), daemon=True,
                                name="hybridviz-simworker")
        self.proc.start()
        child.close()
        self.outbox = _Outbox()
        self.sims: dict[int, RemoteSimulation] = {}
        self.pending: dict[int, list] = {}  # request id -> [event, ok, value]
        self.reader = threading.Thread(target=self._read, name="hybridviz-simpool-reader", daemon=True)
        self.sender = threading.Thread(target=self._send_loop, name="hybridviz-simpool-sender", daemon=True)
        self.reader.start()
        self.sender.start()

    @property
    def alive(self) -> bool:
        return not self.outbox.closed

    def send(self, message) -> None:
        """Queue `message` (op, sim_id, req, args) for the worker; never waits for the pipe."""
        self.outbox.put(message, self.lost_reason)

    def lost_reason(self) -> str:
        code = self.proc.exitcode
        return ("the simulation process of this tab exited unexpectedly"
                + (f" (exit code {code})" if code is not None else "") + "; press Reset to start a new simulation")

    def _send_loop(self) -> None:
        """The sender thread: each batch of queued messages in one pipe message."""
        while (messages := self.outbox.take()) is not None:
            try:
                self.conn.send_bytes(self._pickled(messages))
            except OSError:  # the pipe is closed: the worker is gone
                self._lose()
                return

    def _pickled(self, messages: list) -> bytes:
        """Return `messages` pickled; a message that cannot be leaves out and fails its request."""
        try:
            return pickle.dumps(messages, pickle.HIGHEST_PROTOCOL)
        except Exception:  # noqa: BLE001 - find the culprits, send the others
            return pickle.dumps([m for m in messages if self._picklable(m)], pickle.HIGHEST_PROTOCOL)

    def _picklable(self, message) -> bool:
        try:
            pickle.dumps(message, pickle.HIGHEST_PROTOCOL)
            return True
        except Exception as exc:  # noqa: BLE001 - the caller gets the reason
            slot = self.pending.pop(message[2], None)
            if slot is not None:
                _settle(slot, False, HybridvizError(
                    f"cannot send {message[0]!r} to the simulation process ({type(exc).__name__}: {exc}); "
                    "pass plain values (numbers, settings, scenes)"))
            return False

    def _read(self) -> None:
        """The reader thread: answers to their requests, frames and stops to their simulations."""
        while True:
            try:
                events = self.conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - an unpicklable message: keep reading
                continue
            for kind, sim_id, req, ok, value in events:
                if kind == "reply":
                    slot = self.pending.pop(req, None)
                    if slot is not None:
                        _settle(slot, ok, value)
                    continue
                sim = self.sims.get(sim_id)
                if sim is not None:
                    sim._event(kind, ok, value)
        self._lose()

    def _lose(self) -> None:
        """The worker is gone: fail its requests and tell each of its simulations (once)."""
        if not self.outbox.close():
            return
        self.proc.join(timeout=1.0)
        reason = self.lost_reason()
        for slot in list(self.pending.values()):
            _settle(slot, False, SimulationLostError(reason))
        self.pending.clear()
        for sim in list(self.sims.values()):
            sim._event("lost", False, reason)
        if self.on_lost is not None:
            self.on_lost(self)

    def stop(self) -> None:
        try:
            self.send(("stop", 0, None, ()))
        except SimulationLostError:
            pass
        self.proc.join(timeout=3.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=3.0)
        self.reader.join(timeout=3.0)
        try:
            self.conn.close()
        except OSError:
            pass


class SimPool:
    """Worker processes (spawned, ``default_workers()`` of them, at ``nice``) that run the tabs'
    simulations; with `pin`, each on its core of :func:`core_plan` (``server_cores`` is then the one
    left for the server, which the caller pins itself to with :func:`pin_threads`)."""

    def __init__(self, workers: int | None = None, nice: int = WORKER_NICE, pin: bool = False):
        self._ctx = mp.get_context("spawn")
        self._nice = nice
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = False
        self.restarts = 0  # workers started again after one died
        count = workers or default_workers()
        self.server_cores, plan = core_plan(count) if pin else (None, [None] * count)
        self._workers = [_Worker(self._ctx, nice, cores, self._replace) for cores in plan]
        for w in self._workers:  # fail here (and let the caller fall back) if a worker cannot start
            _request(w, ("ping", 0, None, ()), timeout=60.0)

    @property
    def workers(self) -> int:
        return len(self._workers)

    def pids(self) -> list[int]:
        return [w.proc.pid for w in self._workers]

    @property
    def worker_cores(self) -> list[set[int] | None]:
        """Each worker's cores (None: not pinned)."""
        return [w.cores for w in self._workers]

    def _pick(self, scene) -> _Worker:
        """The worker for a new simulation of `scene` (a dead one is replaced first); hold ``_lock``.

        The rule: the live worker with the fewest simulations, so the counts of any two workers never
        differ by more than one as tabs arrive; among the workers tied for the fewest, the one already
        running the most simulations of an equal scene, so tabs of one scene gather on one worker while
        the counts stay even (each frame's ``step_many`` batch vectorises a scene's runs together);
        then the first. Thirty tabs of one scene on two workers: fifteen each.
        """
        if self._closed:
            raise SimulationLostError("the server is stopping")
        for i, w in enumerate(self._workers):
            if not w.alive:
                self._workers[i] = _Worker(self._ctx, self._nice, w.cores, self._replace)
        fewest = min(len(w.sims) for w in self._workers)
        tied = [w for w in self._workers if len(w.sims) == fewest]
        return max(tied, key=lambda w: sum(s.scene is scene or s.scene == scene for s in list(w.sims.values())))

    def _replace(self, worker: _Worker) -> None:
        """A worker died (its tabs were told their runs stopped): start another in its place at once,
        so the next Reset or new tab finds a live one (the reader thread of the dead one calls this)."""
        with self._lock:
            if self._closed or worker not in self._workers:
                return
            self._workers[self._workers.index(worker)] = _Worker(self._ctx, self._nice, worker.cores,
                                                                 self._replace)
        self.restarts += 1

    def simulation_count(self) -> int:
        """Simulations the workers run for the server's tabs (a leak check)."""
        with self._lock:
            return sum(len(w.sims) for w in self._workers)

    def worker_simulation_count(self) -> int:
        """Simulations the worker processes hold, as they count them (a tab that went and left its
        simulation behind would show here; None-answering dead workers count 0)."""
        total = 0
        for w in list(self._workers):
            try:
                total += _request(w, ("count", 0, None, ()))
            except SimulationLostError:
                pass
        return total

    def create(self, scene, mode: str = "west_asada", settings=None, record_seconds: float = 2.0,
               on_event=None, on_created=None) -> "RemoteSimulation":
        """Make a simulation of `scene` in a worker; `on_event(kind, value)` gets its frames and troubles.

        Without `on_created`, wait for the worker to make it (and raise what it raised). With it,
        return at once: the handle reads t = 0, `mode` and `settings` (the scene's by default) and
        takes requests, which the worker serves after the creation; ``on_created(error)`` is called
        on the reader thread once the worker answered (error None, or why there is no simulation:
        the handle is then closed), as :meth:`RemoteSimulation.ask`'s `on_done`.
        """
        with self._lock:  # picked and registered at once, so concurrent tabs see each other's choice
            worker = self._pick(scene)
            sim = RemoteSimulation(worker, next(self._ids), scene, on_event)
            worker.sims[sim.sim_id] = sim
        args = (scene, mode, settings, record_seconds)
        if on_created is None:
            try:
                sim._adopt(sim._call("create", args))
            except BaseException:
                worker.sims.pop(sim.sim_id, None)
                raise
            return sim
        from hybridviz.analysis import Settings

        sim.mode, sim.settings = mode, settings if settings is not None else Settings.from_scene(scene)

        def created(error) -> None:
            if error is not None:
                sim.close()
            on_created(error)

        try:
            sim.ask("create", args, created)
        except BaseException:
            worker.sims.pop(sim.sim_id, None)
            raise
        return sim

    def frame_logs(self, since: float = 0.0) -> list[dict | None]:
        """Each worker's :meth:`FrameLog.since` `since` (perf_counter s); None for a worker that died."""
        logs = []
        for w in list(self._workers):
            try:
                logs.append(_request(w, ("frame_log", 0, None, (since,))))
            except SimulationLostError:
                logs.append(None)
        return logs

    def close(self) -> None:
        """Stop every worker (the server stops)."""
        with self._lock:
            self._closed = True
            workers = list(self._workers)
        for w in workers:
            w.stop()


def _request(worker: _Worker, message, timeout: float = REQUEST_TIMEOUT):
    """Send a request and wait for its answer (raise what the worker raised)."""
    slot = _send_request(worker, message, None)
    if not slot[0].wait(timeout):
        worker.pending.pop(req, None)
        raise SimulationLostError(f"the simulation process did not answer within {timeout:g} s")
    if not slot[1]:
        raise slot[2]
    return slot[2]


def _send_request(worker: _Worker, message, on_reply) -> list:
    """Queue a request; return its slot [answered, ok, value, on_reply]. `on_reply(ok, value)`, if
    given, is called on the reader thread once it is answered (or fails: a dead worker)."""
    req = next(_REQUESTS)
    slot = [threading.Event(), False, None, on_reply]
    worker.pending[req] = slot
    op, sim_id, _, args = message
    try:
        worker.send((op, sim_id, req, args))
    except SimulationLostError:
        worker.pending.pop(req, None)
        raise
    return slot


def _settle(slot: list, ok: bool, value) -> None:
    """Answer a request's slot: wake its waiter, call its callback (whose failure is printed, never
    raised into the reader thread, which must go on reading)."""
    slot[1], slot[2] = ok, value
    slot[0].set()
    if slot[3] is not None:
        try:
            slot[3](ok, value)
        except Exception:  # noqa: BLE001 - the reader thread serves every simulation of its worker
            import traceback

            traceback.print_exc()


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
        self.on_wait = None  # on_wait(op, seconds) after each round trip that waited (the server's checks)
        self.unanswered = 0  # requests sent by ask() and not answered yet
        self._counts = threading.Lock()  # for unanswered and _resets (the sender's thread and the reader's)
        self._resets = 0  # resets sent and not answered yet: the frames streamed meanwhile are from before them

    def _call(self, op: str, args=()):
        """A round trip: send `op` and wait for the answer (``on_wait(op, seconds)`` is told how long)."""
        if self.lost is not None:
            raise SimulationLostError(self.lost)
        if self.closed:
            raise HybridvizError("this simulation was closed; make a new one with SimPool.create")
        start = time.perf_counter()
        try:
            return _request(self._worker, (op, self.sim_id, None, args))
        finally:
            if self.on_wait is not None:
                self.on_wait(op, time.perf_counter() - start)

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
            if self._resets:
                return
            self.t, self.last_record, self.info = record.t, record, info
        elif kind == "lost":
            self.lost = value
        if self.on_event is not None and not self.closed:
            self.on_event(kind, value if kind != "stopped" else str(value))

    # The Simulation API ------------------------------------------------------------------------
    def step(self, n: int = 1):
        self._adopt(self._call("step", (bounded_steps(n),)))
        return self.last_record

    def reset(self) -> None:
        with self._counts:
            self._resets += 1
        try:
            self._adopt(self._call("reset"))
        finally:
            with self._counts:
                self._resets -= 1
        self.info = None

    def ask(self, op: str, args=(), on_done=None) -> None:
        """Send `op` ("step", "reset", "pause", "set_mode", "set_settings") without waiting for it.

        The worker serves a simulation's requests in the order sent, so later calls see its effect.
        When the answer comes, the reader thread adopts the state it carries (t, settings, mode,
        record) and calls ``on_done(error)``: None, or what the worker raised (a dead worker:
        SimulationLostError). Keep `on_done` short (hand it to another thread): it holds up the
        frames of every simulation of the worker. After a "reset", t reads 0 and the frames streamed
        before the reset was served are dropped.
        """
        if self.lost is not None:
            raise SimulationLostError(self.lost)
        if self.closed:
            raise HybridvizError("this simulation was closed; make a new one with SimPool.create")
        resetting = op == "reset"

        def count(change: int) -> None:
            with self._counts:
                self.unanswered += change
                if resetting:
                    self._resets += change

        def answered(ok: bool, value) -> None:
            try:
                if ok and isinstance(value, dict):  # a simulation's state (a closed one answers None)
                    self._adopt(value)
                if on_done is not None:
                    on_done(None if ok else value)
            finally:
                count(-1)  # after on_done has handed the answer on

        count(+1)
        if resetting:
            self.t, self.last_record, self.info = 0.0, None, None
        try:
            _send_request(self._worker, (op, self.sim_id, None, args), answered)
        except SimulationLostError:
            count(-1)
            raise

    def set_mode(self, mode: str) -> None:
        self._adopt(self._call("set_mode", (mode,)))

    def set_settings(self, settings) -> None:
        self._adopt(self._call("set_settings", (settings,)))

    def set_target_offset(self, offset) -> None:
        """Move the task's target by `offset` (3,) (dx, dy, dphi) [m, m, rad]; never waits (coalesced)."""
        offset = np.asarray(offset, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise HybridvizError(f"a target offset must be 3 finite numbers (dx, dy, dphi), got {offset!r}")
        self._cast("offset", (offset.tolist(),))

    # Running in the worker ---------------------------------------------------------------------
    def play(self, speed: float = 1.0) -> None:
        self._cast("play", (bounded_speed(speed),))

    def set_speed(self, speed: float) -> None:
        self._cast("speed", (bounded_speed(speed),))

    def pause(self) -> None:
        self._adopt(self._call("pause"))

    def close(self) -> None:
        """Forget this simulation (the tab closed or rebuilt it); its frames stop."""
        if self.closed:
            return
        self.closed = True
        self._worker.sims.pop(self.sim_id, None)
        if self.lost is None:
            try:
                self._cast("close")
            except SimulationLostError:
                pass
