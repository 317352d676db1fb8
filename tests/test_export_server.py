"""Export HTML leaves no second server behind: viser's ``as_html`` needs a server of its own, which
is started for the export and stopped after it (it used to stay listening on a loopback port)."""

from __future__ import annotations

import os
import threading

from hybridviz.tools.browser import wait_until


def _listening_ports() -> set[int]:
    """The TCP ports this process listens on (its sockets' inodes in /proc/net/tcp*, state LISTEN)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[3] == "0A" and fields[9] in inodes:
                    ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def test_export_html_stops_its_server():
    import viser

    from hybridviz.ui import export
    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        session = Session(HeadlessOwner(server), "jig_hand")
        ports, threads = _listening_ports(), threading.active_count()
        assert server.get_port() in ports
        for _ in range(2):  # the first export and the next
            page = export.standalone_html(session)
            assert "hybridviz: Jig hand on a surface" in page and page.rstrip().endswith("</html>")
            assert _listening_ports() == ports
            wait_until(lambda: threading.active_count() <= threads, timeout=10.0, message="the export's threads to end")
        session.close()
    finally:
        server.stop()
