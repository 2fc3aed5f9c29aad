"""Distance queries: analytic primitive pairs, point clouds vs brute force, the octree
pitfall, clearance, robot geometry sources, and point Jacobians vs finite differences."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest
from conftest import random_configuration

import taskqp
from taskqp.errors import FrameError, InputError
from taskqp.geometry.distance import AvoidancePoints, DistanceQuery, avoidance_points
from taskqp.geometry.obstacles import (
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    Mesh,
    Plane,
    PointCloud,
    Sphere,
)
from taskqp.geometry.robot_geometry import RobotGeometry, fit_capsule
from taskqp.spatial import quaternion_to_matrix

# --------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def link() -> taskqp.Robot:
    """planar:1 at q = 0: the frame of joint_1 is the world frame."""
    robot = taskqp.load_robot("planar:1")
    robot.update(np.zeros(1))
    return robot


def one_shape(robot: taskqp.Robot, kind: str, **kw) -> RobotGeometry:
    g = RobotGeometry(robot, "none")
    getattr(g, f"add_{kind}")("joint_1", **kw)
    return g


def query(robot, geom, obstacles, rho0=10.0, **kw) -> AvoidancePoints:
    robot.update(np.zeros(robot.nq)) if robot.nq == 1 else None
    return DistanceQuery(geom, obstacles, rho0, **kw).compute(robot)


def check_orientation(ap: AvoidancePoints, atol: float = 1e-9) -> None:
    """n is unit and robot_point − obstacle_point = ρ n for every row."""
    if len(ap) == 0:
        return
    np.testing.assert_allclose(np.linalg.norm(ap.normals, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(ap.robot_points - ap.obstacle_points,
                               ap.distances[:, None] * ap.normals, atol=atol)


def seg_dist(P, a, b):
    d = b - a
    t = np.clip(((P - a) @ d) / (d @ d), 0, 1) if d @ d > 0 else np.zeros(len(P))
    foot = a + t[:, None] * d
    return np.linalg.norm(P - foot, axis=1), foot


# ---------------------------------------------------------- analytic pairs
@pytest.mark.parametrize("gap", [0.7, -0.15])  # separated, penetrating
def test_sphere_sphere(link, gap) -> None:
    c1, r1, r2 = np.array([0.2, 0.1, 0.3]), 0.2, 0.3
    u = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    c2 = c1 - (r1 + r2 + gap) * u  # u points from the obstacle to the robot
    ap = query(link, one_shape(link, "sphere", center=c1, radius=r1), [Sphere(c2, r2)])
    assert len(ap) == 1
    assert ap.distances[0] == pytest.approx(gap, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], u, atol=1e-9)
    np.testing.assert_allclose(ap.robot_points[0], c1 - r1 * u, atol=1e-9)
    np.testing.assert_allclose(ap.obstacle_points[0], c2 + r2 * u, atol=1e-9)
    assert ap.clearance == pytest.approx(gap, abs=1e-9)
    assert ap.penetrating == (1 if gap < 0 else 0)
    check_orientation(ap)


def test_capsule_box_face_edge_corner(link) -> None:
    box = Box([0, 0, 0], [1.0, 1.0, 1.0])
    r = 0.1
    # face: the lower end of a tilted capsule above the top face
    a, b = np.array([0.1, 0.1, 0.8]), np.array([0.3, 0.2, 1.5])
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=r), [box])
    assert ap.distances[0] == pytest.approx(0.8 - 0.5 - r, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(ap.robot_points[0], [0.1, 0.1, 0.8 - r], atol=1e-9)
    np.testing.assert_allclose(ap.obstacle_points[0], [0.1, 0.1, 0.5], atol=1e-9)
    check_orientation(ap)
    # corner: the capsule end off the (+,+,+) corner along the diagonal
    u = np.ones(3) / math.sqrt(3)
    a = np.full(3, 0.5) + 0.6 * u
    ap = query(link, one_shape(link, "capsule", p0=a, p1=a + u, radius=r), [box])
    assert ap.distances[0] == pytest.approx(0.6 - r, abs=1e-7)
    np.testing.assert_allclose(ap.normals[0], u, atol=1e-7)
    np.testing.assert_allclose(ap.obstacle_points[0], [0.5, 0.5, 0.5], atol=1e-7)
    check_orientation(ap, 1e-7)
    # edge of a rotated box: 45 deg about z, the +x corner edge sits at x = √2/2
    rot = Box([0, 0, 0], [1.0, 1.0, 1.0], (math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)))
    a, b = np.array([1.5, 0.0, -0.2]), np.array([1.5, 0.0, 0.2])
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=r), [rot])
    assert ap.distances[0] == pytest.approx(1.5 - math.sqrt(0.5) - r, abs=1e-7)
    np.testing.assert_allclose(ap.normals[0], [1, 0, 0], atol=1e-7)
    check_orientation(ap, 1e-7)


@pytest.mark.parametrize("height", [0.9, 0.05, -0.3])  # above, penetrating, deep
def test_capsule_plane(link, height) -> None:
    floor = Plane((0, 0, -1), 0.0)  # z >= 0 is free
    r = 0.1
    a, b = np.array([0.3, -0.2, height]), np.array([0.8, 0.4, height + 0.7])
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=r), [floor])
    assert ap.distances[0] == pytest.approx(height - r, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], [0, 0, 1], atol=1e-12)  # free-side normal
    np.testing.assert_allclose(ap.robot_points[0], a - [0, 0, r], atol=1e-9)
    assert ap.obstacle_points[0][2] == pytest.approx(0.0, abs=1e-9)
    check_orientation(ap)


def test_capsule_tunnel_wall_sign(link) -> None:
    wall = Plane((0, 1, 0), 2.0)  # tunnel wall at y = 2, robot side y <= 2
    a, b = np.array([0, 1.5, 0]), np.array([1, 1.0, 0])
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=0.1), [wall])
    assert ap.distances[0] == pytest.approx(0.4, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], [0, -1, 0], atol=1e-12)
    check_orientation(ap)


@pytest.mark.parametrize("lateral", [0.8, 0.2])  # separated, penetrating
def test_capsule_sphere(link, lateral) -> None:
    a, b, r = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), 0.15
    c, rs = np.array([0.7, lateral, 0.0]), 0.25
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=r), [Sphere(c, rs)])
    assert ap.distances[0] == pytest.approx(lateral - r - rs, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], [0, -1, 0], atol=1e-9)
    np.testing.assert_allclose(ap.robot_points[0], [0.7, r, 0], atol=1e-9)
    np.testing.assert_allclose(ap.obstacle_points[0], [0.7, lateral - rs, 0], atol=1e-9)
    check_orientation(ap)


def test_capsule_cylinder_side_and_cap(link) -> None:
    cyl = Cylinder([0, 0, -1], [0, 0, 1], 0.3)
    a, b = np.array([1.0, 0, -0.5]), np.array([1.0, 0, 0.5])  # parallel, beside
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=0.1), [cyl])
    assert ap.distances[0] == pytest.approx(1.0 - 0.3 - 0.1, abs=1e-7)
    np.testing.assert_allclose(ap.normals[0], [1, 0, 0], atol=1e-7)
    check_orientation(ap, 1e-7)
    a, b = np.array([0.1, 0.0, 1.5]), np.array([0.1, 0.5, 2.5])  # above the flat cap
    ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=0.1), [cyl])
    assert ap.distances[0] == pytest.approx(0.4, abs=1e-7)
    np.testing.assert_allclose(ap.normals[0], [0, 0, 1], atol=1e-7)
    check_orientation(ap, 1e-7)


def test_capsule_against_capsule_convex_and_mesh(link) -> None:
    cube = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    tris = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    a, b = np.array([1.5, -0.2, 0.1]), np.array([1.5, 0.3, 0.1])
    axis_gap = np.array([1.5, 0.0, 0.1])  # between the two capsule axes
    cases = [
        (Capsule([0, -1, 0], [0, 1, 0], 0.2), np.linalg.norm(axis_gap) - 0.3,
         axis_gap / np.linalg.norm(axis_gap)),
        (ConvexMesh(cube), 1.0 - 0.1, np.array([1.0, 0, 0])),
        (Mesh(cube, tris), 1.0 - 0.1, np.array([1.0, 0, 0])),
    ]
    for obs, expected, normal in cases:
        ap = query(link, one_shape(link, "capsule", p0=a, p1=b, radius=0.1), [obs])
        assert ap.distances[0] == pytest.approx(expected, abs=1e-7), obs
        np.testing.assert_allclose(ap.normals[0], normal, atol=1e-7)
        check_orientation(ap, 1e-7)


def test_robot_box_and_cylinder_shapes(link) -> None:
    g = one_shape(link, "box", center=[0, 0, 1.0], size=[0.4, 0.4, 0.4])
    ap = query(link, g, [Sphere([0, 0, 0], 0.2)])
    assert ap.distances[0] == pytest.approx(1.0 - 0.2 - 0.2, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], [0, 0, 1], atol=1e-9)
    g = one_shape(link, "cylinder", p0=[0, 0, 1.0], p1=[0, 0, 2.0], radius=0.3)
    ap = query(link, g, [Sphere([1.0, 0, 1.5], 0.2)])
    assert ap.distances[0] == pytest.approx(1.0 - 0.3 - 0.2, abs=1e-9)
    np.testing.assert_allclose(ap.normals[0], [-1, 0, 0], atol=1e-9)
    check_orientation(ap)


def test_touching_contact_uses_coal_normal(link) -> None:
    """ρ = 0 exactly: the witness difference is zero, the normal must still be right."""
    ap = query(link, one_shape(link, "sphere", center=[0, 0, 1.0], radius=0.5),
               [Sphere([0, 0, 0.0], 0.5)])
    assert abs(ap.distances[0]) < 1e-12
    np.testing.assert_allclose(ap.normals[0], [0, 0, 1], atol=1e-9)
    assert ap.fallback_normals == 1


def test_moving_obstacle_pose_is_used(link) -> None:
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    s = Sphere([1.0, 0, 0], 0.1)
    q = DistanceQuery(g, [s], 5.0)
    assert q.compute(link).distances[0] == pytest.approx(0.8)
    s.set_pose([0, 2.0, 0])
    ap = q.compute(link)
    assert ap.distances[0] == pytest.approx(1.8)
    np.testing.assert_allclose(ap.normals[0], [0, -1, 0], atol=1e-12)


# ------------------------------------------------------------- point clouds
def tunnel_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points on a tunnel around the drill boom: vault, floor and face, 5 mm noise."""
    k1, k2 = n // 2, n // 4
    th = rng.uniform(0, np.pi, k1)
    wall = np.c_[rng.uniform(-2, 7, k1), 3.0 * np.cos(th), 2.0 + 3.0 * np.sin(th)]
    floor = np.c_[rng.uniform(-2, 7, k2), rng.uniform(-3, 3, k2), np.zeros(k2)]
    k3 = n - k1 - k2
    face = np.c_[np.full(k3, 7.0), rng.uniform(-3, 3, k3), rng.uniform(0, 5, k3)]
    return np.vstack([wall, floor, face]) + rng.normal(scale=0.005, size=(n, 3))


