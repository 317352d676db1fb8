"""Exports of one session besides the snapshot JSON: PNG bytes of a render and a standalone HTML page.

The standalone page is viser's ``as_html()`` of the session's 3D view (redrawn into a private
export server, stopped after each export, since ``as_html`` exists only on ``server.scene``) with the matrices,
the motion numbers, the checks and the legend appended, so it opens offline.
"""

from __future__ import annotations

import html
import struct
import threading
import zlib

import numpy as np

from hybridviz.ui import drawing, panels

_export_lock = threading.Lock()


def png_bytes(image: np.ndarray) -> bytes:
    """Encode an (H, W, 3) or (H, W, 4) uint8 image as PNG."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape[:2]
    channels = 1 if image.ndim == 2 else image.shape[2]
    color_type = {1: 0, 3: 2, 4: 6}[channels]
    raw = b"".join(b"\x00" + image[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def _server():
    """A private viser server for one export (~0.1 s to start): stopped after it, so no second server
    stays listening on a loopback port once the page is made."""
    import viser

    return viser.ViserServer(host="127.0.0.1", port=0, verbose=False)


def standalone_html(session) -> str:
    """Return a self-contained HTML page of the session's 3D view and its matrices."""
    analysis = session.analysis
    with _export_lock:
        server = _server()
        try:
            api = server.scene
            api.reset()
            drawing.flat_lighting(api)
            view = drawing.MechanismView(api, session.mechanism)
            view.update(analysis.q)
            filtered, allowable = session.motions(analysis)
            for name, color, end in (("allowable", "ghost_allowable", allowable), ("filtered", "ghost_filtered", filtered)):
                drawing.GhostArm(api, session.mechanism, name, drawing.P[color]).update(None if end is None else end.q)
            drawing.VectorArrows(api).update(analysis)
            drawing.TwistSpaceView(api, session.inset_origin).update(analysis)
            drawing.ScaleBar(api, (session.view_box[0, 0] + 0.05, session.view_box[0, 1] + 0.08))
            drawing.SceneLegend(api, (session.view_box[0, 0] + 0.75, session.view_box[0, 1] + 0.3))
            pose = session.camera_pose(aspect=16 / 9, covered=0.38)  # the report's panel: at most 36 % wide
            server.initial_camera.position = pose["position"]
            server.initial_camera.look_at = pose["look_at"]
            server.initial_camera.up = pose["up"]
            server.initial_camera.fov = pose["fov"]
            page = api.as_html()
            api.reset()
        finally:
            server.stop()
    report = (f'<style>{panels.css()} #hv-report {{ padding: 12px 18px; font-family: system-ui, sans-serif; }}'
              '</style><section id="hv-report">'
              f"<h2>hybridviz: {html.escape(session.scene.title)}</h2>"
              f"{panels.settings_html(analysis, session.scene)}{drawing.TwistSpaceInset().svg(analysis)}"
              f"{panels.motion_html(analysis)}{panels.landing_html(analysis, filtered, allowable)}{panels.checks_html(analysis)}{panels.legend_html()}"
              f"{panels.matrices_html(analysis, session.scene)}</section>")
    # The viewer fills the window; put the report in a scrollable panel beside it.
    report = ('<div style="position:fixed;right:0;top:0;bottom:0;width:min(460px, 36vw);overflow:auto;'
              'background:#fff;border-left:1px solid #ddd;z-index:1000">' + report + "</div>")
    end = page.rindex("</body>")
    return page[:end] + report + page[end:]
