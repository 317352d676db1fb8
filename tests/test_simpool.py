"""The simulation worker pool: pacing against the wall clock, one batch per frame, coalesced offsets,
requests answered as the Simulation itself answers them, lost workers, closing, balance.

The pacing rules and a frame's batch are checked in this process with a fake clock (exact figures);
the rest against real worker processes, asserting on the workers' own pacing figures and on the
same work done by a local Simulation, never on tight wall timings.
"""

from __future__ import annotations

import collections
import os
import pickle
import signal
import threading
import time

import numpy as np
import pytest

from hybridviz.sim import pool as simpool
from hybridviz.analysis import Settings
from hybridviz.sim.batch import step_many
from hybridviz.sim.control import InfeasibleTaskError
from hybridviz.errors import HybridvizError
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Simulation
from hybridviz.sim.pool import MAX_CATCHUP, SimPool, SimulationLostError

WAIT = 60.0  # [s] the most any test waits for an event that a live worker sends within a frame or two


@pytest.fixture(scope="module")
def pool():
    """One worker, so every simulation of a test shares its frames."""
    p = SimPool(workers=1)
    yield p
    p.close()


@pytest.fixture(scope="module")
def jig():
    return load_scene("jig_hand")


class _Events:
    """The events a proxy's `on_event` gets, in order, with a way to wait for enough of them."""

    def __init__(self):
        self.items: list = []  # (tag, kind, value)
        self.cond = threading.Condition()

    def sink(self, tag):
        def on_event(kind, value):
            with self.cond:
                self.items.append((tag, kind, value))
                self.cond.notify_all()
        return on_event

    def wait_for(self, predicate, what: str, troubles=("stopped", "lost")) -> None:
        """Wait until `predicate(items)`; fail at once when a simulation stops or is lost instead."""
        def trouble():
            return [(t, k, v) for t, k, v in self.items if k in troubles]

        with self.cond:
            met = self.cond.wait_for(lambda: predicate(self.items) or trouble(), WAIT)
            assert not trouble(), f"waiting for {what}: {trouble()}"
            assert met, f"no {what} within {WAIT:g} s"

    def frames(self, tag) -> list:
        with self.cond:
            return [v for t, k, v in self.items if t == tag and k == "frame"]


def _assert_same_record(a, b) -> None:
    assert a.t == b.t
    for name in ("q", "qd", "contact_force", "ee_position", "ee_target", "tau"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-9, err_msg=name)


# --------------------------------------------------------------------------------------------------
# In this process: the pacing rules and one frame's batch


def test_pacing_never_runs_ahead_and_drops_debt_older_than_max_catchup(jig):
    run = simpool._Run(Simulation(jig, record_seconds=0.1))
    dt = jig.dt
    run.start(1.0, now=100.0)
    assert run.due(100.0) == 0
    assert run.due(100.0 + 50.5 * dt) == 50  # whole steps up to the wall clock, never the next one
    run.sim.step(50)
    assert run.due(100.0 + 50.5 * dt) == 0
    info = run.info(100.0 + 50.5 * dt, frame=1, frame_seconds=0.0)
    assert info["simulated"] == pytest.approx(50 * dt) and info["lag"] == pytest.approx(0.5 * dt)
    assert not info["behind"] and info["dropped"] == 0.0
    # A 2 s stall: MAX_CATCHUP of it is made up, the rest dropped and reported.
    later = 102.0 + 50.5 * dt
    bound = int(MAX_CATCHUP / dt)
    assert run.due(later) == bound
    assert run.dropped == pytest.approx(2.0 - MAX_CATCHUP)
    run.sim.step(bound)
    assert run.due(later) == 0
    info = run.info(later, frame=2, frame_seconds=0.0)
    assert info["behind"] and info["dropped"] == pytest.approx(2.0 - MAX_CATCHUP)
    assert info["lag"] - info["dropped"] == pytest.approx(0.5 * dt)
    # Twice real time: twice the steps per second of wall clock.
    run.speed = 2.0
    run.anchor(later)
    assert run.due(later + 0.10025) == 200


