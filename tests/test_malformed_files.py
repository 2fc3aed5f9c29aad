"""Property-based: malformed robot files (URDF, DH tables).

Every load either gives a robot that works (finite kinematics, finite
distances, finite commands) or raises an exception defined by taskqp naming
the problem — never a foreign exception from pinocchio, coal, tomllib or
numpy, and never a model that later yields NaN. (Mesh files and degenerate
obstacles: tests/geometry/test_malformed_obstacles.py.)
"""

from __future__ import annotations

import re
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
