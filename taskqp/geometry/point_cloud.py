"""Point-cloud obstacles, e.g. one depth-sensor frame, with a lazily rebuilt
spatial index (scipy KD-tree or coal octree).

A point cloud's points may be replaced every cycle
(:meth:`PointCloud.set_points`): only its spatial index is rebuilt, lazily,
from the points that can matter (see :class:`PointCloud`).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Literal

import coal
import numpy as np
from scipy.spatial import cKDTree

from taskqp.errors import ObstacleError
from taskqp.geometry.checks import checked, positive, translated
from taskqp.geometry.shapes import IDENTITY_QUATERNION, Obstacle
from taskqp.validation import MAX_EXTENT, as_float, as_points

log = logging.getLogger("taskqp.geometry.obstacles")

__all__ = ["CloudMethod", "PointCloud", "Region"]

CloudMethod = Literal["kdtree", "octree"]

#: Cells an octree addresses on each side of its origin (octomap: 16 levels, 2¹⁵ a side),
#: less a margin for the cells the points fall into.
OCTREE_CELLS = 32000.0
Region = tuple[np.ndarray, np.ndarray]  # (lo, hi): (3,) each, or (m, 3) for m boxes


def _inside(cols: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mask of the points inside the box [lo, hi]; ``cols`` (3, N) holds the
    coordinates column by column (contiguous: ~4x faster than testing the
    strided columns of an (N, 3) array)."""
    x, y, z = cols
    m: np.ndarray = x >= lo[0]
    m &= x <= hi[0]
    m &= y >= lo[1]
    m &= y <= hi[1]
    m &= z >= lo[2]
    m &= z <= hi[2]
    return m


#: Largest KD-tree leaf size accepted (points per leaf; scipy's default is 16).
MAX_LEAFSIZE = 1 << 20


def _leafsize(value: Any) -> int:
    """``leafsize`` as an integer in 1..MAX_LEAFSIZE, or ObstacleError (scipy refuses
    a leaf size < 1 only when the first distance query builds the tree)."""
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    if isinstance(value, float | np.floating) and math.isfinite(value) and value == int(value):
        ok = True
    if not ok or not 1 <= int(value) <= MAX_LEAFSIZE:
        raise ObstacleError(f"PointCloud: leafsize must be an integer from 1 to {MAX_LEAFSIZE} "
                            f"(points per KD-tree leaf), got {value!r}")
    return int(value)


