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
