"""The per-pair coal loop: one coal call from Python per pair, with the coal
functor and result object of each pair built once and reused.

Used for octree pairs (point clouds with ``method="octree"``, and the robot
shapes a KD-tree cloud cannot query exactly) and for every pair when the
pinocchio narrow phase cannot take the geometry
(:func:`~taskqp.geometry.narrow_phase.pinocchio_supports`). Coal pitfalls
handled here (see :mod:`taskqp.geometry.distance`): octree pairs are called
octree first and their witness order checked (:func:`check_octree_order`);
every reused result is ``clear()``-ed before its call.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import coal
import numpy as np

from taskqp.geometry.narrow_phase import Batch, CoalBatch
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.shapes import Obstacle

log = logging.getLogger("taskqp.geometry.distance")

__all__ = ["CoalLoop", "PairCache", "check_octree_order"]

_Z3 = np.zeros((0, 3))


class PairCache:
    """A coal functor and result object kept for one shape–obstacle pair."""

    __slots__ = ("functor", "key", "octree_first", "result")

    key: tuple[int, int]

    def __init__(self, key: tuple[int, int], functor: Any, octree_first: bool) -> None:
        self.key = key
        self.functor = functor
        self.result = coal.DistanceResult()
        self.octree_first = octree_first


class CoalLoop:
    """Coal functors of the robot-shape × obstacle pairs, built on first use.

    ``request`` is the coal DistanceRequest of every call (signed distances).
    """

    def __init__(self, geometry: RobotGeometry, request: coal.DistanceRequest) -> None:
        self.geometry = geometry
        self.request = request
        self._cache: dict[int, tuple[Any, list[PairCache | None], Any, bool]] = {}

    def clear(self) -> None:
        """Forget every functor (the obstacle list or the shapes changed)."""
        self._cache.clear()

    def _table(self, j: int, obstacle: Obstacle, obstacle_geometry: Any, octree: bool
               ) -> list[PairCache | None]:
        """Per-shape coal functors of obstacle ``j`` (rebuilt when either side's
        coal geometry changes)."""
        key = (self.geometry.version, obstacle.geometry_version, id(obstacle_geometry))
        entry = self._cache.get(j)
        if entry is None or entry[0] != key:
            entry = (key, [None] * len(self.geometry), obstacle_geometry, octree)
            self._cache[j] = entry
        return entry[1]

    def _functor(self, i: int, j: int) -> PairCache:
        _, table, ogeom, octree = self._cache[j]
        g = self.geometry[i].geometry
        functor = coal.ComputeDistance(ogeom, g) if octree else coal.ComputeDistance(g, ogeom)
        pc = PairCache((i, j), functor, octree)
        table[i] = pc
        return pc

    def run(self, ii: np.ndarray, jj: np.ndarray, obstacles: list[Obstacle],
            octree_geoms: dict[int, Any], prim: list[bool], prim_o: np.ndarray, gkey: list[int],
            rho0: float, hz: float) -> CoalBatch:
        """Exact coal distances of the pairs (shape ``ii[k]``, obstacle ``jj[k]``,
        obstacle-major), one coal call from Python each: octree pairs (octree
        geometry ``octree_geoms[j]``), and every pair when the pinocchio narrow
        phase is unavailable. ``prim``/``prim_o``: primitive shapes/obstacles
        (their pairs are culled on their exact distance beyond ``hz``);
        ``gkey``: group of each shape."""
        req = self.request
        transform = self.geometry.transform
        lb = math.inf
        dl: list[float] = []
        cd: list[float] = []
        cs: list[int] = []
        co: list[int] = []
        p1: list[np.ndarray] = []
        p2: list[np.ndarray] = []
        nl: list[np.ndarray] = []
        oct_rows: list[int] = []
        j_prev = -1
        table: list[PairCache | None] = []
        tf_o = None
        octree = False
        for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
            if j != j_prev:
                obs = obstacles[j]
                octree = j in octree_geoms
                table = self._table(j, obs, octree_geoms[j] if octree else obs.geometry,
                                    octree)
                tf_o = obs.transform
                j_prev = j
            entry = table[i] or self._functor(i, j)
            res = entry.result
            # a reused result keeps its min_distance, and coal's octree and BVH
            # traversals prune against it: without clear() they return stale values
            res.clear()
            if octree:  # (octree, shape): point 1 on the cloud, normal cloud -> shape
                dk = entry.functor(tf_o, transform(i), req, res)
                dl.append(dk)
                if not -math.inf < dk <= rho0:  # witness points only where they are used
                    continue
                oct_rows.append(len(cd))
                p2.append(res.getNearestPoint1())
                p1.append(res.getNearestPoint2())
                nl.append(res.normal)
            else:  # (shape, obstacle): normal robot -> obstacle
                dk = entry.functor(transform(i), tf_o, req, res)
                if dk > hz and prim[i] and prim_o[j]:  # as pinocchio's: culled on its distance
                    lb = min(lb, dk)
                    continue
                dl.append(dk)
                if not -math.inf < dk <= rho0:
                    continue
                p1.append(res.getNearestPoint1())
                p2.append(res.getNearestPoint2())
                nl.append(-res.normal)
            cd.append(dk)
            cs.append(i)
            co.append(j)
        best = Batch.group(cd, cs, co, gkey, len(obstacles), rho0)
        if not cd:
            batch = CoalBatch(dl, best, _Z3, _Z3, _Z3)
        else:
            pr, po, nc = np.array(p1), np.array(p2), np.array(nl)
            if oct_rows:
                check_octree_order(self.geometry, np.array(cs), np.array(oct_rows), pr, po, nc)
            batch = CoalBatch(dl, best, pr, po, nc)
        batch.lb, batch.pairs = lb, ii.size
        return batch


def check_octree_order(geom: RobotGeometry, ii: np.ndarray, rows: np.ndarray, pr: np.ndarray,
                       po: np.ndarray, nc: np.ndarray) -> None:
    """Swap witness points (and flip the normal) of octree rows whose robot witness
    lies outside the robot shape's bounding box while the cloud's lies inside."""
    idx = ii[rows]
    R, t = geom.R[idx], geom.t[idx]
    lr = np.einsum("nji,nj->ni", R, pr[rows] - t)  # R^T (p - t)
    lo_ = np.einsum("nji,nj->ni", R, po[rows] - t)
    shapes = geom.shapes_view
    lo = np.array([shapes[i].aabb[0] for i in idx.tolist()]) - 1e-6
    hi = np.array([shapes[i].aabb[1] for i in idx.tolist()]) + 1e-6
    in_r = np.all((lr >= lo) & (lr <= hi), axis=1)
    in_o = np.all((lo_ >= lo) & (lo_ <= hi), axis=1)
    swap = rows[~in_r & in_o]
    if swap.size:
        log.warning("coal octree witness points came back in (shape, octree) order for %d "
                    "pair(s); swapped", int(swap.size))
        tmp = pr[swap].copy()
        pr[swap] = po[swap]
        po[swap] = tmp
        nc[swap] *= -1.0
