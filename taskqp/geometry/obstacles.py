"""Obstacles: coal collision geometry plus a world pose, cheap to move every cycle.

Every obstacle holds one coal geometry (``obstacle.geometry``) expressed in
its own local frame and the world pose of that frame as a coal
``Transform3s`` (``obstacle.transform``). Moving an obstacle between control
cycles (:meth:`Obstacle.set_pose`) only rewrites that transform; no coal
object is rebuilt. A point cloud's points may be replaced every cycle
(:meth:`PointCloud.set_points`): only its spatial index is rebuilt, lazily,
from the points that can matter (see :class:`PointCloud`).

Shapes (units: metres; quaternions scalar-first ``(w, x, y, z)``):

=====================================  ==============================================
``Sphere(center, radius)``             solid ball
``Box(center, size, quaternion)``      solid box, ``size`` = full edge lengths (3,)
``Capsule(p0, p1, radius)``            solid capsule around the segment p0–p1
``Cylinder(p0, p1, radius)``           solid cylinder, axis p0–p1, flat caps
``Plane(normal, offset)``              half-space obstacle: ``n·x > offset`` is solid,
                                       ``n·x <= offset`` is free (floor, tunnel wall)
``ConvexMesh(vertices)``               solid convex hull of the vertices
``Mesh(vertices, triangles)``          triangle *surface* (coal BVH), ``Mesh.from_file``
                                       reads ``.stl`` (ASCII/binary) and ``.obj``
``PointCloud(points, resolution)``     (N, 3) points, e.g. one depth-sensor frame
=====================================  ==============================================

Signed distance: solid shapes give negative distances when they overlap the
robot (penetration depth). A :class:`Mesh` is a surface: a robot part that
crossed it gets a negative distance, one entirely inside a closed mesh gets
the (positive) distance to the surface — use :class:`ConvexMesh` for a solid.

Bad input (NaN, wrong shapes, zero radius or size, coplanar hull vertices, a
missing or unreadable mesh file) raises :class:`taskqp.errors.ObstacleError`
naming the obstacle, the argument and the problem; nothing reaches coal that
could crash it (coal's own convex-hull code segfaults on coplanar points, so
hulls are computed with scipy's qhull wrapper, which raises).

Where they live: the base class and primitives in
:mod:`taskqp.geometry.shapes`, meshes in :mod:`taskqp.geometry.meshes` (files:
:mod:`taskqp.geometry.mesh_files`), point clouds in
:mod:`taskqp.geometry.point_cloud`. This module gathers them under one name.
"""

from __future__ import annotations

from collections.abc import Sequence

from taskqp.geometry.mesh_files import read_mesh_file
from taskqp.geometry.meshes import ConvexMesh, Mesh
from taskqp.geometry.point_cloud import CloudMethod, PointCloud, Region
from taskqp.geometry.shapes import Box, Capsule, Cylinder, Obstacle, Plane, Sphere

__all__ = [
    "Box",
    "Capsule",
    "CloudMethod",
    "ConvexMesh",
    "Cylinder",
    "Mesh",
    "Obstacle",
    "ObstacleLike",
    "Plane",
    "PointCloud",
    "Region",
    "Sphere",
    "read_mesh_file",
]

ObstacleLike = Obstacle | Sequence[Obstacle]
