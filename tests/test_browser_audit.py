"""A teacher's scene off the defaults, in Chromium: the 5 mm arm of tests/scenes/audit_tiny.toml.

What only the page shows: its note under the title, and a mouse drag of its gizmo, which moves dr by
the arm's own size (clamped to 0.3 m times its size) instead of stopping at "a singular
configuration" with dr = 0, as every drag of it once did.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

from hybridviz.tools import browser as tooling

pytestmark = pytest.mark.browser
TINY = Path(__file__).resolve().parent / "scenes" / "audit_tiny.toml"
X_ARROW = [(0.15, 0.0, 0.0), (0.12, 0.0, 0.0), (0.18, 0.0, 0.0)]  # points along the gizmo's x arrow [m]


@pytest.fixture(scope="module")
def tiny_app():
    from hybridviz.ui.server import App

    app = App(host="127.0.0.1", port=0, scene=str(TINY))
    yield app
    app.stop()


def test_a_mouse_drag_moves_a_tiny_arm_by_its_own_size(tiny_app, browser):
    from hybridviz import motion
    from hybridviz.ui.session import DR_MAX_TRANSLATION

    for _ in range(3):  # now and then a headless page's gizmo takes no press at all: a new tab then
        context = browser.new_context(viewport={"width": 1400, "height": 900})
        page, session = tooling.connect(tiny_app, context)
        assert session.scene.id == "audit_tiny"
        page.get_by_text("This scene's longest robot reaches 0.0046 m").wait_for(timeout=10_000)
        tooling.dismiss_notifications(page)
        before = session.dr.copy()
        try:
            page.wait_for_timeout(500)
            tooling.drag_node(page, "/gizmo", X_ARROW, 80.0, 0.0)
            break
        except TimeoutError:
            context.close()
    else:
        raise AssertionError("no tab's gizmo moved under the mouse")
    try:
        reach = DR_MAX_TRANSLATION * motion.size_factor(session.mechanism)
        tooling.wait_until(lambda: abs(session.dr[0] - before[0]) > 1e-5, message="the drag to move dr")
        time.sleep(0.5)
        assert 0.0 < math.hypot(*session.dr[:2]) <= reach * (1 + 1e-9), session.dr
        text = page.locator("body").inner_text()
        assert "singular configuration" not in text, text[-2000:]
    finally:
        context.close()
