"""Primitive obstacles: construction, poses, coal conventions (half-space side), bad input."""

from __future__ import annotations

import math

import coal
import numpy as np
import pytest
from geometry_support import coal_distance

from taskqp.errors import InputError, ObstacleError
from taskqp.geometry.shapes import Box, Capsule, Cylinder, Plane, Sphere
from taskqp.spatial import matrix_to_quaternion as rotation_to_quaternion
from taskqp.spatial import quaternion_to_matrix, z_to_direction


# ---------------------------------------------------------------- rotations
def test_quaternion_roundtrip(rng) -> None:
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quaternion_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        q2 = rotation_to_quaternion(R)
        assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-9


def test_z_to_direction(rng) -> None:
    for u in [*rng.normal(size=(10, 3)), np.array([0, 0, 1.0]), np.array([0, 0, -2.0])]:
        R = z_to_direction(u)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R[:, 2], u / np.linalg.norm(u), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_sphere_pose_and_distance() -> None:
    s = Sphere([1.0, 2.0, 3.0], 0.5)
    np.testing.assert_allclose(s.center, [1, 2, 3])
    d, _, p_obs = coal_distance(s, coal.Sphere(0.1), [1.0, 2.0, 4.0])
    assert d == pytest.approx(0.4)
    np.testing.assert_allclose(p_obs, [1, 2, 3.5], atol=1e-9)
    s.set_pose([0.0, 0.0, 0.0])
    d, _, _ = coal_distance(s, coal.Sphere(0.1), [0.0, 0.0, 2.0])
    assert d == pytest.approx(1.4)
    c, r = s.bounding_sphere()
    np.testing.assert_allclose(c, 0)
    assert r == 0.5


def test_box_size_is_full_edge_length_and_quaternion() -> None:
    b = Box([0, 0, 0], [2.0, 1.0, 0.5])
    d, _, p = coal_distance(b, coal.Sphere(0.1), [3.0, 0, 0])
    assert d == pytest.approx(3.0 - 1.0 - 0.1)
    np.testing.assert_allclose(p, [1.0, 0, 0], atol=1e-9)
    # turned 90 deg about z: the 2 m edge now lies along y
    q = (math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4))
    b.set_pose([0, 0, 0], q)
    d, _, _ = coal_distance(b, coal.Sphere(0.1), [3.0, 0, 0])
    assert d == pytest.approx(3.0 - 0.5 - 0.1)
    np.testing.assert_allclose(b.quaternion, q, atol=1e-12)