def brute_force(geom: RobotGeometry, P: np.ndarray):
    """Per shape: min over points of |p − axis| − r, the closest point and the axis foot."""
    out = []
    for i, s in enumerate(geom):
        d, foot = seg_dist(P, geom.A[i], geom.B[i])
        k = int(np.argmin(d))
        out.append((d[k] - s.radius, P[k], foot[k]))
    return out


def check_against_brute(ap: AvoidancePoints, geom: RobotGeometry, P: np.ndarray) -> None:
    truth = brute_force(geom, P)
    for row in range(len(ap)):
        i = int(ap.geometry_indices[row])
        d, p, foot = truth[i]
        assert ap.distances[row] == pytest.approx(d, abs=1e-9)
        np.testing.assert_allclose(ap.obstacle_points[row], p, atol=1e-9)
        # normal from the cloud point towards the axis; robot point on the surface
        n = (foot - p) / np.linalg.norm(foot - p)
        np.testing.assert_allclose(ap.normals[row], n, atol=1e-7)
        np.testing.assert_allclose(ap.robot_points[row], foot - geom[i].radius * n, atol=1e-9)
    check_orientation(ap)


def test_point_cloud_matches_brute_force(boom, rng) -> None:
    P = tunnel_cloud(rng, 20000)
    cloud = PointCloud(P)
    geom = RobotGeometry(boom)
    q_near = DistanceQuery(geom, [cloud], 1.0, per="shape")
    q_all = DistanceQuery(geom, [cloud], 1.0, per="shape", horizon=math.inf)
    seen = 0
    for _ in range(25):
        q = random_configuration(boom, rng)
        boom.update(q)
        ap = q_near.compute(boom)
        check_against_brute(ap, geom, P)
        seen += len(ap)
        truth = min(t[0] for t in brute_force(geom, P))
        exact = q_all.compute(boom)
        assert exact.clearance == pytest.approx(truth, abs=1e-9) and exact.clearance_exact
        if ap.clearance_exact:
            assert ap.clearance == pytest.approx(truth, abs=1e-9)
        else:  # beyond the horizon: a lower bound that is at least the horizon
            assert q_near.horizon <= ap.clearance <= truth + 1e-12
        # every shape within rho0 is reported, none beyond
        expected = {i for i, t in enumerate(brute_force(geom, P)) if t[0] <= 1.0}
        assert set(ap.geometry_indices.tolist()) == expected
    assert seen > 10


