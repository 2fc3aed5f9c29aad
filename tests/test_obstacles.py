"""Obstacles: construction, poses, coal conventions (half-space side), files, bad input."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import coal
import numpy as np
import pytest

from taskqp.errors import InputError, ObstacleError
from taskqp.geometry.obstacles import (
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    Mesh,
    Plane,
    PointCloud,
    Sphere,
    read_mesh_file,
)
from taskqp.spatial import matrix_to_quaternion as rotation_to_quaternion
from taskqp.spatial import quaternion_to_matrix, z_to_direction

REQ = coal.DistanceRequest()
REQ.enable_signed_distance = True


def coal_distance(obstacle, shape: coal.CollisionGeometry, position) -> tuple[float, np.ndarray,
                                                                               np.ndarray]:
    """Signed distance, point on ``shape`` (placed at ``position``), point on the obstacle."""
    res = coal.DistanceResult()
    tf = coal.Transform3s(np.eye(3), np.asarray(position, float))
    d = coal.distance(shape, tf, obstacle.geometry, obstacle.transform, REQ, res)
    return d, res.getNearestPoint1(), res.getNearestPoint2()


CUBE_V = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
CUBE_T = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                   [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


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


# --------------------------------------------------------------- primitives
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


# -------------------------------------------------------------------- files
def _write_binary_stl(path: Path, V: np.ndarray, T: np.ndarray) -> None:
    with path.open("wb") as f:
        f.write(b"binary stl".ljust(80, b" "))
        f.write(struct.pack("<I", T.shape[0]))
        for tri in T:
            f.write(struct.pack("<3f", 0, 0, 0))
            for i in tri:
                f.write(struct.pack("<3f", *V[i]))
            f.write(struct.pack("<H", 0))


def _write_ascii_stl(path: Path, V: np.ndarray, T: np.ndarray) -> None:
    lines = ["solid cube"]
    for tri in T:
        lines += ["facet normal 0 0 0", " outer loop"]
        lines += [f"  vertex {V[i][0]} {V[i][1]} {V[i][2]}" for i in tri]
        lines += [" endloop", "endfacet"]
    lines.append("endsolid cube")
    path.write_text("\n".join(lines))


def _write_obj(path: Path, V: np.ndarray, T: np.ndarray) -> None:
    lines = ["# cube", *[f"v {x} {y} {z}" for x, y, z in V]]
    lines += [f"f {a + 1}/1 {b + 1}/1 {c + 1}/1" for a, b, c in T]
    path.write_text("\n".join(lines))


@pytest.mark.parametrize("writer,suffix", [(_write_binary_stl, ".stl"),
                                           (_write_ascii_stl, ".stl"), (_write_obj, ".obj")])
def test_mesh_from_file(tmp_path: Path, writer, suffix) -> None:
    path = tmp_path / f"cube{suffix}"
    writer(path, CUBE_V, CUBE_T)
    V, T = read_mesh_file(path)
    assert V.shape == (8, 3) and T.shape == (12, 3)
    m = Mesh.from_file(path, position=[0, 0, 1.0])
    d, _, _ = coal_distance(m, coal.Sphere(0.1), [0, 0, 3.0])
    assert d == pytest.approx(3.0 - 1.5 - 0.1, abs=1e-6)
    cm = ConvexMesh.from_file(path, scale=2.0)
    d, _, _ = coal_distance(cm, coal.Sphere(0.1), [3.0, 0, 0])
    assert d == pytest.approx(3.0 - 1.0 - 0.1, abs=1e-6)


def test_obj_polygons_and_negative_indices(tmp_path: Path) -> None:
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\n")
    _, T = read_mesh_file(path)
    assert T.shape == (2, 3)


def test_mesh_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ObstacleError, match="does not exist"):
        Mesh.from_file(tmp_path / "missing.stl")
    bad = tmp_path / "garbage.stl"
    bad.write_bytes(b"\x00\xff" * 50)
    with pytest.raises(ObstacleError, match=r"garbage\.stl"):
        Mesh.from_file(bad)
    txt = tmp_path / "notstl.stl"
    txt.write_text("hello world")
    with pytest.raises(ObstacleError, match="not an STL"):
        Mesh.from_file(txt)
    trunc = tmp_path / "trunc.stl"
    trunc.write_text("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n")
    with pytest.raises(ObstacleError, match="multiple of 3"):
        Mesh.from_file(trunc)
    num = tmp_path / "num.stl"
    num.write_text("solid x\nvertex 0 zero 0\n")
    with pytest.raises(ObstacleError, match="line 2"):
        Mesh.from_file(num)
    obj = tmp_path / "bad.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(ObstacleError, match="line 3"):
        Mesh.from_file(obj)
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ObstacleError, match="no triangles"):
        Mesh.from_file(obj)
    other = tmp_path / "cube.ply"
    other.write_text("ply")
    with pytest.raises(ObstacleError, match="unsupported format"):
        Mesh.from_file(other)
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    with pytest.raises(ObstacleError):
        Mesh.from_file(empty)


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
        (lambda: ConvexMesh(np.zeros((3, 3))), "at least 4"),
        (lambda: ConvexMesh(np.zeros((6, 3))), "coincide"),
        (lambda: ConvexMesh(CUBE_V * [1, 1, 0]), "coplanar"),
        (lambda: ConvexMesh([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]), "coplanar or colli"),
        (lambda: Mesh(CUBE_V, [[0, 1, 99]]), "out of range"),
        (lambda: Mesh(CUBE_V, [[0, 1]]), "shape"),
        (lambda: Mesh(CUBE_V, [[0, 0, 1]]), "zero area"),
        (lambda: Mesh(CUBE_V, [[0.5, 1, 2]]), "integer"),
        (lambda: PointCloud(np.zeros((0, 3))), "empty"),
        (lambda: PointCloud([[0, 0, np.nan]]), "NaN, inf"),
        (lambda: PointCloud(np.zeros((5, 2))), "shape"),
        (lambda: PointCloud(np.zeros((5, 3)), resolution=0.0), "resolution"),
        (lambda: PointCloud(np.zeros((5, 3)), method="voxels"), "method"),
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


def test_mesh_drops_zero_area_triangles(caplog) -> None:
    T = np.vstack([CUBE_T, [[0, 0, 1]]])
    m = Mesh(CUBE_V, T)
    assert m.triangles.shape == (12, 3)
    assert "zero-area" in caplog.text


# -------------------------------------------------------------- point cloud
def test_point_cloud_points_and_index(rng) -> None:
    P = rng.uniform(-1, 1, (1000, 3))
    pc = PointCloud(P)
    assert pc.size == 1000
    assert not pc.points.flags.writeable
    tree, pts = pc.kdtree()
    assert tree is not None and pts.shape == (1000, 3)
    assert pc.index_info["builds"] == 1
    assert pc.kdtree()[0] is tree  # cached
    pc.set_pose([1, 0, 0])
    assert pc.kdtree()[0] is tree  # a pose change rebuilds nothing
    np.testing.assert_allclose(pc.world_points(), P + np.array([1, 0, 0]))
    pc.set_points(P[:10])
    assert pc.size == 10
    _, pts2 = pc.kdtree((np.full(3, -0.1), np.full(3, 0.1)))  # cropped after set_points
    assert pc.index_info["cropped"]
    assert pts2.shape[0] <= 10
    assert pc.octree() is not None and pc.geometry is not None


def test_point_cloud_drop_policy(caplog) -> None:
    pc = PointCloud([[0, 0, 0], [np.nan, 0, 0], [1, 1, 1]], on_invalid="drop")
    assert pc.size == 2 and pc.dropped == 1
    assert "NaN" in caplog.text
    pc.set_points(np.zeros((0, 3)))
    assert pc.is_empty
    _, r = pc.bounding_sphere()
    assert r == -math.inf
    assert "empty" in caplog.text
    pc.set_points([[np.nan, np.nan, np.nan]])
    assert pc.is_empty
