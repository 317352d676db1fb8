"""Finite motions along the constraint (hybridviz.motion), checked against an independent planar
forward kinematics written here from the scene files, the scenes' geometry, and finite differences of
the analysis's first-order vectors."""

import math
from pathlib import Path

import numpy as np
import pytest

from hybridviz import motion
from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene

SCENES = ("jig_hand", "peg_in_hole", "two_robot_grasp")
_MECHANISMS: dict = {}


def mechanism(scene_id: str) -> Mechanism:
    if scene_id not in _MECHANISMS:
        _MECHANISMS[scene_id] = Mechanism(load_scene(scene_id))
    return _MECHANISMS[scene_id]


# ------------------------------------------------------------- independent kinematics from the scene


def link_frames(mech: Mechanism, q: np.ndarray) -> dict:
    """(robot, link) -> (origin (2,), angle): each link turns by its joint, then runs its length."""
    column = {j.name: i for i, j in enumerate(mech.joints)}
    out = {}
    for robot in mech.scene.robots:
        p, theta = np.array(robot.base, float), robot.base_angle
        for link in robot.links:
            theta += q[column[link.name]]
            out[(robot.name, link.name)] = (p.copy(), theta)
            p = p + link.length * np.array([math.cos(theta), math.sin(theta)])
    return out


def frame_pose(frames: dict, frame) -> tuple[np.ndarray, float]:
    origin, theta = frames[(frame.robot, frame.link)]
    c, s = math.cos(theta), math.sin(theta)
    return origin + np.array([c * frame.point[0] - s * frame.point[1], s * frame.point[0] + c * frame.point[1]]), \
        theta + frame.angle


def ee_pose(mech: Mechanism, q) -> np.ndarray:
    p, angle = frame_pose(link_frames(mech, q), mech.scene.end_effector)
    return np.array([p[0], p[1], angle])


def closure(mech: Mechanism, q) -> float:
    """The largest gap of any contact: its point and angle against the feature's (or the other hand's)."""
    frames = link_frames(mech, q)
    column = {j.name: i for i, j in enumerate(mech.joints)}
    worst = 0.0
    for contact in mech.scene.contacts:
        pa, aa = frame_pose(frames, contact.at)
        if contact.type == "grasp":
            pb, ab = frame_pose(frames, contact.other)
        else:
            f = mech.scene.feature(contact.feature)
            s = q[column[f"{contact.name}_slide"]]
            pb = np.array(f.point) + s * np.array(f.direction)
            ab = math.atan2(f.direction[1], f.direction[0])
            if contact.type == "surface":
                ab += q[column[f"{contact.name}_pivot"]]
        gap = math.atan2(math.sin(aa - ab), math.cos(aa - ab))
        worst = max(worst, float(np.max(np.abs(pa - pb))), abs(gap))
    return worst


def body_points(mech: Mechanism, q, per_segment: int = 50) -> np.ndarray:
    """Points along every link centre line and segment attachment (legs, pegs), (m, 2)."""
    frames = link_frames(mech, q)
    points = []
    for robot in mech.scene.robots:
        for link in robot.links:
            origin, theta = frames[(robot.name, link.name)]
            for t in np.linspace(0.0, 1.0, per_segment):
                points.append(origin + t * link.length * np.array([math.cos(theta), math.sin(theta)]))
    for att in mech.scene.attachments:
        if att.shape != "segment":
            continue
        origin, theta = frames[(att.robot, att.link)]
        R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        for t in np.linspace(0.0, 1.0, per_segment):
            points.append(origin + R @ (np.array(att.start) + t * (np.array(att.end) - np.array(att.start))))
    return np.array(points)


def start(scene_id):
    mech = mechanism(scene_id)
    settings = Settings.from_scene(mech.scene)
    return mech, settings, analyze(mech, mech.q_start, np.zeros(3), settings)


