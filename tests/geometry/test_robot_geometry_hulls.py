"""``RobotGeometry(meshes="hull")``: URDF collision meshes as their convex hulls.

Checked against independent computations: the distance from a point to the
hull of a mesh's vertices as a non-negative least-squares problem over convex
combinations (scipy's NNLS, not coal), and the exact triangle-mesh distance
(the hull's distance is never larger: the hull encloses the mesh).
"""

from __future__ import annotations

import logging

import coal
import numpy as np
import pytest
from scipy.optimize import nnls

import taskqp
from taskqp.errors import InputError
from taskqp.geometry.distance import avoidance_points
from taskqp.geometry.geometry_sources import _hull_of
from taskqp.geometry.robot_geometry import RobotGeometry


@pytest.fixture(scope="module")
def ur5() -> taskqp.Robot:
    return taskqp.load_robot("ur5")


def _point_to_hull(V: np.ndarray, p: np.ndarray) -> float:
    """min ‖Vᵀλ − p‖ over λ ≥ 0, Σλ = 1 (the sum row weighted heavily), by NNLS."""
    w = 1e4
    A = np.vstack([V.T, w * np.ones(V.shape[0])])
    b = np.concatenate([p, [w]])
    lam, _ = nnls(A, b, maxiter=50 * V.shape[0])
    return float(np.linalg.norm(V.T @ lam - p))


def test_default_keeps_the_meshes_and_hull_replaces_each(ur5: taskqp.Robot) -> None:
    exact = RobotGeometry(ur5)
    hull = RobotGeometry(ur5, meshes="hull")
    assert [s.name for s in exact.shapes_view] == [s.name for s in hull.shapes_view]
    kinds = [(a.kind, b.kind) for a, b in zip(exact.shapes_view, hull.shapes_view, strict=True)]
    assert ("mesh", "convex") in kinds
    assert all(b == "convex" for a, b in kinds if a == "mesh")
    assert all(a == b for a, b in kinds if a != "mesh")  # primitives stay as they are


def test_hull_distance_to_a_point_matches_an_independent_hull_distance(
        ur5: taskqp.Robot) -> None:
    """A tiny sphere at p: coal's distance to the hull shape = the NNLS distance from p to
    the convex hull of the mesh's vertices (outside points), for every link mesh."""
    rng = np.random.default_rng(3)
    checked = 0
    for go in ur5.collision_model.geometryObjects:
        mesh = go.geometry
        if not isinstance(mesh, coal.BVHModelBase):
            continue
        hull = _hull_of(go.name, mesh)
        V = np.asarray(mesh.vertices(), dtype=float).reshape(-1, 3)
        centre, size = V.mean(axis=0), float(np.ptp(V, axis=0).max())
        req, T = coal.DistanceRequest(), coal.Transform3s()
        for _ in range(6):
            direction = rng.normal(size=3)
            p = centre + (0.6 + rng.random()) * size * direction / np.linalg.norm(direction)
            r = 1e-4
            Tp = coal.Transform3s()
            Tp.setTranslation(p)
            res = coal.DistanceResult()
            d_coal = coal.distance(hull, T, coal.Sphere(r), Tp, req, res) + r
            d_ref = _point_to_hull(V, p)
            assert d_ref > 1e-3  # outside the hull (else NNLS gives 0)
            assert d_coal == pytest.approx(d_ref, abs=2e-6)
            checked += 1
    assert checked >= 30


def test_hull_distances_are_conservative_against_the_meshes(ur5: taskqp.Robot) -> None:
    """Over random configurations and obstacles, every avoidance point of the hull
    geometry is at most as far as the exact mesh query's clearance says (the hull
    encloses the link), and the hull query does report the obstacle when the mesh does."""
    exact = RobotGeometry(ur5)
    hull = RobotGeometry(ur5, meshes="hull")
    rng = np.random.default_rng(11)
    q0 = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])
    seen = 0
    for _ in range(12):
        q = q0 + rng.uniform(-0.4, 0.4, 6)
        ur5.update(q)
        ball = taskqp.Sphere(rng.uniform([-0.2, -0.4, 0.1], [0.6, 0.6, 0.7]), 0.05)
        a = avoidance_points(ur5, [ball], 0.3, geometry=exact)
        b = avoidance_points(ur5, [ball], 0.3, geometry=hull)
        assert b.clearance <= a.clearance + 1e-6
        if a.distances.size:
            seen += 1
            assert b.distances.size >= 1
            assert float(b.distances.min()) <= float(a.distances.min()) + 1e-6
    assert seen >= 3


def test_a_flat_mesh_has_no_hull_and_stays_a_mesh(caplog: pytest.LogCaptureFixture) -> None:
    flat = coal.BVHModelOBBRSS()
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    flat.beginModel(2, 4)
    flat.addVertices(V)
    flat.addTriangles(np.array([[0, 1, 2], [1, 3, 2]], dtype=np.int64))
    flat.endModel()
    with caplog.at_level(logging.INFO, logger="taskqp.geometry.robot_geometry"):
        assert _hull_of("plate", flat) is flat
    assert "plate" in caplog.text and "coplanar" in caplog.text


def test_meshes_option_is_checked(ur5: taskqp.Robot) -> None:
    with pytest.raises(InputError, match="meshes must be 'hull' or 'exact'"):
        RobotGeometry(ur5, meshes="convex")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="meshes must be"):
        RobotGeometry(taskqp.load_robot("drill_boom"), meshes=None)  # type: ignore[arg-type]


def test_avoidance_task_takes_the_option(ur5: taskqp.Robot) -> None:
    box = taskqp.Box([0.25, 0.5, 0.3], [0.12, 0.12, 0.12])
    avoid = taskqp.ObstacleAvoidance([box], rho0=0.15, mu=1e-4, geometry={"meshes": "hull"})
    ctrl = taskqp.Controller(ur5, [taskqp.PoseTask("tool0", [0.5, 0.2, 0.25]), avoid])
    qdot = ctrl.step(np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0]))
    assert np.all(np.isfinite(qdot))
    assert avoid.geometry is not None
    assert {s.kind for s in avoid.geometry.shapes_view} <= {"convex", "box", "sphere",
                                                           "capsule", "cylinder"}
