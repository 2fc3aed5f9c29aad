"""Hostile geometry input: missing collision meshes, bad mesh indices and paths,
a point cloud's leaf size, avoidance on a one-joint robot (issue 12)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

import taskqp
from taskqp.errors import ObstacleError, RobotError
from taskqp.geometry.geometry_sources import unread_geometry
from taskqp.geometry.meshes import ConvexMesh, Mesh
from taskqp.geometry.obstacles import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.model import catalog

# two 0.4 m links; l1's collision is a mesh file, l2's a cylinder
ARM = """<?xml version="1.0"?>
<robot name="arm">
  <link name="base"/>
  <link name="l1">
    <collision><origin xyz="0 0 0.2"/><geometry><mesh filename="{mesh}"/></geometry></collision>
  </link>
  <link name="l2">
    <collision><origin xyz="0 0 0.2"/>
      <geometry><cylinder radius="0.05" length="0.4"/></geometry></collision>
  </link>
  <link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.4"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="jt" type="fixed"><parent link="l2"/><child link="tool"/>
    <origin xyz="0 0 0.4"/></joint>
</robot>
"""


def _arm(tmp_path: Path, mesh: str) -> taskqp.Robot:
    path = tmp_path / "arm.urdf"
    path.write_text(ARM.format(mesh=mesh))
    return taskqp.load_robot(path)


def test_a_missing_collision_mesh_is_an_error_naming_the_link_and_the_file(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    robot = _arm(tmp_path, str(tmp_path / "meshes" / "l1.stl"))
    assert robot.collision_model is None  # the loader drops the whole collision model
    assert unread_geometry(robot) == [
        ("l1", f"mesh file {str(tmp_path / 'meshes' / 'l1.stl')!r} is missing")]
    for kw in ({}, {"source": "urdf"}, {"source": "fitted"}):
        with pytest.raises(RobotError, match=r"link 'l1'.*l1\.stl' is missing.*missing='fit'"):
            RobotGeometry(robot, **kw)  # type: ignore[arg-type]
    ball = taskqp.Sphere([0.3, 0.0, 0.6], 0.05)
    with pytest.raises(RobotError, match="l1"):  # avoidance reads the geometry at bind
        taskqp.Controller(robot, [taskqp.PoseTask("tool", [0.1, 0.0, 0.7]),
                                  taskqp.ObstacleAvoidance([ball], 0.3, 1e-3)])
    # the explicit opt-in: joint-origin capsules, with a warning
    with caplog.at_level(logging.WARNING, logger="taskqp"):
        geom = RobotGeometry(robot, missing="fit")
    assert geom.source == "fitted" and len(geom) == 2
    assert "l1" in caplog.text and "missing='fit'" in caplog.text
    avoid = taskqp.ObstacleAvoidance([ball], 0.3, 1e-3, geometry={"missing": "fit"})
    ctrl = taskqp.Controller(robot, [taskqp.PoseTask("tool", [0.1, 0.0, 0.7]), avoid])
    assert np.all(np.isfinite(ctrl.step(robot.neutral())))
    with pytest.raises(taskqp.InputError, match="missing"):
        RobotGeometry(robot, missing="ignore")  # type: ignore[arg-type]


def test_a_relative_mesh_beside_the_urdf_is_named_with_the_reason(tmp_path: Path) -> None:
    (tmp_path / "meshes").mkdir()
    stl = catalog.erd_share() / "example-robot-data/robots/ur_description/meshes/ur5/collision"
    (tmp_path / "meshes" / "l1.stl").write_bytes((stl / "base.stl").read_bytes())
    robot = _arm(tmp_path, "meshes/l1.stl")
    with pytest.raises(RobotError, match=r"'meshes/l1\.stl' is missing \(there is one beside"):
        RobotGeometry(robot)


def test_a_present_mesh_is_used(tmp_path: Path) -> None:
    stl = catalog.erd_share() / ("example-robot-data/robots/ur_description/meshes/ur5/"
                                 "collision/base.stl")
    robot = _arm(tmp_path, str(stl))
    assert unread_geometry(robot) == []
    geom = RobotGeometry(robot)
    assert geom.source == "urdf" and set(geom.links) == {"l1", "l2"}


def test_robots_without_a_urdf_keep_their_geometry_rules() -> None:
    assert RobotGeometry(taskqp.load_robot("planar:3")).source == "dh"
    assert unread_geometry(taskqp.load_robot("planar:3")) == []


@pytest.mark.parametrize("index", [2**70, -2**70, 10**400, 2.0**70, 1e300])
def test_mesh_indices_beyond_int64_are_out_of_range(index: object) -> None:
    V = np.eye(3)
    with pytest.raises(ObstacleError, match=r"triangles: an index is out of range 0\.\.2"):
        Mesh(V, [[0, 1, index]])


@pytest.mark.parametrize("path", [None, 5, "", 1.5])
def test_mesh_from_file_names_a_bad_path_argument(path: object) -> None:
    for cls in (Mesh, ConvexMesh):
        with pytest.raises(ObstacleError, match=rf"{cls.__name__}\.from_file: path must be"):
            cls.from_file(path)  # type: ignore[arg-type]


@pytest.mark.parametrize("leafsize", [0, -3, True, 2.5, "16", 2**40])
def test_point_cloud_leafsize_is_checked_at_construction(leafsize: object) -> None:
    with pytest.raises(ObstacleError, match="leafsize"):
        PointCloud(np.random.default_rng(0).random((20, 3)), leafsize=leafsize)  # type: ignore[arg-type]


def test_point_cloud_accepts_integral_leafsizes() -> None:
    pts = np.random.default_rng(0).random((20, 3))
    assert PointCloud(pts, leafsize=1).leafsize == 1
    assert PointCloud(pts, leafsize=np.int64(8)).leafsize == 8
    assert PointCloud(pts, leafsize=32.0).leafsize == 32


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_obstacle_avoidance_on_a_one_joint_robot(solver: str) -> None:
    robot = taskqp.load_robot("planar:1")
    avoid = taskqp.ObstacleAvoidance([taskqp.Sphere([0.5, 0.2, 0.0], 0.1)], 0.3, 1e-3)
    ctrl = taskqp.Controller(robot, [taskqp.PoseTask(None, [1.0, 0.0, 0.0]), avoid],
                             solver=solver)
    qdot = ctrl.step(robot.neutral())
    assert qdot.shape == (1,) and np.all(np.isfinite(qdot))
    assert avoid.points is not None and len(avoid.points) >= 1


def test_centres_are_named_as_the_caller_wrote_them() -> None:
    """Issue 12 item 13: Sphere errors said ``position`` for ``center``."""
    from taskqp.errors import ObstacleError
    from taskqp.geometry.shapes import Box, Sphere

    with pytest.raises(ObstacleError, match="center"):
        Sphere([0, 0, float("nan")], 0.1)
    with pytest.raises(ObstacleError, match="center"):
        Box([0, 0], [1, 1, 1])