# ------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("scene_id, dr", [
    ("jig_hand", (0.02, 0.01, 0.0)), ("jig_hand", (0.3, 0.0, 0.0)), ("jig_hand", (-0.3, -0.2, 0.0)),
    ("jig_hand", (0.1, -0.05, 0.4)),
    ("peg_in_hole", (0.01, -0.02, 0.0)), ("peg_in_hole", (0.0, -0.12, 0.3)),
    ("two_robot_grasp", (0.02, 0.01, 0.05)), ("two_robot_grasp", (0.0, -0.3, 0.0)),
    ("two_robot_grasp", (-0.2, 0.1, -0.4)),
])
def test_the_filtered_motion_lands_on_the_essential_request_with_the_loop_closed(scene_id, dr):
    mech, settings, a = start(scene_id)
    m = motion.follow_filtered(mech, mech.q_start, np.array(dr), a.E_p, settings.inverse)
    assert m.reached, m.reason
    moved = ee_pose(mech, m.q) - ee_pose(mech, mech.q_start)
    moved[2] = math.atan2(math.sin(moved[2]), math.cos(moved[2]))
    for column in np.asarray(a.E_p).T:
        assert abs(column @ (moved - np.array(dr))) < 1e-7, f"essential {column} of {moved} vs {dr}"
    assert closure(mech, m.q) < 1e-9
    np.testing.assert_allclose(m.moved, moved, atol=1e-9)


@pytest.mark.parametrize("scene_id", SCENES)
def test_small_motions_move_the_end_effector_by_the_analysis_first_order_vectors(scene_id):
    """Finite differences: for a tiny dr, the motions divided by its size are dr' and dr''."""
    mech, settings, _ = start(scene_id)
    direction = np.array([0.6, -0.5, 0.3])
    a = analyze(mech, mech.q_start, direction, settings)
    h = 1e-5
    filtered = motion.follow_filtered(mech, mech.q_start, h * direction, a.E_p, settings.inverse)
    allowable = motion.follow_allowable(mech, mech.q_start, h * direction, settings.inverse)
    np.testing.assert_allclose(filtered.moved / h, a.dr_filtered, atol=1e-3)
    np.testing.assert_allclose(allowable.moved / h, a.dr_allowable, atol=1e-3)
    assert closure(mech, filtered.q) < 1e-9 and closure(mech, allowable.q) < 1e-9


def test_the_allowable_motion_misses_what_the_filtered_one_keeps():
    """The paper's point (Figs. 5, 6) at finite size: dtheta' followed along the surface changes x,
    the essential coordinate that dtheta'' reaches."""
    mech, settings, a = start("jig_hand")
    dr = np.array([-0.2, 0.05, 0.0])
    allowable = motion.follow_allowable(mech, mech.q_start, dr, settings.inverse)
    filtered = motion.follow_filtered(mech, mech.q_start, dr, a.E_p, settings.inverse)
    assert allowable.reached and filtered.reached
    assert abs(allowable.moved[0] - dr[0]) > 0.02
    assert abs(filtered.moved[0] - dr[0]) < 1e-7


def test_pushing_the_peg_down_stops_at_the_bottom_of_the_hole():
    mech, settings, a = start("peg_in_hole")
    hole = mech.scene.feature("hole")
    m = motion.follow_filtered(mech, mech.q_start, np.array([0.0, -0.3, 0.0]), a.E_p, settings.inverse)
    assert not m.reached and "bottom of the hole" in m.reason
    tip = ee_pose(mech, m.q)[:2]  # the end effector is the peg's tip
    depth = float((tip - np.array(hole.point)) @ np.array(hole.direction))
    assert hole.depth - 1e-3 < depth <= hole.depth + 1e-6


def test_pulling_the_peg_up_stops_at_the_mouth_of_the_hole():
    mech, settings, a = start("peg_in_hole")
    hole = mech.scene.feature("hole")
    m = motion.follow_filtered(mech, mech.q_start, np.array([0.0, 0.3, 0.0]), a.E_p, settings.inverse)
    assert not m.reached and "mouth" in m.reason
    depth = float((ee_pose(mech, m.q)[:2] - np.array(hole.point)) @ np.array(hole.direction))
    assert -1e-6 <= depth < 1e-3


