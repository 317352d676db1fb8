"""Make the README screenshot: ``python -m hybridviz.tools.screenshot [--out static/screenshot.png] [--scene jig_hand]``.

Starts the app on a free port, opens it in headless Chromium (the browser tests' tooling), sets a
readable dr with the Matrices folder closed, and saves the page.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hybridviz.tools import browser as tooling
from hybridviz.ui.server import App

ROOT = Path(__file__).resolve().parents[2]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "static" / "screenshot.png")
    parser.add_argument("--scene", default="jig_hand")
    parser.add_argument("--dr", nargs=3, type=float, default=(0.12, 0.16, 0.0))
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    app = App(host="127.0.0.1", port=0, scene=args.scene)
    try:
        with sync_playwright() as p:
            chromium = tooling.launch(p)
            context = chromium.new_context(viewport={"width": 1600, "height": 900}, device_scale_factor=1)
            page, session = tooling.connect(app, context)
            p_ee, angle = session.analysis.T_world_ee
            session.drag(p_ee[0] + args.dr[0], p_ee[1] + args.dr[1], angle + args.dr[2], snap=True)
            tooling.dismiss_notifications(page)
            time.sleep(2.0)
            tooling.dismiss_notifications(page)  # the browser's own (software WebGL) come late
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            chromium.close()
    finally:
        app.stop()
    sys.stdout.write(f"wrote {args.out}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
