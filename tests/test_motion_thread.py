"""The drag path and the motion thread (hybridviz.ui.workers.MotionQueue): a drag's update answers with
its first-order redraw and never follows the motions along the constraint itself; the motion thread
follows each tab's latest state at a bounded rate and share of the core, and its ghosts land where
following the whole path lands (what Apply does), checked against a cold hybridviz.motion follow."""

import math
import threading
import time

import numpy as np
import pytest

from hybridviz import motion
from hybridviz.catalog import Scenes
from hybridviz.ui import workers


class _FakeSession:
    """What MotionQueue needs of a session: a lock and _follow_motions (here: burn `cpu` seconds and
    record which state was followed)."""

    def __init__(self, cpu: float = 0.0):
        self.lock = threading.RLock()
        self.cpu = cpu
        self.state = 0  # the tab's latest state (a drag changes it)
        self.followed: list[tuple[float, int]] = []  # (when, the state followed)

    def _follow_motions(self):
        end = time.thread_time() + self.cpu
        while time.thread_time() < end:
            pass
        self.followed.append((time.perf_counter(), self.state))


def test_a_tab_is_followed_at_its_latest_state_at_most_hz_times_a_second():
    queue = workers.MotionQueue(hz=10.0, share=1.0)
    tab = _FakeSession()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 0.6:  # a drag at ~500 Hz for 0.6 s
        tab.state += 1
        queue.put(tab)
        time.sleep(0.002)
    assert queue.wait(10.0)
    wall = time.perf_counter() - t0
    assert 1 <= len(tab.followed) <= wall * 10.0 + 1, "coalesced to at most hz follows a second"
    gaps = np.diff([t for t, _ in tab.followed])
    assert np.all(gaps >= 0.1 - 2e-3), "never two follows of a tab within a period"
    assert tab.followed[-1][1] == tab.state, "the latest state is always followed in the end"


def test_the_motion_thread_keeps_to_its_share_of_the_core_whatever_the_drag_rate():
    queue = workers.MotionQueue(hz=1000.0, share=0.25)
    tabs = [_FakeSession(cpu=0.004) for _ in range(6)]
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 1.5:  # six tabs asking far more than the thread may give
        for tab in tabs:
            tab.state += 1
            queue.put(tab)
        time.sleep(0.001)
    wall = time.perf_counter() - t0
    cpu = queue.cpu_seconds
    assert queue.wait(10.0)
    assert queue.followed >= 6
    assert cpu <= 0.25 * wall + 0.01, f"the follows took {cpu:.3f} s of CPU in {wall:.3f} s"


def test_a_busy_tab_is_passed_over_and_followed_once_its_lock_is_free():
    queue = workers.MotionQueue(hz=100.0, share=1.0)
    busy, other = _FakeSession(), _FakeSession()
    busy.lock.acquire()
    try:
        queue.put(busy)
        queue.put(other)
        for _ in range(500):
            if other.followed:
                break
            time.sleep(0.01)
        assert other.followed and not busy.followed
    finally:
        busy.lock.release()
    assert queue.wait(10.0) and busy.followed


# ------------------------------------------------------------------ a session's drags and ghosts

TEACHER_SCENE = "tests/scenes/two_robots_3_2.toml"


@pytest.fixture(scope="module")
def server():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def _cold(session):
    """Where following dtheta'' and dtheta' along the whole path from q lands (as Apply after a
    drag's end): an independent follow of the session's committed state, nothing warm-started."""
    a = session.analysis
    filtered = motion.follow_filtered(session.mechanism, a.q, a.dr, a.E_p, a.settings.inverse)
    allowable = motion.follow_allowable(session.mechanism, a.q, a.dr, a.settings.inverse)
    return filtered, allowable


def _assert_lands_with(mech, q_ghost, q_full, where):
    """Every joint within 1 mm, the end effector within 1 mm and 1 mrad."""
    np.testing.assert_allclose(mech.joint_positions(q_ghost), mech.joint_positions(q_full), atol=1e-3, err_msg=where)
    (p_g, a_g), (p_f, a_f) = mech.end_effector_pose(q_ghost), mech.end_effector_pose(q_full)
    np.testing.assert_allclose(p_g, p_f, atol=1e-3, err_msg=where)
    assert abs(math.remainder(a_g - a_f, 2 * math.pi)) <= 1e-3, where