def test_lifting_the_jig_hand_stops_where_the_leg_cannot_raise_the_end_effector_any_higher():
    """With the foot on the surface, the end effector sits at (0.2, 0.3) from the foot in the wrist's
    frame: its height is at most |(0.2, 0.3)| = 0.3606 m. The motion stops there, singular."""
    mech, settings, a = start("jig_hand")
    m = motion.follow_filtered(mech, mech.q_start, np.array([0.0, 0.3, 0.0]), a.E_p, settings.inverse)
    assert not m.reached and "singular" in m.reason
    height = ee_pose(mech, m.q)[1]
    assert math.hypot(0.2, 0.3) - 5e-3 < height <= math.hypot(0.2, 0.3) + 1e-9
    assert closure(mech, m.q) < 1e-9


def test_pressing_the_jig_hand_down_stops_before_a_link_crosses_the_surface():
    mech, settings, a = start("jig_hand")
    m = motion.follow_filtered(mech, mech.q_start, np.array([0.0, -0.3, 0.0]), a.E_p, settings.inverse)
    assert not m.reached and "cross the surface" in m.reason
    assert body_points(mech, m.q)[:, 1].min() > -1e-6


def test_the_old_one_step_apply_flipped_the_arm_through_the_surface_and_the_motion_does_not():
    """Two Applies of dr = (0, 0.1, 0) as one first-order step each (what Apply did) put a link under
    the surface; followed along the constraint, the arm stays above it."""
    mech, settings, _ = start("jig_hand")
    q_old, q_new = mech.q_start, mech.q_start
    for _ in range(2):
        q_old = mech.move(q_old, analyze(mech, q_old, (0.0, 0.1, 0.0), settings).dtheta_filtered, substeps=10)
        a = analyze(mech, q_new, (0.0, 0.1, 0.0), settings)
        q_new = motion.follow_filtered(mech, q_new, (0.0, 0.1, 0.0), a.E_p, settings.inverse).q
    assert body_points(mech, q_old)[:, 1].min() < -0.05
    assert body_points(mech, q_new)[:, 1].min() > -1e-6
    assert motion.environment_crossing(mech, q_old) != ""
    assert motion.environment_crossing(mech, q_new) == ""


def test_the_foot_stops_at_the_end_of_the_surface():
    mech, settings, a = start("jig_hand")
    surface = mech.scene.feature("surface")
    m = motion.follow_filtered(mech, mech.q_start, np.array([-1.6, 0.0, 0.0]), a.E_p, settings.inverse)
    assert not m.reached
    foot = frame_pose(link_frames(mech, m.q), mech.scene.contacts[0].at)[0]
    if "end of the surface" in m.reason:
        assert abs(foot[0] - surface.point[0]) == pytest.approx(surface.length / 2.0, abs=1e-3)
    else:  # the arm's own limits came first: then the foot is still on the surface
        assert abs(foot[0] - surface.point[0]) <= surface.length / 2.0 + 1e-9
    assert body_points(mech, m.q)[:, 1].min() > -1e-6


def test_an_infeasible_task_is_said_and_nothing_moves():
    mech, settings, _ = start("jig_hand")
    settings = settings.with_names(mech.scene, position=("x", "y", "phi"))
    a = analyze(mech, mech.q_start, np.zeros(3), settings)
    assert not a.checks.position_feasible
    m = motion.follow_filtered(mech, mech.q_start, np.array([0.05, 0.0, 0.1]), a.E_p, settings.inverse)
    assert not m.reached and "infeasible" in m.reason
    np.testing.assert_array_equal(m.q, mech.q_start)


def test_nothing_essential_means_nothing_to_move():
    mech, settings, _ = start("jig_hand")
    settings = settings.with_names(mech.scene, position=())
    a = analyze(mech, mech.q_start, np.zeros(3), settings)
    m = motion.follow_filtered(mech, mech.q_start, np.array([0.05, 0.02, 0.0]), a.E_p, settings.inverse)
    assert m.reached and m.steps == 0
    np.testing.assert_array_equal(m.q, mech.q_start)


def test_the_one_two_inverse_reaches_the_same_essential_target():
    mech, settings, _ = start("jig_hand")
    settings = settings.with_names(mech.scene, position=("x",))
    from dataclasses import replace
    for inverse in ("moore_penrose", "one_two"):
        s = replace(settings, inverse=inverse)
        a = analyze(mech, mech.q_start, np.zeros(3), s)
        m = motion.follow_filtered(mech, mech.q_start, np.array([0.15, 0.0, 0.0]), a.E_p, inverse)
        assert m.reached, m.reason
        assert abs(ee_pose(mech, m.q)[0] - ee_pose(mech, mech.q_start)[0] - 0.15) < 1e-7
        assert closure(mech, m.q) < 1e-9