def test_point_cloud_moved_and_replaced(boom, rng) -> None:
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    P = tunnel_cloud(rng, 5000) - [0, 0, 1.2]  # lower the vault onto the boom
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], 1.5, per="shape")
    check_against_brute(qry.compute(boom), geom, P)
    # move the cloud frame: compare in world coordinates
    quat = np.array([math.cos(0.1), 0.0, 0.0, math.sin(0.1)])
    cloud.set_pose([0.3, -0.2, 0.1], quat)
    Pw = P @ quaternion_to_matrix(quat).T + [0.3, -0.2, 0.1]
    ap = qry.compute(boom)
    assert len(ap) > 0
    check_against_brute(ap, geom, Pw)
    np.testing.assert_allclose(cloud.world_points(), Pw)
    # replace the points every cycle: the index is cropped, the results stay exact
    cloud.set_pose([0, 0, 0], (1, 0, 0, 0))
    for k in range(3):
        Pk = tunnel_cloud(rng, 5000) - [0, 0, 1.1 + 0.05 * k]
        Pk = np.vstack([Pk, rng.uniform([15, -3, 0], [20, 3, 5], (500, 3))])  # far away
        cloud.set_points(Pk)
        ap = qry.compute(boom)
        check_against_brute(ap, geom, Pk)
        assert cloud.index_info["cropped"]
        assert cloud.index_info["last_build_points"] < Pk.shape[0]
    # the cloud then stays put while the robot moves far: full rebuild once, still exact
    builds = cloud.builds
    for _ in range(5):
        boom.update(random_configuration(boom, rng))
        check_against_brute(qry.compute(boom), geom, Pk)
    assert cloud.builds <= builds + 1


