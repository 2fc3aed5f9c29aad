"""Helpers shared by the geometry tests (a plain module: a conftest.py in this
folder would shadow tests/conftest.py for ``from conftest import ...``)."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

import taskqp
from taskqp.geometry.distance import AvoidancePoints, DistanceQuery
from taskqp.geometry.meshes import ConvexMesh, Mesh
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.shapes import Box, Capsule, Cylinder, Plane, Sphere

CUBE_V = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
CUBE_T = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                   [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])

REQ = coal.DistanceRequest()
REQ.enable_signed_distance = True


def coal_distance(obstacle, shape: coal.CollisionGeometry, position) -> tuple[float, np.ndarray,
                                                                               np.ndarray]:
    """Signed distance, point on ``shape`` (placed at ``position``), point on the obstacle."""
    res = coal.DistanceResult()
    tf = coal.Transform3s(np.eye(3), np.asarray(position, float))
    d = coal.distance(shape, tf, obstacle.geometry, obstacle.transform, REQ, res)
    return d, res.getNearestPoint1(), res.getNearestPoint2()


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


def fd_body_point(robot: taskqp.Robot, q: np.ndarray, jid: int, local: np.ndarray,
                  h: float = 1e-6) -> np.ndarray:
    """(3, nv) central finite differences of the world position of ``local``, a point
    fixed in the body of joint ``jid``."""
    J = np.zeros((3, robot.nv))
    for k in range(robot.nv):
        dq = np.zeros(robot.nv)
        dq[k] = h
        pts = []
        for sgn in (1.0, -1.0):
            data = robot.model.createData()
            pin.forwardKinematics(robot.model, data, pin.integrate(robot.model, q, sgn * dq))
            pts.append(data.oMi[jid].act(local))
        J[:, k] = (pts[0] - pts[1]) / (2 * h)
    return J
