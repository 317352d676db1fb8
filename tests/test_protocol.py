"""What a hostile or careless client can send, over raw websockets (no browser): viser's own message
classes, as ``hybridviz/tools/rawtab.py`` speaks them, against the app in this process.

After each bad message the sender's session is intact, and another tab's simulation still advances
in real time (its simulated clock against the wall clock, read from the server's own handle). Then
200 tabs that close at random moments during their session's build leave no session, no worker
simulation and no memory behind.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import gc
import os
import random
import signal
import threading
import time

import numpy as np
import pytest

from hybridviz.tools.rawtab import RawTab, camera_message
from hybridviz.ui.server import App

SPEED = "Speed (× real time)"
REAL_TIME = 0.5  # a simulation advances in real time when its clock gains this much per wall second
# over ADVANCE s: a frozen worker gives 0, the paced worker 1.0 (0.7-1.0 on a busy 2-core machine)
ADVANCE = 2.0
LABELS = (SPEED, "Mode", "Inverse", "Run", "Scene", "phi")


@pytest.fixture(scope="module")
def app():
    app = App(host="127.0.0.1", port=0, scene="jig_hand")
    yield app
    app.stop()


def run(coro, timeout: float = 120.0):
    """Run `coro` to its end on an event loop of its own, in a thread: a browser test's Playwright
    (sync API) may still hold a running loop in this one."""
    with concurrent.futures.ThreadPoolExecutor(1) as executor:
        return executor.submit(asyncio.run, asyncio.wait_for(coro, timeout)).result()


async def _open(app: App) -> tuple[RawTab, object]:
    """A tab whose session is built; return it and its server-side session."""
    before = set(app.sessions)
    tab = await RawTab.open(app.port)
    await tab.read_until(LABELS)
    end = time.monotonic() + 30.0
    while not set(app.sessions) - before:
        assert time.monotonic() < end, "the session was never registered"
        await tab.read(0.05)
    (client_id,) = set(app.sessions) - before
    return tab, app.sessions[client_id]


async def _advance(tab: RawTab, session, seconds: float = ADVANCE, others=()) -> float:
    """Simulated seconds per wall second of `session`'s running simulation over `seconds`, while
    reading every tab (as a browser does)."""
    sim = session.simulation.sim
    t0, w0 = sim.t, time.perf_counter()
    await asyncio.gather(tab.read(seconds), *(o.read(seconds) for o in others))
    return (sim.t - t0) / (time.perf_counter() - w0)


async def _watcher(app: App):
    tab, session = await _open(app)
    await tab.set_value("Run", "Play")
    await tab.read(1.0)  # its first second is warm-up (the worker's WARMUP)
    assert session.simulation.playing
    return tab, session


def _hostile_case(app: App, send, check) -> None:
    """A playing watcher tab; a hostile tab sends `send(tab)`; `check(session, tab)` then holds, and
    the watcher's simulation kept real time all along."""

    async def scenario():
        watcher, watched = await _watcher(app)
        tab, session = await _open(app)
        await tab.set_value("Run", "Play")
        await tab.read(0.3)
        await send(tab)
        rate = await _advance(watcher, watched, others=(tab,))
        assert rate > REAL_TIME, f"the other tab's simulation ran at {rate:.2f}x real time"
        check(session, tab)
        for t in (watcher, tab):
            await t.close()

    run(scenario())


@pytest.mark.parametrize("speed", [1e9, float("inf"), float("nan"), -1e300])
def test_speed_out_of_range_is_clamped_or_refused_and_nobody_freezes(app, speed):
    async def send(tab):
        await tab.set_value(SPEED, speed)
        await tab.read(0.5)

    def check(session, tab):
        value = session.simulation.speed.value
        assert 0.1 <= value <= 4.0
        assert value == {1e9: 4.0, -1e300: 0.1}.get(speed, 1.0)  # inf and NaN are refused, not clamped
        assert tab.values[SPEED] == value  # the sender's widget shows what the server holds
        assert any(title in ("Value clamped", "Value refused") for title, _ in tab.notifications)
        assert session.simulation.playing

    _hostile_case(app, send, check)