def test_point_cloud_point_on_the_axis_uses_a_fallback(link) -> None:
    g = one_shape(link, "capsule", p0=[0, 0, 0], p1=[1, 0, 0], radius=0.1)
    cloud = PointCloud([[0.5, 0.0, 0.0], [0.5, 3.0, 0.0]])
    ap = query(link, g, [cloud])
    assert ap.distances[0] == pytest.approx(-0.1)
    assert ap.fallback_normals == 1
    assert np.all(np.isfinite(ap.normals)) and np.linalg.norm(ap.normals[0]) == pytest.approx(1)
    check_orientation(ap)


def test_empty_cloud_is_safe(link, caplog) -> None:
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    cloud = PointCloud(np.zeros((0, 3)), on_invalid="drop")
    qry = DistanceQuery(g, [cloud], 1.0)
    ap = qry.compute(link)
    assert len(ap) == 0 and ap.clearance == math.inf and ap.empty_obstacles == 1
    cloud.set_points([[0.5, 0, 0]])
    assert qry.compute(link).distances[0] == pytest.approx(0.4)
    cloud.set_points([[np.nan, 0, 0]])
    assert len(qry.compute(link)) == 0
    assert "empty" in caplog.text


# ------------------------------------------------- octree (swapped witnesses)
def test_octree_orientation_against_geometry(boom, rng) -> None:
    """coal returns octree pairs in (octree, shape) order: every result must still have
    its robot point on the robot shape and the normal pointing at the robot."""
    P = tunnel_cloud(rng, 20000) - [0, 0, 1.2]
    res = 0.05
    cloud = PointCloud(P, resolution=res, method="octree")
    geom = RobotGeometry(boom)
    qry = DistanceQuery(geom, [cloud], 2.0, per="shape")
    checked = 0
    for _ in range(10):
        boom.update(random_configuration(boom, rng))
        ap = qry.compute(boom)
        truth = brute_force(geom, P)
        for row in range(len(ap)):
            i = int(ap.geometry_indices[row])
            d_true = truth[i][0]
            if d_true > res * math.sqrt(3):
                # distances to occupied cells: at most one cell diagonal below the points'
                assert d_true - res * math.sqrt(3) - 1e-9 <= ap.distances[row] <= d_true + 1e-9
            elif d_true < 0:
                # coal reports the depth of *an* overlapping cell (its traversal prunes the
                # rest once one overlaps): negative, at most the deepest point's depth
                assert d_true - res * math.sqrt(3) - 1e-9 <= ap.distances[row] < 0
            # the robot point lies on the capsule surface
            pr = ap.robot_points[row]
            dr, _ = seg_dist(pr[None], geom.A[i], geom.B[i])
            assert dr[0] == pytest.approx(geom[i].radius, abs=1e-6)
            # the obstacle point is within a cell of a cloud point
            assert np.min(np.linalg.norm(P - ap.obstacle_points[row], axis=1)) <= res * 1.8
            checked += 1
        check_orientation(ap, 1e-7)
    assert checked > 5