@pytest.mark.parametrize("scene_id", ["jig_hand", "peg_in_hole", "two_robot_grasp", "two_robots_3_2"])
def test_a_drag_answers_first_order_and_its_ghosts_land_where_apply_does(server, scene_id, monkeypatch):
    from hybridviz.ui.session import HeadlessOwner, Session

    session = Session(HeadlessOwner(server), scene_id, scenes=Scenes(paths=[TEACHER_SCENE]))
    try:
        on_drag_path = []
        real = motion.follow_filtered

        def spy(*args, **kwargs):
            on_drag_path.append(threading.current_thread().name)
            return real(*args, **kwargs)

        monkeypatch.setattr(motion, "follow_filtered", spy)
        (x, y), angle = session.analysis.T_world_ee
        x, y, angle = x + session.dr[0], y + session.dr[1], angle + session.dr[2]
        for i in range(25):  # a quarter turn of a 5 cm circle, as the load command drags
            t = 2.0 * math.pi * 0.25 * i / 25
            session.drag(x + 0.05 * math.cos(t) - 0.05, y + 0.05 * math.sin(t), angle)
            time.sleep(0.005)
        assert workers.motion_queue().wait(30.0)
        assert "MainThread" not in on_drag_path, "a drag's update never follows a motion itself"
        assert on_drag_path, "the motion thread followed the drag"
        filtered, allowable = session._motions
        full_filtered, full_allowable = _cold(session)
        assert (filtered is None) == (full_filtered is None)
        if filtered is not None:
            assert filtered.reached == full_filtered.reached, filtered.reason
            _assert_lands_with(session.mechanism, filtered.q, full_filtered.q, f"{scene_id}: the dtheta'' ghost")
            ghost = session.ghosts[1].handle  # drawn where the thread's motion ends
            poses = session.mechanism.link_poses(filtered.q)
            first = session.scene.robots[0].links[0]
            np.testing.assert_allclose(ghost.batched_positions[0][:2], poses[(session.scene.robots[0].name, first.name)][0],
                                       atol=1e-6)
        if full_allowable.reached:
            _assert_lands_with(session.mechanism, allowable.q, full_allowable.q, f"{scene_id}: the dtheta' ghost")
        if filtered is not None:  # Apply lands exactly where the ghost is
            session.apply_motion()
            np.testing.assert_array_equal(session.q, filtered.q)
    finally:
        session.close()


def test_the_end_of_a_drag_limits_dr_by_the_whole_path(server):
    """Let go beyond what the jig hand reaches: dr is cut where the whole path stops, the ghost is
    there and Apply lands there."""
    from hybridviz.ui.session import HeadlessOwner, Session

    session = Session(HeadlessOwner(server), "jig_hand")
    try:
        (x, y), angle = session.analysis.T_world_ee
        session.drag(x, y + 0.25, angle)  # lift: the leg cannot raise the end effector that far
        session.drag(x, y + 0.25, angle, snap=True)
        filtered, _ = session._motions  # the ghost: where the whole path toward the request stopped
        a = session.analysis
        full = motion.follow_filtered(session.mechanism, a.q, np.array([0.0, 0.25, 0.0]), a.E_p, a.settings.inverse)
        assert not full.reached and "singular" in full.reason
        np.testing.assert_allclose(filtered.q, full.q, atol=1e-9)
        assert session.dr[1] < 0.25 - 1e-3  # dr is cut to what that path reached
        np.testing.assert_allclose(session.dr[:2], full.moved[:2], atol=1e-9)
        assert any(title == "Drag limited" for title, _ in session.owner.notifications)
        session.apply_motion()
        np.testing.assert_array_equal(session.q, filtered.q)  # Apply lands at the ghost
    finally:
        session.close()
