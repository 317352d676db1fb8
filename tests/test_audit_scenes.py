"""Scenes a teacher writes, off the defaults (tests/scenes/audit_*.toml): a 7-joint arm, a 1-joint
robot, a passive wrist, three contacts on one robot, a grasp plus a surface, a moving hole, a
frictional moving surface, an arm hung from a ceiling, huge and tiny arms, a scene far from the
origin, a title of Markdown and HTML. Each loads, analyses, opens in a headless session and
simulates with finite values, or is refused in one line naming its file, its field and the fix."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hybridviz.analysis import Settings, analyze
from hybridviz.errors import SceneError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene

HERE = Path(__file__).resolve().parent / "scenes"

REFUSED = {  # the file, then: field 'F': the reason ... and the fix
    "audit_passive_wrist": ("defaults.essential_force", "need 3 actuators", "2 active joints"),
    "audit_passive_wrist_x": ("defaults.essential_force", "the default task is impossible at the start",
                              "leave only 0 controllable force directions"),
    "audit_huge": ("robots[0].links[1].torque_limit", "cannot hold their own weight", "raise torque_limit"),
}
KEEP_CONTACT = ("audit_arm7", "audit_ceiling", "audit_far", "audit_friction_moving", "audit_grasp_surface",
                "audit_huge_light", "audit_markup_title", "audit_moving_hole", "audit_one_joint",
                "audit_three_contacts", "audit_tiny")  # under west_asada, over their first 0.3 s


def test_every_audit_scene_has_an_expected_outcome():
    assert {p.stem for p in HERE.glob("audit_*.toml")} == set(REFUSED) | set(KEEP_CONTACT)


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_refused_in_one_line_naming_file_field_and_fix(name):
    field, *says = REFUSED[name]
    with pytest.raises(SceneError) as info:
        Mechanism(load_scene(HERE / f"{name}.toml"))
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"{HERE / name}.toml: field '{field}': "), text
    assert all(s in text for s in says), text


def test_a_link_at_the_largest_length_and_mass_is_not_refused_for_its_default_inertia():
    """m L^2 / 12 at the scene format's largest mass (1e4 kg) and a 30 m link is 7.5e5 kg m^2 and at
    100 m 8.3e6: the default inertia of valid fields was once refused (MAX_INERTIA was 1e6)."""
    text = (HERE / "audit_huge_light.toml").read_text().replace("length = 30.0, mass = 10.0",
                                                               "length = 100.0, mass = 10000.0")
    from hybridviz.scene import parse_scene

    scene = parse_scene(text, "big")
    assert scene.robots[0].links[0].inertia == pytest.approx(1e4 * 100.0**2 / 12.0)


def _potential(mechanism: Mechanism, q: np.ndarray) -> float:
    """V(q) = -sum m g . c over every body, from the scene's numbers and plain planar kinematics:
    each link's centre half way along it, each massive attachment's at its segment's middle or its
    box's centre, each contact's virtual slide (and pivot) at the feature's point plus q along it."""
    scene, g = mechanism.scene, np.array(mechanism.scene.gravity)
    V, column = 0.0, 0
    for robot in scene.robots:
        origin, angle = np.array(robot.base, float), robot.base_angle
        frames = {}
        for link in robot.links:
            angle += q[column]
            column += 1
            u = np.array([math.cos(angle), math.sin(angle)])
            frames[link.name] = (origin.copy(), angle)
            V -= link.mass * g @ (origin + u * link.length / 2.0)
            origin = origin + u * link.length
        for att in scene.attachments:
            if att.robot == robot.name and att.mass > 0:
                o, a = frames[att.link]
                local = (np.add(att.start, att.end) / 2.0) if att.shape == "segment" else np.array(att.center)
                R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
                V -= att.mass * g @ (o + R @ local)
    for contact in scene.contacts:
        if contact.type == "grasp":
            continue
        feature = scene.feature(contact.feature)
        at = np.array(feature.point) + q[column] * np.array(feature.direction)
        V -= contact.virtual_mass * g @ at
        column += 1
        if contact.type == "surface":
            V -= 1e-6 * g @ at  # the pivot's placeholder body (mechanism._VIRTUAL_REVOLUTE_INERTIA's)
            column += 1
    assert column == mechanism.n
    return V