def test_a_frame_steps_every_due_run_in_one_call_and_shares_its_time(jig):
    peg = load_scene("peg_in_hole")
    scenes = (jig, jig, peg)
    runs = {i + 1: simpool._Run(Simulation(s, record_seconds=0.1)) for i, s in enumerate(scenes)}
    twins = [Simulation(s, record_seconds=0.1) for s in scenes]
    for run, pressed in zip(runs.values(), (10.0, 10.0046, 10.0081)):  # Play at different moments
        run.start(1.0, now=pressed)  # each counts from the next whole step (10.0, 10.005, 10.009)
    runs[4] = simpool._Run(Simulation(jig, record_seconds=0.1))  # not playing: not stepped
    calls = []

    def recording(sims, counts):
        calls.append(list(counts))
        return step_many(sims, counts)

    events = simpool._step_frame(runs, 10.0335, 7, recording)
    assert calls == [[33, 28, 24]]  # one call, each run's own due steps
    assert [(kind, sim_id) for kind, sim_id, *_ in events] == [("frame", 1), ("frame", 2), ("frame", 3)]
    for (_, _, _, ok, (record, info)), twin, count in zip(events, twins, calls[0]):
        assert ok and info["frame"] == 7
        _assert_same_record(record, twin.step(count))  # as if each had been stepped alone
    per_step = [runs[i].cpu / runs[i].cpu_steps for i in (1, 2, 3)]
    assert per_step == pytest.approx([per_step[0]] * 3)  # the call's time in proportion to steps
    assert runs[4].cpu_steps == 0
    simpool._step_frame(runs, 10.0668, 8, recording)
    assert calls[1] == [33, 33, 33]  # from the second frame on, in lock-step
    log = simpool.FrameLog()
    before = {i: (runs[i].cpu, runs[i].cpu_steps) for i in (1, 2, 3)}
    log.serving = 0.002  # what the worker loop counts while it serves requests
    simpool._step_frame(runs, 10.1001, 9, recording, log, late=0.004)
    (start, wall, cpu, steps, late, serving), = log.since(0.0)["frames"]
    assert serving == 0.002 and log.serving == 0.0, "the serving before a frame goes into its row"
    assert (start, steps, late) == (10.1001, sum(calls[2]), 0.004)  # its start, every run's steps, its delay
    for i, count in zip((1, 2, 3), calls[2]):  # the CPU the runs were charged is the frame's
        assert runs[i].cpu - before[i][0] == pytest.approx(cpu * count / steps, rel=1e-9)
        assert runs[i].cpu_steps - before[i][1] == count
    assert wall > 0.0 and cpu > 0.0


def test_a_worker_frame_log_keeps_the_last_frames_in_order_and_the_collector_pauses():
    import gc

    log = simpool.FrameLog(size=4)
    for k in range(6):  # two past its size: the first two are gone
        log.add(100.0 + k, 0.01 * k, 0.005 * k, 33 + k, 0.001 * k)
    got = log.since(0.0)
    assert got["frames_logged"] == 6 and got["columns"] == ("start", "wall", "cpu", "steps", "late", "serving")
    assert got["frames"][:, 0].tolist() == [102.0, 103.0, 104.0, 105.0], "the last four, oldest first"
    assert got["frames"][:, 3].tolist() == [35, 36, 37, 38]
    assert log.since(103.5)["frames"][:, 0].tolist() == [104.0, 105.0]
    gc.callbacks.append(log.on_gc)
    try:
        before = time.perf_counter()
        gc.collect(1)
    finally:
        gc.callbacks.remove(log.on_gc)
    (start, seconds, generation), = log.since(before)["gc_pauses"]
    assert generation == 1 and start >= before and 0.0 <= seconds < time.perf_counter() - before


def test_a_run_whose_step_raises_stops_with_its_reason_and_the_others_go_on(jig):
    runs = {i: simpool._Run(Simulation(jig, record_seconds=0.1)) for i in (1, 2)}
    for run in runs.values():
        run.start(1.0, now=0.0)

    def failing_first(sims, counts):
        return [HybridvizError("contact lost: the jig hand has lifted off the surface"), sims[1].step(counts[1])]

    events = simpool._step_frame(runs, 0.05, 1, failing_first)
    (kind1, id1, _, ok1, value1), (kind2, id2, _, ok2, _) = events
    assert (kind1, id1, ok1) == ("stopped", 1, False) and "lifted off" in str(value1)
    assert (kind2, id2, ok2) == ("frame", 2, True)
    assert not runs[1].playing and runs[2].playing
    assert [kind for kind, *_ in simpool._step_frame(runs, 0.1, 2, step_many)] == ["frame"]


