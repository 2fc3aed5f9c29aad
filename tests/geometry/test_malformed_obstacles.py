"""Property-based: malformed mesh files and degenerate obstacles.

Every construction either gives an obstacle that works (finite distances,
finite commands next to the Panda) or raises an exception defined by taskqp
naming the problem — never a foreign exception from coal, scipy or numpy.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import taskqp

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


# ---------------------------------------------------------------- mesh files
def _binary_stl(tris: np.ndarray, count: int | None = None) -> bytes:
    head = b"taskqp test".ljust(80, b" ")
    n = tris.shape[0] if count is None else count
    rec = np.zeros(tris.shape[0], dtype=[("normal", "<f4", 3), ("corners", "<f4", (3, 3)),
                                         ("attr", "<u2")])
    with np.errstate(over="ignore"):
        rec["corners"] = tris  # 1e300 becomes inf in float32, as a corrupt file would hold
    return head + struct.pack("<I", n) + rec.tobytes()


def _ascii_stl(tris: np.ndarray) -> bytes:
    facets = "".join(
        "facet normal 0 0 0\n outer loop\n"
        + "".join(f"  vertex {float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in t)
        + " endloop\nendfacet\n" for t in tris
    )
    return f"solid t\n{facets}endsolid t\n".encode()


def _obj(vertices: np.ndarray, faces: list[list[int]]) -> bytes:
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(i) for i in f) for f in faces]
    return ("\n".join(lines) + "\n").encode()


BAD_FLOATS = [math.nan, math.inf, -math.inf, 1e300]


@st.composite
def corrupted(draw: st.DrawFn, values: list[float]) -> list[float]:
    """``values``, with one entry replaced by a bad float about one time in four."""
    if values and draw(st.integers(0, 3)) == 0:
        values = list(values)
        values[draw(st.integers(0, len(values) - 1))] = draw(st.sampled_from(BAD_FLOATS))
    return values


@st.composite
def mesh_files(draw: st.DrawFn) -> tuple[str, bytes]:
    kind = draw(st.sampled_from(["stl", "ascii", "obj", "bytes", "truncated"]))
    n = draw(st.integers(0, 8))
    flat = draw(st.lists(st.floats(-0.3, 0.3), min_size=9 * n, max_size=9 * n))
    tris = np.array(draw(corrupted(flat)), dtype=float).reshape(n, 3, 3)
    if draw(st.booleans()) and n:  # degenerate: all corners on one line or one point
        tris[:] = tris[:1, :1] + np.linspace(0, 1, 3)[None, :, None] * draw(st.sampled_from([0, 1]))
    if kind == "stl":
        count = draw(st.integers(0, 10**6)) if draw(st.integers(0, 3)) == 0 else None
        return "m.stl", _binary_stl(tris, count)
    if kind == "ascii":
        return "m.stl", _ascii_stl(tris)
    if kind == "obj":
        verts = tris.reshape(-1, 3)
        faces = draw(st.lists(st.lists(st.integers(-3, 3 * n + 2), min_size=1, max_size=4),
                              max_size=6))
        return "m.obj", _obj(verts, faces)
    if kind == "truncated":
        blob = _binary_stl(tris)
        return "m.stl", blob[: draw(st.integers(0, len(blob)))]
    return draw(st.sampled_from(["m.stl", "m.obj", "m.ply"])), draw(st.binary(max_size=300))


def _check_obstacle(obstacle: taskqp.Obstacle, panda: taskqp.Robot) -> None:
    """A constructed obstacle gives finite distances and finite commands next to the Panda."""
    q = panda.neutral()
    avoid = taskqp.ObstacleAvoidance([obstacle], rho0=0.5, mu=1e-3, hard=True)
    ctrl = taskqp.Controller(panda, [taskqp.PostureTask(q), avoid], solver="qp")
    qdot = ctrl.step(q)
    assert np.all(np.isfinite(qdot))
    ap = avoid.points
    assert ap is not None
    for arr in (ap.distances, ap.normals, ap.robot_points, ap.obstacle_points):
        assert np.all(np.isfinite(arr))
    assert not math.isnan(ap.clearance)
    ref = taskqp.Controller(panda, [taskqp.PostureTask(q), avoid], solver="reference")
    assert np.all(np.isfinite(ref.step(q)))


@SETTINGS
@given(spec=mesh_files(), convex=st.booleans(), scale=st.sampled_from([1.0, 0.0, -1.0, 1e-9]))
def test_malformed_mesh_files(tmp_path_factory: pytest.TempPathFactory, panda: taskqp.Robot,
                              spec: tuple[str, bytes], convex: bool, scale: float) -> None:
    name, blob = spec
    path = tmp_path_factory.mktemp("mesh") / name
    path.write_bytes(blob)
    cls = taskqp.ConvexMesh if convex else taskqp.Mesh
    try:
        obstacle = cls.from_file(path, scale=scale, position=(0.5, 0.0, 0.4))
    except taskqp.TaskqpError as exc:
        assert str(exc)
        event(f"rejected: {type(exc).__name__}")
        return
    event("loaded")
    _check_obstacle(obstacle, panda)


# ---------------------------------------------------------- degenerate obstacles
BAD_SIZES = [-0.1, 0.0, math.nan, math.inf, 1e-12, 1e300]


@st.composite
def obstacles(draw: st.DrawFn) -> tuple[type, tuple]:
    """An obstacle class and its arguments: valid ones near the Panda, one of
    them corrupted about one time in four (a bad coordinate or a bad size)."""
    kind = draw(st.sampled_from(["sphere", "box", "capsule", "cylinder", "plane", "convex",
                                 "mesh", "cloud"]))
    point = st.lists(st.floats(-0.8, 0.8), min_size=3, max_size=3)
    size = st.floats(1e-3, 0.3)
    bad_size = draw(st.sampled_from(BAD_SIZES)) if draw(st.integers(0, 3)) == 0 else None
    if kind == "sphere":
        return taskqp.Sphere, (draw(point.flatmap(corrupted)), bad_size or draw(size))
    if kind == "box":
        sizes = [draw(size) for _ in range(3)]
        if bad_size is not None:
            sizes[draw(st.integers(0, 2))] = bad_size
        return taskqp.Box, (draw(point.flatmap(corrupted)), sizes)
    if kind in ("capsule", "cylinder"):
        p0 = draw(point.flatmap(corrupted))
        p1 = list(p0) if draw(st.integers(0, 3)) == 0 else draw(point)  # zero length
        cls = taskqp.Capsule if kind == "capsule" else taskqp.Cylinder
        return cls, (p0, p1, bad_size or draw(size))
    if kind == "plane":
        normal = draw(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).flatmap(corrupted))
        return taskqp.Plane, (normal, bad_size or draw(st.floats(-1.0, 1.0)))
    n = draw(st.integers(0, 8))
    flat = draw(st.lists(st.floats(-0.8, 0.8), min_size=3 * n, max_size=3 * n).flatmap(corrupted))
    pts = np.array(flat, dtype=float).reshape(n, 3)
    if n and draw(st.integers(0, 3)) == 0:  # degenerate: every point on one line
        pts = pts[:1] + np.linspace(0.0, 1.0, n)[:, None] * np.array([0.1, 0.0, 0.0])
    if kind == "cloud":
        return taskqp.PointCloud, (pts,)
    if kind == "convex":
        return taskqp.ConvexMesh, (pts,)
    faces = draw(st.lists(st.lists(st.integers(-1, n), min_size=3, max_size=3), max_size=6))
    return taskqp.Mesh, (pts, np.array(faces).reshape(-1, 3))


@SETTINGS
@given(spec=obstacles())
def test_degenerate_obstacles(panda: taskqp.Robot, spec: tuple[type, tuple]) -> None:
    cls, args = spec
    try:
        obstacle = cls(*args)
    except taskqp.TaskqpError as exc:
        assert str(exc)
        event(f"rejected: {type(exc).__name__}")
        return
    event(f"built: {cls.__name__}")
    _check_obstacle(obstacle, panda)
