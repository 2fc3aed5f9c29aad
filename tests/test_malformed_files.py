"""Property-based: malformed robot files, mesh files and degenerate obstacles.

Every load either gives a robot or an obstacle that works (finite kinematics,
finite distances, finite commands) or raises an exception defined by taskqp
naming the problem — never a foreign exception from pinocchio, coal, tomllib
or numpy, and never a model that later yields NaN.
"""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import taskqp
from taskqp.model.robot import robots_dir

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])

# tokens a broken file may hold where a number belongs
BAD_TOKENS = ["nan", "inf", "-inf", "", "abc", "1e400", "-1", "0", "1 2", "1 2 3 4", "-0.5",
              "1e-300", "3.0.1", "\"2\"", "[1, 2]", "true"]

URDF = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base">
    <collision><geometry><box size="0.2 0.2 0.1"/></geometry></collision>
  </link>
  <link name="l1">
    <collision><origin xyz="0 0 0.2" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.4"/></geometry></collision>
  </link>
  <link name="l2">
    <collision><origin xyz="0.15 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.04" length="0.3"/></geometry></collision>
  </link>
  <link name="tool">
    <collision><geometry><sphere radius="0.03"/></geometry></collision>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/><origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" velocity="1.5" effort="10"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0 0 0.4" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" velocity="1.5" effort="10"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="tool"/><origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="0.2" velocity="0.3" effort="10"/>
  </joint>