def test_bogus_dropdown_options_are_refused_and_the_tab_still_works(app):
    async def send(tab):
        for label, value in (("Inverse", "bogus"), ("Mode", "bogus"), ("Scene", "../pyproject.toml"),
                             ("Scene", "/etc/passwd.toml"), ("Run", "Explode"), ("phi", 1)):
            await tab.set_value(label, value)
        await tab.read(0.3)
        await tab.set_value("phi", True)  # a real toggle after the bogus ones
        await tab.read(0.5)

    def check(session, tab):
        assert session.inverse.value == "Moore-Penrose"
        assert session.simulation.mode.value == "west_asada" and session.simulation.sim.mode == "west_asada"
        assert session.scene.id == "jig_hand"
        assert "phi" in session.analysis.position_names  # the toggle after them was applied
        refused = [body for title, body in tab.notifications if title == "Value refused"]
        assert refused and "is not one of its options" in refused[0]

    _hostile_case(app, send, check)


def test_other_properties_than_value_are_refused(app):
    async def send(tab):
        from viser import _messages as vm

        await tab.send(vm.GuiUpdateMessage(uuid=tab.uuids[SPEED], updates={"max": 1e9, "value": 3.0}))
        await tab.send(vm.GuiUpdateMessage(uuid=tab.uuids["Inverse"], updates={"options": ["bogus"]}))
        await tab.read(0.5)

    def check(session, tab):
        assert session.simulation.speed.max == 4.0 and session.simulation.speed.value == 1.0
        assert tuple(session.inverse.options) == ("Moore-Penrose", "1,2-inverse")

    _hostile_case(app, send, check)


def test_a_zero_height_camera_is_dropped_before_and_after_the_build(app):
    async def scenario():
        watcher, watched = await _watcher(app)
        before = app.session_count()
        tab = await RawTab.open(app.port, camera=False)
        await tab.send(camera_message(height=0))
        await tab.send(camera_message(width=0))
        await asyncio.gather(tab.read(0.5), watcher.read(0.5))
        assert app.session_count() == before  # viser counts a tab connected at its first camera message
        known = set(app.sessions)
        await tab.send(camera_message())  # a good one: the tab starts
        await tab.read_until(LABELS)
        await tab.send(camera_message(height=0))
        rate = await _advance(watcher, watched, others=(tab,))
        assert rate > REAL_TIME, f"the other tab's simulation ran at {rate:.2f}x real time"
        (session,) = [s for k, s in app.sessions.items() if k not in known]
        assert session.owner.camera.image_height == 720 and session._camera_fitted
        for t in (watcher, tab):
            await t.close()

    run(scenario())


def test_a_huge_upload_is_refused(app):
    async def scenario():
        from viser import _messages as vm

        tab, session = await _open(app)
        await tab.send(vm.FileTransferStartUpload(source_component_uuid=tab.uuids["Import snapshot"],
                                                  transfer_uuid="t1", filename="x.json", mime_type="application/json",
                                                  part_count=1, size_bytes=10**12))
        await tab.read(0.3)
        assert "t1" not in session.owner.gui._current_file_upload_states
        assert any(title == "Upload refused" for title, _ in tab.notifications)
        await tab.close()

    run(scenario())


def test_the_worker_survives_any_request_and_is_restarted_if_it_dies(app):
    async def scenario():
        from hybridviz.errors import HybridvizError

        watcher, watched = await _watcher(app)
        sim = watched.simulation.sim
        from hybridviz.sim.pool import MAX_STEP_REQUEST

        sim.pause()  # the clock as the worker has it
        t0, w0 = sim.t, time.perf_counter()
        sim._adopt(sim._call("step", (10**12,)))  # bypassing the proxy's own checks; Step pauses the run
        assert 0 < sim.t - t0 <= MAX_STEP_REQUEST * sim.dt + 1e-9 and time.perf_counter() - w0 < 5.0
        with pytest.raises(HybridvizError):
            sim._call("step", ("x",))
        for op, args in (("play", ("abc",)), ("play", (float("nan"),)), ("offset", (None,)), ("nonsense", ()),
                         ("play", (1.0,)), ("speed", (float("inf"),)), ("speed", (1e300,))):
            sim._cast(op, args)
        rate = await _advance(watcher, watched)
        assert rate > REAL_TIME, f"after the bad requests the simulation ran at {rate:.2f}x real time"
        pids, restarts = app.sim_pool.pids(), app.sim_pool.restarts
        os.kill(pids[0], signal.SIGKILL)
        end = time.monotonic() + 20.0
        while not any(title == "Simulation stopped" for title, _ in watcher.notifications):
            assert time.monotonic() < end, "the tab was never told its run stopped"
            await watcher.read(0.1)
        while app.sim_pool.restarts == restarts:
            assert time.monotonic() < end, "the dead worker was not replaced"
            await watcher.read(0.1)
        assert app.sim_pool.pids()[0] != pids[0]
        await watcher.set_value("Run", "Reset")  # a new simulation, on the new worker
        await watcher.read(1.0)
        while not watched.simulation.answered():  # Reset does not wait for the new worker to make it
            assert time.monotonic() < end + 30.0, "the new worker never made the simulation"
            await watcher.read(0.1)
        await watcher.set_value("Run", "Play")
        await watcher.read(1.5)
        rate = await _advance(watcher, watched)
        assert rate > REAL_TIME, f"on the new worker the simulation ran at {rate:.2f}x real time"
        await watcher.close()

    run(scenario(), timeout=180.0)