class PointCloud(Obstacle):
    """A point cloud obstacle, e.g. one depth-sensor frame: ``points`` (N, 3), m,
    in the cloud's frame (``position``/``quaternion`` place that frame; default
    the world frame).

    Distance method (``method``):

    * ``"kdtree"`` (default): a scipy ``cKDTree`` over the points. Capsule and
      sphere robot parts are queried *exactly* against the points themselves
      (distance to a point minus the part's radius) by
      :mod:`taskqp.geometry.distance`; other robot shapes (boxes, cylinders, meshes) use
      a coal octree of the same points, built on first need.
    * ``"octree"``: a coal ``OcTree`` with cells of ``resolution`` (m); every
      robot shape is queried through coal. Points become occupied cubes, so
      distances are to cube faces: up to ``resolution·√3`` less than to the
      points themselves.

    Replacing the points every cycle (:meth:`set_points`) only marks the
    index stale. It is rebuilt lazily at the next distance query and, after a
    ``set_points``, only from the points inside the box the query needs (the
    union of one box per robot capsule, grown by the query horizon and by
    ``crop_margin``, m, see :mod:`taskqp.geometry.distance`); a later query whose box is not covered
    rebuilds it from all points (a cloud that stays put pays that once).
    Moving the cloud (:meth:`set_pose`) rebuilds nothing.
    ``index_info`` reports the index kind, build count and the last build's
    time (``last_build_ms``, of which ``last_crop_ms`` selecting the points)
    and size.

    Invalid input: ``on_invalid="raise"`` (default) raises ObstacleError for
    NaN/inf points or an empty cloud; ``on_invalid="drop"`` drops non-finite
    rows and accepts an empty cloud, which then contributes no avoidance point
    and an infinite clearance (a warning is logged whenever points are dropped
    or the cloud becomes empty, and ``dropped``/``is_empty`` report it).
    """

    kind = "point_cloud"

    def __init__(
        self,
        points: Any,
        resolution: float = 0.05,
        *,
        position: Any = (0.0, 0.0, 0.0),
        quaternion: Any = IDENTITY_QUATERNION,
        method: CloudMethod = "kdtree",
        on_invalid: Literal["raise", "drop"] = "raise",
        leafsize: int = 16,
        crop_margin: float = 0.3,
        name: str | None = None,
    ) -> None:
        if method not in ("kdtree", "octree"):
            raise ObstacleError(f"PointCloud: method must be 'kdtree' or 'octree', got {method!r}")
        if on_invalid not in ("raise", "drop"):
            raise ObstacleError(
                f"PointCloud: on_invalid must be 'raise' or 'drop', got {on_invalid!r}")
        self.resolution = positive("PointCloud", "resolution", resolution)
        self.method: CloudMethod = method
        self.on_invalid = on_invalid
        self.leafsize = _leafsize(leafsize)
        self.dropped = 0
        self._points = np.zeros((0, 3))
        self.crop_margin = checked("PointCloud", as_float, "crop_margin", crop_margin, minimum=0.0)
        self._tree: cKDTree | None = None
        self._tree_valid = False
        self._octree_valid = False
        self._warned_resolution = False
        self._tree_points = np.zeros((0, 3))
        self._tree_box: Region | None = None
        self._octree: Any = None
        self._octree_box: Region | None = None
        self._replaced = False
        self.builds = 0
        self.last_build_ms = 0.0  # crop + build, ms
        self.last_crop_ms = 0.0
        self.last_build_points = 0
        self._was_empty = False
        super().__init__(None, position, quaternion, bound_center=np.zeros(3),
                         bound_radius=-math.inf, name=name)
        self.points_version = 0
        self._store(points, "points")
        self._replaced = False

    # ------------------------------------------------------------ points
    def _store(self, points: Any, arg: str) -> None:
        # a private copy: the KD-tree indexes this array without copying it
        P = translated(self.name, as_points, arg, points)
        bad = 0
        lo = hi = np.zeros(3)
        if P.shape[0]:
            # per-column reductions (a reduction over axis 0 of an (N, 3) array
            # is ~10x slower); NaN propagates, so one test covers NaN, inf and range
            lo = np.array([P[:, 0].min(), P[:, 1].min(), P[:, 2].min()])
            hi = np.array([P[:, 0].max(), P[:, 1].max(), P[:, 2].max()])
            if not (lo.min() >= -MAX_EXTENT and hi.max() <= MAX_EXTENT):
                valid = (np.abs(P) <= MAX_EXTENT).all(axis=1)  # False for NaN
                bad = int(P.shape[0] - np.count_nonzero(valid))
        if bad:
            if self.on_invalid == "raise":
                raise ObstacleError(
                    f"{self.name}: {arg} has {bad} point(s) with NaN, inf or out-of-range "
                    f"(beyond ±{MAX_EXTENT:g} m) coordinates (pass on_invalid='drop' to drop "
                    "them)")
            log.warning("%s: dropped %d point(s) with NaN/inf/out-of-range coordinates of %d",
                        self.name, bad, P.shape[0])
            P = np.ascontiguousarray(P[valid])
            if P.shape[0]:
                lo = np.array([P[:, 0].min(), P[:, 1].min(), P[:, 2].min()])
                hi = np.array([P[:, 0].max(), P[:, 1].max(), P[:, 2].max()])
        self.dropped = bad
        if P.shape[0] == 0:
            if self.on_invalid == "raise":
                raise ObstacleError(f"{self.name}: {arg} is empty (0 points); pass "
                                    "on_invalid='drop' to accept empty clouds")
            if not self._was_empty:
                log.warning("%s: the point cloud is empty; it contributes no avoidance point",
                            self.name)
            self._was_empty = True
        else:
            self._was_empty = False
        self._points = P
        if P.shape[0]:  # the sphere around the box encloses every point
            c, r = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
        else:
            c, r = np.zeros(3), -math.inf
        self._bound_center, self._bound_radius = c, r
        self._tree = None
        self._tree_box = None
        self._tree_valid = False
        self._octree = None
        self._octree_box = None
        self._octree_valid = False
        self._geometry = None
        self._replaced = True
        self.geometry_version += 1
        self.version += 1
        self.points_version += 1  # counts set_points calls (ObstacleAvoidance's max_age)

    def set_points(self, points: Any) -> None:
        """Replace the points (N, 3), m, in the cloud's frame.

        Costs one finiteness check and a bounding box (O(N)); the spatial index
        is rebuilt lazily at the next query, from the needed region only.
        """
        self._store(points, "points")

    @property
    def points(self) -> np.ndarray:
        """The points (N, 3) in the cloud's frame (read-only view)."""
        v = self._points.view()
        v.flags.writeable = False
        return v

    @property
    def size(self) -> int:
        return int(self._points.shape[0])

    @property
    def is_empty(self) -> bool:
        return self._points.shape[0] == 0

    def world_points(self) -> np.ndarray:
        """The points in the world frame (N, 3), m (a new array)."""
        return self._points @ self._R.T + self._p

    @property
    def index_info(self) -> dict[str, Any]:
        """Which spatial index is in use and what building it cost."""
        return {
            "method": self.method,
            "index": "scipy cKDTree (exact point distances)" if self.method == "kdtree"
            else f"coal OcTree (cells {self.resolution:g} m)",
            "builds": self.builds,
            "last_build_ms": self.last_build_ms,
            "last_crop_ms": self.last_crop_ms,
            "last_build_points": self.last_build_points,
            "cropped": (self._tree_box if self.method == "kdtree" else self._octree_box)
            is not None,
        }

    # ------------------------------------------------------------ indices
    def _crop(self, region: Region | None) -> tuple[np.ndarray, Region | None]:
        """Points inside any box of ``region`` (cloud frame, grown by
        ``crop_margin``) when the cloud was just replaced; else all points."""
        P = self._points
        if region is None or not self._replaced:
            return P, None
        lo = np.atleast_2d(region[0]) - self.crop_margin
        hi = np.atleast_2d(region[1]) + self.crop_margin
        cols = np.ascontiguousarray(P.T)
        idx = np.flatnonzero(_inside(cols, lo.min(axis=0), hi.max(axis=0)))  # union box
        if lo.shape[0] > 1 and idx.size:
            sub = cols.take(idx, axis=1)  # contiguous (3, n)
            keep = _inside(sub, lo[0], hi[0])
            for k in range(1, lo.shape[0]):
                keep |= _inside(sub, lo[k], hi[k])
            idx = idx[keep]
        return P.take(idx, axis=0), (lo, hi)

    @staticmethod
    def _covers(have: Region | None, need: Region | None) -> bool:
        """True when every box of ``need`` lies inside the matching box of ``have``."""
        if have is None:
            return True
        if need is None:
            return False
        nlo, nhi = np.atleast_2d(need[0]), np.atleast_2d(need[1])
        hlo, hhi = have
        if nlo.shape != hlo.shape:
            return False
        return bool(np.all(nlo >= hlo) and np.all(nhi <= hhi))

    def kdtree(self, box: Region | None = None) -> tuple[cKDTree | None, np.ndarray]:
        """The KD-tree covering ``box`` and the points it indexes; ``(None,
        empty)`` when no point lies in the region.

        ``box`` is ``(lo, hi)`` in the cloud frame, each (3,) for one box or
        (m, 3) for a union of m boxes (one per robot capsule); None = all points.
        """
        if self._tree_valid and self._covers(self._tree_box, box):
            return self._tree, self._tree_points
        if self._tree_valid:  # a cropped tree no longer covers the need: use all points
            self._replaced = False
        t0 = time.perf_counter()
        P, tree_box = self._crop(box)
        self.last_crop_ms = (time.perf_counter() - t0) * 1e3
        self._tree_points = P
        self._tree = cKDTree(P, leafsize=self.leafsize, balanced_tree=False,
                             compact_nodes=False, copy_data=False) if P.shape[0] else None
        self._tree_box = tree_box
        self._tree_valid = True
        self._note_build(t0, P.shape[0])
        return self._tree, self._tree_points

    def octree(self, box: Region | None = None) -> Any:
        """The coal OcTree (cells of ``resolution``) covering ``box`` (cloud
        frame; None = all points), or None when no point lies in the region."""
        if self._octree_valid and self._covers(self._octree_box, box):
            return self._octree
        if self._octree_valid:
            self._replaced = False
        t0 = time.perf_counter()
        P, oct_box = self._crop(box)
        self.last_crop_ms = (time.perf_counter() - t0) * 1e3
        self._octree = coal.makeOctree(P, self._octree_resolution(P)) if P.shape[0] else None
        self._octree_box = oct_box
        self._octree_valid = True
        self._geometry = self._octree
        self.geometry_version += 1
        self._note_build(t0, P.shape[0])
        return self._octree

    def _octree_resolution(self, P: np.ndarray) -> float:
        """The cell size (m) to build ``P``'s octree with: ``resolution``, or coarser when a
        point lies beyond the octree's reach.

        coal's octree (octomap, 16 levels) addresses ±32768 cells about the origin;
        a point beyond ``32768·resolution`` crashes the process in the distance query
        (a 1e-4 m resolution reaches 3.3 m). Cells are then grown until every point
        fits — distances only get smaller, the safe side — with one warning.
        """
        reach = float(np.abs(P).max())
        if reach < OCTREE_CELLS * self.resolution:
            return self.resolution
        coarse = reach / OCTREE_CELLS * 1.001
        if not self._warned_resolution:
            log.warning("%s: octree resolution %g m cannot index points %.3g m from the "
                        "cloud frame's origin; cells of %.3g m are used instead", self.name,
                        self.resolution, reach, coarse)
            self._warned_resolution = True
        return coarse

    def _note_build(self, t0: float, n: int) -> None:
        self.builds += 1
        self.last_build_ms = (time.perf_counter() - t0) * 1e3
        self.last_build_points = int(n)
