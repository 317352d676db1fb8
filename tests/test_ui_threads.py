"""Our threads and viser's: a GUI write from any of our threads never walks asyncio's waiters off
their loop ("deque mutated during iteration"), and the simulation's status line is never drawn while
a rebuild replaces the simulation (the AttributeError on ``_status_text``)."""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import threading
import time

from hybridviz.tools.browser import wait_until


class _WatchedWaiters(collections.deque):
    """asyncio.Event's waiters, noting every thread that walks them."""

    def __init__(self):
        super().__init__()
        self.walked_by: list[int] = []

    def __iter__(self):
        self.walked_by.append(threading.get_ident())
        return super().__iter__()


def _loop_thread():
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    return loop, thread


def _push_while_waited(buffer, loop, thread) -> list[int]:
    """Push a message from this thread while a coroutine on `loop` waits for the buffer's message
    event (as viser's sender does); return the threads that walked the event's waiters."""
    from viser import _messages as vm

    waiters = _WatchedWaiters()
    buffer.message_event._waiters = waiters

    async def wait():
        await buffer.message_event.wait()
        buffer.message_event.clear()

    woken = asyncio.run_coroutine_threadsafe(wait(), loop)
    wait_until(lambda: len(waiters) == 1, 5, interval=0.005, message="the sender to wait")
    buffer.push(vm.GuiRemoveMessage(uuid="x"))
    woken.result(5)  # the waiter is woken either way
    return waiters.walked_by


def test_a_push_from_our_threads_wakes_vipers_sender_on_its_loop_only():
    """viser's ``push`` sets its asyncio.Event on the pushing thread, which walks the event's waiter
    deque while the loop may change it; with ``thread_safe_wakeups`` only the loop walks it."""
    from viser.infra._async_message_buffer import AsyncMessageBuffer

    from hybridviz.ui.workers import thread_safe_wakeups

    loop, thread = _loop_thread()
    try:
        plain = AsyncMessageBuffer(loop, persistent_messages=False)
        walked = _push_while_waited(plain, loop, thread)
        assert threading.get_ident() in walked, "viser's own event is walked off its loop (the race)"

        fixed = AsyncMessageBuffer(loop, persistent_messages=False)
        thread_safe_wakeups(fixed)
        walked = _push_while_waited(fixed, loop, thread)
        assert walked and set(walked) == {thread.ident}, "only the loop may walk the waiters"
        thread_safe_wakeups(fixed)  # twice is once
        assert type(fixed.message_event).__name__ == "_LoopEvent"

        # Dozens of pushes while the loop is busy (one drag's atomic block) wake it once, not per message.
        from viser import _messages as vm

        scheduled, real = [], loop.call_soon_threadsafe

        def counting(callback, *args, **kwargs):
            scheduled.append(getattr(callback, "__name__", ""))
            return real(callback, *args, **kwargs)

        loop.call_soon_threadsafe = counting
        busy = asyncio.run_coroutine_threadsafe(asyncio.sleep(0), loop)
        busy.result(5)
        blocked, release = threading.Event(), threading.Event()
        loop.call_soon_threadsafe(lambda: (blocked.set(), release.wait(5)))
        assert blocked.wait(5)
        for i in range(50):
            fixed.push(vm.GuiRemoveMessage(uuid=f"y{i}"))
        fixed.atomic_start()  # inside an atomic block, not at all: viser wakes the loop at its end
        for i in range(50):
            fixed.push(vm.GuiRemoveMessage(uuid=f"z{i}"))
        fixed.atomic_end()
        release.set()
        loop.call_soon_threadsafe = real
        assert scheduled.count("_set_here") == 1, scheduled
        assert scheduled.count("set") == 51, "viser's own wake-ups: each push outside the block, and its end"
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


def test_the_app_installs_the_wakeups_on_its_broadcast_buffer_and_every_connection():
    from hybridviz.ui import protocol
    from hybridviz.ui.server import App
    from hybridviz.ui.workers import _LoopEvent

    app = App(host="127.0.0.1", port=0, scene="jig_hand")
    try:
        websock = app.server._websock_server
        assert isinstance(websock._broadcast_buffer.message_event, _LoopEvent)

        async def visit():
            async with protocol.connect(app.port, 30) as ws:
                await ws.send(protocol.encode(protocol.camera_message()))
                deadline = time.time() + 30
                while not app.sessions and time.time() < deadline:
                    await asyncio.sleep(0.05)
                states = list(websock._client_state_from_id.values())
                return [type(s.message_buffer.message_event) for s in states]

        with concurrent.futures.ThreadPoolExecutor(1) as executor:  # a browser test's Playwright (sync API)
            kinds = executor.submit(asyncio.run, visit()).result()  # may hold a running loop in this thread
        assert kinds and all(kind is _LoopEvent for kind in kinds)
    finally:
        app.stop()


def test_the_status_line_is_never_drawn_while_a_rebuild_replaces_the_simulation(monkeypatch):
    """A toggle's push draws the status line from the settings pusher's thread; a Reset arm rebuilds
    the simulation under the session's lock. The status line must be drawn under that lock too,
    or the rebuild swaps the simulation out from under it (seen under load: an AttributeError)."""
    import viser

    from hybridviz.ui import simulation as sim_ui
    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        session = Session(HeadlessOwner(server), "jig_hand")  # stepped here: the push is at once
        panel = session.simulation
        inside, go, pusher = threading.Event(), threading.Event(), []
        real = sim_ui.set_gui_prop

        def drawing(handle, prop, value):  # the pusher's thread stops while drawing the status line
            if handle is panel.status and threading.current_thread() in pusher and not inside.is_set():
                inside.set()
                go.wait(5)
            return real(handle, prop, value)

        monkeypatch.setattr(sim_ui, "set_gui_prop", drawing)
        session._quiet = True
        session.toggles.show(("y",), ("fy",))
        session._quiet = False
        session._guarded(session._settings_changed)
        errors = []

        def push():
            try:
                session._push_settings()
            except Exception as exc:  # noqa: BLE001 - the test reports it
                errors.append(exc)

        pusher.append(threading.Thread(target=push))
        pusher[0].start()
        assert inside.wait(5), "the push never drew the status line"
        rebuild = threading.Thread(target=lambda: session._guarded(session.reset))
        rebuild.start()
        rebuild.join(0.5)
        rebuilt_meanwhile = not rebuild.is_alive()
        go.set()
        pusher[0].join(5)
        rebuild.join(10)
        assert not rebuilt_meanwhile, "a rebuild replaced the simulation while its status line was drawn"
        assert not errors and not rebuild.is_alive()
        assert panel.sim.settings == session.settings  # Reset arm: the scene's own choice, both sides
    finally:
        if session is not None:
            session.close()
        server.stop()