def test_segments_enter_a_polygon_exactly_when_sampled_points_fall_inside_it():
    """The separating-axis test against brute force: points along the segment inside the rectangle
    (cases within 1e-3 of touching are left out: sampling cannot decide them)."""
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(400):
        cx, cy, w, h, angle = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.1, 1), rng.uniform(0.1, 1), rng.uniform(0, 3)
        R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        local = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2.0
        polygon = np.array([cx, cy]) + local @ R.T
        segment = rng.uniform(-1.5, 1.5, size=(2, 2))
        t = np.linspace(0.0, 1.0, 4001)[:, None]
        points = (segment[0] + t * (segment[1] - segment[0]) - np.array([cx, cy])) @ R  # in the box's frame
        depth = np.minimum(w / 2 - np.abs(points[:, 0]), h / 2 - np.abs(points[:, 1])).max()
        if abs(depth) < 1e-3:
            continue
        env = _environment_of([polygon])
        enters = motion._segments_enter(segment[None], env["polygons"], env["axes"], env["lo"], env["hi"])
        assert bool(enters[0, 0]) == (depth > 0), (segment, polygon)
        checked += 1
    assert checked > 300


def _environment_of(polygons):
    polygons = np.array(polygons)
    edges = np.roll(polygons, -1, axis=1) - polygons
    axes = np.stack([edges[..., 1], -edges[..., 0]], axis=-1)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    proj = np.einsum("pav,pkv->pak", axes, polygons)
    return {"polygons": polygons, "axes": axes, "lo": proj.min(-1), "hi": proj.max(-1)}


def test_the_environment_solids_are_where_the_scene_puts_the_surface_and_the_hole():
    solids = dict(motion.environment_solids(mechanism("jig_hand").scene))
    surface = solids["surface 'surface'"]
    assert surface[:, 1].max() == pytest.approx(0.0) and surface[:, 1].min() < -0.5
    assert surface[:, 0].min() == pytest.approx(-1.6) and surface[:, 0].max() == pytest.approx(1.6)
    hole = motion.environment_solids(mechanism("peg_in_hole").scene)
    walls = [poly for name, poly in hole if name.startswith("wall")]
    bottom = next(poly for name, poly in hole if name.startswith("bottom"))
    # The hole at x = 1.2, 0.05 wide, its mouth at y = 0.2 and its bottom 0.15 below.
    assert sorted(round(float(np.abs(p[:, 0] - 1.2).min()), 6) for p in walls) == [0.025, 0.025]
    assert bottom[:, 1].max() == pytest.approx(0.05)


def test_a_warm_start_from_a_nearby_motion_lands_on_the_same_essential_request():
    """A drag continues each motion from the end of the last one: it must land where following the
    whole path lands (the same configuration where the essential variables fix it: the jig hand)."""
    mech, settings, a = start("jig_hand")
    previous = motion.follow_filtered(mech, mech.q_start, np.array([-0.19, -0.05, 0.0]), a.E_p, settings.inverse)
    dr = np.array([-0.2, -0.06, 0.0])
    warm = motion.follow_filtered(mech, mech.q_start, dr, a.E_p, settings.inverse, start=previous.q)
    full = motion.follow_filtered(mech, mech.q_start, dr, a.E_p, settings.inverse)
    assert warm.reached and full.reached and warm.steps < full.steps
    np.testing.assert_allclose(warm.moved[:2], dr[:2], atol=1e-7)
    np.testing.assert_allclose(warm.q, full.q, atol=1e-6)
    allowable_warm = motion.follow_allowable(mech, motion.follow_allowable(mech, mech.q_start, dr * 0.95).q,
                                             dr * 0.05, origin=mech.q_start)
    allowable_full = motion.follow_allowable(mech, mech.q_start, dr)
    np.testing.assert_allclose(allowable_warm.moved, allowable_full.moved, atol=2e-3)