@pytest.mark.parametrize("name", ["audit_arm7", "audit_grasp_surface", "audit_moving_hole", "audit_ceiling"])
def test_gravity_torques_are_the_derivative_of_the_potential_energy(name):
    mechanism = Mechanism(load_scene(HERE / f"{name}.toml"))
    rng = np.random.default_rng(3)
    for q in (mechanism.q_start, mechanism.q_start + rng.normal(0.0, 0.3, mechanism.n)):
        h = 1e-6
        fd = np.array([(_potential(mechanism, q + h * e) - _potential(mechanism, q - h * e)) / (2 * h)
                       for e in np.eye(mechanism.n)])
        np.testing.assert_allclose(mechanism.gravity_torques(q), fd, rtol=1e-6, atol=1e-6)


def test_the_weight_check_refuses_only_what_no_contact_force_can_hold():
    """The huge arm (10 t links of 15-30 m, 500 N m limits) is refused; the same arm in zero gravity,
    or with the largest torque limit and 10 kg links, loads: the refusal is its weight. Statics
    checked independently: at the start, no contact wrench (least squares over lambda of the
    torques scaled by their limits, a plain lstsq of the whole system) brings every torque under
    its limit."""
    text = (HERE / "audit_huge.toml").read_text()
    from hybridviz.scene import parse_scene

    weightless = text.replace("[[robots]]", "gravity = [0.0, 0.0]\n\n[[robots]]", 1).replace("-20000.0", "-1.0")
    Mechanism(parse_scene(weightless, "weightless"))  # (20 kN would be refused too: the joints cannot press it)
    Mechanism(load_scene(HERE / "audit_huge_light.toml"))
    heavy = parse_scene(text, "heavy")
    light = parse_scene(text.replace("mass = 10000.0", "mass = 1.0").replace("-20000.0", "-1.0"), "light")
    for scene, refused in ((heavy, True), (light, False)):
        m = _unchecked(scene)
        g = m.gravity_torques(m.q_start)
        Jc_T = m.jacobians(m.q_start)[1].T
        a = m.active
        limits = np.array([link.torque_limit for r in scene.robots for link in r.links] +
                          [math.inf] * (m.n - sum(len(r.links) for r in scene.robots)))[a]
        # tau_a = g_a - (J_c^T lam)_a within the limits, 0 = g_p - (J_c^T lam)_p (rows weighted heavily)
        W = 1e6
        A = np.vstack([Jc_T[a] / limits[:, None], W * Jc_T[~a]])
        b = np.concatenate([g[a] / limits, W * g[~a]])
        lam = np.linalg.lstsq(A, b, rcond=None)[0]
        worst = float(np.max(np.abs((g[a] - Jc_T[a] @ lam) / limits)))
        assert (worst > 1.0) == refused, worst
        if refused:
            with pytest.raises(SceneError, match="cannot hold their own weight"):
                Mechanism(scene)
        else:
            Mechanism(scene)


def _unchecked(scene):
    """The mechanism of `scene` without its weight check (to compute the statics independently)."""
    original = Mechanism._check_weight
    Mechanism._check_weight = lambda self: None
    try:
        return Mechanism(scene)
    finally:
        Mechanism._check_weight = original


@pytest.mark.parametrize("name", KEEP_CONTACT)
def test_loads_analyses_and_simulates_with_its_contact_kept(name):
    from hybridviz.sim.plant import Simulation

    scene = load_scene(HERE / f"{name}.toml")
    mechanism = Mechanism(scene)
    analysis = analyze(mechanism, mechanism.q_start, np.array(scene.dr), Settings.from_scene(scene))
    assert analysis.checks.position_feasible and analysis.checks.force_feasible, analysis.checks.verdict
    # eq. (25): dr'' keeps the essential part of dr (E_p's columns, projected independently here)
    E = analysis.E_p
    essential = E @ np.linalg.pinv(E) if E.size else np.zeros((3, 3))
    scale = max(1e-3, float(np.abs(analysis.dr).max()))
    np.testing.assert_allclose(essential @ analysis.dr_filtered, essential @ analysis.dr, rtol=0, atol=1e-9 * scale)
    assert np.all(np.isfinite(analysis.F_p)) and np.all(np.isfinite(analysis.tau_filtered))
    sim = Simulation(scene, "west_asada")
    sim.step(int(round(0.3 / scene.dt)))
    series = sim.series()
    assert np.all(np.isfinite(series["tau"])) and np.all(np.isfinite(series["q"]))
    assert sim.summary()["time_without_contact"] == 0.0, sim.summary()["notes"]


