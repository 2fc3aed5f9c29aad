"""The robot–obstacle pair set: every enabled robot shape × every live
obstacle, with the broad-phase data that change only when the obstacles or
the shapes do, and the pinocchio narrow phase over the solid obstacles.

* :class:`ObstacleState`: per-obstacle broad-phase data (bounding sphere,
  plane, enabled/empty flags), re-read when an obstacle's ``version`` changes;
* :class:`ObstacleLayout`: which pairs are computed every cycle (two
  primitives) and which are culled on their bounding spheres first;
* :class:`ObstaclePairs`: the robot shapes on their joints and the solid
  obstacles on joint 0 in one pinocchio GeometryModel
  (:class:`~taskqp.geometry.narrow_phase.PinocchioPairs`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin

from taskqp.geometry.narrow_phase import PRIMITIVES, PinocchioPairs
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.robot_shapes import RobotShape
from taskqp.geometry.shapes import Box, Capsule, Cylinder, Obstacle, Plane, Sphere

__all__ = ["ObstacleLayout", "ObstaclePairs", "ObstacleState", "add_shapes"]

_PRIMITIVE_OBSTACLES = (Sphere, Box, Capsule, Cylinder, Plane)


def add_shapes(gm: pin.GeometryModel, shapes: list[RobotShape]) -> None:
    """Add robot shapes to ``gm``, each on its joint at its placement."""
    for s in shapes:
        gm.addGeometryObject(pin.GeometryObject(s.name, s.joint_id, pin.SE3(s.placement),
                                                s.geometry))


class ObstacleState:
    """Broad-phase data of the obstacle list, re-read per obstacle when its
    ``version`` (pose or shape) changes. ``stamp`` counts changes of the set
    of live obstacles (enabled and not empty), ``pose_stamp`` changes of the
    obstacles' versions, ``changes`` the calls of :meth:`sync` that saw any
    change (a version or an enabled flag): while it stays, nothing moved."""

    def __init__(self, obstacles: list[Obstacle]) -> None:
        n = len(obstacles)
        self.stamp = 0
        self.pose_stamp = 0
        self.changes = 0
        self.version = [-1] * n
        self.enabled: list[bool | None] = [None] * n  # None: not read yet
        self.geometry_id = [0] * n
        self.center = np.zeros((n, 3))
        self.radius = np.zeros(n)
        self.empty = np.zeros(n, dtype=bool)
        self.is_cloud = np.array([isinstance(o, PointCloud) for o in obstacles], dtype=bool)
        self.is_plane = [isinstance(o, Plane) for o in obstacles]
        self.any_plane = any(self.is_plane)
        self.primitive = np.array([isinstance(o, _PRIMITIVE_OBSTACLES) for o in obstacles],
                                  dtype=bool)
        self.plane_normal = np.zeros((n, 3))
        self.plane_offset = np.zeros(n)
        self.free_direction = np.full((n, 3), np.nan)
        self.live = np.zeros(n, dtype=bool)
        self.clouds: list[int] = []
        # columns of the pinocchio narrow phase: every obstacle but point clouds
        self.solid = np.flatnonzero(~self.is_cloud)
        self.all_solid = bool(self.solid.size == n)
        self.n_empty = 0

    def sync(self, obstacles: list[Obstacle]) -> None:
        """Re-read the obstacles whose version or enabled flag changed."""
        moved = structure = False
        version, enabled, empty = self.version, self.enabled, self.empty
        for j, o in enumerate(obstacles):
            v = o.version
            if v != version[j]:
                version[j] = v
                was = empty[j]
                self._read(j, o)
                moved = True
                structure = structure or bool(empty[j] != was)
            e = o.enabled
            if e != enabled[j]:
                enabled[j] = e
                structure = True
        if moved:
            self.pose_stamp += 1
        if moved or structure:
            self.changes += 1
        if structure:
            self.stamp += 1
            en = np.array(enabled, dtype=bool)
            self.live = en & ~empty
            self.n_empty = int(np.count_nonzero(en & empty))
            self.clouds = np.flatnonzero(self.is_cloud & self.live).tolist()

    def _read(self, j: int, o: Obstacle) -> None:
        self.geometry_id[j] = 0 if self.is_cloud[j] else id(o.geometry)
        if isinstance(o, Plane):
            self.plane_normal[j] = o.normal
            self.plane_offset[j] = o.offset
            self.free_direction[j] = o.free_direction
            self.center[j], self.radius[j] = 0.0, 0.0  # the bound is the plane's own
            return
        self.center[j], self.radius[j] = o.bounding_sphere()
        self.empty[j] = o.is_empty


class ObstacleLayout:
    """Broad-phase masks, fixed until the shapes or the set of live obstacles
    change; :meth:`refresh` re-reads what depends on the obstacles' poses.

    ``always``: pairs of two primitives (sphere, capsule, box, cylinder,
    plane), computed exactly every cycle — in C++ one costs less than its
    bound test in numpy — and culled on their exact distance. ``bounded``:
    the other pairs that count (meshes, convex hulls, point clouds), culled
    on the bounding-sphere bound; ``bound_any`` says whether there are any.
    """

    def __init__(self, geom: RobotGeometry, st: ObstacleState) -> None:
        en = geom.enabled
        prim = np.array([s.kind in PRIMITIVES for s in geom.shapes_view], dtype=bool)
        pairs = en[:, None] & st.live  # the pairs that count
        self.always = pairs & prim[:, None] & st.primitive
        self.always_any = bool(self.always.any())
        self.bounded = pairs & ~self.always
        self.bound_any = bool(self.bounded.any())
        is_plane = np.array(st.is_plane, dtype=bool)
        self.planes = np.flatnonzero(is_plane & self.bounded.any(axis=0))
        self.bound_radius = geom.bound_radius[:, None]
        self.rplane = np.where(en & ~prim, geom.bound_radius, -math.inf)[:, None]
        self.pose_stamp = -1

    def refresh(self, st: ObstacleState) -> None:
        # R_r + R_o for the bounded pairs, -inf for the rest (primitive pairs,
        # disabled shapes, disabled or empty obstacles): their bound becomes
        # +inf, never near and never the smallest culled bound
        self.rsum = np.where(self.bounded, self.bound_radius + st.radius, -math.inf)
        self.plane_nt = st.plane_normal[self.planes].T.copy()
        self.plane_off = st.plane_offset[self.planes]
        self.pose_stamp = st.pose_stamp


class ObstaclePairs(PinocchioPairs):
    """Every robot shape × every non-cloud obstacle in one pinocchio GeometryModel.

    The robot shapes ride on their joints (placement = the shape's placement in
    the joint frame), the obstacles on joint 0 (placement = their world pose,
    rewritten when they move). One ``pin.updateGeometryPlacements`` +
    ``pin.computeDistances`` per cycle runs coal over the *active* pairs in C++:
    the primitive pairs always (those beyond the horizon are then culled on
    their exact distance), the others when the broad phase keeps them
    (inactive pairs keep stale results: only the pairs activated this cycle
    are read).
    Pair ``i * n_p + p`` is (shape i, obstacle ``cols[p]``), robot first: the
    witness points come back as (robot, obstacle), the normal robot → obstacle.
    pinocchio clears each result before its call (no stale pruning; the tests
    move a mesh away to check).
    """

    def __init__(self, geometry: RobotGeometry, obstacles: list[Obstacle], cols: np.ndarray,
                 key: tuple[Any, ...], gkey: list[int], primitive: np.ndarray) -> None:
        self.key = key
        self.stamp: tuple[int, int] = (-1, -1)  # (geometry version, pose stamp) of the last check
        gm = pin.GeometryModel()
        shapes = geometry.shapes_view
        add_shapes(gm, shapes)
        n_s, n_o = len(shapes), len(obstacles)
        self.cols = cols.tolist()
        self.obstacles = [obstacles[j] for j in self.cols]
        n_p = len(self.obstacles)
        for p, o in enumerate(self.obstacles):
            gm.addGeometryObject(pin.GeometryObject(f"obstacle:{self.cols[p]}:{o.name}", 0,
                                                    pin.SE3(o.rotation, o.position), o.geometry))
        # per pair: (shape, obstacle) and its group key (-1: on the fixed base)
        pair_ij = [(i, j) for i in range(n_s) for j in self.cols]
        keys = [gkey[i] * n_o + j if gkey[i] >= 0 else -1 for i, j in pair_ij]
        # primitive pairs: computed whatever their bound, culled on their distance
        prim_s = [s.kind in PRIMITIVES for s in shapes]
        cheap = [prim_s[i] and bool(primitive[j]) for i, j in pair_ij]
        super().__init__(gm, [(i, n_s + p) for i in range(n_s) for p in range(n_p)], keys, cheap,
                         pair_ij)
        self.objects = [gm.geometryObjects[n_s + p] for p in range(n_p)]
        # per pair (shape, obstacle, joint of the shape, shape * n_o + obstacle)
        jid = geometry.joint_ids
        self.sides = np.array([(i, j, jid[i], i * n_o + j) for i, j in pair_ij],
                              dtype=np.int64).reshape(-1, 4)
        self.versions = [o.version for o in self.obstacles]

    def _place(self) -> None:
        versions = self.versions
        for p, o in enumerate(self.obstacles):
            if o.version != versions[p]:  # moved: rewrite its placement
                versions[p] = o.version
                self.objects[p].placement = pin.SE3(o.rotation, o.position)
