"""The server's shared threads: the drag thread that draws every tab's gizmo drags in turn, the motion
thread that follows their ghosts along the constraint, and the settings pusher that hands each tab's
choices to its simulation (docs/design.md, "The browser app")."""

from __future__ import annotations

import asyncio
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor

MOTION_HZ = 10.0  # a dragging tab's ghosts are followed at most this often
MOTION_SHARE = 0.25  # the motion thread's CPU is kept to at most this fraction of the server's core


class DragQueue:
    """The one thread that draws every tab's gizmo drags, in the order the tabs asked.

    viser runs a plain callback on a 32-thread pool: a class dragging at 20 Hz kept dozens of threads
    contending for the GIL and the session locks, each update finishing late. Here a gizmo event only
    puts its tab in line (a tab already in line keeps its place and merges: the drag drawn reads the
    gizmo's latest pose, and an end of drag is remembered), and this thread draws the tabs in turn,
    each update drawn and flushed before the next starts. A tab whose session is busy (a Reset, a
    simulation frame) is passed over until its lock is free, so it never holds up the others.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._line: dict[int, list] = {}  # id(session) -> [session, first arrival, end seen], in order
        self._waited, self._drawn = 0.0, 0  # running totals: seconds drags waited in line, drags drawn
        self._thread = threading.Thread(target=self._run, name="hybridviz-drags", daemon=True)
        self._thread.start()

    def put(self, session, end: bool) -> bool:
        """Put `session` in line for a drag; False when it was already waiting (merged into it)."""
        with self._cond:
            slot = self._line.get(id(session))
            if slot is not None:
                slot[2] = slot[2] or end
                return False
            self._line[id(session)] = [session, time.perf_counter(), end]
            self._cond.notify()
            return True

    def _next(self) -> list:
        """Wait for the first tab in line whose session lock is free; return its slot, lock held."""
        with self._cond:
            while True:
                for key, slot in self._line.items():
                    if slot[0].lock.acquire(blocking=False):
                        del self._line[key]
                        return slot
                self._cond.wait(None if not self._line else 0.002)

    def waits(self) -> tuple[float, int]:
        """Return the running totals (seconds drags waited in line before drawing, drags drawn)."""
        with self._cond:
            return self._waited, self._drawn

    def _run(self) -> None:
        while True:
            session, arrived, end = self._next()
            with self._cond:
                self._waited += time.perf_counter() - arrived
                self._drawn += 1
            dr = None
            try:
                dr = session._gizmo_drag(arrived, end)
            except Exception:  # noqa: BLE001 - one tab's failure must not stop every tab's drags
                traceback.print_exc()
            finally:
                session.lock.release()
            if dr is not None:
                session.send_target_offset(dr)


class MotionQueue:
    """The one thread that follows every dragging tab's motions along the constraint, off the drag path.

    A drag's answer is its first-order redraw (the dr arrows, the twist inset, the panels): about a
    millisecond. Following the motions to the ghosts' end points costs a few more (re-linearised
    steps, each closing the loop and checking the environment), and done on every update it made a
    class's drags cost 5-30 ms each and the server's core the bottleneck. Here a drag only puts its tab
    in line (a tab already in line merges: the follow reads the tab's latest state), a tab is
    followed at most `hz` times a second, and the thread sleeps after each follow so that its CPU
    stays under `share` of the core: the ghosts' cost does not grow with the drag rate, and under a
    class's load they update less often instead of slowing the drags. A tab whose session is busy is
    passed over until its lock is free.
    """

    def __init__(self, hz: float = MOTION_HZ, share: float = MOTION_SHARE):
        self.period, self.share = 1.0 / hz, share
        self._cond = threading.Condition()
        self._line: dict[int, list] = {}  # id(session) -> [session, earliest start], in order
        self._busy = False  # a follow is running
        self.followed = 0  # follows so far (tests, the load report)
        self.cpu_seconds = 0.0  # CPU time of those follows (the thread's, in the session's lock)
        self._thread = threading.Thread(target=self._run, name="hybridviz-motions", daemon=True)
        self._thread.start()

    def put(self, session) -> bool:
        """Put `session` in line for a follow of its latest state; False when it was already waiting."""
        with self._cond:
            if id(session) in self._line:
                return False
            last = getattr(session, "_motions_followed_at", -float("inf"))
            self._line[id(session)] = [session, last + self.period]
            self._cond.notify()
            return True

    def wait(self, timeout: float = 10.0) -> bool:
        """Wait until no tab is in line and no follow runs (tests); return False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._line and not self._busy, timeout)

    def _next(self):
        """Wait for the first tab in line that is due and whose session lock is free; return it, lock held."""
        with self._cond:
            while True:
                now, soonest = time.perf_counter(), None
                for key, (session, due) in self._line.items():
                    if due > now:
                        soonest = due if soonest is None else min(soonest, due)
                    elif session.lock.acquire(blocking=False):
                        del self._line[key]
                        self._busy = True
                        return session
                if not self._line:
                    self._cond.notify_all()  # wait() may return
                    self._cond.wait()
                else:
                    self._cond.wait(0.002 if soonest is None else max(0.0005, min(soonest - now, 0.05)))

    def _run(self) -> None:
        while True:
            session = self._next()
            c0 = time.thread_time()
            try:
                session._follow_motions()
            except Exception:  # noqa: BLE001 - one tab's failure must not stop every tab's ghosts
                traceback.print_exc()
            finally:
                session._motions_followed_at = time.perf_counter()
                session.lock.release()
            cpu = time.thread_time() - c0
            with self._cond:
                self._busy = False
                self.followed += 1
                self.cpu_seconds += cpu
                self._cond.notify_all()
            time.sleep(cpu * (1.0 / self.share - 1.0))  # the share of the core, whatever the drag rate