def test_octree_order_guard_swaps_back(link) -> None:
    """If coal ever returned (shape, octree) order, the bounding-box check swaps it back."""
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    qry = DistanceQuery(g, [PointCloud([[1.0, 0, 0]], method="octree")], 2.0)
    ap = qry.compute(link)
    pr, po = ap.robot_points.copy(), ap.obstacle_points.copy()
    nc = -ap.normals.copy()
    # feed the guard the swapped order: robot witness out on the cloud, cloud's on the robot
    qry._check_octree_order(ap.geometry_indices, np.array([0]), po, pr, nc)
    np.testing.assert_allclose(po, ap.robot_points)
    np.testing.assert_allclose(pr, ap.obstacle_points)
    np.testing.assert_allclose(nc, ap.normals)


def test_kdtree_cloud_with_box_shape_goes_through_octree(link) -> None:
    g = one_shape(link, "box", center=[0, 0, 0], size=[0.2, 0.2, 0.2])
    cloud = PointCloud([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], resolution=0.02)
    ap = query(link, g, [cloud])
    assert ap.distances[0] == pytest.approx(0.9, abs=0.02 * math.sqrt(3))
    np.testing.assert_allclose(ap.normals[0], [-1, 0, 0], atol=1e-6)  # from the cloud
    assert ap.robot_points[0][0] == pytest.approx(0.1, abs=1e-9)
    check_orientation(ap, 1e-7)


# ----------------------------------------------------- clearance and horizon
def test_clearance_beyond_the_horizon_is_a_lower_bound(link) -> None:
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    far = Sphere([5.0, 0, 0], 0.5)
    ap = query(link, g, [far], rho0=0.3)
    assert len(ap) == 0
    assert not ap.clearance_exact
    assert 0.6 <= ap.clearance <= 4.4
    assert ap.clearance == pytest.approx(4.4)  # the sphere bound is tight for spheres
    ap = query(link, g, [far], rho0=0.3, horizon=math.inf)
    assert ap.clearance_exact and ap.clearance == pytest.approx(4.4)
    assert ap.pairs_checked == 1
    near = Sphere([0.5, 0, 0], 0.1)
    ap = query(link, g, [far, near], rho0=0.4)
    assert ap.clearance_exact and ap.clearance == pytest.approx(0.3)
    assert ap.obstacle_indices.tolist() == [1]
    assert query(link, g, []).clearance == math.inf


def test_points_beyond_rho0_are_not_reported(link) -> None:
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    ap = query(link, g, [Sphere([0.61, 0, 0], 0.2)], rho0=0.3)
    assert len(ap) == 0 and ap.clearance == pytest.approx(0.31)
    ap = query(link, g, [Sphere([0.59, 0, 0], 0.2)], rho0=0.3)
    assert len(ap) == 1


def test_disabled_obstacle_and_excluded_link(link) -> None:
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    s = Sphere([0.5, 0, 0], 0.1)
    qry = DistanceQuery(g, [s], 1.0)
    assert len(qry.compute(link)) == 1
    s.enabled = False
    assert len(qry.compute(link)) == 0
    s.enabled = True
    g.exclude("joint_1")
    assert len(qry.compute(link)) == 0
    g.include("joint_1")
    assert len(qry.compute(link)) == 1


# ----------------------------------------------------------- robot geometry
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


# --------------------------------------------- J_Oi against finite differences
@pytest.mark.parametrize("name", ["panda", "drill_boom", "planar:4"])
def test_point_jacobians_match_finite_differences(name, rng) -> None:
    robot = taskqp.load_robot(name)
    geom = RobotGeometry(robot)
    h = 1e-6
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
            J_fd = np.zeros((3, robot.nv))
            for k in range(robot.nv):
                dq = np.zeros(robot.nv)
                dq[k] = h
                pts = []
                for sgn in (1.0, -1.0):
                    data = robot.model.createData()
                    pin.forwardKinematics(robot.model, data, pin.integrate(robot.model, q,
                                                                           sgn * dq))
                    pts.append(data.oMi[jid].act(local))
                J_fd[:, k] = (pts[0] - pts[1]) / (2 * h)
            np.testing.assert_allclose(J[row], J_fd, atol=1e-6)
            checked += 1
    assert checked >= 4