def _rss(pid: int | str = "self") -> float:
    """Resident memory of a process [MB]; of this one (the server) after a collection and after
    handing freed heap back to the system (``malloc_trim``: glibc keeps freed blocks resident), as
    the soak measures it."""
    if pid == "self":
        from hybridviz.tools.bench import _rss_mib

        return _rss_mib() * 2**20 / 1e6
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


async def _drop_during_build(port: int, rng: random.Random, build_seconds: float) -> None:
    tab = await RawTab.open(port)
    await asyncio.sleep(rng.uniform(0.0, build_seconds))
    await tab.close()


def _settle(app: App, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while app.session_count() or app.sim_pool.worker_simulation_count():
        assert time.monotonic() < end, (f"{app.session_count()} sessions and "
                                        f"{app.sim_pool.worker_simulation_count()} worker simulations left")
        time.sleep(0.1)
    gc.collect()


def test_tabs_closed_during_their_build_leave_nothing_behind(app):
    rng = random.Random(20)

    async def wave(n: int, at_once: int = 10) -> None:
        for start in range(0, n, at_once):
            await asyncio.gather(*(_drop_during_build(app.port, rng, 0.4) for _ in range(min(at_once, n - start))))

    _settle(app)
    # Warm-up: the first sessions fill caches (meshes, bounds), start the build threads and raise the
    # allocator's high-water mark for ten builds at once (~10 MB over the first 100 drops, then flat:
    # 206.6, 206.8, 206.8, 206.8 MB after each further 100, with the same count of Python objects).
    run(wave(100))
    _settle(app)
    rss, worker_rss, threads = _rss(), _rss(app.sim_pool.pids()[0]), threading.active_count()
    run(wave(200), timeout=300.0)
    _settle(app)
    assert app.session_count() == 0 and app.sim_pool.worker_simulation_count() == 0
    print(f"200 drops: server RSS {rss:.1f} -> {_rss():.1f} MB, worker {worker_rss:.1f} -> "
          f"{_rss(app.sim_pool.pids()[0]):.1f} MB, threads {threads} -> {threading.active_count()}")
    assert _rss() - rss < 10.0, f"server RSS {rss:.1f} -> {_rss():.1f} MB"
    assert _rss(app.sim_pool.pids()[0]) - worker_rss < 10.0, f"worker RSS {worker_rss:.1f} -> {_rss(app.sim_pool.pids()[0]):.1f} MB"
    assert threading.active_count() <= threads, f"threads {threads} -> {threading.active_count()}"


def test_a_bad_snapshot_upload_is_a_notification_naming_the_file_and_is_not_kept(app):
    from hybridviz import snapshot
    from hybridviz.mechanism import Mechanism

    async def upload(tab, name: str, content: bytes) -> None:
        from viser import _messages as vm

        uuid = tab.uuids["Import snapshot"]
        await tab.send(vm.FileTransferStartUpload(source_component_uuid=uuid, transfer_uuid=name, filename=name,
                                                  mime_type="application/json", part_count=1,
                                                  size_bytes=len(content)))
        await tab.send(vm.FileTransferPart(source_component_uuid=uuid, transfer_uuid=name, part_index=0,
                                           content=content))
        end = time.monotonic() + 20.0
        while not any(title in ("Import failed", "Snapshot imported") for title, _ in tab.notifications):
            assert time.monotonic() < end, f"no notification for {name}"
            await tab.read(0.1)

    async def scenario():
        tab, session = await _open(app)
        good = snapshot.dumps(Mechanism(session.scene), session.analysis)
        for name, text, says in (
                ("digits.json", good.replace('"version": 1', '"version": ' + "9" * 4400), "an integer of 4400 digits"),
                ("deep.json", good.replace('"motion": {', '"x": ' + "[" * 990 + "]" * 990 + ', "motion": {'),
                 "nested deeper than 32"),
                ("elsewhere.json", good.replace('"scene": "jig_hand"', '"scene": "/etc/passwd.toml"'),
                 "field 'scene': unknown scene")):
            await upload(tab, name, text.encode())
            failed = [body for title, body in tab.notifications if title == "Import failed"]
            assert failed and failed[-1].startswith(f"{name}: ") and says in failed[-1], failed
            assert session.upload.value is None  # not kept after its import
            tab.notifications.clear()
        await upload(tab, "good.json", good.encode())
        assert ("Snapshot imported", "scene jig_hand") in tab.notifications
        await tab.close()

    run(scenario())


def test_values_in_bounds_pass_silently_whole_numbers_included(app):
    async def scenario():
        tab, session = await _open(app)
        for value in (2, 3.5, 0.1, 4):  # the page sends 2, not 2.0, for a whole number
            await tab.set_value(SPEED, value)
            await tab.read(0.3)
            assert session.simulation.speed.value == float(value)
            assert type(session.simulation.speed.value) is float
        await tab.set_value("phi", True)
        await tab.read(0.3)
        assert "phi" in session.analysis.position_names
        assert not [n for n in tab.notifications if n[0] in ("Value clamped", "Value refused")], tab.notifications
        await tab.close()

    run(scenario())


def test_a_gizmo_pose_that_is_not_a_pose_is_refused_and_the_gizmo_still_drags(app):
    """viser stores any gizmo pose a client sends; a quaternion of 1 number or a position of text once
    broke every later read of the gizmo (the drag thread raised on each drag). Each bad pose is
    refused (the tab is told, and its gizmo is sent back to the server's pose), dr and the gizmo's pose
    stay, and a good drag after them still moves dr."""
    import math

    import msgspec

    async def raw_drag(tab, name, wxyz, position):
        owner = tab.gizmos[name]["owner"]
        await tab.ws.send(msgspec.msgpack.encode({"type": "TransformControlsDragStartMessage", "name": name,
                                                  "owner": owner}))
        await tab.ws.send(msgspec.msgpack.encode({"type": "TransformControlsUpdateMessage", "name": name,
                                                  "wxyz": wxyz, "position": position, "owner": owner}))
        await tab.ws.send(msgspec.msgpack.encode({"type": "TransformControlsDragEndMessage", "name": name,
                                                  "owner": owner}))

    async def scenario():
        tab, session = await _open(app)
        name = session.gizmo.handle.name
        x, y, angle = session.gizmo.pose()
        dr, pose = session.dr.copy(), (x, y, angle)
        good_wxyz, good_position = [1.0, 0.0, 0.0, 0.0], [x, y, 0.1]
        # (text where viser expects floats never gets here: viser's own decoding closes that connection)
        for wxyz, position in (([1.0], good_position), (good_wxyz, [0.0] * 5), ([1.0, 0.0], [0.0]),
                               ([math.nan, 0.0, 0.0, 0.0], good_position), ([0.0] * 4, good_position),
                               (good_wxyz, [math.inf, 0.0, 0.1]), (good_wxyz, [1e308, 0.0, 0.1]),
                               ([1e308, 1e308, 0.0, 0.0], [x, y, -1e308])):
            tab.notifications.clear()
            tab.gizmos[name]["position"] = None  # the page's gizmo, wherever the bad pose put it
            await raw_drag(tab, name, wxyz, position)
            await tab.read(0.4)
            np.testing.assert_allclose(session.gizmo.pose(), pose, rtol=0, atol=1e-12, err_msg=str((wxyz, position)))
            assert tab.gizmos[name]["position"] is not None, "the sender's gizmo was not sent back"
            np.testing.assert_allclose(tab.gizmos[name]["position"][:2], pose[:2], rtol=0, atol=1e-9)
            np.testing.assert_allclose(session.dr, dr, rtol=0, atol=1e-12)  # the end of a drag redraws it
        await asyncio.sleep(2.1)  # the refusals' notifications are limited to one each NOTIFY_EVERY s
        tab.notifications.clear()
        await raw_drag(tab, name, [1.0], good_position)
        await tab.read(0.4)
        assert any(title == "Drag refused" for title, _ in tab.notifications), tab.notifications
        # a good drag, 2 cm along x, non-unit quaternion (the same rotation), still moves dr
        await raw_drag(tab, name, [3.0, 0.0, 0.0, 0.0], [x + 0.02, y, 0.1])
        end = time.monotonic() + 10.0
        while abs(session.dr[0] - (dr[0] + 0.02)) > 1e-9:
            assert time.monotonic() < end, f"the good drag after the bad ones did not move dr: {session.dr}"
            await tab.read(0.1)
        await tab.close()

    run(scenario())