def test_capsule_and_cylinder_axis() -> None:
    c = Capsule([0, 0, 0], [0, 0, 2.0], 0.2)
    np.testing.assert_allclose(c.p0, [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(c.p1, [0, 0, 2], atol=1e-12)
    d, _, p = coal_distance(c, coal.Sphere(0.1), [0, 0, 3.0])  # beyond the p1 end
    assert d == pytest.approx(3.0 - 2.0 - 0.2 - 0.1)
    np.testing.assert_allclose(p, [0, 0, 2.2], atol=1e-9)
    d, _, _ = coal_distance(c, coal.Sphere(0.1), [1.0, 0, 1.0])  # beside the middle
    assert d == pytest.approx(1.0 - 0.2 - 0.1)
    # cylinder: flat caps
    y = Cylinder([1, 0, 0], [3, 0, 0], 0.5)
    d, _, p = coal_distance(y, coal.Sphere(0.1), [4.0, 0.2, 0.0])
    assert d == pytest.approx(4.0 - 3.0 - 0.1)
    np.testing.assert_allclose(p, [3.0, 0.2, 0.0], atol=1e-9)
    d, _, _ = coal_distance(y, coal.Sphere(0.1), [2.0, 0.0, 2.0])
    assert d == pytest.approx(2.0 - 0.5 - 0.1)
    y.set_segment([0, 0, 0], [0, 2.0, 0])
    np.testing.assert_allclose(y.p1, [0, 2, 0], atol=1e-12)
    with pytest.raises(ObstacleError, match="keeps the length"):
        y.set_segment([0, 0, 0], [0, 3.0, 0])


def test_capsule_with_coincident_ends_is_a_sphere() -> None:
    c = Capsule([1, 1, 1], [1, 1, 1], 0.3)
    d, _, _ = coal_distance(c, coal.Sphere(0.1), [1, 1, 2.0])
    assert d == pytest.approx(1.0 - 0.3 - 0.1)


@pytest.mark.parametrize(
    ("normal", "offset", "inside", "outside"),
    [
        ((0, 0, -1), 0.0, [0, 0, 1.0], [0, 0, -1.0]),  # floor: z >= 0 free
        ((1, 0, 0), 2.0, [1.5, 0, 0], [2.5, 0, 0]),  # wall at x = 2: x <= 2 free
        ((0, 2.0, 0), 4.0, [0, 1.0, 0], [0, 3.0, 0]),  # non-unit normal: y <= 2 free
    ],
)
def test_plane_free_side_and_sign(normal, offset, inside, outside) -> None:
    """n·x <= offset is free: positive distance there, negative beyond."""
    pl = Plane(normal, offset)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    off = offset / np.linalg.norm(normal)
    r = 0.1
    for point, sign in ((inside, 1.0), (outside, -1.0)):
        d, p_robot, _ = coal_distance(pl, coal.Sphere(r), point)
        expected = (off - n @ np.asarray(point, float)) - r
        assert d == pytest.approx(expected, abs=1e-9)
        assert np.sign(d) == sign
        # the robot's witness is its deepest point towards the solid side
        np.testing.assert_allclose(p_robot, np.asarray(point, float) + r * n, atol=1e-9)
        assert pl.signed_distance(point)[0] == pytest.approx(expected + r)
    np.testing.assert_allclose(pl.normal, n)
    assert pl.offset == pytest.approx(off)


def test_plane_pose_and_set_plane() -> None:
    pl = Plane((0, 0, -1), 0.0)  # floor z = 0
    pl.set_pose([0, 0, 0.5])  # raised by 0.5 m
    assert pl.offset == pytest.approx(-0.5)
    d, _, _ = coal_distance(pl, coal.Sphere(0.1), [0, 0, 1.0])
    assert d == pytest.approx(0.4)
    pl.set_plane((1, 0, 0), 1.0)
    d, _, _ = coal_distance(pl, coal.Sphere(0.1), [0, 0, 1.0])
    assert d == pytest.approx(0.9)
    np.testing.assert_allclose(pl.normal, [1, 0, 0])


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Sphere([0, 0, 0], 0.0), "radius must be > 0"),
        (lambda: Sphere([0, 0, 0], -1.0), "radius must be > 0"),
        (lambda: Sphere([0, np.nan, 0], 1.0), "NaN"),
        (lambda: Sphere([0, 0], 1.0), "shape"),
        (lambda: Box([0, 0, 0], [1, 0, 1]), "edge length"),
        (lambda: Box([0, 0, 0], [1, 1, 1], (2, 0, 0, 0)), "unit norm"),
        (lambda: Capsule([0, 0, 0], [1, 0, 0], 0.0), "radius must be > 0"),
        (lambda: Capsule([0, 0, 0], [np.inf, 0, 0], 0.1), "NaN or inf"),
        (lambda: Cylinder([0, 0, 0], [0, 0, 0], 0.1), "zero length"),
        (lambda: Cylinder([0, 0, 0], [0, 0, 1], 0.0), "radius must be > 0"),
        (lambda: Plane([0, 0, 0], 1.0), "normal must be non-zero"),
        (lambda: Plane([0, 0, 1], np.nan), "finite"),
    ],
)
def test_bad_input_raises_obstacle_error(make, match) -> None:
    with pytest.raises(ObstacleError, match=match):
        make()


def test_obstacle_error_is_an_input_error() -> None:
    with pytest.raises(InputError):
        Sphere([0, 0, 0], 0.0)


def test_set_pose_validates() -> None:
    s = Sphere([0, 0, 0], 1.0)
    with pytest.raises(ObstacleError, match="position"):
        s.set_pose([np.nan, 0, 0])
    with pytest.raises(ObstacleError, match="quaternion"):
        s.set_pose([0, 0, 0], (0, 0, 0, 0))
    v = s.version
    s.set_pose([1, 0, 0])
    assert s.version > v