</robot>
"""


def _checked_robot(path: Path, record: bool = True) -> None:
    """Load ``path``; a robot that loads must run a controller cycle with finite output."""
    try:
        robot = taskqp.load_robot(path)
    except taskqp.TaskqpError as exc:
        assert str(exc)
        if record:
            event(f"rejected: {type(exc).__name__}")
        return
    if record:
        event("loaded")
    q = robot.neutral()
    assert np.all(np.isfinite(q)) and q.shape == (robot.nq,)
    p, quat = robot.frame_pose(q, robot.ee_frame)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(quat))
    assert np.all(np.isfinite(robot.frame_jacobian(q, robot.ee_frame)))
    goal = p + np.array([0.05, 0.0, 0.0])
    ball = taskqp.Sphere(p + np.array([0.0, 0.1, 0.0]), 0.02)
    for solver in ("reference", "qp"):
        tasks: list[taskqp.Task] = [taskqp.PoseTask(robot.ee_frame, goal, kv=1.0)]
        if robot.nq == robot.nv:  # position limits need nq == nv (documented InputError)
            tasks.append(taskqp.JointLimits())
        qdot = taskqp.Controller(robot, tasks, solver=solver).step(q)
        assert np.all(np.isfinite(qdot))
        # the collision geometry (URDF elements or DH capsules) is read here
        avoid = taskqp.ObstacleAvoidance([ball], rho0=0.3, mu=1e-3, hard=True)
        try:
            ctrl = taskqp.Controller(robot, [*tasks, avoid], solver=solver)
        except taskqp.TaskqpError as exc:
            assert str(exc)
            continue
        assert np.all(np.isfinite(ctrl.step(q)))
        assert avoid.points is not None and np.all(np.isfinite(avoid.points.distances))


def _mutate_numbers(text: str, data: st.DataObject) -> str:
    """Replace a few numeric tokens of ``text`` by bad tokens."""
    spots = [m.span() for m in re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?", text)]
    for _ in range(data.draw(st.integers(1, 3))):
        if not spots:
            break
        a, b = spots[data.draw(st.integers(0, len(spots) - 1))]
        text = text[:a] + data.draw(st.sampled_from(BAD_TOKENS)) + text[b:]
        spots = [m.span() for m in re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?", text)]
    return text


def _mutate_lines(text: str, data: st.DataObject) -> str:
    """Delete, duplicate or truncate lines of ``text``."""
    lines = text.splitlines()
    if not lines:
        return text
    action = data.draw(st.sampled_from(["delete", "duplicate", "truncate", "swap"]))
    i = data.draw(st.integers(0, len(lines) - 1))
    if action == "delete":
        del lines[i]
    elif action == "duplicate":
        lines.insert(i, lines[i])
    elif action == "swap":
        j = data.draw(st.integers(0, len(lines) - 1))
        lines[i], lines[j] = lines[j], lines[i]
    else:
        return "\n".join(lines)[: data.draw(st.integers(0, len(text)))]
    return "\n".join(lines)


def _mutated(text: str, data: st.DataObject) -> str:
    """One to three rounds of number or line mutations of ``text``."""
    for _ in range(data.draw(st.integers(1, 3))):
        if data.draw(st.booleans()):
            text = _mutate_numbers(text, data)
        else:
            text = _mutate_lines(text, data)
    return text


@SETTINGS
@given(data=st.data())
def test_malformed_urdf(tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    path = tmp_path_factory.mktemp("urdf") / "arm3.urdf"
    path.write_text(_mutated(URDF, data))
    _checked_robot(path)


def test_intact_urdf_template_loads(tmp_path: Path) -> None:
    """The template the mutations start from is a working robot (the sweep is not vacuous)."""
    path = tmp_path / "arm3.urdf"
    path.write_text(URDF)
    robot = taskqp.load_robot(path)
    assert robot.nv == 3 and bool(robot.prismatic[2])
    assert robot.collision_model is not None and robot.collision_model.ngeoms == 4
    _checked_robot(path, record=False)


@SETTINGS
@given(data=st.data())
def test_malformed_dh_table(tmp_path_factory: pytest.TempPathFactory, data: st.DataObject) -> None:
    path = tmp_path_factory.mktemp("dh") / "boom.toml"
    path.write_text(_mutated((robots_dir() / "drill_boom.toml").read_text(), data))
    _checked_robot(path)


@SETTINGS
@given(blob=st.binary(max_size=400))
def test_random_bytes_as_robot_files(tmp_path_factory: pytest.TempPathFactory,
                                     blob: bytes) -> None:
    folder = tmp_path_factory.mktemp("bytes")
    for name in ("r.urdf", "r.toml"):
        path = folder / name
        path.write_bytes(blob)
        _checked_robot(path)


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


@pytest.mark.parametrize(("old", "new", "where", "match"), [
    ('xyz="0 0 0.4"', 'xyz="nan 0 0.4"', "load", "could not be parsed"),
    ('lower="-2.5" upper="2.5"', 'lower="2.5" upper="-2.5"', "load", "lower joint limit"),
    ('xyz="0 0 0.4"', 'xyz="1e300 0 0.4"', "load", "placement of 'j2'"),
    ('velocity="1.5"', 'velocity="-1"', "load", "could not be parsed"),
    ('radius="0.05"', 'radius="-0.05"', "geometry", "radius"),
    # urdfdom skips a collision element it cannot read: the link would be invisible
    ('rpy="0 1.5708 0"', 'rpy="nan 1.5708 0"', "load", "link 'l2' has 1 collision"),
])
def test_named_urdf_faults(tmp_path: Path, old: str, new: str, where: str, match: str) -> None:
    """Known faults: at load (RobotError) or when the collision geometry is read (InputError)."""
    path = tmp_path / "arm3.urdf"
    assert old in URDF
    path.write_text(URDF.replace(old, new, 1))
    if where == "load":
        with pytest.raises(taskqp.RobotError, match=match):
            taskqp.load_robot(path)
        return
    robot = taskqp.load_robot(path)
    avoid = taskqp.ObstacleAvoidance([taskqp.Sphere([1.0, 0.0, 0.5], 0.05)], rho0=0.3, mu=1e-3)
    with pytest.raises(taskqp.InputError, match=match):
        taskqp.Controller(robot, [avoid], solver="qp")