def test_a_worker_keeps_one_object_of_each_scene_its_tabs_bring(jig):
    """Each create request brings its own unpickled copy of the scene; the worker keeps the first one
    of each (so a frame's group keys compare by identity), and a different scene stays apart."""
    runs = {}
    copies = [pickle.loads(pickle.dumps(s)) for s in (jig, jig, load_scene("peg_in_hole"), jig)]
    for sim_id, scene in enumerate(copies, start=1):
        simpool._handle(runs, "create", sim_id, (scene, "west_asada", None, 0.1))
    scenes = [runs[i].sim.scene for i in (1, 2, 3, 4)]
    assert scenes[0] is copies[0] and scenes[1] is scenes[0] and scenes[3] is scenes[0]
    assert scenes[2] is copies[2] and scenes[2] != scenes[0]
    records = step_many([runs[i].sim for i in (1, 2, 4)], [5, 5, 5])
    expected = Simulation(jig, record_seconds=0.1).step(5)
    for record in records:  # sharing the scene changes nothing in what each steps
        _assert_same_record(record, expected)


def test_the_outbox_keeps_order_and_lets_the_latest_offset_win():
    box = simpool._Outbox()
    reason = lambda: "gone"  # noqa: E731
    for message in [("offset", 1, None, ([1.0, 0, 0],)), ("offset", 2, None, ([2.0, 0, 0],)),
                    ("offset", 1, None, ([3.0, 0, 0],)), ("play", 1, None, (1.0,)),
                    ("offset", 1, None, ([4.0, 0, 0],)), ("offset", 1, None, ([5.0, 0, 0],)),
                    ("offset", 2, None, ([6.0, 0, 0],))]:
        box.put(message, reason)
    assert len(box._messages) == 4
    assert box.take() == [("offset", 1, None, ([3.0, 0, 0],)), ("offset", 2, None, ([6.0, 0, 0],)),
                          ("play", 1, None, (1.0,)), ("offset", 1, None, ([5.0, 0, 0],))]
    box.put(("offset", 1, None, ([7.0, 0, 0],)), reason)  # after a take: a new message, not a replacement
    assert box.take() == [("offset", 1, None, ([7.0, 0, 0],))]
    box.close()
    with pytest.raises(SimulationLostError, match="gone"):
        box.put(("play", 1, None, (1.0,)), reason)
    assert box.take() is None


# --------------------------------------------------------------------------------------------------
# Real worker processes


def test_playing_simulations_keep_to_the_wall_clock_in_shared_frames(pool, jig):
    events = _Events()
    sims = [pool.create(jig, on_event=events.sink(i)) for i in range(3)]
    try:
        for sim in sims:
            sim.play(1.0)
        events.wait_for(lambda items: all(sum(t == i and k == "frame" for t, k, _ in items) >= 45 for i in range(3)),
                        "45 frames of each simulation")
        for sim in sims:
            sim.pause()
    finally:
        for sim in sims:
            sim.close()
    order = [(v[1]["frame"], t) for t, k, v in events.items if k == "frame"]
    seen = [f for f, _ in order]
    assert seen == sorted(seen), "the events of one frame arrive together, frames in order"
    by_frame: dict[int, set] = {}
    for f, tag in order:
        assert tag not in by_frame.setdefault(f, set()), "one frame per simulation per worker frame"
        by_frame[f].add(tag)
    assert sum(len(tags) == 3 for tags in by_frame.values()) >= 10, "the three are stepped in the same frames"
    for i, sim in enumerate(sims):
        frames = events.frames(i)
        times = [record.t for record, _ in frames]
        assert times == sorted(set(times)), "each simulation's frames in order, each a step further"
        for _, info in frames:
            assert info["lag"] >= info["frame_seconds"] - 1e-6 >= -1e-6, "never ahead of the wall clock"
            # Up to the frame's start, the wall clock was simulated (to two steps) or dropped and said.
            assert -1e-6 <= info["lag"] - info["dropped"] - info["frame_seconds"] < 2 * jig.dt
        assert frames[-1][1]["real_time_fraction"] <= 1.0
        assert sim.t >= times[-1]  # the pause's answer is at least where the last frame was
    (log,) = pool.frame_logs()  # the worker's own log has every frame it stepped, these among them
    starts = log["frames"][:, 0]
    assert np.all(np.diff(starts) > 0) and log["frames_logged"] >= len(by_frame)
    for row in log["frames"][-10:]:
        assert 0.0 < row[2] and 0.0 <= row[1] and row[3] >= 1 and row[4] >= 0.0 and row[5] >= 0.0