# ------------------------------------------------------------------ inputs
def test_query_bad_input(link) -> None:
    g = one_shape(link, "sphere", center=[0, 0, 0], radius=0.1)
    with pytest.raises(InputError, match="rho0"):
        DistanceQuery(g, [], 0.0)
    with pytest.raises(InputError, match="horizon"):
        DistanceQuery(g, [], 0.5, horizon=0.1)
    with pytest.raises(InputError, match="obstacles"):
        DistanceQuery(g, ["sphere"], 0.5)  # type: ignore[list-item]
    with pytest.raises(InputError, match="geometry"):
        DistanceQuery("robot", [], 0.5)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="per"):
        DistanceQuery(g, [], 0.5, per="joint")  # type: ignore[arg-type]


def test_penetrating_at_start_gives_finite_results(boom) -> None:
    q = boom.neutral()
    boom.update(q)
    geom = RobotGeometry(boom)
    geom.update(boom)
    # an obstacle around the middle of the boom: deep penetration from the start
    c = 0.5 * (geom.A[1] + geom.B[1])
    for obs in (Sphere(c, 0.5), Box(c, [1, 1, 1]), PointCloud(c + np.zeros((1, 3))),
                PointCloud(c + np.zeros((1, 3)), method="octree")):
        ap = DistanceQuery(geom, [obs], 1.0).compute(boom)
        assert ap.penetrating >= 1 and ap.clearance < 0
        assert np.all(np.isfinite(ap.normals)) and np.all(np.isfinite(ap.robot_points))
        check_orientation(ap, 1e-6)


def test_fixed_base_shapes_count_for_clearance_only(panda) -> None:
    g = RobotGeometry(panda, include_fixed=True)
    assert "panda_link0" in g.links
    q = panda.neutral()
    panda.update(q)
    base = Sphere([-0.3, 0.0, 0.06], 0.1)  # next to the base, far from the moving links
    ap = DistanceQuery(g, [base], 0.3, per="shape").compute(panda)
    base_rows = [i for i, lk in enumerate(ap.links) if lk == "panda_link0"]
    assert not base_rows  # never an avoidance point: the base cannot move away
    assert np.all(ap.joint_ids > 0)
    truth = (0.3 - 0.09) - 0.09 - 0.1  # to the base capsule's end sphere at x = -0.09
    assert ap.clearance == pytest.approx(truth, abs=1e-6)


def test_top_level_names() -> None:
    assert taskqp.Sphere is Sphere and taskqp.PointCloud is PointCloud
    assert taskqp.RobotGeometry is RobotGeometry
    from taskqp.tasks.avoidance import ObstacleAvoidance

    assert taskqp.ObstacleAvoidance is ObstacleAvoidance


# ------------------------------------------- narrow phase in C++ (pinocchio)
def coal_reference(geom: RobotGeometry, i: int, obs) -> tuple[float, np.ndarray, np.ndarray]:
    """Signed distance and witness points (robot, obstacle) of one pair, straight from coal."""
    req = coal.DistanceRequest()
    req.enable_signed_distance = True
    res = coal.DistanceResult()
    tf = coal.Transform3s(geom.R[i], geom.t[i])
    d = coal.distance(geom[i].geometry, tf, obs.geometry, obs.transform, req, res)
    return d, res.getNearestPoint1(), res.getNearestPoint2()


def on_surface(geometry, tf, point: np.ndarray, tol: float = 1e-7) -> bool:
    """True when ``point`` lies on the surface of a coal geometry placed at ``tf``."""
    req = coal.DistanceRequest()
    req.enable_signed_distance = True
    probe = coal.Transform3s(np.eye(3), np.asarray(point, dtype=float))
    d = coal.distance(coal.Sphere(1e-9), probe, geometry, tf, req, coal.DistanceResult())
    return abs(d) <= tol


