"""The simulation panel against a slow worker: no drag waits on a worker reply, and the panel's
buttons keep their meaning when the reply comes late. In-process (a real worker pool), no browser."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hybridviz.sim import pool as pool_module
from hybridviz.tools.browser import wait_until

DELAY = 1.0  # [s] every reply of the worker is held back this long (a worker far behind its clock)
DRAG_LIMIT = 0.4  # [s] a drag answered later than this waited for the worker


@pytest.fixture(scope="module")
def pool():
    p = pool_module.SimPool(workers=1)
    yield p
    p.close()


class _SlowReplies:
    """A worker's pipe whose replies reach the server DELAY late (frames come at once): the reader
    thread waits before handing each list of replies over, as it would wait for a worker behind."""

    def __init__(self, conn, delay: float):
        self._conn, self.delay = conn, delay
        self.slow = {"reply"}  # the kinds held back (add "frame" for a worker whose frames are late too)

    def recv(self):
        events = self._conn.recv()
        if any(event[0] in self.slow for event in events):
            time.sleep(self.delay)
        return events

    def __getattr__(self, name):
        return getattr(self._conn, name)


@pytest.fixture()
def tab(pool):
    """(session, panel, owner) of a tab on `pool`, whose worker's replies come DELAY late."""
    import viser

    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    owner = HeadlessOwner(server)
    session = Session(owner, "jig_hand", sim_pool=pool)
    worker = session.simulation.sim._worker
    worker.conn = _SlowReplies(worker.conn, DELAY)
    pool_module._request(worker, ("ping", 0, None, ()))  # the reader's next recv goes through the proxy
    try:
        yield session, session.simulation, owner
    finally:
        worker.conn = worker.conn._conn
        pool_module._request(worker, ("ping", 0, None, ()))
        session.close()
        server.stop()


def _drag_seconds(session, step: float = 0.002) -> float:
    """Move the gizmo a little and put the tab's drag in the server's drag line, as a gizmo event
    does; return the seconds from then to the end of its redraw (10 s: never drawn)."""
    from hybridviz.ui.workers import drag_queue

    x, y = (float(v) for v in session.gizmo.handle.position[:2])
    session.gizmo.handle.position = (x + step, y, 0.1)
    drawn = len(session.timings)
    start = time.perf_counter()
    drag_queue().put(session, end=False)
    try:
        wait_until(lambda: len(session.timings) > drawn, 10.0, interval=0.002, message="the drag's redraw")
    except TimeoutError:
        return 10.0
    return time.perf_counter() - start


def _while(action, session) -> float:
    """Run `action` on another thread (as viser runs a button's callback) and drag meanwhile;
    return the slowest drag's seconds."""
    thread = threading.Thread(target=action, daemon=True)
    thread.start()
    time.sleep(0.1)  # the action has sent its request
    slowest = max(_drag_seconds(session) for _ in range(3))
    thread.join(10)
    assert not thread.is_alive(), "the action never returned"
    return slowest


def _toggle(session, position) -> None:
    """Tick the essential positions `position` (force fy) as the student does, without the push to
    the simulation that a toggle also queues (Play adopts the tab's settings itself)."""
    session._quiet = True
    try:
        session.toggles.show(position, ("fy",))
    finally:
        session._quiet = False
    session._guarded(session._settings_changed)


