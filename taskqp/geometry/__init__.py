"""Geometry: obstacle shapes, the robot's collision geometry and distance queries."""

from taskqp.geometry.distance import AvoidancePoints, DistanceQuery
from taskqp.geometry.obstacles import (
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    Mesh,
    Obstacle,
    Plane,
    PointCloud,
    Sphere,
)
from taskqp.geometry.robot_geometry import RobotGeometry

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
    "Sphere",
]
