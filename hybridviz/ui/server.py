"""The ``serve`` command: a viser server where every browser tab gets its own :class:`Session`."""

from __future__ import annotations

import gc
import socket
import sys
import threading
import time

from hybridviz.errors import HybridvizError
from hybridviz.scene import load_scene

GIL_SWITCH_INTERVAL = 0.001  # [s] Python's default is 0.005; see App


def port_is_free(host: str, port: int) -> bool:
    """Return True if nothing listens on host:port."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class App:
    """The running app: one viser server and a Session per connected client.

    The process's GIL switch interval is GIL_SWITCH_INTERVAL: a drag's redraw (~0.25 ms of CPU) runs on
    the drag thread, which waits for the GIL while the event loop or the simulation drawer holds it,
    up to one interval each time. In two interleaved pairs of load runs (30 students), 1 ms instead of
    5 gave median drag latencies of 18.6 and 19.4 ms against 22.0 and 20.7, p95 40.8 and 36.6 against
    41.1 and 40.1, with as many simulation runs in real time.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, scene: str = "jig_hand",
                 verbose: bool = False, pin_cores: bool = False):
        import viser

        from hybridviz.ui.session import Session

        load_scene(scene)  # an unknown scene is a one-line error before anything starts
        self.scene_id = scene
        self.requested_port = port
        self.port_was_taken = port != 0 and not port_is_free(host, port)
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.host = host
        self.sessions: dict[int, Session] = {}
        self._lock = threading.Lock()
        self._session_class = Session
        self.sim_pool = _start_pool(pin_cores)
        self.server_cores = None  # the cores this process runs on, if pinned (until stop)
        self._cores_before = None
        if self.sim_pool is not None and self.sim_pool.server_cores is not None:
            from hybridviz.sim.pool import pin_threads, usable_cores

            before = usable_cores()
            if pin_threads(self.sim_pool.server_cores):
                self.server_cores, self._cores_before = self.sim_pool.server_cores, before
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        _freeze_startup_objects()
        self._interval_before = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_INTERVAL)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def _connect(self, client) -> None:
        try:
            session = self._session_class(client, self.scene_id, sim_pool=self.sim_pool)
        except Exception as exc:  # noqa: BLE001 - the tab says why instead of hanging
            import traceback

            traceback.print_exc()
            client.add_notification("The app could not start this tab", f"{type(exc).__name__}: {exc}",
                                    color="red")
            return
        client.camera.on_update(lambda _camera: session.on_camera())
        with self._lock:
            self.sessions[client.client_id] = session
        for extra in _extra_panel_factories:
            extra(session)

    def _disconnect(self, client) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None and hasattr(session, "close"):
            session.close()

    def stop(self) -> None:
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for session in sessions:
            if hasattr(session, "close"):
                session.close()
        self.server.stop()
        if self.sim_pool is not None:
            self.sim_pool.close()
            self.sim_pool = None
        sys.setswitchinterval(self._interval_before)  # the process goes on (a test, the load command)
        if self._cores_before is not None:  # ... as it was
            from hybridviz.sim.pool import pin_threads

            pin_threads(self._cores_before)
            self.server_cores = self._cores_before = None


def _freeze_startup_objects() -> None:
    """Take what is alive once the app is up (modules, viser's, numpy's and Pinocchio's objects, 98k)
    out of the cyclic garbage collector's sight: under a class's load each full collection traversed
    all ~150k objects for 50-130 ms holding the GIL, a pause that every drag in flight waited out,
    16-19 times in 100 s. Objects made later (sessions, their handles) are collected as usual."""
    gc.collect()
    gc.freeze()


def _start_pool(pin: bool = False):
    """The simulation worker processes (one per core the server does not keep, at least one; with
    `pin`, each on a core of its own, the first core left to the server: ``simpool.core_plan``), or
    None: the tabs then step in threads here (and nothing is pinned)."""
    try:
        from hybridviz.sim.pool import SimPool

        return SimPool(pin=pin)
    except Exception as exc:  # noqa: BLE001 - the app still works, each tab simulates in a thread
        sys.stderr.write(f"hybridviz: simulation workers unavailable ({type(exc).__name__}: {exc}); "
                         "simulations run in the server process\n")
        return None


# Panels that other features add to every session (the simulation panel registers here).
_extra_panel_factories: list = []


def run_serve(args) -> int:
    """Serve the app until interrupted; print the URL actually served."""
    try:
        app = App(host=args.host, port=args.port, scene=args.scene, pin_cores=True)
    except OSError as exc:
        raise HybridvizError(f"cannot serve on {args.host}:{args.port}: {exc.strerror}") from None
    if app.port_was_taken or app.port != args.port:
        sys.stdout.write(f"port {args.port} is taken; serving on port {app.port} instead\n")
    sys.stdout.write(f"hybridviz is running at {app.url}  (scene {app.scene_id}; Ctrl+C to stop)\n")
    sys.stdout.flush()
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return 0
    finally:
        app.stop()


run = run_serve
