"""The ``serve`` command: a viser server where every browser tab gets its own :class:`Session`."""

from __future__ import annotations

import gc
import queue
import socket
import sys
import threading
import time
import warnings

from hybridviz.errors import HybridvizError

GIL_SWITCH_INTERVAL = 0.001  # [s] Python's default is 0.005; see App
SESSION_THREADS = 16  # threads that build and close the tabs' sessions (a build once waited for the worker's answer;
# with 4 or 8 a class arriving under load queued behind those round trips: 23-24 of 30 sessions seen in a load run)
STOP_WAIT = 10.0  # [s] stop waits this long for each of them to finish its work


def port_is_free(host: str, port: int) -> bool:
    """Return True if nothing listens on host:port."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def network_warning(host: str, port: int, addresses=None) -> str | None:
    """The warning for a server open to every network (host 0.0.0.0 or ::), with the URLs students
    can open (this machine's addresses: nobody can open 0.0.0.0); None for any other host."""
    if host not in ("0.0.0.0", "::"):
        return None
    addresses = machine_addresses() if addresses is None else addresses
    urls = "  ".join(f"http://{a}:{port}/" for a in addresses) or "(this machine has no network address)"
    return (f"warning: --host {host} opens the app to every network this machine is on: anyone who can "
            f"reach it can use it. Students open {urls}")


def _check_bindable(host: str) -> None:
    """A one-line error if `host` is no address of this machine (viser would fail in its thread)."""
    import ipaddress

    family = socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, 0))
        except OSError as exc:
            raise HybridvizError(f"cannot serve on {host}: {exc.strerror} (give an address of this machine, "
                                 "127.0.0.1 or 0.0.0.0)") from None


def machine_addresses() -> list[str]:
    """This machine's IPv4 addresses other than loopback (what students type), read from the network
    interfaces without any name look-up (which can hang on a machine without DNS)."""
    import fcntl
    import struct

    addresses = []
    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for name in names:
            try:
                packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name[:15].encode()))  # SIOCGIFADDR
            except OSError:
                continue  # no IPv4 address on this interface
            address = socket.inet_ntoa(packed[20:24])
            if not address.startswith("127.") and address not in addresses:
                addresses.append(address)
    return addresses