def test_requests_answer_as_the_simulation_itself_does(pool, jig):
    remote, local = pool.create(jig), Simulation(jig, record_seconds=2.0)
    try:
        assert remote.t == 0.0 and remote.settings == local.settings and remote.mode == "west_asada"
        _assert_same_record(remote.step(40), local.step(40))
        remote.set_target_offset([0.01, -0.002, 0.0])
        local.set_target_offset([0.01, -0.002, 0.0])
        _assert_same_record(remote.step(25), local.step(25))
        remote.set_mode("p_ap")
        local.set_mode("p_ap")
        _assert_same_record(remote.step(10), local.step(10))
        assert remote.mode == "p_ap"
        with pytest.raises(HybridvizError) as caught:
            local.set_mode("bogus")
        with pytest.raises(HybridvizError, match="unknown controller mode 'bogus'") as remote_caught:
            remote.set_mode("bogus")
        assert str(remote_caught.value) == str(caught.value)
        impossible = Settings.from_scene(jig).with_names(jig, position=("x", "y", "phi"))
        with pytest.raises(InfeasibleTaskError, match="Position task impossible"):
            remote.set_settings(impossible)
        assert remote.settings == local.settings
        with pytest.raises(HybridvizError, match="3 finite numbers"):
            remote.set_target_offset([0.01, 0.0])
        with pytest.raises(HybridvizError, match="cannot send 'set_settings'"):
            remote.set_settings(lambda: None)  # cannot be pickled: said, and the pipe stays usable
        remote.reset()
        local.reset()
        assert remote.t == 0.0 and remote.last_record is None and remote.info is None
        _assert_same_record(remote.step(5), local.step(5))
        remote.play(1.0)
        remote.set_speed(2.0)
        remote.pause()
        assert remote.t >= 5 * jig.dt
    finally:
        remote.close()
    with pytest.raises(HybridvizError, match="closed"):
        remote.step(1)


def test_offsets_never_wait_for_a_busy_worker_and_the_latest_wins(jig):
    p = SimPool(workers=1)
    try:
        sim = p.create(jig)
        worker = sim._worker
        os.kill(worker.proc.pid, signal.SIGSTOP)  # the worker reads nothing: the pipe fills up
        try:
            done = threading.Event()
            offsets = [np.array([0.001 * k, 0.0, 0.0]) for k in range(1, 2001)]

            stuck = []

            def drag():
                for _ in range(200_000):  # casts until the sender is stuck on the full pipe: a backlog
                    sim.set_speed(1.0)
                    if len(worker.outbox._messages) >= 20_000:  # far more than one batch: not sent
                        stuck.append(True)
                        break
                for offset in offsets:
                    sim.set_target_offset(offset)
                done.set()

            threading.Thread(target=drag, daemon=True).start()
            assert done.wait(WAIT), "a cast waited for the worker"
            assert stuck, "the pipe never filled: the test needs the sender blocked"
            queued = [m for m in worker.outbox._messages if m[0] == "offset"]
            assert len(queued) == 1 and queued[0][3][0] == offsets[-1].tolist(), "the latest offset waits alone"
        finally:
            os.kill(worker.proc.pid, signal.SIGCONT)
        local = Simulation(jig, record_seconds=2.0)
        local.set_target_offset(offsets[-1])
        _assert_same_record(sim.step(3), local.step(3))
        sim.close()
    finally:
        p.close()