@pytest.mark.parametrize("scene_id", SCENES)
def test_the_filtered_step_in_a_null_space_basis_is_the_papers_filter(scene_id):
    """The step N (Q^T J_t N)^+ Q^T e (Moore-Penrose) equals (29)'s F_p J_t^+ e from method.py, for
    every choice of essential positions that is feasible here."""
    from hybridviz import linalg, method
    mech, settings, _ = start(scene_id)
    J_t, J_c = mech.jacobians(mech.q_start)
    e = np.array([0.03, -0.02, 0.05])
    checked = 0
    for names in (("x",), ("y",), ("phi",), ("x", "y"), ("x", "phi"), ("y", "phi"), ("x", "y", "phi")):
        E = np.array([[1.0 if axis == name else 0.0 for axis in ("x", "y", "phi")] for name in names]).T
        Q = motion.essential_basis(E)
        rank, gain, N, A, A_pinv = motion._essential_map(J_t, J_c, Q)
        if rank < Q.shape[1]:
            continue
        assert rank == linalg.rank(A) and gain == pytest.approx(np.linalg.svd(A, compute_uv=False)[-1])
        np.testing.assert_allclose(A_pinv, linalg.pinv(A), atol=1e-12)  # one SVD for all three
        P_ap, _ = method.allowable_projectors(J_c)
        jP_ep = linalg.pinv(J_t) @ method.essential_projector(E) @ J_t
        expected = method.filter_matrix(P_ap, jP_ep) @ linalg.pinv(J_t) @ e
        np.testing.assert_allclose(N @ (linalg.pinv(A) @ (Q.T @ e)), expected, atol=1e-10)
        checked += 1
    assert checked >= 1


@pytest.mark.parametrize("scene_id", SCENES)
def test_the_environment_poses_every_body_where_the_independent_kinematics_puts_it(scene_id):
    """The environment checks bodies posed from its own per-link segment ends: they must be
    body_segments' bodies, the links where this file's forward kinematics puts them."""
    mech = mechanism(scene_id)
    env = motion._environment(mech)
    assert motion._environment(mech) is env, "prepared once per mechanism"
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = mech.q_start + rng.uniform(-0.4, 0.4, mech.n)
        segments = env.segments(q)
        bodies = motion.body_segments(mech, q)
        assert env.body_names == [name for name, _ in bodies]
        np.testing.assert_allclose(segments, np.array([segment for _, segment in bodies]), atol=1e-12)
        frames = link_frames(mech, q)
        links = [(robot, link) for robot in mech.scene.robots for link in robot.links]
        for i, (robot, link) in enumerate(links):
            origin, theta = frames[(robot.name, link.name)]
            np.testing.assert_allclose(segments[i, 0], origin, atol=1e-9)
            np.testing.assert_allclose(segments[i, 1], origin + link.length * np.array([math.cos(theta), math.sin(theta)]),
                                       atol=1e-9)


def test_the_environments_of_mechanisms_no_longer_used_are_freed():
    """The environment cache must not keep a tab's mechanism alive once the tab has gone."""
    import gc
    import weakref

    mech = Mechanism(load_scene("jig_hand"))
    motion.environment_crossing(mech, mech.q_start)
    assert mech in motion._ENVIRONMENTS
    gone = weakref.ref(mech)
    del mech
    gc.collect()
    assert gone() is None


def test_a_body_inside_a_solid_at_the_start_does_not_freeze_the_motions_and_is_said():
    """A teacher's arm based under its table (tests/scenes/friction_table.toml: the shoulder starts inside
    the solid under the surface line): the motions move, and still stop where another body enters it."""
    mech = Mechanism(load_scene(Path(__file__).parent / "scenes" / "friction_table.toml"))
    table = mech.scene.feature("table")
    top = table.point[1]
    points = body_points(mech, mech.q_start)
    shoulder = points[:50]  # body_points lists the first link's centre line first
    assert (shoulder[:, 1] < top - 1e-3).any()  # independently: part of the shoulder is under the line
    assert points[50:150, 1].min() > top - 1e-9  # the elbow and the wrist are not
    notes = motion.start_overlaps(mech)
    assert len(notes) == 1 and "'shoulder'" in notes[0] and "surface 'table'" in notes[0]
    assert motion.environment_crossing(mech, mech.q_start) == ""
    E_p = np.eye(3)[:, :2]
    along = motion.follow_filtered(mech, mech.q_start, np.array([-0.3, 0.0, 0.0]), E_p)
    assert along.reached and abs(along.moved[0] + 0.3) < 1e-6
    down = motion.follow_filtered(mech, mech.q_start, np.array([0.0, -0.3, 0.0]), E_p)
    assert not down.reached and "'wrist' would cross the surface 'table'" in down.reason
    assert body_points(mech, down.q)[50:150, 1].min() > top - 1e-6
    assert motion.start_overlaps(mechanism("jig_hand")) == ()