class App:
    """The running app: one viser server and a Session per connected client.

    The process's GIL switch interval is GIL_SWITCH_INTERVAL: a drag's redraw (~0.25 ms of CPU) runs on
    the drag thread, which waits for the GIL while the event loop or the simulation drawer holds it,
    up to one interval each time. In two interleaved pairs of load runs (30 students), 1 ms instead of
    5 gave median drag latencies of 18.6 and 19.4 ms against 22.0 and 20.7, p95 40.8 and 36.6 against
    41.1 and 40.1, with as many simulation runs in real time.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, scene: str = "jig_hand",
                 verbose: bool = False, pin_cores: bool = False, scenes_dir=None):
        import viser

        from hybridviz.catalog import from_command_line
        from hybridviz.mechanism import Mechanism
        from hybridviz.ui.session import Session

        # The tabs offer the scenes of scenes/ (or scenes_dir), and `scene` if it is a path (from the
        # command line): by id only, whatever a client asks for.
        self.scenes, scene = from_command_line(scene, scenes_dir)
        # An unknown or refused scene (a file that does not load, a loop that does not close, an
        # impossible default task) is a one-line error before anything starts, not an error in every tab.
        Mechanism(self.scenes.load(scene))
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
        self._building: dict[int, bool] = {}  # client id -> closed while its session is being built
        self._work: queue.SimpleQueue = queue.SimpleQueue()  # (work, args) for the session threads; None: stop
        self._threads = [threading.Thread(target=self._serve_work, name="hybridviz-session", daemon=True)
                         for _ in range(SESSION_THREADS)]
        for thread in self._threads:
            thread.start()
        self._session_options = {"scenes": self.scenes}
        from hybridviz.ui import guard
        from hybridviz.ui.workers import thread_safe_wakeups

        guard.install_server(self.server)
        thread_safe_wakeups(self.server._websock_server._broadcast_buffer)  # noqa: SLF001 - viser's own buffer
        self.server._websock_server.on_client_connect(self._guard_connection)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        # A tab closed during its build (or a drag) is drawn into until its session closes: viser warns
        # of every message kind queued on its closed connection, which says nothing wrong here.
        warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)
        _freeze_startup_objects()
        self._interval_before = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_INTERVAL)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    async def _guard_connection(self, conn) -> None:
        """A new websocket (before its first message is served): check what it sends (``guard``);
        our threads may wake its sender (``thread_safe_wakeups``)."""
        from hybridviz.ui import guard
        from hybridviz.ui.workers import thread_safe_wakeups

        def notify(title: str, body: str) -> None:
            client = self.server.get_clients().get(conn.client_id)
            if client is not None:
                client.add_notification(title, body, auto_close_seconds=8.0, color="red")

        guard.install(conn, notify)
        thread_safe_wakeups(conn.get_message_buffer())

    async def _connect(self, client) -> None:
        """On the event loop, in order with :meth:`_disconnect`: the session is built on a thread
        of its own (~40 ms of work; its simulation is asked of the worker without waiting), and a
        disconnect that comes first cancels it."""
        with self._lock:
            self._building[client.client_id] = False  # True once its tab has gone
        self._spawn(self._build, client)

    def _spawn(self, work, *args) -> None:
        """Run `work` on one of the app's SESSION_THREADS, so a class arriving at once builds its
        sessions side by side. The threads are started once (a thread per build cost the server
        ~90 MB of RSS over 200 tabs: every new thread's malloc arena kept its share)."""
        self._work.put((work, args))

    def _serve_work(self) -> None:
        while (item := self._work.get()) is not None:
            work, args = item
            try:
                work(*args)
            except Exception:  # noqa: BLE001 - a session's close failed; the thread serves on
                import traceback

                traceback.print_exc()

    def _build(self, client) -> None:
        client_id = client.client_id
        with self._lock:
            if self._building.get(client_id, True):  # closed before its build began
                self._building.pop(client_id, None)
                return
        session = None
        try:
            session = self._session_class(client, self.scene_id, sim_pool=self.sim_pool,
                                          **self._session_options)
            client.camera.on_update(lambda _camera: session.on_camera())
            for extra in _extra_panel_factories:
                extra(session)
        except Exception as exc:  # noqa: BLE001 - the tab says why instead of hanging
            import traceback

            traceback.print_exc()
            if session is not None and hasattr(session, "close"):
                session.close()
            session = None
            client.add_notification("The app could not start this tab", f"{type(exc).__name__}: {exc}",
                                    color="red")
        with self._lock:
            gone = self._building.pop(client_id, True)
            if session is not None and not gone:
                self.sessions[client_id] = session
        if session is not None and gone and hasattr(session, "close"):
            session.close()  # its tab closed while it was being built

    async def _disconnect(self, client) -> None:
        """On the event loop, in order with :meth:`_connect`: close the session (off the loop: a
        worker round trip can take a while), or mark the build under way to be undone."""
        with self._lock:
            if client.client_id in self._building:
                self._building[client.client_id] = True
            session = self.sessions.pop(client.client_id, None)
        if session is not None and hasattr(session, "close"):
            self._spawn(session.close)

    def session_count(self) -> int:
        """Sessions alive or being built (a test's and the soak's measure of leaks)."""
        with self._lock:
            return len(self.sessions) + len(self._building)

    def stop(self) -> None:
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for session in sessions:
            if hasattr(session, "close"):
                session.close()
        self.server.stop()
        for _ in self._threads:
            self._work.put(None)
        for thread in self._threads:
            thread.join(STOP_WAIT)
        with self._lock:
            late = list(self.sessions.values())  # built while the server stopped
            self.sessions.clear()
        for session in late:
            if hasattr(session, "close"):
                session.close()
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
    _check_bindable(args.host)
    try:
        app = App(host=args.host, port=args.port, scene=args.scene, pin_cores=True, scenes_dir=args.scenes)
    except OSError as exc:
        raise HybridvizError(f"cannot serve on {args.host}:{args.port}: {exc.strerror}") from None
    if args.port != 0 and (app.port_was_taken or app.port != args.port):
        sys.stdout.write(f"port {args.port} is taken; serving on port {app.port} instead\n")
    sys.stdout.write(f"hybridviz is running at {app.url}  (scene {app.scene_id}; Ctrl+C to stop)\n")
    warning = network_warning(args.host, app.port)
    if warning is not None:
        sys.stderr.write(warning + "\n")
    sys.stdout.flush()
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return 0
    finally:
        app.stop()


run = run_serve
