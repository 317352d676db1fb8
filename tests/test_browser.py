"""End to end: Playwright drives Debian's Chromium against a live app server started by the fixtures.

Assertions read the page (what a student sees) and the tab's server-side session (what was computed).
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hybridviz.scene import discover, load_scene
from hybridviz.tools.browser import dismiss_notifications, drag_node, wait_until

pytestmark = pytest.mark.browser
ROOT = Path(__file__).resolve().parent.parent


def _choose_scene(page, session, scene_id: str) -> None:
    page.get_by_label("Scene").click()
    page.get_by_role("option", name=scene_id, exact=True).click()
    wait_until(lambda: session.scene.id == scene_id, message=f"scene {scene_id} to load")
    page.get_by_text(load_scene(scene_id).title + ".").first.wait_for(timeout=10_000)


def _checked(page, name: str) -> bool:
    return page.get_by_role("checkbox", name=name, exact=True).is_checked()


Y_ARROW = [(0.0, 0.15, 0.0), (0.0, 0.12, 0.0), (0.0, 0.18, 0.0)]  # points along the gizmo's y arrow [m]


def _drag_gizmo_y(page, session, pixels: float) -> None:
    """Grab the gizmo's y arrow with the mouse and pull it `pixels` up the screen."""
    page.wait_for_timeout(500)
    drag_node(page, "/gizmo", Y_ARROW, 0.0, -pixels)


def _download(page, button: str):
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name=button, exact=True).click()
    return info.value