@pytest.mark.parametrize("file", ["arm2_surface.toml", "two_link_arm_holds_bar.toml"])
def test_an_arm_of_two_joints_follows_dr_prime_without_calling_every_pose_singular(file):
    """J_t has rank 2 at every pose of a 2-joint arm: the dtheta' ghost used to stop at once ("singular
    configuration") for every drag. It follows the analysis's request map (the workspace form) and its
    finite differences are the analysis's dr'."""
    mech = Mechanism(load_scene(Path(__file__).parent / "scenes" / file))
    settings = Settings.from_scene(mech.scene)
    direction = np.array([0.6, -0.5, 0.3])
    a = analyze(mech, mech.q_start, direction, settings)
    h = 1e-5
    small = motion.follow_allowable(mech, mech.q_start, h * direction, settings.inverse, E_p=a.E_p)
    np.testing.assert_allclose(small.moved / h, a.dr_allowable, atol=1e-3)
    far = motion.follow_allowable(mech, mech.q_start, 0.1 * direction / np.linalg.norm(direction),
                                  settings.inverse, E_p=a.E_p)
    assert far.steps > 0 and "singular" not in far.reason
    assert closure(mech, far.q) < 1e-9


def test_a_millimetre_arm_moves_as_the_same_arm_a_metre_long():
    """Kinematics has no scale: tests/scenes/audit_tiny.toml is audit_markup_title.toml's jig hand
    shrunk 500 times (links of 2, 1.6 and 1 mm). Each filtered motion of the tiny arm by dr / 500
    ends at the joint angles the large arm's motion by dr ends at (two freedoms, both essential). Before the motions' lengths scaled with the
    scene (motion.size_factor), every motion of the tiny arm stopped at once: "a singular
    configuration" (its 2 mm per radian is below MIN_GAIN everywhere)."""
    here = Path(__file__).resolve().parent / "scenes"
    large, tiny = (Mechanism(load_scene(here / f"audit_{name}.toml")) for name in ("markup_title", "tiny"))
    shrink = tiny.scene.robots[0].links[0].length / large.scene.robots[0].links[0].length
    assert shrink == pytest.approx(1 / 500)
    np.testing.assert_allclose(tiny.q_start, large.q_start, atol=1e-9)
    E_p = np.eye(3)[:, :2]  # x and y essential, as the scenes' defaults
    per_joint = np.array([shrink if j.type == "prismatic" else 1.0 for j in tiny.joints])  # a slide is a length
    for dr in ((0.05, 0.0, 0.0), (-0.03, 0.02, 0.0), (0.0, -0.02, 0.1)):
        dr = np.array(dr)
        want = motion.follow_filtered(large, large.q_start, dr, E_p)
        got = motion.follow_filtered(tiny, tiny.q_start, dr * np.array([shrink, shrink, 1.0]), E_p)
        assert want.reached and got.reached, (dr, want.reason, got.reason)
        np.testing.assert_allclose(got.q, want.q * per_joint, atol=1e-7)
        # dr' is not scale-free (J_t^+ weighs metres of the slide against radians, the identity
        # metric in SI units), but it is no more singular for being small
        want = motion.follow_allowable(large, large.q_start, dr)
        got = motion.follow_allowable(tiny, tiny.q_start, dr * np.array([shrink, shrink, 1.0]))
        assert want.reached and got.reached, (dr, want.reason, got.reason)
    assert motion.size_factor(large) == 1.0 and motion.size_factor(tiny) == pytest.approx(0.0046)