def test_reset_with_a_slow_worker_never_holds_up_a_drag_and_puts_the_run_back_at_zero(tab):
    session, panel, owner = tab
    panel.play()
    wait_until(lambda: panel.sim.t > 0.2, 30, message="the run to start")
    settings = panel.sim.settings
    slowest = _while(panel.reset, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while Reset waited for the worker"
    wait_until(lambda: not panel._mail and panel.sim._resets == 0, 10, message="the reset's reply")
    time.sleep(0.2)
    assert panel.sim.t == 0.0 and not panel.playing and not panel.active
    assert panel.sim.settings == settings, "Reset keeps the run's settings"
    assert "t = 0.000 s" in panel.status.content
    panel.play()  # and runs again from there
    wait_until(lambda: panel.sim.t > 0.1, 30, message="the run after Reset")
    panel.pause()


def test_play_after_a_toggle_with_a_slow_worker_never_holds_up_a_drag_and_runs_the_new_variables(tab):
    session, panel, owner = tab
    _toggle(session, ("y",))
    assert panel.sim.settings != session.settings
    slowest = _while(panel.play, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while Play waited for the worker"
    wait_until(lambda: panel.playing and panel.sim.t > 0.1, 30, message="the run with y essential")
    assert panel.sim.settings == session.settings, "Play runs the tab's new essential variables"
    assert "essential position y," in panel.status.content
    panel.pause()


def test_a_refused_toggle_with_a_slow_worker_leaves_the_run_as_it_was_with_its_message(tab):
    session, panel, owner = tab
    before = panel.sim.settings
    _toggle(session, ("x", "y", "phi"))  # phi too: the jig hand cannot keep it (infeasible)
    assert not session.analysis.checks.position_feasible
    slowest = _while(panel.play, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while Play waited for the worker"
    reason = session.analysis.checks.position_reason
    wait_until(lambda: any(t == "Simulation not started" and reason in b for t, b in owner.notifications),
               10, message="the refusal")
    time.sleep(0.3)
    assert panel.sim.t == 0.0 and not panel.playing and not panel.active, "an impossible task must not start"
    assert panel.sim.settings == before, "a refused toggle leaves the simulation's settings as they were"
    assert "Your essential variables are not used" in panel.status.content


def test_no_button_of_the_panel_holds_up_a_drag_while_the_worker_is_slow(tab):
    """Step, Pause, the mode, a toggle's push and Reset arm (a new simulation) with a slow worker:
    the drags are answered meanwhile, and each one's effect lands when the worker answers."""
    session, panel, owner = tab
    slowest = _while(lambda: panel.step(10), session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while Step waited for the worker"
    wait_until(panel.answered, 10, message="the step's reply")
    assert np.isclose(panel.sim.t, 10 * panel.sim.dt) and panel.active

    panel.play()
    wait_until(lambda: panel.playing and panel.sim.t > 0.1, 30, message="the run")
    slowest = _while(panel.pause, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while Pause waited for the worker"
    time.sleep(DELAY + 0.3)
    t_paused = panel.sim.t
    time.sleep(0.3)
    assert panel.sim.t == t_paused and not panel.playing

    def mode():
        panel.mode.value = "selection"  # runs the dropdown's callback, as a student's choice does

    slowest = _while(mode, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while the mode waited for the worker"
    wait_until(lambda: panel.sim.mode == "selection", 10, message="the mode's reply")

    _toggle(session, ("y",))
    slowest = _while(session._push_settings, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while a toggle's push waited for the worker"
    wait_until(lambda: panel.sim.settings == session.settings, 10, message="the push's reply")

    old = panel.sim
    slowest = _while(lambda: session._guarded(session.reset), session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while Reset arm made a new simulation"
    assert panel.sim is not old and old.closed
    panel.play()
    wait_until(lambda: panel.playing and panel.sim.t > 0.1, 30, message="the new simulation to run")
    assert panel.sim.settings == session.settings
    panel.pause()


def test_replies_for_a_simulation_the_tab_has_moved_on_from_change_nothing(tab):
    """A Play whose settings' reply comes after a Reset arm (a new simulation) must not start the
    new one; a Play then Pause before the reply must not start either."""
    session, panel, owner = tab
    _toggle(session, ("y",))
    panel.play()  # its settings' reply is a second away
    panel.pause()
    time.sleep(DELAY + 0.5)
    assert not panel.playing and not panel.active and panel.sim.t == 0.0

    _toggle(session, ("x",))
    panel.play()
    session._guarded(session.reset)  # a new simulation before the reply
    time.sleep(DELAY + 0.5)
    assert not panel.playing and not panel.active and panel.sim.t == 0.0
    assert not any(t == "Something went wrong" for t, _ in owner.notifications)


def test_no_worker_round_trip_is_made_holding_the_tabs_lock(tab):
    """The panel never waits for the worker while holding the session's lock (the drag path's):
    every round trip the handle makes is reported to the panel, which counts those made under it."""
    session, panel, owner = tab
    panel.play()
    wait_until(lambda: panel.sim.t > 0.1, 30, message="the run")
    _toggle(session, ("y",))
    session._push_settings()
    panel.pause()
    panel.step(5)
    panel.reset()
    session._guarded(session.reset)
    panel.play()
    time.sleep(DELAY + 0.5)
    panel.pause()
    time.sleep(DELAY + 0.3)
    assert session.worker_waits_locked == [], f"round trips under the tab's lock: {session.worker_waits_locked}"
    with session.lock:  # a round trip made under it is counted (the check can fail)
        panel.sim._call("ping")
    assert [op for op, _ in session.worker_waits_locked] == ["ping"]
    assert session.worker_waits_locked[0][1] >= DELAY * 0.9


def test_an_impossible_toggle_during_a_run_pauses_it_in_the_worker_too_and_says_so(tab):
    """During a run, essential variables the task cannot keep are refused: the run pauses (the
    worker stops stepping it, not only the panel) at the settings it had, and the student is told."""
    session, panel, owner = tab
    panel.play()
    wait_until(lambda: panel.playing and panel.sim.t > 0.2, 30, message="the run")
    before = panel.sim.settings
    _toggle(session, ("x", "y", "phi"))
    slowest = _while(session._push_settings, session)
    assert slowest < DRAG_LIMIT, f"a drag waited {slowest:.2f} s while a toggle's push waited for the worker"
    wait_until(lambda: any(t == "Simulation paused" for t, _ in owner.notifications), 10, message="the pause")
    wait_until(panel.answered, 10, message="the worker's pause")
    t_paused = panel.sim.t
    time.sleep(0.5)
    assert panel.sim.t == t_paused and not panel.playing, "the worker kept stepping a refused run"
    assert panel.sim.settings == before and panel.active
    assert "Your essential variables are not used" in panel.status.content


def test_until_the_runs_first_step_is_drawn_a_drag_moves_the_kinematic_arm(tab):
    """Play with a worker whose frames come a second late: the arm shows the run from its first step
    drawn; until then a drag is answered as before the run (dr follows the gizmo), not swallowed by
    a run with no step to aim from."""
    session, panel, owner = tab
    session.simulation.sim._worker.conn.slow.add("frame")
    panel.play()
    assert "Starting the run" in panel.status.content, "Play says at once that it was taken"
    dr = session.dr.copy()
    assert _drag_seconds(session, step=0.01) < DRAG_LIMIT
    assert not panel.active and not np.allclose(session.dr, dr), "the drag moved nothing"
    assert any(g.handle is None or g.handle.visible for g in session.ghosts)
    wait_until(lambda: panel.active and panel.frames > 0, 10, message="the run's first step drawn")
    assert all(g.handle is None or not g.handle.visible for g in session.ghosts)
    panel.pause()