def test_page_connects_and_the_canvas_renders(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    image = page.locator("canvas").first.screenshot()
    pixels = _decode_png_rgb(image)
    assert pixels.std() > 10, "the 3D canvas screenshot is blank"
    dark = np.count_nonzero(pixels.sum(axis=2) < 300)
    assert dark > 500, "the arm (dark links) is not drawn on the canvas"
    assert session.analysis.scene_id == "jig_hand"


def test_every_scene_loads_with_the_toggles_of_its_file(open_tab):
    page, session = open_tab()
    for scene_id in reversed(list(discover())):
        if session.scene.id != scene_id:
            _choose_scene(page, session, scene_id)
        scene = load_scene(scene_id)
        for axis in ("x", "y", "phi"):
            want = axis in scene.essential_position
            wait_until(lambda: _checked(page, axis) == want, 10, message=f"{scene_id}: position {axis}")
        for axis in scene.force_axis_names():
            want = axis in scene.essential_force
            wait_until(lambda: _checked(page, axis) == want, 10, message=f"{scene_id}: force {axis}")
        assert session.analysis.position_names == scene.essential_position


def test_ticking_phi_on_the_jig_hand_makes_the_task_infeasible_and_unticking_restores_it(open_tab):
    page, session = open_tab()
    assert page.get_by_text("Task feasible").is_visible()
    page.get_by_role("checkbox", name="phi", exact=True).check()
    page.get_by_text("Task infeasible").wait_for(timeout=10_000)
    assert not session.analysis.checks.position_feasible
    assert "Position task impossible" in page.inner_text("body")
    page.get_by_role("checkbox", name="phi", exact=True).uncheck()
    page.get_by_text("Task feasible").wait_for(timeout=10_000)
    assert session.analysis.checks.position_feasible


def test_a_mouse_drag_changes_dr_and_the_exported_snapshot_keeps_its_essential_part(open_tab, tmp_path):
    for _ in range(3):  # now and then a headless page's gizmo takes no press at all: a new tab then
        page, session = open_tab()
        dismiss_notifications(page)
        dr_before = session.dr.copy()
        try:
            _drag_gizmo_y(page, session, 60)
            break
        except TimeoutError:
            continue
    else:
        raise AssertionError("no tab's gizmo moved under the mouse")
    wait_until(lambda: abs(session.dr[1] - dr_before[1]) > 0.02, message="the drag to change dr")
    time.sleep(0.3)
    shown = page.locator('[data-vector="dr"]').inner_text()
    assert f"{session.dr[1]:.3g}" in shown, f"the panel does not show the dragged dr: {shown}"

    path = tmp_path / "snapshot.json"
    _download(page, "Export snapshot").save_as(path)
    data = json.loads(path.read_text())
    dr = np.array(data["motion"]["dr"])
    dr_filtered = np.array(data["motion"]["dr_filtered"])
    wP_ep = np.array(data["matrices"]["wP_ep"])
    assert np.allclose(dr, session.dr), "the snapshot's dr is not the dragged one"
    assert abs(dr[1] - dr_before[1]) > 0.02
    assert np.allclose(wP_ep @ dr_filtered, wP_ep @ dr, atol=1e-9), \
        "dr'' lost part of the essential (x, y) motion of the dragged dr"
    assert path.read_text() == session.snapshot_text(), "the download is not exactly snapshot.dumps"
    check = subprocess.run([sys.executable, "app.py", "snapshot", "--check", str(path)], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr


def test_importing_a_broken_file_shows_why_and_changes_nothing(open_tab, tmp_path):
    page, session = open_tab()
    page.get_by_role("checkbox", name="phi", exact=True).check()
    page.get_by_text("Task infeasible").wait_for(timeout=10_000)
    before = session.snapshot_text()
    broken = json.loads(before)
    broken["mechanism"]["joints"] = broken["mechanism"]["joints"][:2]
    for name, content, reason in (("garbage.json", b"{ this is not json", "invalid JSON"),
                                  ("short.json", json.dumps(broken).encode(), "mechanism.joints")):
        with page.expect_file_chooser() as chooser:
            page.get_by_role("button", name="Import snapshot").click()
        chooser.value.set_files(files=[{"name": name, "mimeType": "application/json", "buffer": content}])
        page.get_by_text(reason).first.wait_for(timeout=10_000)  # the notification says why
        assert "Import failed" in page.inner_text("body")
        assert session.snapshot_text() == before
        dismiss_notifications(page)
    assert _checked(page, "phi") and "Task infeasible" in page.inner_text("body")

    # A valid snapshot of another state restores it.
    page.get_by_role("button", name="Reset arm", exact=True).click()
    wait_until(lambda: session.snapshot_text() != before, message="the reset")
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Import snapshot").click()
    chooser.value.set_files(files=[{"name": "ok.json", "mimeType": "application/json", "buffer": before.encode()}])
    wait_until(lambda: session.snapshot_text() == before, message="the import to restore the state")
    wait_until(lambda: _checked(page, "phi"), 10, message="the phi checkbox to follow the import")


def test_two_browser_contexts_are_independent(open_tab):
    page_a, session_a = open_tab()
    page_b, session_b = open_tab()
    assert session_a is not session_b
    page_a.get_by_role("checkbox", name="phi", exact=True).check()
    page_a.get_by_text("Task infeasible").wait_for(timeout=10_000)
    _choose_scene(page_b, session_b, "peg_in_hole")
    time.sleep(0.5)
    assert session_a.scene.id == "jig_hand" and not session_a.analysis.checks.position_feasible
    assert session_b.analysis.checks.position_feasible
    assert not _checked(page_b, "phi")
    assert "Task feasible" in page_b.inner_text("body")
    assert page_a.get_by_label("Scene").input_value() == "jig_hand"


def test_png_glb_and_html_exports_download(open_tab, tmp_path):
    import trimesh

    page, session = open_tab()
    glb = _download(page, "Export GLB")
    glb.save_as(tmp_path / "scene.glb")
    loaded = trimesh.load(tmp_path / "scene.glb", file_type="glb")
    assert len(loaded.geometry) >= 5
    html_file = _download(page, "Export HTML")
    html_file.save_as(tmp_path / "scene.html")
    text = (tmp_path / "scene.html").read_text()
    assert "__VISER_EMBED_DATA__" in text and 'data-matrix="F_p"' in text
    png = _download(page, "Export PNG")
    png.save_as(tmp_path / "view.png")
    pixels = _decode_png_rgb((tmp_path / "view.png").read_bytes())
    assert pixels.shape[0] > 100 and pixels.std() > 5


def _decode_png_rgb(data: bytes) -> np.ndarray:
    import imageio.v3 as iio

    image = iio.imread(io.BytesIO(data), extension=".png")
    return np.asarray(image)[..., :3].astype(float)


def _arm_pose_on_page(page) -> list[float]:
    return page.evaluate("""() => {
        const o = window.__viserMutable.nodeRefFromName['/mech/link/arm/shoulder/elbow'];
        return [o.position.x, o.position.y, o.position.z, o.quaternion.w, o.quaternion.z];
    }""")


def test_play_updates_the_plots_and_pause_stops_the_arm(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    panel = session.simulation
    plot = page.locator(".uplot").first
    plot.scroll_into_view_if_needed()
    before_plot = plot.screenshot()
    before_arm = _arm_pose_on_page(page)
    page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: panel.sim.t > 1.0 and panel.plot_updates >= 5, 30, message="the simulation to run 1 s")
    page.wait_for_function("() => { const e = document.querySelector('[data-sim-t]');"
                           " return e && parseFloat(e.dataset.simT) > 0.5; }", timeout=10_000)
    assert plot.screenshot() != before_plot, "the contact-force plot did not change while playing"
    assert not np.allclose(_arm_pose_on_page(page), before_arm, atol=1e-6), "the arm did not move while playing"
    assert panel.frames / max(panel.sim.t, 1e-9) > 10, "the arm is redrawn too rarely"

    page.get_by_role("button", name="Pause", exact=True).click()
    wait_until(lambda: not panel.playing, message="the pause")
    time.sleep(0.3)
    t_paused, arm_paused = panel.sim.t, _arm_pose_on_page(page)
    time.sleep(1.0)
    assert panel.sim.t == t_paused, "the simulation kept running after Pause"
    assert np.allclose(_arm_pose_on_page(page), arm_paused, atol=1e-9), "the arm kept moving after Pause"
    page.get_by_role("button", name="Reset", exact=True).click()  # the simulation's (the arm's is "Reset arm")
    wait_until(lambda: panel.sim.t == 0.0, message="the simulation reset")


def test_play_uses_the_tabs_essential_variables_and_refuses_an_impossible_task(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    panel = session.simulation
    phi = page.get_by_role("checkbox", name="phi", exact=True)
    phi.check()
    page.get_by_text("Task infeasible").wait_for(timeout=10_000)
    reason = session.analysis.checks.position_reason
    page.get_by_role("button", name="Play", exact=True).click()
    notification = page.locator(".mantine-Notification-root").filter(has_text="Simulation not started")
    notification.filter(has_text=reason).first.wait_for(timeout=10_000)  # it says why, in the core's words
    time.sleep(0.5)
    assert panel.sim.t == 0.0 and not panel.playing, "an impossible task must not start"
    assert panel.sim.settings.essential_position != session.settings.essential_position
    dismiss_notifications(page)

    phi.uncheck()
    page.get_by_text("Task feasible").wait_for(timeout=10_000)
    page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: panel.sim.t > 0.2, 30, message="the simulation to run with x, y essential")
    assert panel.sim.settings == session.settings
    page.get_by_text("Controller: essential position x, y, essential force fy").first.wait_for(timeout=10_000)
    page.get_by_role("button", name="Pause", exact=True).click()
    wait_until(lambda: not panel.playing, message="the pause")


def test_reset_keeps_the_scene_nodes_unless_the_scene_file_changed(monkeypatch):
    """Reset restores the scene's start; it rebuilds the tab's scene nodes only for a changed file."""
    import dataclasses

    import viser

    from hybridviz.ui import drawing
    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        session = Session(HeadlessOwner(server), "jig_hand")
        start = session.snapshot_text()
        view = session.mechanism_view
        rebuilt = []
        real = drawing.flat_lighting
        monkeypatch.setattr(drawing, "flat_lighting", lambda api: (rebuilt.append(api), real(api)))
        session.set_essential(("x",), ())
        session.apply_motion()
        assert session.snapshot_text() != start
        session.reset()
        assert session.snapshot_text() == start and not rebuilt and session.mechanism_view is view
        assert np.array_equal(session.analysis.q, session.mechanism.q_start)

        edited = dataclasses.replace(session.scene, dr=(0.05, 0.0, 0.0))  # the teacher edits the file
        monkeypatch.setattr(session.scenes, "load", lambda scene_id: edited)
        session.reset()
        assert rebuilt and session.mechanism_view is not view and session.scene == edited
        assert np.allclose(session.dr, (0.05, 0.0, 0.0))
    finally:
        if session is not None:
            session.close()
        server.stop()


def test_a_scene_whose_arm_starts_inside_its_table_says_so_under_its_title():
    """A teacher's arm based under the table line (tests/scenes/friction_table.toml): the scene's text
    names the link and the surface, and the shipped scenes say nothing of the kind."""
    from pathlib import Path

    import viser

    from hybridviz.catalog import Scenes
    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        scenes = Scenes(paths=[Path(__file__).parent / "scenes" / "friction_table.toml"])
        session = Session(HeadlessOwner(server), "jig_hand", scenes=scenes)
        assert "lies inside" not in session.description.content
        session._load("friction_table")
        text = session.description.content
        assert "the link 'shoulder' lies inside the surface 'table'" in text and "Move the robot's base" in text
    finally:
        if session is not None:
            session.close()
        server.stop()


def test_play_during_a_rebuild_never_touches_the_ghosts_the_rebuild_removed(monkeypatch):
    """Regression: Play right after a rebuild of the scene's nodes (a Reset did one every time) raised
    "Cannot assign to 'visible' on a removed handle".

    Server-side and deterministic: Play is pressed (from another thread, as viser's callbacks run)
    exactly when a scene switch has removed the scene's nodes and not yet drawn the new ones.
    """
    import threading

    import viser

    from hybridviz.ui import drawing
    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        session = Session(HeadlessOwner(server), "jig_hand")
        panel = session.simulation
        errors, players = [], []
        real = drawing.flat_lighting

        def play():
            try:
                panel.play()
            except Exception as exc:  # noqa: BLE001 - the assertion shows it
                errors.append(exc)

        def lighting(api):  # called right after the reset removed every node
            real(api)
            if not players:
                players.append(threading.Thread(target=play))
                players[0].start()
                players[0].join(0.5)

        monkeypatch.setattr(drawing, "flat_lighting", lighting)
        session.set_scene("peg_in_hole")
        players[0].join(30)
        assert not errors, errors
        wait_until(lambda: panel.playing and panel.active, 10, message="Play after the reset")
        assert all(g.handle is None or not g.handle.visible for g in session.ghosts)
        panel.pause()
    finally:
        if session is not None:
            session.close()
        server.stop()


def test_gizmo_updates_that_queue_while_a_tab_is_busy_merge_into_its_latest_pose():
    """Drag coalescing: updates that arrive while a tab's session is busy merge into one drag of the
    gizmo's latest pose (an end of drag among them is kept), and a busy tab never holds up another's."""
    from types import SimpleNamespace

    import viser

    from hybridviz.ui.session import HeadlessOwner, Session

    servers = [viser.ViserServer(host="127.0.0.1", port=0, verbose=False) for _ in range(2)]
    sessions = []
    try:
        busy, other = sessions[:] = [Session(HeadlessOwner(server), "jig_hand") for server in servers]
        handled = {id(busy): [], id(other): []}
        for session in sessions:
            real = session._drag_locked
            session._drag_locked = (lambda x, y, angle, snap, session=session, real=real:
                                    (handled[id(session)].append((x, y, angle, snap)), real(x, y, angle, snap))[1])
        p_ee, angle_ee = busy.analysis.T_world_ee
        move, end = SimpleNamespace(phase="update"), SimpleNamespace(phase="end")
        with busy.lock:  # a slow moment: five updates arrive, the gizmo moving on each
            for i in range(5):
                busy.gizmo.handle.position = (p_ee[0] + 0.01 * (i + 1), p_ee[1], 0.1)
                busy._on_gizmo(move)
            other._on_gizmo(move)  # in line after the busy tab, drawn while it is still busy
            wait_until(lambda: len(handled[id(other)]) == 1, 10, message="the other tab's drag")
            assert handled[id(busy)] == [] and busy.drags_dropped == 4
        wait_until(lambda: len(handled[id(busy)]) == 1, 10, message="the busy tab's drag")
        x, _, _, snap = handled[id(busy)][0]
        assert x == pytest.approx(p_ee[0] + 0.05) and not snap, "the drag drawn is not the latest pose"
        assert busy.dr[0] == pytest.approx(0.05), "dr is not the latest gizmo pose minus the end effector"
        with busy.lock:
            busy._on_gizmo(move)
            busy._on_gizmo(end)  # merged into the update waiting in line: the drag snaps the gizmo
        wait_until(lambda: len(handled[id(busy)]) == 2, 10, message="the end of the drag")
        assert handled[id(busy)][1][3] is True and busy.drags_dropped == 5
        with other.lock:  # a tab that closes while its drag waits in line is not drawn
            other._on_gizmo(move)
            other.close()
        busy._on_gizmo(move)  # in line behind it: once drawn, the closed tab's turn has passed
        wait_until(lambda: len(handled[id(busy)]) == 3, 10, message="the drag after the closed tab's")
        assert len(handled[id(other)]) == 1
    finally:
        for session in sessions:
            session.close()
        for server in servers:
            server.stop()


def test_the_apps_simulations_run_in_worker_processes_and_a_crashed_worker_is_said(live_app):
    """Play steps the tab's simulation in the app's pool, paced to the wall clock; a killed worker
    stops the run with a notification (no hang) and Reset starts a new simulation."""
    import os
    import signal

    import viser

    from hybridviz.ui.session import HeadlessOwner, Session

    pool = live_app.sim_pool
    assert pool is not None and pool.workers >= 1
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    owner = HeadlessOwner(server)
    session = Session(owner, "jig_hand", sim_pool=pool)
    try:
        panel = session.simulation
        assert panel.remote and os.getpid() not in pool.pids()
        start = time.perf_counter()
        panel.play()
        wait_until(lambda: panel.sim.t > 1.0, 30, message="a second of simulation")
        wall = time.perf_counter() - start
        assert panel.sim.t <= wall + 0.05, "the simulation ran ahead of the wall clock"
        assert panel.sim.info["real_time_fraction"] > 0.5 and panel.frames > 10
        panel.pause()
        wait_until(panel.answered, 10, message="the worker to pause")  # Pause does not wait for it
        t_paused = panel.sim.t
        time.sleep(0.5)
        assert panel.sim.t == t_paused
        panel.play()
        time.sleep(0.3)
        os.kill(panel.sim._worker.proc.pid, signal.SIGKILL)
        wait_until(lambda: any(t == "Simulation stopped" and "exited unexpectedly" in b
                               for t, b in owner.notifications), 15, message="the crash notification")
        assert not panel.playing
        panel.reset()  # a new simulation in a new worker
        panel.play()
        wait_until(lambda: panel.sim.t > 0.2, 30, message="the new simulation to run")
        panel.pause()
    finally:
        session.close()
        server.stop()


def test_set_props_sends_one_message_with_only_the_changed_props_and_nothing_when_unchanged():
    """drawing.set_props against viser's own bookkeeping: what it stores is what viser's setter then
    finds unchanged, and what it sends is exactly the props that changed, in one message."""
    import viser

    from hybridviz.ui import drawing

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        arrow = server.scene.add_arrows("/a", points=np.zeros((1, 2, 3), np.float32), colors=(1, 2, 3),
                                        shaft_radius=0.01, head_radius=0.02, head_length=0.03)
        sent = []
        buffer = server._websock_server.get_message_buffer()
        real = buffer.push
        buffer.push = lambda message: (sent.append(message), real(message))[1]
        points = np.array([[[0.0, 0.0, 0.0], [0.1, 0.2, 0.0]]])  # float64: stored as the prop's float32
        assert drawing.set_props(arrow, points=points, head_length=0.03) == 1
        assert len(sent) == 1 and set(sent[0].updates) == {"points"}
        assert sent[0].updates["points"].dtype == np.float32
        assert sent[0].updates["points"] is not arrow.points, "the message must not alias the stored array"
        np.testing.assert_array_equal(arrow.points, points.astype(np.float32))
        arrow.points = points.astype(np.float32)  # viser's setter finds nothing to send
        arrow.head_length = 0.03
        assert len(sent) == 1
        assert drawing.set_props(arrow, points=points, head_length=0.03) == 0 and len(sent) == 1
        assert drawing.set_props(arrow, points=2 * points, head_length=0.05, head_radius=0.02) == 2
        assert len(sent) == 2 and set(sent[1].updates) == {"points", "head_length"}
        assert arrow.head_length == 0.05
        arrow.remove()
        with pytest.raises(RuntimeError, match="removed"):
            drawing.set_props(arrow, head_length=0.1)
    finally:
        server.stop()


def test_set_gui_prop_stores_and_sends_what_vipers_setter_does():
    """panels.set_gui_prop against viser's own setter on an HTML block and a plot: the same stored
    prop and the same GuiUpdateMessage (uuid and updates); on a removed handle it raises as viser does."""
    import viser

    from hybridviz.ui import panels

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        x = np.linspace(0.0, 1.0, 5)
        handles = {"html": (server.gui.add_html("a"), server.gui.add_html("a"), "content", "<p>b</p>"),
                   "plot": (server.gui.add_uplot(data=(x, x), series=(viser.uplot.Series(label="t"),
                                                                      viser.uplot.Series(label="y"))),
                            server.gui.add_uplot(data=(x, x), series=(viser.uplot.Series(label="t"),
                                                                      viser.uplot.Series(label="y"))),
                            "data", (x.copy(), 2.0 * x))}
        sent = []
        buffer = server._websock_server.get_message_buffer()
        real = buffer.push
        buffer.push = lambda message: (sent.append(message), real(message))[1]
        for kind, (ours, theirs, name, value) in handles.items():
            del sent[:]
            panels.set_gui_prop(ours, name, value)
            setattr(theirs, name, value)
            assert [type(m).__name__ for m in sent] == ["GuiUpdateMessage"] * 2, kind
            mine, viser_s = sent
            assert mine.uuid == ours._impl.uuid and viser_s.uuid == theirs._impl.uuid, kind
            assert set(mine.updates) == set(viser_s.updates) == {name}, kind
            pairs = ((mine.updates[name], viser_s.updates[name]), (getattr(ours, name), getattr(theirs, name)))
            for a, b in pairs:  # what is sent, and what is stored
                if isinstance(value, str):
                    assert a == b == value, kind
                else:
                    assert len(a) == len(b), kind
                    for u, v in zip(a, b):
                        assert np.array_equal(u, v) and np.asarray(u).dtype == np.asarray(v).dtype, kind
            ours.remove()
            with pytest.raises(RuntimeError, match="removed"):
                panels.set_gui_prop(ours, name, value)
    finally:
        server.stop()


def test_a_hidden_ghost_sends_nothing_and_shows_the_latest_drag_when_shown_again():
    """While a simulation drives the arm its ghosts are hidden: a drag then poses them for nobody, so
    it sends no ghost message; shown again, each ghost is where the last drag's motion along the
    constraint ends (session.motions: the allowable one, then the filtered one)."""
    import viser

    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        session = Session(HeadlessOwner(server), "jig_hand")
        ghost_names = {ghost.handle._impl.name for ghost in session.ghosts}
        sent = []
        buffer = server._websock_server.get_message_buffer()
        real = buffer.push
        buffer.push = lambda message: (sent.append(message), real(message))[1]
        p_ee, angle_ee = session.analysis.T_world_ee
        session.show_ghosts(False)
        for k in range(1, 4):
            session.drag(p_ee[0] + 0.02 * k, p_ee[1] - 0.01 * k, angle_ee)
        ghost_updates = [m for m in sent if getattr(m, "name", None) in ghost_names
                         and type(m).__name__ == "SceneNodeUpdateMessage"]
        assert ghost_updates == [], "hidden ghosts must not be redrawn"
        assert len(sent) > 0, "the drags themselves were drawn"
        session.show_ghosts(True)
        analysis = session.analysis
        filtered, allowable = session.motions(analysis)
        for ghost, end in zip(session.ghosts, (allowable, filtered)):
            assert ghost.handle.visible
            poses = session.mechanism.link_poses(end.q)
            links = [(robot.name, link.name) for robot in session.scene.robots for link in robot.links]
            expected = np.array([(poses[link][0][0], poses[link][0][1], 0.0) for link in links], np.float32)
            np.testing.assert_array_equal(ghost.handle.batched_positions[:len(links)], expected)
        assert any(getattr(m, "name", None) in ghost_names for m in sent[len(ghost_updates):])
    finally:
        server.stop()


def test_server_load_degrades_the_frame_rate_while_drags_wait_and_recovers_with_hysteresis():
    """ServerLoad on an injected clock and drag-wait totals: 30 Hz until drags wait more than
    LOADED_WAIT on average over a window, 15 Hz until they wait less than UNLOADED_WAIT; the plots
    likewise at PLOT_HZ, or LOADED_PLOT_HZ while loaded."""
    from hybridviz.ui import simulation as sim_ui

    clock, totals = [0.0], [0.0, 0]
    load = sim_ui.ServerLoad(lambda: tuple(totals), window=1.0, clock=lambda: clock[0])

    def second(drags: int, wait_each: float) -> float:
        clock[0] += 1.0
        totals[0] += drags * wait_each
        totals[1] += drags
        return load.frame_interval()

    fast, slow = 1.0 / sim_ui.FRAME_HZ, 1.0 / sim_ui.LOADED_FRAME_HZ
    assert sim_ui.LOADED_PLOT_HZ < sim_ui.PLOT_HZ
    assert load.frame_interval() == fast  # nothing measured yet
    assert second(100, 0.5 * sim_ui.LOADED_WAIT) == fast
    assert load.plot_interval() == 1.0 / sim_ui.PLOT_HZ
    assert second(0, 0.0) == fast  # no drags: nothing waits
    assert second(100, 2.0 * sim_ui.LOADED_WAIT) == slow
    assert load.plot_interval() == 1.0 / sim_ui.LOADED_PLOT_HZ
    middle = (sim_ui.LOADED_WAIT + sim_ui.UNLOADED_WAIT) / 2.0
    assert second(100, middle) == slow, "between the thresholds the rate must stay where it was"
    assert second(100, 0.5 * sim_ui.UNLOADED_WAIT) == fast
    assert load.plot_interval() == 1.0 / sim_ui.PLOT_HZ
    assert second(100, middle) == fast
    clock[0] += 0.5  # within a window nothing is re-measured
    totals[0] += 10.0
    totals[1] += 1
    assert load.frame_interval() == fast


def test_a_drag_never_waits_for_the_simulation_panel_and_its_offset_reaches_the_next_step():
    """The drag thread sends every tab's target offset: it must not wait for a panel's lock (held
    for long by a worker round trip or by the thread fallback's stepping); a simulation stepped in
    the server takes the latest offset at its next step."""
    import threading

    import viser

    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        session = Session(HeadlessOwner(server), "jig_hand")  # no pool: the panel steps it here
        panel = session.simulation
        sent = []
        real = panel.sim.set_target_offset
        panel.sim.set_target_offset = lambda offset: (sent.append(np.array(offset)), real(offset))[1]
        session.send_target_offset(np.array([0.01, 0.0, 0.0]))
        assert panel._pending_offset is None, "an offset before the simulation runs must not be kept"
        panel.step(1)  # the simulation now drives the arm
        with panel.lock:  # as while a step or a worker round trip holds it
            offsets = (np.array([0.02, 0.0, 0.0]), np.array([0.03, 0.01, 0.0]))
            senders = [threading.Thread(target=session.send_target_offset, args=(dr,)) for dr in offsets]
            for sender in senders:
                sender.start()
                sender.join(5)
            assert not any(sender.is_alive() for sender in senders), "the drag waited for the panel's lock"
            assert sent == []
        panel.step(1)
        assert len(sent) == 1 and np.array_equal(sent[0], offsets[-1]), "the next step must take the latest"
        panel.step(1)
        assert len(sent) == 1
    finally:
        if session is not None:
            session.close()
        server.stop()


def test_the_status_says_when_the_controller_ignores_the_tabs_inverse():
    """The controller's filters use Moore-Penrose inverses: with the tab's Inverse set to the 1,2-inverse,
    the simulation's status says that choice applies to the analysis only (and says nothing by default)."""
    import viser

    from hybridviz.ui.session import HeadlessOwner, Session
    from hybridviz.ui.workers import settings_pusher

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        session = Session(HeadlessOwner(server), "jig_hand")  # no pool: the panel steps it here
        panel = session.simulation
        panel.step(1)
        assert "Moore-Penrose" not in panel.status.content
        session.inverse.value = "1,2-inverse"
        session._on_toggle()
        assert session.settings.inverse == "one_two"
        assert settings_pusher().wait(), "the settings push must land"
        assert panel.sim.settings.inverse == "one_two", "the simulation follows the tab's settings"
        panel.step(1)
        assert "your Inverse choice applies to the analysis only" in panel.status.content
    finally:
        if session is not None:
            session.close()
        server.stop()


def test_a_toggle_never_waits_for_the_simulation_and_its_latest_settings_land_last():
    """A toggle's push to a simulation whose worker is slow (blocked here) runs off the callback:
    the toggles return at once, later ones merge into the waiting push, and the simulation ends up
    with the tab's last choice."""
    import threading

    import viser

    from hybridviz.ui.session import HeadlessOwner, Session
    from hybridviz.ui.workers import settings_pusher

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = None
    try:
        session = Session(HeadlessOwner(server), "jig_hand")
        panel = session.simulation
        release, pushed = threading.Event(), []
        real = panel.set_settings

        def slow(settings):  # a worker busy stepping: the round trip waits until released
            release.wait(10)
            pushed.append(settings)
            real(settings)

        panel.set_settings = slow
        choices = [("y",), ("x",), ("y",)]

        def toggle_all():
            for position in choices:
                session._quiet = True
                session.toggles.show(position, ("fy",))
                session._quiet = False
                session._on_toggle()

        toggler = threading.Thread(target=toggle_all)
        toggler.start()
        toggler.join(5)
        assert not toggler.is_alive(), "a toggle waited for the simulation's round trip"
        assert session.analysis.position_names == ("y",), "each toggle is drawn at once"
        release.set()
        assert settings_pusher().wait()
        assert 1 <= len(pushed) <= 2, "a push waiting in line takes the later changes"
        assert pushed[-1] == session.settings and panel.sim.settings == session.settings
    finally:
        if session is not None:
            session.close()
        server.stop()


def test_a_tabs_own_gizmo_does_not_echo_the_dragged_pose_but_still_reports_it():
    """DragGizmo(echo=False), as in a tab's own scene: viser's update of the gizmo queues no
    message (nobody else views the scene), and the callback still reads the dragged pose."""
    import asyncio

    import viser
    from viser import _messages as vm

    from hybridviz.ui import drawing

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        seen = []

        async def on_change(event):
            seen.append(gizmos[event.target is gizmos[1].handle].pose())

        gizmos = [drawing.DragGizmo(server.scene, on_change, name=f"/g{i}", echo=echo)
                  for i, echo in enumerate((True, False))]
        sent = []
        buffer = server._websock_server.get_message_buffer()
        real = buffer.push
        buffer.push = lambda message: (sent.append(message), real(message))[1]
        loop = server._websock_server._background_event_loop
        for name in ("/g0", "/g1"):
            update = vm.TransformControlsUpdateMessage(name=name, wxyz=(1.0, 0.0, 0.0, 0.0),
                                                       position=(0.25, -0.5, 0.1), owner="")
            asyncio.run_coroutine_threadsafe(server.scene._handle_transform_controls_updates(0, update),
                                             loop).result(10)
        assert {m.name for m in sent} == {"/g0"}, "only the echoing gizmo may queue its pose"
        assert seen == [(0.25, -0.5, 0.0), (0.25, -0.5, 0.0)]
    finally:
        server.stop()


def _angle_z(wxyz) -> float:
    """The angle of a rotation about z given as a unit quaternion wxyz."""
    return 2.0 * math.atan2(wxyz[3], wxyz[0])


def _rotate_z(wxyz, v):
    """v (3,) rotated by the unit quaternion wxyz about z (a planar frame's rotation)."""
    w, _, _, z = wxyz
    c, s = w * w - z * z, 2.0 * w * z  # cos and sin of the angle
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _world_pose(handle, nodes: dict) -> tuple[np.ndarray, float]:
    """The world position (3,) and angle of a scene node composed through the scene tree: its own
    pose as sent, then each ancestor's in `nodes` (name -> handle; other ancestors are at the origin)."""
    position, angle = np.asarray(handle.position, float), _angle_z(handle.wxyz)
    name = handle.name
    while "/" in name.strip("/"):
        name = name.rsplit("/", 1)[0]
        parent = nodes.get(name)
        if parent is not None:
            position = np.asarray(parent.position, float) + _rotate_z(parent.wxyz, position)
            angle += _angle_z(parent.wxyz)
    return position, angle


def test_every_contact_marker_and_drawing_frame_lands_where_the_mechanism_puts_it_via_the_scene_tree():
    """A contact marker is a child of its link's frame, a pivot on its slide a child of the slide's, a
    link a child of the link before it: composed through the scene tree (each node's pose as sent) each
    lands on Mechanism.contact_points / geometry.part_poses at any q; a redraw sends nothing for the
    markers and the fixed frames, and for a link below another only its orientation."""
    import viser

    from hybridviz import geometry
    from hybridviz.mechanism import Mechanism
    from hybridviz.ui.drawing import MechanismView

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    rng = np.random.default_rng(3)
    try:
        for scene_id in discover():
            mechanism = Mechanism(load_scene(scene_id))
            view = MechanismView(server.scene, mechanism, root=f"/{scene_id}")
            fixed = geometry.fixed_drawing_frames(mechanism)
            chained = geometry.link_drawing_parents(mechanism.scene)
            nodes = {frame.name: frame for frame in view.frames.values()}
            contacts = mechanism.scene.contacts
            parents = [view.frames[("link", c.at.robot, c.at.link)] for c in contacts]
            assert len(view.contacts) == len(contacts)
            for handle, parent in zip(view.contacts, parents):  # in the scene tree under its link
                assert handle.name.rsplit("/", 1)[0] == parent.name
            for key, parent_key in {**{k: p for k, (p, _) in fixed.items()}, **chained}.items():
                assert view.frames[key].name.rsplit("/", 1)[0] == view.frames[parent_key].name, key
            sent = []
            buffer = server._websock_server.get_message_buffer()
            real = buffer.push
            buffer.push = lambda message: (sent.append(message), real(message))[1]
            view.update(mechanism.q_start)
            for _ in range(3):
                q = mechanism.q_start + rng.uniform(-0.3, 0.3, mechanism.n)
                del sent[:]
                view.update(q)
                assert sent and not [m for m in sent if "contact_" in getattr(m, "name", "")]
                for handle, expected in zip(view.contacts, mechanism.contact_points(q)):
                    np.testing.assert_allclose(_world_pose(handle, nodes)[0][:2], expected, atol=1e-9)
                poses = geometry.part_poses(mechanism, q)  # every frame, as composed through the scene tree
                for key, frame in view.frames.items():
                    kinds = {type(m).__name__ for m in sent if getattr(m, "name", "") == frame.name}
                    if key in fixed:
                        assert not kinds, key
                    elif key in chained:  # a link turns about the end of the one before it
                        assert kinds == {"SetOrientationMessage"}, key
                    position, drawn = _world_pose(frame, nodes)
                    x, y, angle = poses[key]
                    np.testing.assert_allclose(position[:2], (x, y), atol=1e-9)
                    assert math.remainder(drawn - angle, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
            buffer.push = real
    finally:
        server.stop()


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _thread_cores(pid: int) -> set[frozenset]:
    """The distinct affinities of the threads of process `pid`."""
    import os

    return {frozenset(os.sched_getaffinity(int(t.name))) for t in Path(f"/proc/{pid}/task").iterdir()}


def test_the_serve_command_runs_the_page_and_its_simulation_each_on_a_core_of_its_own(browser):
    """`python app.py serve`, as a user starts it: the page loads, Play runs the simulation in the
    worker process (the status line's clock moves), every thread of the server runs on the first core
    and the worker's on another (simpool.core_plan); Ctrl+C stops it cleanly."""
    import os
    import signal
    import socket

    from hybridviz.sim import pool as simpool

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "app.py", "serve", "--port", str(port)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    context = None
    try:
        lines = []  # viser's banner may come first
        while not any("hybridviz is running at" in line for line in lines):
            line = proc.stdout.readline()
            assert line, "".join(lines) + proc.stderr.read()  # it exited
            lines.append(line)
        assert f"http://127.0.0.1:{port}/" in lines[-1], lines
        context = browser.new_context(viewport={"width": 1400, "height": 900})
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{port}/")
        page.get_by_role("button", name="Play", exact=True).wait_for(timeout=60_000)
        dismiss_notifications(page)
        page.get_by_role("button", name="Play", exact=True).click()
        page.wait_for_function("() => { const e = document.querySelector('[data-sim-t]');"
                               " return e && parseFloat(e.dataset.simT) > 0.5; }", timeout=60_000)
        server, plan = simpool.core_plan(simpool.default_workers())
        workers = [pid for pid in _children(proc.pid)
                   if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text() and
                   "resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_text()]
        assert len(workers) == len(plan), workers
        everywhere = frozenset(os.sched_getaffinity(0))
        assert _thread_cores(proc.pid) == {frozenset(server) if server else everywhere}
        assert sorted(map(sorted, (c for w in workers for c in _thread_cores(w)))) == sorted(
            sorted(c) if c else sorted(everywhere) for c in plan)
    finally:
        if context is not None:
            context.close()
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert code == 0, proc.stderr.read()
