"""A picture a student can trust (issue 19), in headless Chromium against a live server: Apply lands
where the panel says, nothing crosses the environment, a drag during a run keeps the contact, the
panel fits beside the figure, the view stays planar, no exception text reaches the page, the PNG holds
the whole figure without the gizmo, and a tampered snapshot is refused. One server and one browser
for the module (conftest's session fixtures); each test opens its own tab."""

from __future__ import annotations

import io
import json
import math
import time

import numpy as np
import pytest

from hybridviz import motion
from hybridviz.tools.browser import dismiss_notifications, wait_until


def _independent_kinematics():
    """test_motion's planar kinematics written from the scene files (not the product's)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("_kinematics", Path(__file__).with_name("test_motion.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.body_points, module.closure, module.ee_pose


body_points, closure, ee_pose = _independent_kinematics()

DRAGS = {  # small, large, and (jig hand) upward
    "jig_hand": ((0.03, 0.01, 0.0), (-0.28, -0.1, 0.0), (0.0, 0.1, 0.0)),
    "peg_in_hole": ((0.01, -0.02, 0.0), (0.0, -0.25, 0.3), (0.0, 0.1, 0.0)),
    "two_robot_grasp": ((0.02, 0.01, 0.05), (-0.25, 0.15, -0.6), (0.0, 0.2, 0.0)),
}


@pytest.fixture()
def tab(open_tab):
    def opener(size=(1280, 720)):
        page, session = open_tab()
        page.set_viewport_size({"width": size[0], "height": size[1]})
        dismiss_notifications(page)
        return page, session
    return opener


def _notifications(page) -> str:
    return " ".join(page.locator(".mantine-Notification-root").all_inner_texts())


@pytest.mark.parametrize("scene_id", sorted(DRAGS))
def test_apply_lands_on_the_essential_request_or_says_why_and_nothing_crosses_the_environment(tab, scene_id):
    page, session = tab()
    if session.scene.id != scene_id:
        with session.lock:
            session.set_scene(scene_id)
    for dr in DRAGS[scene_id]:
        with session.lock:
            session.reset()
            q0 = session.q.copy()
            p, a = session.analysis.T_world_ee
        dismiss_notifications(page)
        session.drag(p[0] + dr[0], p[1] + dr[1], a + dr[2], snap=True)
        with session.lock:
            dr_used = session.dr.copy()  # limited to what the mechanism reaches, if it was
            E_p = np.asarray(session.analysis.E_p)
            ghosts = [g for g in session.motions(session.analysis)]
        page.get_by_role("button", name="Apply motion", exact=True).click()
        wait_until(lambda: not np.array_equal(session.q, q0) or "Apply" in _notifications(page),
                   timeout=15, message="the Apply")
        time.sleep(0.3)
        with session.lock:
            q = session.q.copy()
        moved = ee_pose(session.mechanism, q) - ee_pose(session.mechanism, q0)
        moved[2] = math.atan2(math.sin(moved[2]), math.cos(moved[2]))
        missing = np.abs(E_p.T @ (np.asarray(dr) - moved))  # [m] or [rad]
        said = _notifications(page)
        if np.any(missing > 1e-3):  # 1 mm or 1 mrad
            assert "limited" in said or "stopped short" in said, (scene_id, dr, missing, said)
            assert np.all(np.abs(E_p.T @ (dr_used - moved)) < 1e-3), "Apply lands where the limited drag says"
        assert "Traceback" not in page.inner_text("body")
        assert closure(session.mechanism, q) < 1e-9
        for configuration in [q] + [g.q for g in ghosts if g is not None]:
            assert motion.environment_crossing(session.mechanism, configuration) == ""
            if scene_id == "jig_hand":
                assert body_points(session.mechanism, configuration)[:, 1].min() > -1e-6


def test_a_ten_centimetre_upward_target_drag_during_a_jig_hand_run_does_not_diverge(tab):
    page, session = tab()
    panel = session.simulation
    page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: panel.sim is not None and panel.sim.t > 1.0, timeout=30, message="the run")
    assert page.get_by_role("button", name="Apply motion", exact=True).is_disabled()
    x, y, angle = session.gizmo.pose()
    record = panel._last_record()
    assert math.hypot(x - record.ee_target[0], y - record.ee_target[1]) < 0.05, "the gizmo follows the run"
    session.drag(x, y + 0.10, angle, snap=True)
    t_drag = panel.sim.t
    wait_until(lambda: panel.sim.t > t_drag + 2.0, timeout=60, message="two simulated seconds")
    record = panel._last_record()
    page.get_by_role("button", name="Pause", exact=True).click()
    assert getattr(panel.sim, "lost", None) is None
    assert np.all(np.isfinite(record.q))
    assert record.in_contact or "limited" in _notifications(page)
    assert abs(record.contact_force[1] + 20.0) < 5.0, "the arm still presses on the surface"
    assert "diverged" not in page.inner_text("body")
    page.get_by_role("button", name="Reset", exact=True).click()


def _boxes(page) -> dict:
    """Screen boxes [px] (x0, y0, x1, y1): the control panel, the twist-space inset, the canvas, and
    the arm with its ghosts (the world boxes of every visible part, projected, clipped to the canvas:
    what is drawn)."""
    return page.evaluate("""() => {
        const m = window.__viserMutable, canvas = document.querySelector('canvas');
        const r = canvas.getBoundingClientRect();
        const project = (names) => {
            const pts = [];  // the corners of every visible part's world bounding box, on screen
            for (const name of names) {
                const o = m.nodeRefFromName[name];
                if (!o || !o.visible) continue;
                o.updateWorldMatrix(true, true);
                o.traverseVisible((c) => {
                    if (!c.geometry) return;
                    let box;
                    if (c.isInstancedMesh) { c.computeBoundingBox(); box = c.boundingBox.clone(); }
                    else { c.geometry.computeBoundingBox(); box = c.geometry.boundingBox.clone(); }
                    if (!box || box.isEmpty()) return;
                    box.applyMatrix4(c.matrixWorld);
                    for (const x of [box.min.x, box.max.x]) for (const y of [box.min.y, box.max.y])
                        for (const z of [box.min.z, box.max.z]) {
                            const v = box.min.clone().set(x, y, z); v.project(m.camera);
                            pts.push([r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height]);
                        }
                });
            }
            if (!pts.length) return null;
            const xs = pts.map(p => p[0]), ys = pts.map(p => p[1]);
            const box = [Math.max(r.left, Math.min(...xs)), Math.max(r.top, Math.min(...ys)),
                         Math.min(r.right, Math.max(...xs)), Math.min(r.bottom, Math.max(...ys))];
            return box[0] < box[2] && box[1] < box[3] ? box : null;
        };
        let best = null;
        for (const el of document.querySelectorAll('div')) {  // the control panel: the widest box at the right
            const b = el.getBoundingClientRect();
            if (b.width > 250 && b.width < 600 && b.height > 200 && b.right > window.innerWidth - 40 &&
                b.left > window.innerWidth / 2 && (!best || b.width * b.height > best.width * best.height)) best = b;
        }
        const inset = document.querySelector('svg[data-inset]');
        const i = inset && inset.getBoundingClientRect();
        return {panel: best && [best.left, best.top, best.right, best.bottom],
                inset: i && i.width > 0 ? [i.left, i.top, i.right, i.bottom] : null,
                canvas: [r.left, r.top, r.right, r.bottom],
                arm: project(['/mech', '/ghost_allowable', '/ghost_filtered'])};
    }""")


def _settled_boxes(page) -> dict:
    """The boxes once two looks 0.4 s apart agree (the page has drawn the new scene and view)."""
    previous = None
    for _ in range(20):
        time.sleep(0.4)
        boxes = _boxes(page)
        if previous is not None and all(
                (boxes[k] is None) == (previous[k] is None) and (boxes[k] is None or np.allclose(boxes[k], previous[k], atol=1.0))
                for k in boxes):
            return boxes
        previous = boxes
    return boxes


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _assert_apart(boxes, where) -> None:
    assert boxes["panel"] and boxes["inset"] and boxes["arm"], (where, boxes)
    assert not _overlap(boxes["panel"], boxes["inset"]), (where, boxes)
    assert not _overlap(boxes["panel"], boxes["arm"]), (where, boxes)
    assert not _overlap(boxes["inset"], boxes["arm"]), (where, boxes)
    assert not _overlap(boxes["inset"], boxes["canvas"]) and not _overlap(boxes["panel"], boxes["canvas"]), \
        (where, "the figure's canvas is beside the panels, never under them", boxes)


@pytest.mark.parametrize("size", [(1280, 720), (1600, 900)])
def test_the_panel_leaves_the_inset_and_the_arm_uncovered_and_tables_fit_or_scroll(tab, size):
    page, session = tab(size)
    for scene_id in ("jig_hand", "two_robot_grasp", "peg_in_hole"):
        with session.lock:
            session.set_scene(scene_id)
            session.reset_view()
        boxes = _settled_boxes(page)
        _assert_apart(boxes, (scene_id, size))
        canvas = boxes["canvas"]
        arm = boxes["arm"]
        assert arm[0] > canvas[0] + 1 and arm[2] < canvas[2] - 1, (scene_id, size, "the fitted view shows the whole arm", boxes)
        assert size[0] - (canvas[2] - canvas[0]) < 720, "the canvas keeps most of the width"
    # The first things a student does are on the first screen of the panel, without scrolling.
    for name in ("Apply motion", "Reset arm"):
        button = page.get_by_role("button", name=name, exact=True).bounding_box()
        assert button and button["y"] + button["height"] <= size[1], name
    assert page.get_by_role("checkbox", name="y", exact=True).first.bounding_box()["y"] < size[1]
    page.get_by_text("Matrices", exact=True).first.click()
    time.sleep(0.8)
    tables = page.evaluate("""() => [...document.querySelectorAll('[data-matrix-box]')].map(box => {
        const scroll = box.querySelector('.hv-scroll'), table = box.querySelector('table');
        const style = getComputedStyle(scroll);
        return [box.dataset.matrixBox, scroll.clientWidth, table.scrollWidth, style.overflowX,
                box.getBoundingClientRect().right, box.parentElement.getBoundingClientRect().right];
    })""")
    assert len(tables) >= 9
    for name, visible, content, overflow, right, parent_right in tables:
        assert visible >= content or overflow in ("auto", "scroll"), (name, visible, content, overflow)
        assert right <= parent_right + 1, f"{name} runs out of its panel"
    page.get_by_text("Matrices", exact=True).first.click()


def test_the_inset_stays_put_beside_the_arm_after_a_pan_a_zoom_and_three_applies(tab):
    page, session = tab((1280, 720))
    with session.lock:
        session.set_scene("jig_hand")
        session.reset_view()
    before = _settled_boxes(page)
    _assert_apart(before, "fitted")
    canvas = before["canvas"]
    cx, cy = (canvas[0] + canvas[2]) / 2, (canvas[1] + canvas[3]) / 2
    page.mouse.move(cx, cy + 150)  # a pan (right-button drag) toward the inset, then a zoom in
    page.mouse.down(button="right")
    page.mouse.move(cx - 200, cy + 150, steps=10)
    page.mouse.up(button="right")
    page.mouse.wheel(0, -300)
    time.sleep(0.5)
    for _ in range(3):
        with session.lock:
            p, a = session.analysis.T_world_ee
        session.drag(p[0] - 0.12, p[1] + 0.03, a, snap=True)
        page.get_by_role("button", name="Apply motion", exact=True).click()
        time.sleep(0.6)
    after = _settled_boxes(page)
    assert after["arm"] != before["arm"], "the pan and zoom moved the figure"
    assert np.allclose(after["inset"], before["inset"], atol=1.0), "the inset keeps its place and size on screen"
    _assert_apart(after, "after a pan, a zoom and three Applies")


def test_no_plot_tick_label_is_clipped(tab):
    page, session = tab()
    panel = session.simulation
    page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: panel.sim is not None and panel.sim.t > 1.5, timeout=30, message="the run")
    page.get_by_role("button", name="Pause", exact=True).click()
    time.sleep(1.0)
    clipped = page.evaluate("""() => {
        const out = [];
        for (const plot of document.querySelectorAll('.uplot')) {
            const box = plot.getBoundingClientRect();
            for (const tick of plot.querySelectorAll('.u-axis div')) {
                const t = tick.getBoundingClientRect();
                if (!tick.textContent.trim() || t.width === 0) continue;
                const range = document.createRange(); range.selectNodeContents(tick);
                const text = range.getBoundingClientRect();
                if (text.left < box.left - 0.5 || text.right > box.right + 0.5 || text.width > t.width + 0.5 &&
                    getComputedStyle(tick).overflow === 'hidden') out.push(tick.textContent);
            }
        }
        return [document.querySelectorAll('.uplot').length, out];
    }""")
    assert clipped[0] >= 3 and clipped[1] == [], clipped
    page.get_by_role("button", name="Reset", exact=True).click()


def test_an_empty_canvas_drag_does_not_rotate_the_view(tab):
    page, session = tab()
    camera = session.owner.camera

    def direction():
        d = np.asarray(camera.position, float) - np.asarray(camera.look_at, float)
        return d / np.linalg.norm(d)

    before = direction()
    assert before[2] > 0.9999
    page.mouse.move(120, 650)
    page.mouse.down()
    page.mouse.move(380, 520, steps=12)
    page.mouse.up()
    time.sleep(1.0)
    wait_until(lambda: direction()[2] > 0.9999, timeout=5, message="the top view back")
    assert np.allclose(direction(), before, atol=1e-4)
    # A tilted report far from the view (viser's default camera, 5 m away, as a report from before the
    # fit reached the browser) is turned back to the top view at the view's own zoom, not at 5 m.
    distance = float(np.linalg.norm(np.asarray(camera.position, float) - np.asarray(camera.look_at, float)))
    look_at = np.asarray(camera.look_at, float)
    camera.position = tuple(look_at + np.array([3.0, 3.0, 3.0]))
    camera.look_at = tuple(look_at)  # (setting the position alone moves look_at along)
    assert direction()[2] < 0.9
    wait_until(lambda: direction()[2] > 0.9999, timeout=10, message="the top view back after a far tilt")
    after = float(np.linalg.norm(np.asarray(camera.position, float) - np.asarray(camera.look_at, float)))
    assert abs(after - distance) < 1e-3 * distance, (after, distance)


def test_unticking_every_essential_position_shows_no_exception_text(tab):
    page, session = tab()
    for axis in ("x", "y"):
        page.get_by_role("checkbox", name=axis, exact=True).first.click()
        time.sleep(0.5)
    wait_until(lambda: session.analysis.position_names == (), timeout=10, message="the unticking")
    time.sleep(1.0)
    text = page.inner_text("body")
    for word in ("Error", "Traceback", "Assertion", "data must have"):
        assert word not in text, word
    page.get_by_role("button", name="Reset arm", exact=True).click()


def test_the_exported_png_holds_the_whole_mechanism_and_no_gizmo(tab, tmp_path):
    import imageio.v3 as iio

    page, session = tab((1600, 900))
    for scene_id in ("two_robot_grasp", "peg_in_hole"):
        with session.lock:
            session.set_scene(scene_id)
        time.sleep(1.0)
        with page.expect_download(timeout=30_000) as info:
            page.get_by_role("button", name="Export PNG", exact=True).click()
        info.value.save_as(tmp_path / f"{scene_id}.png")
        image = np.asarray(iio.imread(tmp_path / f"{scene_id}.png"))
        rgb = image[..., :3].astype(int)
        drawn = (image[..., 3] > 0) & (rgb.sum(axis=-1) < 3 * 235) if image.shape[-1] == 4 else rgb.sum(-1) < 705
        rows, cols = np.nonzero(drawn)
        h, w = drawn.shape
        margin = 0.01
        assert rows.min() > margin * h and rows.max() < (1 - margin) * h, (scene_id, rows.min(), rows.max(), h)
        assert cols.min() > margin * w and cols.max() < (1 - margin) * w, (scene_id, cols.min(), cols.max(), w)
        # The same render with the gizmo shown differs from the export exactly where the gizmo is.
        assert session.gizmo.handle.visible, "the gizmo is back on the page"
        pose = session.camera_pose(aspect=w / h, covered=0.0)
        with_gizmo = session.owner.get_render(height=h, width=w, wxyz=(0.0, 1.0, 0.0, 0.0), position=pose["position"],
                                              fov=pose["fov"], transport_format="png", timeout=20.0)
        differs = np.abs(np.asarray(with_gizmo)[..., :3].astype(int) - rgb).sum(axis=-1) > 60
        assert differs.sum() > 200, f"{scene_id}: the gizmo is not in the figure's view, or it was in the export"


def test_a_tampered_snapshot_is_refused_on_import_and_the_session_is_unchanged(tab):
    page, session = tab()
    with session.lock:
        p, a = session.analysis.T_world_ee
    session.drag(p[0] + 0.05, p[1], a, snap=True)
    text = session.snapshot_text()
    data = json.loads(text)
    data["matrices"]["P_ap"][0][0] += 0.25
    tampered = json.dumps(data).encode()
    with session.lock:
        session.reset()
    before = session.snapshot_text()
    dismiss_notifications(page)
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Import snapshot").click()
    chooser.value.set_files(files=[{"name": "tampered.json", "mimeType": "application/json", "buffer": tampered}])
    page.get_by_text("disagree with their recomputation").first.wait_for(timeout=15_000)
    assert "matrices.P_ap[0][0]" in _notifications(page)
    assert session.snapshot_text() == before