def test_a_worker_serves_every_request_list_waiting_in_its_pipe_within_its_budget():
    """Between frames a worker serves all the lists waiting (a class's drags send more than one a
    frame; one a frame let its pipe back up and requests wait seconds), but stops at its budget, also
    within a list (the server's sender sends what queued up as one), keeping the order."""
    import multiprocessing as mp

    server, worker = mp.Pipe()
    backlog = collections.deque()
    try:
        for req in range(1, 6):  # five pipe messages, one request each
            server.send([("ping", 0, req, ())])
        assert simpool._serve_waiting(worker, {}, backlog)
        assert not worker.poll(0), "every waiting list served"
        replies = [server.recv() for _ in range(5)]
        assert [r[0][2] for r in replies] == [1, 2, 3, 4, 5], "answered in order"
        for req in range(6, 9):
            server.send([("ping", 0, req, ())])
        assert simpool._serve_waiting(worker, {}, backlog, budget=0.0)
        assert server.recv()[0][2] == 6 and worker.poll(0), "past its budget: the rest at the next frame"
        assert simpool._serve_waiting(worker, {}, backlog)
        assert [server.recv()[0][2] for _ in range(2)] == [7, 8]
        # The budget holds within a list: its rest waits in the backlog, served before newer lists.
        server.send([("ping", 0, req, ()) for req in (10, 11, 12)])
        server.send([("ping", 0, 13, ())])
        assert simpool._serve_waiting(worker, {}, backlog, budget=0.0)
        assert [r[2] for r in server.recv()] == [10] and [m[2] for m in backlog] == [11, 12]
        assert simpool._serve_waiting(worker, {}, backlog)
        assert [r[2] for r in server.recv()] == [11, 12] and [r[2] for r in server.recv()] == [13]
        assert not backlog and not worker.poll(0)
        server.send([("stop", 0, None, ())])
        assert simpool._serve_waiting(worker, {}, backlog) is False, "told to stop"
    finally:
        server.close()
        worker.close()


def test_a_killed_worker_fails_requests_and_tells_every_simulation(jig):
    p = SimPool(workers=1)
    try:
        events = _Events()
        sims = [p.create(jig, on_event=events.sink(i)) for i in range(2)]
        sims[0].play(1.0)
        events.wait_for(lambda items: any(k == "frame" for _, k, _ in items), "frame")
        os.kill(sims[0]._worker.proc.pid, signal.SIGKILL)
        events.wait_for(lambda items: {t for t, k, _ in items if k == "lost"} == {0, 1}, "'lost' for both",
                        troubles=("stopped",))
        for tag, kind, value in events.items:
            if kind == "lost":
                assert "exited unexpectedly" in value and "Reset" in value
        for sim in sims:
            with pytest.raises(SimulationLostError, match="exited unexpectedly"):
                sim.pause()
            with pytest.raises(SimulationLostError):
                sim.step(1)
            with pytest.raises(SimulationLostError):
                sim.play(1.0)
            sim.close()
        fresh = p.create(jig)  # a new worker replaces the dead one
        assert fresh.step(2).t == pytest.approx(jig.dt)
        fresh.close()
    finally:
        p.close()


def test_a_request_in_flight_when_the_worker_dies_fails_instead_of_hanging(jig):
    p = SimPool(workers=1)
    try:
        sim = p.create(jig)
        worker = sim._worker
        os.kill(worker.proc.pid, signal.SIGSTOP)
        failed = []

        def ask():
            try:
                sim.step(1)
            except SimulationLostError as exc:
                failed.append(str(exc))

        asking = threading.Thread(target=ask, daemon=True)
        asking.start()
        deadline = time.monotonic() + WAIT
        while not worker.pending and time.monotonic() < deadline:  # until the request is in flight
            time.sleep(0.01)
        assert worker.pending
        os.kill(worker.proc.pid, signal.SIGKILL)
        asking.join(WAIT)
        assert not asking.is_alive() and failed and "exited unexpectedly" in failed[0]
    finally:
        p.close()


def test_closing_a_simulation_stops_its_frames(pool, jig):
    events = _Events()
    kept, closed = pool.create(jig, on_event=events.sink("kept")), pool.create(jig, on_event=events.sink("closed"))
    try:
        kept.play(1.0)
        closed.play(1.0)
        events.wait_for(lambda items: any(t == "closed" and k == "frame" for t, k, _ in items), "frame")
        closed.close()
        after = len(events.frames("closed"))
        before = len(events.frames("kept"))
        events.wait_for(lambda items: sum(t == "kept" and k == "frame" for t, k, _ in items) >= before + 15,
                        "15 more frames of the other simulation")
        assert len(events.frames("closed")) == after
        kept.pause()
    finally:
        kept.close()


