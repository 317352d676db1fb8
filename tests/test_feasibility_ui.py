"""End to end: the Feasibility folder (table and map) and the four controllers side by side, in Chromium
against the live app of the fixtures. Every figure on the page is compared with the core's own
computation (``feasibility_table``, ``conditioning``, ``sim.compare.compare``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybridviz import feasibility
from hybridviz.analysis import Settings
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene
from hybridviz.sim.compare import MODES, compare
from hybridviz.tools.browser import dismiss_notifications, drag_node, wait_until

pytestmark = pytest.mark.browser
FOLDER = "Feasibility: table and map"


def _choose_scene(page, session, scene_id: str) -> None:
    page.get_by_label("Scene").click()
    page.get_by_role("option", name=scene_id, exact=True).click()
    wait_until(lambda: session.scene.id == scene_id, message=f"scene {scene_id} to load")


def _show_feasibility(page) -> None:
    page.get_by_text(FOLDER, exact=True).click()
    page.get_by_role("button", name="Show the table and the map").click()


def _rows(page) -> list:
    return page.eval_on_selector_all(
        "tr[data-row]", "els => els.map(e => [e.dataset.position, e.dataset.force, e.dataset.verdict,"
                        " e.hasAttribute('data-current')])")


def _current_value(page):
    return page.evaluate("() => { const e = document.querySelector('[data-map-status][data-current-value]');"
                         " return e ? Number(e.dataset.currentValue) : null; }")


def _split(text: str) -> tuple[str, ...]:
    return tuple(text.split()) if text else ()


def test_the_table_and_the_map_equal_the_core_on_every_scene(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    _show_feasibility(page)
    for scene_id in sorted(discover()):
        if session.scene.id != scene_id:
            _choose_scene(page, session, scene_id)
        scene = load_scene(scene_id)
        mechanism = Mechanism(scene)
        settings = Settings.from_scene(scene)
        table = feasibility.feasibility_table(mechanism, mechanism.q_start, settings)
        wait_until(lambda: len(_rows(page)) == len(table.rows) and session.feasibility.table is not None
                   and session.feasibility.table.rows[0].settings.contact_force == settings.contact_force,
                   30, message=f"{scene_id}: the table's {len(table.rows)} rows")
        rows = _rows(page)
        for (position, force, verdict, current), row in zip(rows, table.rows):
            assert (_split(position), _split(force)) == (row.position, row.force)
            assert verdict == ("feasible" if row.feasible else "infeasible"), (scene_id, row.position, row.force)
        assert [i for i, r in enumerate(rows) if r[3]] == [table.current]
        # The map's figure at the current configuration: the core's conditioning there.
        J_t, J_c = mechanism.jacobians(mechanism.q_start)
        E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
        want = feasibility.conditioning(J_t, J_c, E_p)
        got = wait_until(lambda: _current_value(page), 60, message=f"{scene_id}: the map's current value")
        assert got == pytest.approx(want, rel=1e-12, abs=1e-15), scene_id
        assert page.locator("svg[data-feasibility-map] circle[data-current]").count() == 1


def test_clicking_a_row_ticks_its_choice_and_a_drag_is_answered_while_the_map_computes(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    panel = session.feasibility
    _show_feasibility(page)
    wait_until(lambda: len(_rows(page)) == 64, 30, message="the table")
    wait_until(lambda: _current_value(page), 60, message="the first map")
    scene, table, start = session.scene, panel.table, session.settings
    # A feasible choice of other essential motions (their map is computed again).
    target = next(r for r in table.rows if r.feasible and r.position and r.force
                  and r.settings.essential_position != start.essential_position)
    index = table.rows.index(target) + 1
    # A map of cells half as wide, with a budget and a time limit it does not reach: it computes for
    # tens of seconds (every reachable cell), so the drag below happens during the computation.
    panel.map_cell, panel.map_samples, panel.map_time_limit = 0.01, 1_000_000, 600.0
    page.locator(f'tr[data-row="{index}"]').click()
    wait_until(lambda: session.settings.essential_position == target.settings.essential_position
               and session.settings.essential_force == target.settings.essential_force, 10,
               message="the clicked row's choice")
    wait_until(lambda: panel.computing and _current_value(page) is None, 10, message="the new map to start")
    drags = len(session.timings)  # one entry per drag update drawn
    page.wait_for_timeout(300)
    drag_node(page, "/gizmo", [(0.0, 0.15, 0.0), (0.0, 0.12, 0.0), (0.0, 0.18, 0.0)], 0.0, -60.0)  # its y arrow, up
    wait_until(lambda: len(session.timings) > drags, 60, message="the drag answered")
    dy = session.dr[1]
    wait_until(lambda: page.locator('tr[data-vector="dr"] td').nth(1).inner_text() == f"{dy:.3g}", 20,
               message="the drag's dy on the page")
    assert panel.computing and _current_value(page) is None, "the map stopped before the drag was answered"
    for axis in ("x", "y", "phi"):
        assert page.get_by_role("checkbox", name=axis, exact=True).is_checked() == (axis in target.position)
    for axis in scene.force_axis_names():
        assert page.get_by_role("checkbox", name=axis, exact=True).is_checked() == (axis in target.force)
    assert page.locator(f'tr[data-row="{index}"][data-current]').count() == 1
    # Back to the first choice: the long map is cancelled and the default one computed.
    panel.map_cell, panel.map_samples, panel.map_time_limit = (feasibility.MAP_CELL, feasibility.MAP_MAX_SAMPLES,
                                                                feasibility.MAP_TIME_LIMIT)
    page.locator(f'tr[data-row="{table.current + 1}"]').click()
    value = wait_until(lambda: _current_value(page), 60, message="the first choice's map again")
    J_t, J_c = Mechanism(scene).jacobians(session.q)  # not the tab's own (its Pinocchio data is the tab's)
    E_p = np.array(start.essential_position, dtype=float).reshape(-1, 3).T
    assert value == pytest.approx(feasibility.conditioning(J_t, J_c, E_p), rel=1e-12)


def test_the_four_controllers_button_gives_the_headless_rows(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    if session.scene.id != "peg_in_hole":  # the shortest task of the shipped scenes
        _choose_scene(page, session, "peg_in_hole")
    page.get_by_text("Four controllers side by side", exact=True).click()
    page.get_by_role("button", name="Run the four controllers").click()
    page.locator("table[data-compare]").wait_for(timeout=180_000)
    rows = page.eval_on_selector_all("table[data-compare] tr[data-mode]", """els => els.map(e => ({
        mode: e.dataset.mode, ran: e.dataset.ran === 'true', rms: Number(e.dataset.essentialErrorRms),
        force: Number(e.dataset.forceErrorRms), contact: Number(e.dataset.timeInContact),
        why: e.querySelector('.hv-why').innerText}))""")
    assert [r["mode"] for r in rows] == list(MODES)
    headless = compare(load_scene("peg_in_hole"))
    for row, want in zip(rows, headless.runs):
        assert row["ran"] == want.ran
        assert row["why"] == want.sentence
        if want.ran:
            s = want.summary
            assert row["rms"] == pytest.approx(s["essential_error_rms"], rel=1e-12)
            assert row["force"] == pytest.approx(s["force_error_rms"], rel=1e-12)
            assert row["contact"] == pytest.approx(s["t"] - s["time_without_contact"], rel=1e-12)
    assert page.locator(".uplot").count() >= 2  # essential error and contact force, four traces each
    wait_until(lambda: len(session.comparison.ghosts) == 4 and all(
        g.handle is not None and bool(g.handle.visible) for g in session.comparison.ghosts.values()),
        20, message="the four ghosts replayed")
    ghosts = session.comparison.ghosts
    assert set(ghosts) == set(MODES)
    # Replayed together: each ghost ends at its own run's last configuration.
    wait_until(lambda: all(g._drawn == r.trace.q[-1].tobytes() for g, r in
                           ((ghosts[r.mode], r) for r in session.comparison.comparison.runs)), 30,
               message="the ghosts at the runs' ends")
    recorded = json.loads(session.snapshot_text())["comparison"]
    assert [r["mode"] for r in recorded["rows"]] == list(MODES)
    assert recorded["rows"][0]["essential_error_rms"] == headless.runs[0].summary["essential_error_rms"]
    # The snapshot carries the run's summary; imported, the table shows it again.
    text = session.snapshot_text()
    session.import_snapshot(text.encode("utf-8"), source="comparison.json")
    page.get_by_text("From the snapshot").first.wait_for(timeout=20_000)
    again = page.eval_on_selector_all("table[data-compare] tr[data-mode]", """els => els.map(e => ({
        mode: e.dataset.mode, rms: Number(e.dataset.essentialErrorRms), why: e.querySelector('.hv-why').innerText}))""")
    assert again == [{"mode": r["mode"], "rms": r["rms"], "why": r["why"]} for r in rows]
    assert json.loads(session.snapshot_text())["comparison"] == recorded


def test_the_metric_dropdown_sets_the_mass_metric_and_says_what_it_changes(open_tab):
    page, session = open_tab()
    dismiss_notifications(page)
    assert "essential part of dr'' is the request's" in page.locator("[data-metric-note]").inner_text()
    page.get_by_label("Metric").click()
    page.get_by_role("option", name="Mass (MR 11.6)", exact=True).click()
    wait_until(lambda: session.settings.metric == "mass" and session.analysis.settings.metric == "mass", 10,
               message="the mass metric")
    from hybridviz.analysis import mass_matrix
    a = session.analysis
    mechanism = Mechanism(session.scene)
    M = mass_matrix(mechanism, a.q)
    assert np.abs(M @ a.P_ap - a.P_ap.T @ M).max() < 1e-9  # the panel's P_ap is the M-self-adjoint one
    assert json.loads(session.snapshot_text())["settings"]["metric"] == "mass"
    page.get_by_label("Metric").click()
    page.get_by_role("option", name="Identity (paper)", exact=True).click()
    wait_until(lambda: session.settings.metric == "identity", 10, message="the identity metric again")
