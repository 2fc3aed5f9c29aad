"""Robot geometry: URDF, DH and fitted sources, editing, batched world poses, and the point
Jacobians of avoidance points against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_configuration
from geometry_support import check_orientation, fd_body_point, seg_dist

import taskqp
from taskqp.errors import FrameError, InputError
from taskqp.geometry.distance import DistanceQuery, avoidance_points
from taskqp.geometry.robot_geometry import RobotGeometry, fit_capsule
from taskqp.geometry.shapes import Plane, Sphere


def test_panda_urdf_capsules_and_one_point_per_link(panda) -> None:
    g = RobotGeometry(panda)
    assert g.source == "urdf"
    kinds = {s.kind for s in g}
    assert kinds == {"capsule"}  # cylinder + end spheres merged
    assert "panda_link0" not in g.links  # the fixed base is left out
    assert len(g.links) == 10
    raw = RobotGeometry(panda, merge_capsules=False)
    assert {"cylinder", "sphere"} <= {s.kind for s in raw}
    q = panda.neutral()
    panda.update(q)
    p, _ = panda.frame_pose(q, "panda_link7")
    obs = Sphere(p + np.array([0.25, 0, 0]), 0.05)
    ap_link = DistanceQuery(g, [obs], 0.4).compute(panda)
    ap_shape = DistanceQuery(g, [obs], 0.4, per="shape").compute(panda)
    assert len(set(ap_link.links)) == len(ap_link)
    assert len(ap_shape) > len(ap_link)
    assert ap_link.distances[0] == pytest.approx(ap_shape.distances.min())
    check_orientation(ap_link)


def test_geometry_add_remove_override_exclude(panda) -> None:
    g = RobotGeometry(panda)
    n = len(g)
    g.add_sphere("panda_hand", [0, 0, 0.1], 0.05, name="tool_ball")
    assert len(g) == n + 1 and "tool_ball" in g.names
    g.remove("tool_ball")
    assert len(g) == n
    g.override("panda_link5", "capsule", p0=[0, 0, -0.3], p1=[0, 0, 0], radius=0.1)
    assert next(s for s in g if s.link == "panda_link5").radius == pytest.approx(0.1)
    assert sum(s.link == "panda_link5" for s in g) == 1
    g.exclude("panda_leftfinger", "panda_rightfinger")
    assert not any(s.enabled for s in g if "finger" in s.link)
    with pytest.raises(FrameError, match="no shape"):
        g.remove("nonexistent")
    with pytest.raises(FrameError, match="not in robot"):
        g.add_sphere("no_such_frame", [0, 0, 0], 0.1)
    with pytest.raises(InputError, match="radius"):
        g.add_capsule("panda_link3", [0, 0, 0], [0, 0, 1], 0.0)
    with pytest.raises(InputError, match="kind"):
        g.override("panda_link3", "torus")


def test_shape_given_in_a_link_frame_follows_it(panda, rng) -> None:
    g = RobotGeometry(panda, "none")
    g.add_sphere("panda_hand", [0.0, 0.0, 0.1], 0.02)
    for _ in range(3):
        q = random_configuration(panda, rng)
        panda.update(q)
        g.update(panda)
        M = panda.frame_placement(q, "panda_hand")
        np.testing.assert_allclose(g.A[0], M.act(np.array([0.0, 0.0, 0.1])), atol=1e-12)


def test_fitted_capsules_enclose_the_mesh_vertices(ur5, rng) -> None:
    g = RobotGeometry(ur5, "fitted")
    assert {s.kind for s in g} <= {"capsule", "sphere"}
    cm = ur5.collision_model
    for s in g:
        verts = [np.asarray(go.geometry.vertices()) @ np.array(go.placement.rotation).T
                 + np.array(go.placement.translation)
                 for go in cm.geometryObjects
                 if cm is not None and ur5.model.frames[go.parentFrame].name == s.link
                 and hasattr(go.geometry, "vertices")]
        for V in verts:
            d, _ = seg_dist(V, s.p0, s.p1) if np.linalg.norm(s.p1 - s.p0) > 0 else (
                np.linalg.norm(V - s.p0, axis=1), None)
            assert d.max() <= s.radius + 1e-9
    joints = RobotGeometry(ur5, "fitted", fit="joints", radius=0.04)
    assert len(joints) >= ur5.nv - 1


def test_fit_capsule_simple() -> None:
    P = np.array([[0, 0, 0], [0, 0, 2.0], [0.1, 0, 1.0], [-0.1, 0, 1.0]])
    p0, p1, r = fit_capsule(P)
    assert r == pytest.approx(0.1)
    assert {round(p0[2], 6), round(p1[2], 6)} == {0.1, 1.9}


def test_ur5_mesh_geometry_distance(ur5) -> None:
    g = RobotGeometry(ur5)
    assert "mesh" in {s.kind for s in g}
    q = ur5.neutral()
    ur5.update(q)
    p, _ = ur5.frame_pose(q, "tool0")
    ap = DistanceQuery(g, [Sphere(p + np.array([0, 0, 0.3]), 0.05), Plane((0, 0, -1), -0.05)],
                       0.5).compute(ur5)
    assert len(ap) > 0
    assert np.all(np.isfinite(ap.normals))
    check_orientation(ap, 1e-6)


def test_geometry_update_poses(panda, rng) -> None:
    """Batched world poses (and the lazily formed rotations) equal oMi * placement."""
    g = RobotGeometry(panda)
    for _ in range(3):
        q = random_configuration(panda, rng)
        panda.update(q)
        g.update(panda)
        for i, s in enumerate(g):
            M = np.array(panda.data.oMi[s.joint_id].homogeneous) @ s.placement
            np.testing.assert_allclose(g.R[i], M[:3, :3], atol=1e-12)
            np.testing.assert_allclose(g.t[i], M[:3, 3], atol=1e-12)
            oM = np.array(panda.data.oMi[s.joint_id].homogeneous)
            np.testing.assert_allclose(g.A[i], oM[:3, :3] @ s.p0 + oM[:3, 3], atol=1e-12)
            np.testing.assert_allclose(g.B[i], oM[:3, :3] @ s.p1 + oM[:3, 3], atol=1e-12)
            tf = g.transform(i)
            np.testing.assert_allclose(tf.getTranslation(), M[:3, 3], atol=1e-12)


# --------------------------------------------- J_Oi against finite differences
@pytest.mark.parametrize("name", ["panda", "drill_boom", "planar:4"])
def test_point_jacobians_match_finite_differences(name, rng) -> None:
    robot = taskqp.load_robot(name)
    geom = RobotGeometry(robot)
    checked = 0
    for _ in range(4):
        q = random_configuration(robot, rng)
        robot.update(q)
        geom.update(robot)
        # an obstacle near the middle of the robot so that several links are active
        c = geom.centers.mean(axis=0)
        ap = avoidance_points(robot, [Sphere(c + np.array([0.05, 0.0, 0.02]), 0.05)], 5.0,
                              geometry=geom)
        assert len(ap) > 0
        J = robot.point_jacobians(None, ap.joint_ids, ap.robot_points)
        for row in range(len(ap)):
            jid = int(ap.joint_ids[row])
            local = robot.data.oMi[jid].actInv(ap.robot_points[row])  # fixed in the link
            np.testing.assert_allclose(J[row], fd_body_point(robot, q, jid, local), atol=1e-6)
            checked += 1
    assert checked >= 4


def test_point_jacobians_equal_the_cross_product_form(panda, rng) -> None:
    panda.update(random_configuration(panda, rng))
    ids = rng.integers(1, panda.model.njoints, size=9)
    pts = rng.normal(size=(9, 3))
    J = panda.data.J
    expected = (J[None, :3] - np.cross(pts[:, :, None], J[None, 3:], axis=1)) * \
        panda._support[ids][:, None, :]
    np.testing.assert_allclose(panda.point_jacobians(None, ids, pts), expected, atol=1e-14)
    with pytest.raises(InputError, match="out of range"):
        panda.point_jacobians(None, [panda.model.njoints], [[0.0, 0.0, 0.0]])
    with pytest.raises(InputError, match="out of range"):
        panda.point_jacobians(None, [-1], [[0.0, 0.0, 0.0]])
