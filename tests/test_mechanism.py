"""The mechanism against forward kinematics written here, independently of Pinocchio."""

import math
from pathlib import Path

import numpy as np
import pytest

from hybridviz.errors import ConfigurationError, SceneError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene, parse_scene

SCENES = list(discover())


def _link_pose(scene, q, robot_name, link_name):
    """World (origin, angle) of a link frame: origin at its joint, x along the link."""
    offset = 0
    for robot in scene.robots:
        if robot.name == robot_name:
            break
        offset += len(robot.links)
    p = np.array(robot.base, dtype=float)
    angle = robot.base_angle
    for i, link in enumerate(robot.links):
        angle += q[offset + i]
        if link.name == link_name:
            return p, angle
        p = p + link.length * np.array([math.cos(angle), math.sin(angle)])
    raise KeyError(link_name)


def _frame(scene, q, frame):
    p, angle = _link_pose(scene, q, frame.robot, frame.link)
    c, s = math.cos(angle), math.sin(angle)
    point = p + np.array([[c, -s], [s, c]]) @ np.array(frame.point)
    return point, angle + frame.angle


def _virtual_frame(scene, q, contact_index, column):
    """World (point, angle) at the end of a contact's virtual chain, or its grasp frame."""
    contact = scene.contacts[contact_index]
    if contact.type == "grasp":
        return _frame(scene, q, contact.other)
    feature = scene.feature(contact.feature)
    d = np.array(feature.direction)
    line_angle = math.atan2(d[1], d[0])
    point = np.array(feature.point) + q[column] * d
    angle = line_angle + (q[column + 1] if contact.type == "surface" else 0.0)
    return point, angle


def _independent_kinematics(scene, q):
    """Return (end-effector pose (3,), closure residual (3k,)) computed by hand."""
    p_ee, a_ee = _frame(scene, q, scene.end_effector)
    column = sum(len(r.links) for r in scene.robots)
    residual = []
    for i, contact in enumerate(scene.contacts):
        p_a, a_a = _frame(scene, q, contact.at)
        p_b, a_b = _virtual_frame(scene, q, i, column)
        column += {"surface": 2, "hole": 1, "grasp": 0}[contact.type]
        residual.extend([*(p_a - p_b), a_a - a_b])
    return np.array([*p_ee, a_ee]), np.array(residual)


def _finite_difference(f, q, eps=1e-6):
    columns = []
    for i in range(len(q)):
        dq = np.zeros_like(q)
        dq[i] = eps
        columns.append((f(q + dq) - f(q - dq)) / (2 * eps))
    return np.stack(columns, axis=1)


@pytest.mark.parametrize("scene_id", SCENES)
def test_jacobians_match_finite_differences_of_independent_kinematics(scene_id):
    scene = load_scene(scene_id)
    mech = Mechanism(scene)
    rng = np.random.default_rng(7)
    for trial in range(5):
        q = mech.q_start + (0.3 * rng.standard_normal(mech.n) if trial else 0.0)
        J_t, J_c = mech.jacobians(q)
        J_t_fd = _finite_difference(lambda x: _independent_kinematics(scene, x)[0], q)
        J_c_fd = _finite_difference(lambda x: _independent_kinematics(scene, x)[1], q)
        np.testing.assert_allclose(J_t, J_t_fd, atol=1e-7, err_msg="J_t disagrees with hand-written kinematics")
        np.testing.assert_allclose(J_c, J_c_fd, atol=1e-7, err_msg="J_c disagrees with hand-written kinematics")


@pytest.mark.parametrize("scene_id", SCENES)
def test_pose_and_residual_match_independent_kinematics(scene_id):
    scene = load_scene(scene_id)
    mech = Mechanism(scene)
    q = mech.q_start + 0.2
    pose, residual = _independent_kinematics(scene, q)
    p, angle = mech.end_effector_pose(q)
    np.testing.assert_allclose(p, pose[:2], atol=1e-12)
    assert math.isclose(math.remainder(angle - pose[2], 2 * math.pi), 0.0, abs_tol=1e-12)
    wrapped = residual.copy()
    wrapped[2::3] = np.remainder(wrapped[2::3] + math.pi, 2 * math.pi) - math.pi
    np.testing.assert_allclose(mech.closure_residual(q), wrapped, atol=1e-12)


@pytest.mark.parametrize("scene_id", SCENES)
def test_start_configuration_is_closed(scene_id):
    mech = Mechanism(load_scene(scene_id))
    assert np.max(np.abs(mech.closure_residual(mech.q_start))) < 1e-10


def test_contact_jacobian_equals_pinocchio_constraint_jacobian():
    """J_c = J_a - J_b, cross-checked with Pinocchio's own RigidConstraintModel (notes/pinocchio.md)."""
    import pinocchio as pin

    mech = Mechanism(load_scene("jig_hand"))
    q = mech.q_start
    model, data = mech.model, mech.data
    fa, fb = model.frames[model.getFrameId("foot/a")], model.frames[model.getFrameId("foot/b")]
    cm = pin.RigidConstraintModel(pin.ContactType.CONTACT_6D, model, fa.parentJoint, fa.placement,
                                  fb.parentJoint, fb.placement, pin.LOCAL_WORLD_ALIGNED)
    cd = cm.createData()
    pin.computeJointJacobians(model, data, q)
    cm.calc(model, data, cd)
    J6 = pin.getConstraintJacobian(model, data, cm, cd)
    _, J_c = mech.jacobians(q)
    np.testing.assert_allclose(J6[[0, 1, 5]], J_c, atol=1e-12)


def test_jig_hand_has_three_active_and_two_virtual_joints():
    mech = Mechanism(load_scene("jig_hand"))
    assert [j.name for j in mech.joints] == ["shoulder", "elbow", "wrist", "foot_slide", "foot_pivot"]
    assert [j.active for j in mech.joints] == [True, True, True, False, False]
    assert [j.type for j in mech.joints][3:] == ["prismatic", "revolute"]


def test_move_stays_closed_and_unreachable_surface_is_reported():
    scene = load_scene("jig_hand")
    mech = Mechanism(scene)
    q = mech.move(mech.q_start, np.array([0.05, -0.02, 0.01, 0.0, 0.0]))
    assert np.max(np.abs(mech.closure_residual(q))) < 1e-10
    with pytest.raises(ConfigurationError, match="finite"):
        mech.close(np.full(5, np.nan))
    # A surface 5 m below the base is out of the arm's reach (2.3 m): the loop cannot be closed.
    text = Path(scene.source).read_text().replace("point = [0.0, 0.0]\ndirection", "point = [0.0, -5.0]\ndirection")
    assert "[0.0, -5.0]" in text
    with pytest.raises(SceneError, match=r"^<string>: field 'contacts\[0\]': cannot close the loop at contact 'foot'"):
        Mechanism(parse_scene(text, "far_surface"))