class SettingsPusher:
    """Hands each tab's new essential variables to its simulation off viser's callback threads.

    A push sends the settings to the worker and returns (the panel carries out the answer when it
    comes, ``SimulationPanel.set_settings``); it once waited for the worker's answer, seconds when
    the worker was behind, and on viser's 32 callback threads a class ticking its toggles at once
    held every thread. A tab's push waits in line, at most one per tab (it reads the tab's settings
    when it runs, so later changes merge into it), and a tab's pushes run in order. Play and Step
    adopt the tab's current settings themselves, pushed or not.
    """

    def __init__(self, threads: int = 4):
        self._lock = threading.Condition()
        self._queued: set[int] = set()  # sessions with a push waiting to start
        self._busy = 0  # pushes queued or running
        self._executor = ThreadPoolExecutor(threads, thread_name_prefix="hybridviz-settings")

    def push(self, session) -> None:
        """Let `session`'s simulation follow its settings soon (never waits)."""
        with self._lock:
            if id(session) in self._queued:
                return  # the waiting push reads the latest settings
            self._queued.add(id(session))
            self._busy += 1
        self._executor.submit(self._run, session)

    def wait(self, timeout: float = 10.0) -> bool:
        """Wait until every push so far has run (tests); return False on timeout."""
        with self._lock:
            return self._lock.wait_for(lambda: self._busy == 0, timeout)

    def _run(self, session) -> None:
        try:
            with session._push_lock:  # one at a time per tab, so the latest settings land last
                with self._lock:
                    self._queued.discard(id(session))
                if not session.closed:
                    session._push_settings()
        except Exception as exc:  # noqa: BLE001 - reported to the student and on stderr
            traceback.print_exc()
            session.notify("Simulation not updated", f"{type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                self._busy -= 1
                self._lock.notify_all()


def one_per_server(make):
    """Return a function that builds ``make()`` on its first call (once, whichever thread calls
    first) and returns that same object ever after: the server's shared worker threads."""
    lock, made = threading.Lock(), []

    def get():
        if not made:
            with lock:
                if not made:
                    made.append(make())
        return made[0]

    return get


settings_pusher = one_per_server(SettingsPusher)
"""The server's settings pusher (started on first use)."""
drag_queue = one_per_server(DragQueue)
"""The server's drag thread (started on first use)."""
motion_queue = one_per_server(MotionQueue)
"""The server's motion thread (started on first use)."""


class _LoopEvent(asyncio.Event):
    """An asyncio.Event that is set on its own event loop, whichever thread calls ``set``.

    viser 1.1.1's message buffer sets its ``message_event`` in ``push`` on the pushing thread, and
    ``asyncio.Event.set`` walks the event's waiters (a deque) that the loop adds to and removes
    from: our threads (drags, the drawing thread, the settings pushers) push all the time, and under a
    class's load one did so while the loop changed the deque ("deque mutated during iteration",
    raised into our drawing, cutting a Reset short). Off its loop, ``set`` here is scheduled on the
    loop instead, at most one at a time, and not at all inside an atomic block of `buffer` (viser
    wakes the loop at its end): viser calls it for every message, dozens in one drag's atomic block,
    and one wake-up of the loop per message (a write to its self-pipe each) cost a class's drags
    more than the race. A set scheduled and not run yet covers every message pushed before it runs
    (they are in the buffer when its waiter wakes).
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, buffer=None):
        super().__init__()
        self._home = loop
        self._buffer = buffer
        self._scheduled = False  # a set is scheduled on the loop and has not run yet

    def set(self) -> None:
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is self._home:
            super().set()
            return
        if self._scheduled or getattr(self._buffer, "atomic_counter", 0) > 0:  # (read under its lock: push's)
            return
        self._scheduled = True
        try:
            self._home.call_soon_threadsafe(self._set_here)
        except RuntimeError:  # the loop is closed (the server stopped): nobody waits any more
            self._scheduled = False

    def _set_here(self) -> None:
        self._scheduled = False  # before the set: a message pushed from now on schedules another
        super().set()


def thread_safe_wakeups(buffer) -> None:
    """Give a viser message buffer (``conn.get_message_buffer()``, the server's broadcast buffer)
    an event that our threads may set safely (:class:`_LoopEvent`); a waiter on its old event is
    woken, and waits on the new one from its next message on."""
    old = buffer.message_event
    if isinstance(old, _LoopEvent):
        return
    buffer.message_event = _LoopEvent(buffer.event_loop, buffer)
    try:
        buffer.event_loop.call_soon_threadsafe(old.set)
    except RuntimeError:
        pass