@pytest.fixture(scope="module")
def session_on():
    """A headless session (no browser) that can load any audit scene: session_on(name)."""
    import viser

    from hybridviz.catalog import Scenes
    from hybridviz.ui.session import HeadlessOwner, Session

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = Session(HeadlessOwner(server), "jig_hand",
                      scenes=Scenes(paths=sorted(HERE.glob("audit_*.toml"))))

    def load(name):
        session._load(name)
        session.owner.notifications.clear()
        return session

    yield load
    session.close()
    server.stop()


@pytest.mark.parametrize("name", KEEP_CONTACT)
def test_a_session_opens_it_and_takes_wild_drags(session_on, name):
    """dr of 3 m, 40 rad, 1e6, NaN, inf and -0 from the gizmo: dr stays finite and within the
    session's limits (scaled with the scene, motion.size_factor), NaN and inf are refused in words."""
    from hybridviz import motion
    from hybridviz.errors import HybridvizError
    from hybridviz.ui.session import DR_MAX_ROTATION, DR_MAX_TRANSLATION

    session = session_on(name)
    assert session.scene.id == name
    reach = DR_MAX_TRANSLATION * motion.size_factor(session.mechanism)
    x, y, angle = session.gizmo.pose()
    for dx, dy, da in ((3.0, 0.0, 0.0), (0.0, 0.0, 40.0), (1e6, 1e6, 1e6), (-0.0, -0.0, -0.0), (-3.0, 2.0, -40.0)):
        session.drag(x + dx, y + dy, angle + da, snap=True)
        assert np.all(np.isfinite(session.dr))
        assert math.hypot(*session.dr[:2]) <= reach * (1 + 1e-12) and abs(session.dr[2]) <= DR_MAX_ROTATION
    for bad in (math.nan, math.inf):
        before = session.dr.copy()
        with pytest.raises(HybridvizError, match="not finite"):
            session.drag(bad, y, angle, snap=True)
        np.testing.assert_array_equal(session.dr, before)
    session.reset()


def test_a_tiny_arm_is_dragged_by_its_own_size_and_is_not_called_singular(session_on):
    """The 5 mm arm: a drag of 3 m is clamped to 0.3 m times its size (1.4 mm), not to 0.3 m (65
    times the arm), and a drag of half a millimetre is reached, not stopped at "a singular
    configuration" (every drag of it once was, at dr = 0)."""
    session = session_on("audit_tiny")
    p, angle = session.analysis.T_world_ee
    session.drag(p[0] + 3.0, p[1], angle, snap=True)
    assert math.hypot(*session.dr[:2]) == pytest.approx(0.3 * 0.0046)
    session.reset()
    p, angle = session.analysis.T_world_ee
    session.owner.notifications.clear()
    session.drag(p[0] + 5e-4, p[1], angle, snap=True)
    np.testing.assert_allclose(session.dr, [5e-4, 0.0, 0.0], atol=1e-12)
    assert not any("singular" in body for _, body in session.owner.notifications), session.owner.notifications


def test_a_title_of_markdown_and_html_shows_as_typed(session_on):
    """The title and description are a teacher's text: no tag, link or image of theirs reaches the
    page's Markdown as markup (viser renders Markdown's raw HTML)."""
    session = session_on("audit_markup_title")
    text = session.description.content
    import re

    for markup in ("<img", "<script", "<iframe", "<style"):
        assert markup not in text, (markup, text)
    assert not re.search(r"(?<!\\)\]\(", text), text  # no link or image: each ] is escaped
    assert "&lt;img src=x onerror=alert(1)&gt;" in text and "\\[link\\]" in text


def test_a_scene_far_smaller_or_larger_than_the_view_draws_says_so_under_its_title(session_on):
    """The view draws links, joints and the gizmo at sizes for arms of 1-10 m (the screenshots: a
    5 mm arm hidden under 4.5 cm links and a 28 cm gizmo; a 69 m arm drawn as hairlines)."""
    tiny = session_on("audit_tiny").description.content
    assert "reaches 0.0046 m" in tiny and "far too thick and hide the arm" in tiny
    huge = session_on("audit_huge_light").description.content
    assert "reaches 69 m" in huge and "hard to see" in huge
    for name in ("audit_far", "audit_arm7", "audit_one_joint"):  # reaches of 2.3, 2.45 and 1 m
        assert "The view draws links" not in session_on(name).description.content, name