def check_against_coal(ap: AvoidancePoints, row: int, geom: RobotGeometry, obstacles) -> float:
    """Row ``row`` has coal's distance and coal's witness points — or, where the closest
    points are not unique (an axis parallel to a face), another pair as valid. (GJK
    pairs agree to coal's tolerance only: a functor warm-starts from its last guess.)"""
    i, j = int(ap.geometry_indices[row]), int(ap.obstacle_indices[row])
    d, p1, p2 = coal_reference(geom, i, obstacles[j])
    assert ap.distances[row] == pytest.approx(d, abs=1e-7)
    pr, po = ap.robot_points[row], ap.obstacle_points[row]
    if max(np.abs(pr - p1).max(), np.abs(po - p2).max()) > 1e-12:
        assert on_surface(geom[i].geometry, coal.Transform3s(geom.R[i], geom.t[i]), pr)
        assert on_surface(obstacles[j].geometry, obstacles[j].transform, po)
    return d


def solid_obstacles(center: np.ndarray) -> list:
    cube = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.1, 0.1) for z in (-0.1, 0.1)])
    tris = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return [
        Box(center + np.array([0.25, 0.0, 0.0]), [0.2, 0.3, 0.1], (0.9238795, 0.0, 0.3826834, 0.0)),
        Sphere(center + np.array([0.0, 0.2, 0.0]), 0.06),
        Capsule(center + np.array([-0.2, -0.1, -0.1]), center + np.array([-0.2, 0.1, 0.1]), 0.04),
        Cylinder(center + np.array([0.0, -0.25, -0.1]), center + np.array([0.0, -0.25, 0.1]), 0.05),
        ConvexMesh(cube, position=center + np.array([0.0, 0.0, 0.25])),
        Mesh(cube, tris, position=center + np.array([0.0, 0.0, -0.25])),
        Plane((0, 0, -1), -(center[2] - 0.35)),  # floor below the obstacles
    ]


def test_pinocchio_narrow_phase_matches_coal_per_pair(panda, rng) -> None:
    """Every avoidance point (per shape) equals a fresh coal call on that pair: distance,
    witness points, normal; separated and penetrating, every obstacle kind."""
    geom = RobotGeometry(panda)
    checked, penetrating = 0, 0
    for _ in range(6):
        q = random_configuration(panda, rng)
        panda.update(q)
        geom.update(panda)
        obstacles = solid_obstacles(geom.centers[len(geom) // 2])
        ap = DistanceQuery(geom, obstacles, 0.5, per="shape", horizon=math.inf).compute(panda)
        assert ap.clearance_exact
        for row in range(len(ap)):
            d = check_against_coal(ap, row, geom, obstacles)
            checked += 1
            penetrating += d < 0
        check_orientation(ap, 1e-7)
        truth = min(coal_reference(geom, i, o)[0] for i in range(len(geom)) for o in obstacles)
        assert ap.clearance == pytest.approx(truth, abs=1e-7)
    assert checked > 30 and penetrating > 0


def test_pinocchio_results_are_not_stale(link) -> None:
    """Pairs leave and re-enter the horizon (deactivated, then active again) and a mesh
    moves away (coal's BVH traversal would prune against a stale result)."""
    cube = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    tris = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    g = one_shape(link, "capsule", p0=[0, -0.1, 0], p1=[0, 0.1, 0], radius=0.1)
    mesh = Mesh(cube, tris, position=[1.0, 0.0, 0.0])
    box = Box([0.0, 1.0, 0.0], [1.0, 1.0, 1.0])
    qry = DistanceQuery(g, [mesh, box], 1.0)  # horizon 2 m
    expected = []
    for x in (1.0, 6.0, 1.5, 2.7, 0.9):  # 6 m: beyond the horizon (mesh pair culled)
        mesh.set_pose([x, 0.0, 0.0])
        box.set_pose([0.0, x + 0.1, 0.0])
        ap = qry.compute(link)
        d_mesh = x - 0.5 - 0.1
        d_box = x + 0.1 - 0.5 - 0.2
        expected.append((x, d_mesh, d_box))
        rows = dict(zip(ap.obstacle_indices.tolist(), ap.distances.tolist(), strict=True))
        if d_mesh <= 1.0:
            assert rows[0] == pytest.approx(d_mesh, abs=1e-9)
        else:
            assert 0 not in rows
        if d_box <= 1.0:
            assert rows[1] == pytest.approx(d_box, abs=1e-9)
        else:
            assert 1 not in rows
        assert ap.clearance == pytest.approx(min(d_mesh, d_box), abs=1e-9) or (
            not ap.clearance_exact and ap.clearance <= min(d_mesh, d_box))
        check_orientation(ap)
    assert len(expected) == 5


def test_primitive_pairs_beyond_the_horizon_are_culled_exactly(link) -> None:
    """Primitive pairs are computed in C++ whatever their bound: beyond the horizon they
    count as culled, with their exact distance as the (tight) bound."""
    g = one_shape(link, "capsule", p0=[0, 0, 0], p1=[0.5, 0, 0], radius=0.05)
    box = Box([0.25, 3.0, 0.0], [0.2, 0.2, 0.2])
    ap = query(link, g, [box], rho0=0.3)
    assert len(ap) == 0 and not ap.clearance_exact
    assert ap.clearance == pytest.approx(3.0 - 0.1 - 0.05, abs=1e-9)
    near = Box([0.25, 0.5, 0.0], [0.2, 0.2, 0.2])
    ap = query(link, g, [box, near], rho0=0.5)
    assert ap.clearance_exact and ap.clearance == pytest.approx(0.35, abs=1e-9)
    assert ap.obstacle_indices.tolist() == [1]


def test_moving_and_toggled_solid_obstacles(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    p, _ = panda.frame_pose(q, "panda_hand")
    box = Box(p + np.array([0.3, 0.0, 0.0]), [0.1, 0.1, 0.1])
    hull = ConvexMesh(np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05)
                                for z in (-0.05, 0.05)]), position=p + np.array([0.0, 0.3, 0.0]))
    geom = RobotGeometry(panda)
    qry = DistanceQuery(geom, [box, hull], 0.4)
    for shift in (0.0, 0.1, -0.05):
        box.set_pose(p + np.array([0.3 + shift, 0.0, 0.0]))
        hull.set_pose(p + np.array([0.0, 0.3 - shift, 0.0]),
                      (math.cos(shift), 0.0, 0.0, math.sin(shift)))
        ap = qry.compute(panda)
        geom.update(panda)
        for row in range(len(ap)):
            check_against_coal(ap, row, geom, [box, hull])
        check_orientation(ap, 1e-7)
        assert {0, 1} <= set(ap.obstacle_indices.tolist())
    box.enabled = False
    assert 0 not in qry.compute(panda).obstacle_indices.tolist()
    box.enabled = True
    assert 0 in qry.compute(panda).obstacle_indices.tolist()


