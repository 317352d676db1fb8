"""The meshes of every scene: vertex-coloured, finite, placed where the mechanism says; GLB export."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import trimesh

from hybridviz import geometry
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene

SCENES = tuple(discover())


@pytest.fixture(scope="module", params=SCENES)
def mechanism(request):
    return Mechanism(load_scene(request.param))


def test_every_part_is_vertex_coloured_and_finite(mechanism):
    parts = (geometry.environment_parts(mechanism.scene) + geometry.link_parts(mechanism.scene)
             + geometry.virtual_joint_parts(mechanism))
    assert parts
    for part in parts:
        assert part.mesh.visual.kind == "vertex", f"{part.name} is not coloured by vertex (GLB would need scipy)"
        assert np.all(np.isfinite(part.mesh.vertices)), part.name
        assert len(part.mesh.faces) > 0, part.name


def test_active_and_virtual_joints_are_drawn_differently():
    active = geometry.joint_mesh("revolute", True)
    passive = geometry.joint_mesh("revolute", False)
    slider = geometry.joint_mesh("prismatic", False)
    colours = [set(map(tuple, m.visual.vertex_colors[:, :3])) for m in (active, passive, slider)]
    assert colours[0] != colours[1], "active and passive revolute joints have the same colours"
    assert geometry.PALETTE["virtual_joint"] in colours[1] and geometry.PALETTE["virtual_joint"] in colours[2]
    # The passive revolute is a ring: nothing is drawn at its centre.
    assert np.min(np.hypot(*passive.vertices[:, :2].T)) > geometry.JOINT_RADIUS * 0.4


def test_every_virtual_joint_has_a_symbol(mechanism):
    symbols = geometry.virtual_joint_parts(mechanism)
    assert len(symbols) == sum(j.virtual for j in mechanism.joints)


def test_a_link_bar_ends_at_the_next_joint(mechanism):
    q = mechanism.q_start
    T = geometry.part_transforms(mechanism, q)
    joints = mechanism.joint_positions(q)
    column = 0
    for robot in mechanism.scene.robots:
        for i, link in enumerate(robot.links):
            tip = T[("link", robot.name, link.name)] @ np.array([link.length, 0.0, 0.0, 1.0])
            if i + 1 < len(robot.links):
                assert np.allclose(tip[:2], joints[column + 1], atol=1e-9), link.name
            column += 1


def test_the_glb_reloads_with_every_part(mechanism):
    data = geometry.scene_glb(mechanism, mechanism.q_start)
    scene = trimesh.load(io.BytesIO(data), file_type="glb")
    n_parts = (len(geometry.environment_parts(mechanism.scene)) + len(geometry.link_parts(mechanism.scene))
               + len(geometry.virtual_joint_parts(mechanism)) + mechanism.n_contacts)
    assert len(scene.geometry) == n_parts
    lo, hi = scene.bounds
    box = geometry.bounds(mechanism, mechanism.q_start)
    assert np.allclose(lo[:2], box[0], atol=0.02) and np.allclose(hi[:2], box[1], atol=0.02)


def test_pose_matrix_and_quaternion_describe_the_same_rotation():
    angle = 0.7
    T = geometry.pose_matrix((1.0, 2.0), angle)
    w, x, y, z = geometry.quaternion_z(angle)
    assert math.isclose(2 * math.atan2(z, w), angle)
    assert np.allclose(T[:2, 3], (1.0, 2.0)) and math.isclose(math.atan2(T[1, 0], T[0, 0]), angle)


def test_part_poses_are_the_part_transforms_as_planar_poses(mechanism):
    q = mechanism.q_start + 0.05
    T = geometry.part_transforms(mechanism, q)
    poses = geometry.part_poses(mechanism, q)
    assert poses.keys() == T.keys()
    for key, (x, y, angle) in poses.items():
        assert np.allclose(T[key], geometry.pose_matrix((x, y), angle)), f"frame {key} is posed differently"


def test_a_fixed_drawing_frame_is_at_its_parents_origin_turned_by_its_angle_at_any_q():
    """Against part_poses (Pinocchio's forward kinematics) on every scene, at random q."""
    rng = np.random.default_rng(5)
    found = 0
    for scene_id in discover():
        m = Mechanism(load_scene(scene_id))
        fixed = geometry.fixed_drawing_frames(m)
        found += len(fixed)
        for _ in range(5):
            poses = geometry.part_poses(m, m.q_start + rng.uniform(-0.5, 0.5, m.n))
            for key, (parent, angle) in fixed.items():
                px, py, pa = poses[parent]
                x, y, a = poses[key]
                assert (x, y) == pytest.approx((px, py), abs=1e-12)
                assert math.remainder(a - (pa + angle), 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert found >= 1  # the jig hand's foot pivot, on its slide


def test_a_chained_link_sits_at_the_end_of_the_link_before_it_at_any_q(mechanism):
    """link_drawing_parents: in its parent's frame (relative_pose), a link is at the parent link's
    length along it, turned by its own joint angle, at every q, so a redraw sends it an angle only."""
    rng = np.random.default_rng(11)
    lengths = {("link", r.name, link.name): link.length for r in mechanism.scene.robots for link in r.links}
    chained = geometry.link_drawing_parents(mechanism.scene)
    assert len(chained) == sum(len(r.links) - 1 for r in mechanism.scene.robots)
    for _ in range(5):
        q = mechanism.q_start + rng.uniform(-0.5, 0.5, mechanism.n)
        poses = geometry.part_poses(mechanism, q)
        for key, parent in chained.items():
            x, y, angle = geometry.relative_pose(poses[parent], poses[key])
            assert (x, y) == pytest.approx((lengths[parent], 0.0), abs=1e-12), key
            # world angle = parent's + relative: composing the two poses gives the child's back
            px, py, pa = poses[parent]
            c, s = math.cos(pa), math.sin(pa)
            back = (px + c * x - s * y, py + s * x + c * y, pa + angle)
            assert back == pytest.approx(poses[key], abs=1e-12), key