def test_a_surface_far_away_along_its_own_line_is_refused_naming_the_contact():
    """The jig hand's surface moved 50 m along its own line: the foot is on the line but 48.7 m off
    the end of the 3.2 m surface (drawn 3.2 m long, simulated 6.4 m), resting on nothing. It loaded,
    and every drag said the contact had reached the end of the surface. The contact must start on it
    (on the simulated segment: within `length` of the point)."""
    from hybridviz.scene import SCENES_DIR, parse_scene

    text = (SCENES_DIR / "jig_hand.toml").read_text()
    far = text.replace("point = [0.0, 0.0]\ndirection", "point = [50.0, 0.0]\ndirection", 1)
    assert far != text
    with pytest.raises(SceneError) as info:
        Mechanism(parse_scene(far, "far", source="far.toml"))
    message = str(info.value)
    assert message.startswith("far.toml: field 'contacts[0].at': the contact starts 48.") and \
        "beyond its end even in the simulation (the surface is 3.2 m long, simulated 3.2 m either way); move the " \
        "surface's point" in message, message
    # 0.5 mm inside its end, it loads
    jig = Mechanism(load_scene("jig_hand"))
    foot_x = float(jig.contact_points(jig.q_start)[0][0])
    edge = text.replace("point = [0.0, 0.0]\ndirection", f"point = [{foot_x - 3.2 + 5e-4!r}, 0.0]\ndirection", 1)
    Mechanism(parse_scene(edge, "edge", source="edge.toml"))


@pytest.mark.parametrize("fy", [-20.0, -300.0, -600.0, -1000.0, -1e5])
def test_an_essential_contact_force_the_joints_cannot_press_is_refused_exactly_when_statics_says(fy):
    """The jig hand asked to press fy (its essential force) with 500 N m joints: refused naming
    defaults.contact_force (then task.force) exactly when no contact wrench with that fy keeps the
    torques under their limits by the test's own statics (a weighted least squares of the whole
    system: fy fixed, no torque on a passive joint, torques scaled by their limits). 1e5 N once
    loaded, and every run saturated all its torques and lost the contact at once."""
    from hybridviz.scene import SCENES_DIR, parse_scene

    text = (SCENES_DIR / "jig_hand.toml").read_text()
    pressing = text.replace("[0.0, -20.0, 0.0]", f"[0.0, {fy!r}, 0.0]")
    assert pressing.count(f"{fy!r}") == 2 or fy == -20.0
    scene = parse_scene(pressing, "pressing", source="pressing.toml")
    m = _unchecked(scene)
    g, B, a = m.gravity_torques(m.q_start), m.jacobians(m.q_start)[1].T, m.active
    limits = np.array([link.torque_limit for link in scene.robots[0].links])
    W = 1e6
    E = np.array([[0.0, 1.0, 0.0]])  # fy
    A = np.vstack([B[a] / limits[:, None], W * B[~a], W * E])
    rhs = np.concatenate([-g[a] / limits, -W * g[~a], W * np.array([fy])])
    f = np.linalg.lstsq(A, rhs, rcond=None)[0]
    refused = float(np.linalg.norm((g[a] + B[a] @ f) / limits)) > math.sqrt(a.sum())
    if refused:
        with pytest.raises(SceneError) as info:
            Mechanism(scene)
        assert str(info.value).startswith("pressing.toml: field 'defaults.contact_force': the joints cannot press "
                                          "this essential contact force"), str(info.value)
    else:
        Mechanism(scene)
    assert refused == (fy <= -600.0)  # the figures seen: 20 and 300 N can be pressed, 600 N cannot
    if not refused:  # the task's force is checked the same way
        task_only = text.replace("force = [0.0, -20.0, 0.0]           #", "force = [0.0, -100000.0, 0.0]  #")
        with pytest.raises(SceneError, match="field 'task.force': the joints cannot press"):
            Mechanism(parse_scene(task_only, "task", source="task.toml"))


def test_a_scene_whose_gains_do_not_suit_its_arm_says_so_under_its_title_before_a_run(session_on):
    """hybridviz.gains at load: the 7-joint arm's default gains are scaled down for its light wrist, too
    soft for its heavy shoulder (13 mm RMS on a 2 mm task); the note says so and names a kp that tracks."""
    text = session_on("audit_arm7").description.content
    assert "Simulation: kp = 98.7 is soft for this arm" in text and "control.kp = 980 tracks it" in text, text
    for name in ("audit_far", "audit_one_joint", "audit_three_contacts"):
        assert "Simulation:" not in session_on(name).description.content, name