def test_coal_loop_fallback_when_pinocchio_refuses(link, monkeypatch, caplog) -> None:
    import taskqp.geometry.distance as distance

    def refuse(*args, **kwargs):
        raise RuntimeError("no such pair type")

    g = one_shape(link, "capsule", p0=[0, 0, 0], p1=[1, 0, 0], radius=0.1)
    obstacles = [Box([0.5, 0.6, 0.0], [0.2, 0.2, 0.2]), Sphere([0.5, -0.5, 0.0], 0.1),
                 Plane((0, 0, -1), 0.3)]
    good = DistanceQuery(g, obstacles, 1.0).compute(link)
    monkeypatch.setattr(distance, "_PinocchioPairs", refuse)
    qry = DistanceQuery(g, obstacles, 1.0)
    ap = qry.compute(link)
    assert "per-pair coal loop" in caplog.text
    np.testing.assert_allclose(ap.distances, good.distances, atol=1e-12)
    np.testing.assert_allclose(ap.normals, good.normals, atol=1e-12)
    np.testing.assert_allclose(ap.robot_points, good.robot_points, atol=1e-12)
    assert ap.obstacle_indices.tolist() == good.obstacle_indices.tolist()
    qry.compute(link)  # the refusal is remembered: no second attempt, no second warning
    assert caplog.text.count("per-pair coal loop") == 1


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


def test_coal_loop_fallback_culls_like_pinocchio(link, monkeypatch) -> None:
    import taskqp.geometry.distance as distance

    g = one_shape(link, "capsule", p0=[0, 0, 0], p1=[0.5, 0, 0], radius=0.05)
    far = Box([0.25, 3.0, 0.0], [0.2, 0.2, 0.2])
    good = DistanceQuery(g, [far], 0.3).compute(link)
    def refuse(*args, **kwargs):
        raise RuntimeError("refused")

    monkeypatch.setattr(distance, "_PinocchioPairs", refuse)
    ap = DistanceQuery(g, [far], 0.3).compute(link)
    assert (ap.clearance, ap.clearance_exact) == (good.clearance, good.clearance_exact)
    assert not ap.clearance_exact and len(ap) == 0
