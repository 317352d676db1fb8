"""Browser tooling shared by the end-to-end tests and :mod:`hybridviz.tools.screenshot` (Playwright + Debian's
Chromium, imported only by them): launch, connect a tab to its server-side session, find the gizmo
on screen."""

from __future__ import annotations

import time

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def launch(playwright):
    """Launch headless Chromium with the flags that work on this machine (software WebGL)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)


def wait_until(predicate, timeout: float = 20.0, interval: float = 0.05, message: str = "condition"):
    """Poll `predicate` until it returns a truthy value; raise TimeoutError naming `message`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {message}")


def connect(app, context, timeout: float = 60.0):
    """Open the app in `context`; return (page, session) once the tab is connected and drawn."""
    before = set(app.sessions)
    page = context.new_page()
    page.goto(app.url)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=timeout * 1000)
    new = wait_until(lambda: set(app.sessions) - before, timeout, message="the tab's session")
    session = app.sessions[next(iter(new))]
    page.get_by_text("Apply motion").first.wait_for(timeout=timeout * 1000)
    page.wait_for_function("() => window.__viserMutable && window.__viserMutable.nodeRefFromName"
                           " && window.__viserMutable.nodeRefFromName['/gizmo']", timeout=timeout * 1000)
    wait_until(lambda: session._camera_fitted, timeout, message="the camera fit")
    return page, session


def node_screen_point(page, name: str, offset=(0.0, 0.0, 0.0)) -> tuple[float, float]:
    """Return the page coordinates of a scene node's origin plus a world offset [m] on the canvas."""
    return tuple(page.evaluate(
        """([name, offset]) => {
            const m = window.__viserMutable;
            const obj = m.nodeRefFromName[name];
            obj.updateWorldMatrix(true, false);
            // The node's position is in viser's world frame (its parent's frame); three.js's own
            // world is y-up, so offset in the parent's frame and map through it.
            const v = obj.position.clone();
            v.x += offset[0]; v.y += offset[1]; v.z += offset[2];
            obj.parent.updateWorldMatrix(true, false);
            obj.parent.localToWorld(v);
            v.project(m.camera);
            const canvas = document.querySelector('canvas');
            const r = canvas.getBoundingClientRect();
            return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
        }""", [name, list(offset)]))


def drag_node(page, name: str, offsets, dx: float, dy: float) -> None:
    """Drag a scene node's handle with the mouse: press at the node's origin plus an offset [m] and pull
    it (dx, dy) pixels in ten steps. In headless Chromium a press on a handle now and then picks nothing
    (the node, which the server places where a drag leaves it, does not move within 3 s); the next
    offset of `offsets` (points along the same handle) is then tried, and a node none of them moves
    raises."""
    where = """(name) => { const o = window.__viserMutable.nodeRefFromName[name];
                          return [o.position.x, o.position.y, o.position.z]; }"""
    for offset in offsets:
        before = page.evaluate(where, name)
        x, y = node_screen_point(page, name, offset)
        page.mouse.move(x - 3, y + 3)
        page.wait_for_timeout(50)
        page.mouse.move(x, y)  # a hover first: the handle is picked before the press
        page.wait_for_timeout(50)
        page.mouse.down()
        for i in range(1, 11):
            page.mouse.move(x + dx * i / 10, y + dy * i / 10)
            page.wait_for_timeout(40)
        page.mouse.up()
        for _ in range(30):
            page.wait_for_timeout(100)
            if page.evaluate(where, name) != before:
                return
    raise TimeoutError(f"the mouse did not move the node {name!r} from any of {len(offsets)} points")


def dismiss_notifications(page) -> None:
    """Close every notification on the page (e.g. the software-WebGL notice)."""
    try:
        page.locator(".mantine-Notification-closeButton").first.wait_for(timeout=3000)
    except Exception:  # noqa: BLE001 - no notification to close
        return
    for button in page.locator(".mantine-Notification-closeButton, .mantine-Notification-root button").all():
        try:
            button.click(timeout=1000)
        except Exception:  # noqa: BLE001 - a notification may close itself meanwhile
            pass
