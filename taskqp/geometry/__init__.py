"""Geometry: obstacle shapes, the robot's collision geometry and distance queries.

Obstacles: :mod:`~taskqp.geometry.shapes` (base class, primitives),
:mod:`~taskqp.geometry.meshes` and :mod:`~taskqp.geometry.mesh_files`,
:mod:`~taskqp.geometry.point_cloud` (all gathered in
:mod:`~taskqp.geometry.obstacles`). Robot geometry:
:mod:`~taskqp.geometry.robot_geometry`, :mod:`~taskqp.geometry.robot_shapes`,
:mod:`~taskqp.geometry.geometry_sources`. Distance queries: robot–obstacle
:mod:`~taskqp.geometry.distance`, robot–robot (self-collision, two robots)
:mod:`~taskqp.geometry.self_distance`; results in :mod:`~taskqp.geometry.results`.
"""

from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.meshes import ConvexMesh, Mesh
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.results import AvoidancePoints, SelfAvoidancePoints
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.self_distance import SelfDistanceQuery
from taskqp.geometry.self_pairs import SelfPairSet
from taskqp.geometry.shapes import Box, Capsule, Cylinder, Obstacle, Plane, Sphere

__all__ = [
    "AvoidancePoints",
    "Box",
    "Capsule",
    "ConvexMesh",
    "Cylinder",
    "DistanceQuery",
    "Mesh",
    "Obstacle",
    "Plane",
    "PointCloud",
    "RobotGeometry",
    "SelfAvoidancePoints",
    "SelfDistanceQuery",
    "SelfPairSet",
    "Sphere",
]
