"""Mesh obstacles: a convex hull is solid, a triangle mesh a surface; bad input."""

from __future__ import annotations

import coal
import numpy as np
import pytest
from geometry_support import CUBE_T, CUBE_V, coal_distance

from taskqp.errors import ObstacleError
from taskqp.geometry.meshes import ConvexMesh, Mesh


def test_convex_mesh_is_solid() -> None:
    cm = ConvexMesh(np.vstack([CUBE_V, [[0.0, 0.0, 0.0]]]))  # interior point dropped
    assert cm.vertices.shape == (8, 3)
    d, _, p = coal_distance(cm, coal.Sphere(0.1), [2.0, 0.1, 0.0])
    assert d == pytest.approx(1.4)
    np.testing.assert_allclose(p, [0.5, 0.1, 0.0], atol=1e-9)
    d, _, _ = coal_distance(cm, coal.Sphere(0.1), [0.3, 0.0, 0.0])  # inside: depth 0.3
    assert d == pytest.approx(-0.3, abs=1e-6)
    cm.set_pose([10, 0, 0])
    d, _, _ = coal_distance(cm, coal.Sphere(0.1), [12.0, 0, 0])
    assert d == pytest.approx(1.4)


def test_mesh_is_a_surface() -> None:
    m = Mesh(CUBE_V, CUBE_T)
    d, _, p = coal_distance(m, coal.Sphere(0.1), [2.0, 0.0, 0.2])
    assert d == pytest.approx(1.4)
    np.testing.assert_allclose(p, [0.5, 0.0, 0.2], atol=1e-9)
    # a sphere wholly inside a closed surface is 0.4 m from it (positive)
    d, _, _ = coal_distance(m, coal.Sphere(0.1), [0.0, 0.0, 0.0])
    assert d == pytest.approx(0.4)


def test_mesh_drops_zero_area_triangles(caplog) -> None:
    T = np.vstack([CUBE_T, [[0, 0, 1]]])
    m = Mesh(CUBE_V, T)
    assert m.triangles.shape == (12, 3)
    assert "zero-area" in caplog.text


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: ConvexMesh(np.zeros((3, 3))), "at least 4"),
        (lambda: ConvexMesh(np.zeros((6, 3))), "coincide"),
        (lambda: ConvexMesh(CUBE_V * [1, 1, 0]), "coplanar"),
        (lambda: ConvexMesh([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]), "coplanar or colli"),
        (lambda: Mesh(CUBE_V, [[0, 1, 99]]), "out of range"),
        (lambda: Mesh(CUBE_V, [[0, 1]]), "shape"),
        (lambda: Mesh(CUBE_V, [[0, 0, 1]]), "zero area"),
        (lambda: Mesh(CUBE_V, [[0.5, 1, 2]]), "integer"),
    ],
)
def test_bad_input_raises_obstacle_error(make, match) -> None:
    with pytest.raises(ObstacleError, match=match):
        make()