def test_thirty_tabs_spread_evenly_and_tabs_of_one_scene_gather_on_one_worker():
    jig, peg = load_scene("jig_hand"), load_scene("peg_in_hole")
    p = SimPool(workers=2)
    try:
        # Arrivals A B B A A B B A ...: the fewest-first rule alone would give each worker both scenes.
        sims = [p.create(jig if "ABBA"[k % 4] == "A" else peg) for k in range(30)]
        by_worker: dict[int, list] = {}
        for sim in sims:
            by_worker.setdefault(id(sim._worker), []).append(sim.scene.id)
        assert sorted(len(ids) for ids in by_worker.values()) == [15, 15]
        assert sorted(tuple(set(ids)) for ids in by_worker.values()) == [("jig_hand",), ("peg_in_hole",)]
        for sim in sims[:12]:  # six of each scene
            sim.close()
        counts = sorted(len(w.sims) for w in p._workers)
        newcomers = [p.create(jig) for _ in range(12)]
        assert counts == [9, 9] and sorted(len(w.sims) for w in p._workers) == [15, 15]
        for sim in sims[12:] + newcomers:
            sim.close()
    finally:
        p.close()


@pytest.mark.parametrize("cores, workers", [(1, 1), (2, 1), (4, 3), (8, 7)])
def test_the_server_keeps_one_core_and_the_workers_get_the_others(monkeypatch, cores, workers):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)))
    assert simpool.default_workers() == workers


@pytest.mark.parametrize("cores, workers, server, plan", [
    ({0}, 1, None, [None]),  # one core: nothing to separate
    ({0, 1}, 1, {0}, [{1}]),
    ({5, 2}, 1, {2}, [{5}]),  # the allowed cores, whichever they are
    ({0, 1, 2, 3}, 3, {0}, [{1}, {2}, {3}]),
    ({0, 1}, 3, {0}, [{1}, {1}, {1}]),  # more workers than cores left: they share them
])
def test_the_core_plan_gives_the_server_the_first_core_and_the_workers_the_others(cores, workers, server, plan):
    assert simpool.core_plan(workers, cores) == (server, plan)


def test_pin_threads_moves_every_thread_of_the_process_and_the_ones_it_starts_later():
    """In a child interpreter (this test process stays as it is): a thread started before the call and
    one started after both run on the chosen core only."""
    import subprocess
    import sys

    core = min(simpool.usable_cores())
    code = f"""
import os, threading
from hybridviz.sim.pool import pin_threads
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()
assert pin_threads({{{core}}})
after = threading.Thread(target=stop.wait); after.start()
tids = [int(t) for t in os.listdir("/proc/self/task")]
print(sorted({{frozenset(os.sched_getaffinity(t)) for t in tids}}, key=sorted), len(tids))
stop.set()
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    masks, threads = out.stdout.rsplit(" ", 1)
    assert masks == f"[frozenset({{{core}}})]", out.stdout + out.stderr
    assert int(threads) >= 3, out.stdout  # the main thread, the two started here, and numpy's if any


def test_a_pinned_pool_runs_each_worker_on_its_core_and_leaves_the_first_to_the_server(jig):
    cores = simpool.usable_cores()
    p = SimPool(workers=1, pin=True)
    try:
        server, plan = simpool.core_plan(1)
        assert p.server_cores == server
        pid = p.pids()[0]
        masks = {frozenset(os.sched_getaffinity(int(t))) for t in os.listdir(f"/proc/{pid}/task")}
        assert masks == {frozenset(plan[0] if plan[0] is not None else cores)}, "every thread of the worker"
        if len(cores) >= 2:
            assert server == {min(cores)} and not server & plan[0]
        events = _Events()
        remote = p.create(jig, record_seconds=0.1, on_event=events.sink("a"))
        remote.play()
        events.wait_for(lambda items: len(events.frames("a")) >= 3, "frames from the pinned worker")
    finally:
        p.close()
