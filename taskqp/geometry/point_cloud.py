"""Point-cloud obstacles, e.g. one depth-sensor frame, with a lazily built
spatial index (a voxel grid for exact point distances, or a coal octree).

A point cloud's points may be replaced every cycle
(:meth:`PointCloud.set_points`): that costs a copy and one validation pass (the
bounding boxes of runs of consecutive points), and the next distance query
scans the new points once for the cells near the robot, skipping the runs whose
box misses the marked cells (see :mod:`taskqp.geometry.cloud_grid`); points
queried again are indexed. With numba installed (``taskqp[fast]``) the copy, the
validation and the boxes are one compiled pass, and so are the scan and the nearest
point of each segment (:mod:`taskqp.geometry.cloud_kernels`; same results, the
distances within rounding of the numpy path's).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from typing import Any, Literal

import coal
import numpy as np
from scipy.spatial import cKDTree

from taskqp.errors import ObstacleError
from taskqp.geometry.checks import checked, positive, translated
from taskqp.geometry.cloud_grid import (
    BOUND_BLOCK,
    DEDUP_MIN,
    REFINE_MIN,
    CellIndex,
    Lattice,
    MarkPlan,
    Marks,
    Shell,
    bit_pairs,
    block_bounds,
    block_runs,
    max_move2,
    nearest_on_segments,
    nearest_pairs,
    refine,
    same_reach,
    unique_rows,
    within_reach,
)
from taskqp.geometry.cloud_kdtree import KD_MIN, AxisSamples, kd_nearest
from taskqp.geometry.cloud_kernels import Kernels, kernels
from taskqp.geometry.shapes import IDENTITY_QUATERNION, Obstacle
from taskqp.validation import MAX_EXTENT, as_float, as_points

log = logging.getLogger("taskqp.geometry.obstacles")

__all__ = ["SCANS_BEFORE_INDEX", "CloudMethod", "PointCloud", "Region"]

CloudMethod = Literal["kdtree", "octree"]

#: Cells an octree addresses on each side of its origin (octomap: 16 levels, 2¹⁵ a side),
#: less a margin for the cells the points fall into.
OCTREE_CELLS = 32000.0
#: Exact queries of the same points answered by a scan before the points are indexed.
SCANS_BEFORE_INDEX = 8
#: A segment box covering more cells than this makes a query take every point as a candidate.
MAX_MARKED = 1 << 20
#: Cells are marked for the reach plus this many cells, and the marks are kept while the
#: robot's segments move less than that.
MARGIN = 0.3
#: A cloud that stays put answers from a shell of points while the segments move less than
#: this many cells (see :class:`~taskqp.geometry.cloud_grid.Shell`); less than MARGIN.
SHELL = 0.1
#: A query the shell answers marks the cells anew once the segments moved more than this
#: fraction of the room the marks leave for the next shell (MARGIN - SHELL cells); the rest
#: lets the old marks serve a shell taken before the new marks' points are gathered (a
#: quarter of 0.2 cells: three cycles of the drill boom's motion in its benchmark).
AHEAD = 0.75
#: Marks taken ahead are found in one such query, marked in the next and their points
#: gathered in the one after (their cost on three cycles) when the last marks lasted at
#: least this many queries; taken more often, they are marked at once (three mid-cost
#: cycles that often would raise the median cycle).
SPLIT_MARKS = 10
#: A scan first keeps the points of the blocks (runs of BOUND_BLOCK consecutive points)
#: whose bounding box meets the marked cells' box, or else the points in their slab along
#: one axis, when that keeps at most this fraction of them; otherwise it tries again after
#: CULL_RETRY scans. Clouds of fewer than BLOCKS_MIN blocks get no block boxes.
CULL_KEEP = 0.5
BLOCKS_MIN = 8
#: Most stretches of consecutive blocks a scan keys in place (more are gathered first);
#: stretches at most RUN_GAP blocks apart are keyed as one, with the blocks between (a
#: part's few numpy calls cost about what keying that many points does).
MAX_RUNS = 8
RUN_GAP = 2
CULL_RETRY = 16
#: Most (point, segment) pairs evaluated one by one; more go through matrix products, and
#: so do pairs covering more than DENSE_PAIRS of the candidates per segment (a pair costs
#: ~2.5 times one entry of the matrix products here).
MAX_PAIRS = 1 << 17
DENSE_PAIRS = 0.4
#: A scan searches each segment within its last nearest distance plus this many cells.
TIGHT = 0.5
#: References to a spare points buffer when only the cloud holds it (its attribute, the
#: local name and ``sys.getrefcount``'s argument): more means a view or a caller holds it.
_SPARE_REFS = 3
#: Whether that count is exact: CPython up to 3.13 with the GIL. Python 3.14 borrows
#: references on the stack and free-threaded builds defer counts, so a low count would
#: not prove the buffer unheld there: the spare is then never reused (a new array each
#: time, as before the reuse).
_REFCOUNT_EXACT = (sys.implementation.name == "cpython" and sys.version_info < (3, 14)
                   and bool(getattr(sys, "_is_gil_enabled", lambda: True)()))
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


#: Largest leaf size accepted (points per leaf).
MAX_LEAFSIZE = 1 << 20


def _leafsize(value: Any) -> int:
    """``leafsize`` as an integer in 1..MAX_LEAFSIZE, or ObstacleError."""
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    if isinstance(value, float | np.floating) and math.isfinite(value) and value == int(value):
        ok = True
    if not ok or not 1 <= int(value) <= MAX_LEAFSIZE:
        raise ObstacleError(f"PointCloud: leafsize must be an integer from 1 to {MAX_LEAFSIZE} "
                            f"(points per KD-tree leaf), got {value!r}")
    return int(value)


def _origin_rows(P: np.ndarray) -> np.ndarray:
    """Mask of the rows of ``P`` (n, 3) exactly at (0, 0, 0)."""
    m: np.ndarray = P[:, 0] == 0.0
    if m.any():
        m &= P[:, 1] == 0.0
        m &= P[:, 2] == 0.0
    return m


class PointCloud(Obstacle):
    """A point cloud obstacle, e.g. one depth-sensor frame: ``points`` (N, 3), m,
    in the cloud's frame (``position``/``quaternion`` place that frame; default
    the world frame).

    Distance method (``method``):

    * ``"kdtree"`` (default; the name is historical): *exact* point
      distances. Capsule and sphere robot parts are queried against the points
      themselves (distance to a point minus the part's radius) through a voxel
      grid (:mod:`taskqp.geometry.cloud_grid`); other robot shapes (boxes,
      cylinders, meshes) use a coal octree of the same points, built on first
      need.
    * ``"octree"``: a coal ``OcTree`` with cells of ``resolution`` (m); every
      robot shape is queried through coal. Points become occupied cubes, so
      distances are to cube faces: up to ``resolution·√3`` less than to the
      points themselves.

    Replacing the points every cycle (:meth:`set_points`) costs a copy and one
    validation pass, which also bounds every run of
    :data:`~taskqp.geometry.cloud_grid.BOUND_BLOCK` consecutive points by a box (a
    sensor lists its points in scan order, so most runs lie far from the robot). The
    next exact query scans the new points once: the runs whose box meets the marked
    cells' box (or, for points in no useful order, those in their slab along one axis)
    get a cell key per point, and a table lookup keeps those in the cells near the robot;
    after :data:`SCANS_BEFORE_INDEX` queries of the same points they are sorted
    by cell once, and later queries read only the cells near the robot. The
    octree is rebuilt lazily, after a ``set_points`` only from the points
    inside the box the query needs (grown by ``crop_margin``, m); a later query
    whose box is not covered rebuilds it from all points. Moving the cloud
    (:meth:`set_pose`) rebuilds nothing. ``index_info`` reports what the index
    cost.

    Rules for degenerate points (exact distances and octree alike):

    * identical points are one obstacle point: the cell index keeps one copy
      of each, and a scan with more than :data:`~taskqp.geometry.cloud_grid.DEDUP_MIN`
      candidates deduplicates them (distances are unchanged; 10⁶ copies of a
      point cost what one does once indexed);
    * ``drop_origin=True`` (default): a point *exactly* at the origin of the
      cloud frame — zero range, how depth sensors report an invalid pixel — is
      not an obstacle point (a warning is logged once per cloud); pass
      ``drop_origin=False`` for a cloud whose frame origin can hold a real point.

    Invalid input: ``on_invalid="raise"`` (default) raises ObstacleError for
    NaN/inf points or an empty cloud; ``on_invalid="drop"`` drops non-finite
    rows and accepts an empty cloud, which then contributes no avoidance point
    and an infinite clearance (a warning is logged whenever points are dropped
    or the cloud becomes empty, and ``dropped``/``is_empty`` report it).
    ``leafsize`` (points per leaf, validated) is the leaf size of the KD-tree
    a cloud that stays put gets when many of its points lie near the robot.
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
        drop_origin: bool = True,
        name: str | None = None,
    ) -> None:
        if method not in ("kdtree", "octree"):
            raise ObstacleError(f"PointCloud: method must be 'kdtree' or 'octree', got {method!r}")
        if on_invalid not in ("raise", "drop"):
            raise ObstacleError(
                f"PointCloud: on_invalid must be 'raise' or 'drop', got {on_invalid!r}")
        if not isinstance(drop_origin, bool | np.bool_):
            raise ObstacleError(f"PointCloud: drop_origin must be True or False, got "
                                f"{drop_origin!r}")
        self.resolution = positive("PointCloud", "resolution", resolution)
        self.method: CloudMethod = method
        self.on_invalid = on_invalid
        self.leafsize = _leafsize(leafsize)
        self.drop_origin = bool(drop_origin)
        self.dropped = 0
        # the compiled passes (numba), chosen once per process, or None: the numpy path
        self._kern: Kernels | None = kernels()
        # the points column by column (3, N), C-contiguous (contiguous coordinates: ~4x
        # faster to test than the strided columns of an (N, 3) array), and as (N, 3)
        self._cols = np.zeros((3, 0))
        self._points = self._cols.T
        self._blocks: tuple[np.ndarray, np.ndarray] | None = None  # see block_bounds
        self._spare: np.ndarray | None = None
        self._lo = self._hi = 0.0
        self.crop_margin = checked("PointCloud", as_float, "crop_margin", crop_margin, minimum=0.0)
        self._octree_valid = False
        self._warned_resolution = False
        self._warned_origin = False
        self._octree: Any = None
        self._octree_box: Region | None = None
        self._replaced = False
        self._lattice: Lattice | None = None
        self._marks: Marks | None = None
        self._plan: MarkPlan | None = None  # marks found ahead, committed a query later
        self._gather_next = False  # marks committed ahead: their points gathered a query later
        # the pairs and segments last found for a set of candidate bits (see _pairs_of)
        self._pairs_seen: tuple[np.ndarray, int, Any, np.ndarray] | None = None
        self._queries = 0  # exact queries answered (nearest calls)
        self._marked_at = 0  # the query that last took marks
        self._index: CellIndex | None = None
        self._gathered: tuple[int, np.ndarray, np.ndarray] | None = None
        # the points gathered for the marks a commit ahead replaced, kept until the new
        # marks' points are gathered: (their ends, margin, reach, reach bytes, X, bits)
        self._held: tuple[np.ndarray, float, np.ndarray, bytes, np.ndarray, np.ndarray] | \
            None = None
        self._shell: Shell | None = None
        self._tree: cKDTree | None = None
        self._tree_of: CellIndex | None = None
        self._prev_axis = np.zeros(0)
        self.shell_hits = 0
        self.widened = 0
        self._scans = 0
        self._buf = np.zeros((3, 0))
        self._kbuf = np.zeros(0)
        self._ibuf = np.zeros(0, dtype=np.intp)
        self._obuf = np.zeros(0, dtype=np.uint8)  # the scan kernel's bits
        self._cull_wait = 0  # scans left before the slab cull is tried again
        self.builds = 0
        self.scans = 0
        self.last_build_ms = 0.0  # crop + build, ms
        self.last_crop_ms = 0.0
        self.last_build_points = 0
        self.last_candidates = 0
        self.duplicates_removed = 0
        self.origin_points = 0
        self._last_scanned = False
        self._was_empty = False
        super().__init__(None, position, quaternion, bound_center=np.zeros(3),
                         bound_radius=-math.inf, name=name)
        self.points_version = 0
        self._store(points, "points")
        self._replaced = False

    # ------------------------------------------------------------ points
    def _copy_in(self, points: Any, arg: str
                 ) -> tuple[np.ndarray, float, float, tuple[np.ndarray, np.ndarray] | None]:
        """``points`` as a private C-contiguous float64 copy, column by column (3, N),
        with :meth:`_bounds`: written into the array of the points replaced before the
        last ones when nothing outside holds it (a scanner's frames then reuse two
        buffers instead of mapping fresh memory each cycle), else a new array."""
        spare = self._spare
        reuse = isinstance(points, np.ndarray) and points.dtype.kind in "fiu" and \
            points.ndim == 2 and points.shape[1] == 3 and spare is not None and \
            spare.shape == points.shape[::-1] and points.shape[0] and _REFCOUNT_EXACT and \
            sys.getrefcount(spare) <= _SPARE_REFS
        kern = self._kern
        if kern is not None and isinstance(points, np.ndarray) and points.dtype == np.float64 \
                and points.ndim == 2 and points.shape[1] == 3 and points.shape[0]:
            # one pass: the copy, the blocks' boxes and the validation (cloud_kernels)
            if reuse:
                self._spare = None
            C, blo, bhi, lo, hi, bad = kern.store_columns(points, BOUND_BLOCK, MAX_EXTENT,
                                                          spare if reuse else None)
            if bad:  # _store finds and handles the invalid points (the numpy path's way)
                return C, math.nan, math.nan, None
            return C, lo, hi, (blo, bhi) if C.shape[1] >= BLOCKS_MIN * BOUND_BLOCK else None
        if reuse:
            assert spare is not None
            self._spare = None
            # written through the transposed view: read in the points' order (twice as
            # fast here as reading them column by column)
            np.copyto(spare.T, points, casting="unsafe")
            return spare, *self._bounds(spare)
        if isinstance(points, np.ndarray) and points.dtype.kind in "fiu" and \
                points.ndim == 2 and points.shape[1] == 3:
            C = np.empty(points.shape[::-1])
            C.T[...] = points
        else:
            C = np.ascontiguousarray(translated(self.name, as_points, arg, points).T)
        return (C, *self._bounds(C)) if C.shape[1] else (C, 0.0, 0.0, None)

    def _store(self, points: Any, arg: str) -> None:
        # a private copy: the index refers to this array without copying it; NaN
        # propagates through min and max, so one test covers NaN, inf and range
        C, lo, hi, blocks = self._copy_in(points, arg)
        bad = 0
        if C.shape[1] and not (lo >= -MAX_EXTENT and hi <= MAX_EXTENT):
            valid = (np.abs(C) <= MAX_EXTENT).all(axis=0)  # False for NaN
            bad = int(C.shape[1] - np.count_nonzero(valid))
        if bad:
            if self.on_invalid == "raise":
                raise ObstacleError(
                    f"{self.name}: {arg} has {bad} point(s) with NaN, inf or out-of-range "
                    f"(beyond ±{MAX_EXTENT:g} m) coordinates (pass on_invalid='drop' to drop "
                    "them)")
            log.warning("%s: dropped %d point(s) with NaN/inf/out-of-range coordinates of %d",
                        self.name, bad, C.shape[1])
            C = np.ascontiguousarray(C[:, valid])
            lo, hi, blocks = self._bounds(C) if C.shape[1] else (0.0, 0.0, None)
        self.dropped = bad
        if C.shape[1] == 0:
            if self.on_invalid == "raise":
                raise ObstacleError(f"{self.name}: {arg} is empty (0 points); pass "
                                    "on_invalid='drop' to accept empty clouds")
            if not self._was_empty:
                log.warning("%s: the point cloud is empty; it contributes no avoidance point",
                            self.name)
            self._was_empty = True
        else:
            self._was_empty = False
        if self._cols is not C and self._cols.shape[1]:
            self._spare = self._cols  # reused by a later set_points if nobody holds it
        self._cols = C
        self._points = C.T  # the only view of the columns the cloud keeps
        self._blocks = blocks
        self._lo, self._hi = lo, hi
        if C.shape[1]:  # the sphere around the cube [lo, hi]³ encloses every point
            c = np.full(3, 0.5 * (lo + hi))
            r = 0.5 * math.sqrt(3.0) * (hi - lo)
        else:
            c, r = np.zeros(3), -math.inf
        self._bound_center, self._bound_radius = c, r
        self._index = None  # the lattice and its marks stay while new points fit in it
        self._gathered = None
        self._held = None
        self._shell = None
        self._scans = 0
        self._octree = None
        self._octree_box = None
        self._octree_valid = False
        self._geometry = None
        self._replaced = True
        self.geometry_version += 1
        self.version += 1
        self.points_version += 1  # counts set_points calls (ObstacleAvoidance's max_age)

    @staticmethod
    def _bounds(C: np.ndarray) -> tuple[float, float, tuple[np.ndarray, np.ndarray] | None]:
        """Least and greatest coordinate of the points ``C`` (3, N ≥ 1) (NaN if any is
        NaN), and the boxes of their blocks (None for fewer than BLOCKS_MIN blocks: the
        blocks' boxes give the bounds at about the cost of whole-array reductions)."""
        if C.shape[1] < BLOCKS_MIN * BOUND_BLOCK:
            return float(C.min()), float(C.max()), None
        blo, bhi = block_bounds(C, BOUND_BLOCK)
        return float(blo.min()), float(bhi.max()), (blo, bhi)

    def set_points(self, points: Any) -> None:
        """Replace the points (N, 3), m, in the cloud's frame.

        Costs a copy and one validation pass (O(N); the points are kept column by
        column, with the boxes of runs of consecutive points); the next distance query
        scans the points once for those near the robot. The copy goes into the
        buffer of the points replaced before the last ones when nothing outside the
        cloud still refers to it (e.g. a view from :attr:`points`), so a scanner's
        frames of one size cycle through two buffers.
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
            "index": "voxel grid (exact point distances)" if self.method == "kdtree"
            else f"coal OcTree (cells {self.resolution:g} m)",
            "builds": self.builds,
            "scans": self.scans,
            "last_build_ms": self.last_build_ms,
            "last_crop_ms": self.last_crop_ms,
            "last_build_points": self.last_build_points,
            "last_candidates": self.last_candidates,
            "shell_hits": self.shell_hits,
            "widened": self.widened,
            "duplicates_removed": self.duplicates_removed,
            "origin_points_dropped": self.origin_points,
            "cropped": self._last_scanned if self.method == "kdtree"
            else self._octree_box is not None,
        }

    # ------------------------------------------------------ exact distances
    def lattice(self, cell: float) -> Lattice | None:
        """The cube lattice of cells of about ``cell`` (m) over the points' bounds (cloud
        frame), None for an empty cloud; kept while new points fit in it."""
        if self._points.shape[0] == 0:
            return None
        lat = self._lattice
        if lat is None or not lat.fits(self._lo, self._hi, cell):
            lat = Lattice(self._lo, self._hi, cell)
            self._lattice = lat
            self._index = None
            self._marks = None
            self._gathered = None
            self._held = None
        return lat

    def nearest(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, cell: float,
                samples: AxisSamples | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The exact nearest point of each segment A–B ((K, 3) each, cloud frame) that
        has a point within ``reach`` (K,) of its axis: those segments' indices (m,),
        the points (m, 3), their axis distances (m,), m, and the closest points on
        the segments (m, 3); ``cell`` (m) the grid's cell size.

        Indexed points (a cloud that stays put) also keep a :class:`~taskqp.geometry.
        cloud_grid.Shell`, answered alone while the segments move less than its margin;
        with more than :data:`~taskqp.geometry.cloud_kdtree.KD_MIN` of them near the
        segments (and ``samples`` of the segments given) they are searched through a
        KD-tree instead (:func:`~taskqp.geometry.cloud_kdtree.kd_nearest`).
        """
        self._queries += 1
        sh = self._shell
        ends = np.concatenate((A, B))
        got = sh.answer(A, B, reach, ends) if sh is not None else None
        if got is not None:  # (its rows within reach already)
            self.shell_hits += 1
            self._mark_ahead(A, B, reach, ends)
            return got
        reach_l = reach.tolist()
        finite = all(math.isfinite(r) for r in reach_l)
        indexed = self._points.shape[0] != 0 and (
            self._index is not None or self._scans >= SCANS_BEFORE_INDEX
            or not finite)
        tight = reach if indexed else self._tight_reach(reach, cell)
        kern = self._kern
        if indexed and samples is not None and finite and \
                self._near_count(A, B, reach, cell, ends) > KD_MIN:
            # many points near the segments: the tree's search (exact either way;
            # the points are counted from the cell index, not gathered)
            self._shell = None
            self._prev_axis = np.zeros(0)
            assert self._index is not None
            return kd_nearest(self._kd(), self._index.points, A, B, samples)
        while True:
            X, bits = self._candidates(A, B, tight, cell, indexed, finite, ends)
            n = X.shape[0]
            d2: np.ndarray
            pairs: tuple[np.ndarray, np.ndarray] | None = None
            compiled = kern is not None and bits is not None and \
                (not indexed or n <= REFINE_MIN)
            if compiled:
                assert kern is not None and bits is not None
                # one compiled pass over the (point, segment) pairs the bits name, which
                # for indexed points also takes the shell's rows from them
                d2 = np.zeros(0)
                if indexed:
                    assert self._lattice is not None
                    segs, j, d, foot, *rows = kern.nearest_shell(
                        X, bits, A, B, reach, SHELL * self._lattice.cell)
                else:
                    segs, j, d, foot = kern.nearest_bits(X, bits, A, B)
            else:
                pairs, segs = self._pairs_of(bits, n, A.shape[0])
                if pairs is not None:  # one distance per point and segment near it
                    segs, j, d, foot, d2 = nearest_pairs(X, A, B, *pairs)
                else:
                    if n == 0 or segs.size == 0:
                        segs = segs[:0]
                        d, foot, X, d2 = np.zeros(0), np.zeros((0, 3)), X[:0], np.zeros((0, 0))
                    else:
                        if n > REFINE_MIN:  # a dense wall within reach: thin it first
                            assert self._lattice is not None
                            m = SHELL * self._lattice.cell
                            cap = reach[segs] + m if indexed else tight[segs]
                            X = refine(X, A[segs], B[segs], cap, 2.0 * m if indexed else 0.0,
                                       self._lattice.cell, MAX_MARKED)
                        if X.shape[0]:
                            j, d, foot, d2 = nearest_on_segments(X, A[segs], B[segs],
                                                                 squared=indexed)
                        else:
                            segs = segs[:0]
                            d, foot, d2 = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 0))
            if tight is reach:  # not tightened: exact as it is
                break
            # a tightened reach is exact only where a point lies within it (a few
            # numbers per segment: plain floats)
            tight_l = tight.tolist()
            found = [False] * A.shape[0]
            for k, dk in zip(segs.tolist(), d.tolist(), strict=True):
                found[k] = dk <= tight_l[k]
            short = [t < r and not f for t, r, f in zip(tight_l, reach_l, found, strict=True)]
            if not any(short):
                break
            tight = np.array([r if sh else t for t, r, sh in zip(tight_l, reach_l, short,
                                                                 strict=True)])
            self.widened += 1
        if indexed:
            assert self._lattice is not None
            margin = SHELL * self._lattice.cell
            if compiled:  # its rows found with the nearest points (Kernels.nearest_shell)
                owners, rows_x = rows
                self._shell = Shell.of_rows(A, B, reach, margin, owners, rows_x, kern)
            else:
                self._shell = Shell(A, B, reach, margin, X, segs, d2, d, pairs, kern)
        if segs.size:
            X = X[j]
        self._prev_axis = np.full(A.shape[0], math.inf)
        self._prev_axis[segs] = d
        return within_reach(segs, X, d, foot, reach)

    def _pairs_of(self, bits: np.ndarray | None, n: int, K: int
                  ) -> tuple[tuple[np.ndarray, np.ndarray] | None, np.ndarray]:
        """The (segment, point) pairs the candidates' ``bits`` name (:func:`~taskqp.geometry.
        cloud_grid.bit_pairs`; None: evaluate densely) and the segments they name, kept for
        the same candidates (the gathered points of a cloud that stays put serve several
        shells)."""
        got = self._pairs_seen
        if bits is not None and got is not None and got[0] is bits and got[1] == K:
            return got[2], got[3]
        pairs = bit_pairs(bits, n, K, MAX_PAIRS, DENSE_PAIRS) if n else None
        segs = pairs[0][:0] if pairs is not None else np.flatnonzero(self._active(bits, K))
        if bits is not None and self._index is not None:
            self._pairs_seen = (bits, K, pairs, segs)
        return pairs, segs

    def _mark_ahead(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, ends: np.ndarray
                    ) -> None:
        """In a query the shell answered: mark the cells anew (and gather their points)
        when the segments have used more than AHEAD of the room the marks leave for taking
        the next shell, so that the query which takes it does not also mark (the two costs
        fall on different cycles). When the last marks lasted SPLIT_MARKS queries or more,
        the cells are found in one such query, marked in the next and their points
        gathered in the one after (:class:`~taskqp.geometry.cloud_grid.MarkPlan`; the
        costs fall on three cycles), when the plan still holds there with room for the
        next shell. Marks are exact whenever they are taken; the shell does not depend on
        them, and a query that takes a shell gathers the points itself if they are not."""
        m, lat = self._marks, self._lattice
        if self._gather_next:  # the marks committed by the last query: their points now
            self._gather_next = False
            g = self._gathered
            if m is not None and not m.everything and self._index is not None and \
                    (g is None or g[0] != m.stamp):
                self._gathered = (m.stamp, *self._index.gather(m.ukeys, m.ubits, self._kern))
            self._held = None
            return
        plan, self._plan = self._plan, None
        if m is None or lat is None or m.lattice is not lat or m.everything or \
                A.shape[0] != m.K or self._index is None:
            return
        if plan is not None and plan.marks is m and \
                plan.valid(A, B, reach, SHELL * lat.cell, ends):
            g = self._gathered
            # the old marks' points serve a shell taken before the new ones' are gathered
            self._held = (m.ends, m.margin, m.reach, m.reach_key, g[1], g[2]) \
                if g is not None and g[0] == m.stamp else None
            self._commit(m, plan, gather=False)
            self._gather_next = True
            return
        room = (MARGIN - SHELL) * lat.cell
        if m.valid(A, B, reach, SHELL * lat.cell + (1.0 - AHEAD) * room, ends):
            return
        plan = m.plan(A, B, reach, MARGIN * lat.cell, MAX_MARKED)
        if self._queries - self._marked_at >= SPLIT_MARKS:
            self._plan = plan  # marks last long: their cost on three cycles
        else:  # marks taken often: one costlier cycle rather than three
            self._commit(m, plan)

    def _commit(self, m: Marks, plan: MarkPlan, gather: bool = True) -> None:
        """Mark the cells of ``plan`` and (``gather``) gather their indexed points."""
        m.commit(plan)
        self._marked_at = self._queries
        if gather and not m.everything and self._index is not None:
            self._gathered = (m.stamp, *self._index.gather(m.ukeys, m.ubits, self._kern))

    def _kd(self) -> cKDTree:
        """The KD-tree over the cell index's points (built once per index)."""
        assert self._index is not None
        if self._tree is None or self._tree_of is not self._index:
            t0 = time.perf_counter()
            pts = self._index.points
            self._tree = cKDTree(pts, leafsize=self.leafsize, balanced_tree=False,
                                 compact_nodes=False, copy_data=False)
            self._tree_of = self._index
            self._note_build(t0, pts.shape[0])
        return self._tree

    def _tight_reach(self, reach: np.ndarray, cell: float) -> np.ndarray:
        """For a scan: each segment's reach cut to its last nearest axis distance plus
        TIGHT cells, rounded up to whole cells (so that the marks last); a segment with no
        point within the cut reach is searched again with its full reach."""
        prev = self._prev_axis
        if prev.shape != reach.shape:
            return reach
        # whole cells (inf where no point was within reach), a few numbers: plain floats
        return np.array([r if not math.isfinite(p) else min(r, math.ceil(p / cell + TIGHT) * cell)
                         for r, p in zip(reach.tolist(), prev.tolist(), strict=True)])

    def candidates(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, cell: float,
                   shell: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Points (n, 3), cloud frame, that include every point within ``reach`` (K,) of
        segment A–B ((K, 3) each, cloud frame) — duplicates and (``drop_origin``)
        zero-range points removed — and a mask (K,) of the segments that may have
        a point within reach (False: none has); about ``cell`` (m) the grid's cell
        size. ``shell``: the points must cover ``reach`` plus the shell margin (SHELL
        cells), for a :class:`~taskqp.geometry.cloud_grid.Shell` taken from them."""
        X, bits = self._candidates(A, B, reach, cell, shell)
        return X, self._active(bits, A.shape[0])

    def _active(self, bits: np.ndarray | None, K: int) -> np.ndarray:
        """Mask (K,) of the segments the candidates' ``bits`` name (None: every one)."""
        if bits is None:
            return np.ones(K, dtype=bool)
        if bits.size == 0 or self._marks is None:
            return np.zeros(K, dtype=bool)
        return self._marks.active(bits)

    def _marked(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, cell: float,
                shell: bool, finite: bool | None = None, ends: np.ndarray | None = None
                ) -> tuple[Lattice, Marks, bool] | None:
        """The lattice and the marks valid for segments A–B and ``reach`` (re-marked when
        needed; ``shell``: covering the shell margin too; ``finite``: whether every reach
        is finite, if known; ``ends``: A and B stacked, if at hand), and whether every
        point is a candidate; None for an empty cloud."""
        K = A.shape[0]
        everything = not (bool(np.isfinite(reach).all()) if finite is None else finite)
        # every point counts for an infinite reach: any lattice serves
        lat = self._lattice if everything and self._lattice is not None and \
            self._lattice.fits(self._lo, self._hi, self._lattice.requested) else self.lattice(cell)
        if lat is None:
            return None
        m = self._marks
        if m is None or m.lattice is not lat or m.K != K:
            m = self._marks = Marks(lat, K, self._kern)
            self._gathered = None
            self._held = None
        extra = SHELL * lat.cell if shell else 0.0
        if not everything and not m.valid(A, B, reach, extra, ends):
            plan, self._plan = self._plan, None
            if plan is not None and plan.marks is m and plan.valid(A, B, reach, extra, ends):
                m.commit(plan)  # found ahead and still holding
            else:
                m.mark(A, B, reach, MARGIN * lat.cell, MAX_MARKED)
            self._marked_at = self._queries
        return lat, m, everything or m.everything

    def _near_count(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, cell: float,
                    ends: np.ndarray | None = None) -> int:
        """How many indexed points lie in the cells marked near segments A–B (every
        indexed point when the marks cover everything; the points held for a shell, see
        :meth:`_held_for`, when they serve); builds the index if needed."""
        held = self._held_for(A, B, reach, ends)
        if held is not None:
            self.last_candidates = int(held[0].shape[0])
            return self.last_candidates
        got = self._marked(A, B, reach, cell, True, True, ends)
        if got is None:
            return 0
        lat, m, everything = got
        if self._index is None:
            self._build_index(lat)
        assert self._index is not None
        g = self._gathered
        n: int
        if everything:
            n = self._index.points.shape[0]
        elif g is not None and g[0] == m.stamp:  # these marks' points, gathered ahead
            n = int(g[1].shape[0])
        else:
            n = self._index.count(m.ukeys)
        self.last_candidates = n
        return n

    def _held_for(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray,
                  ends: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
        """For a shell: the points and bits gathered for the marks the last commit ahead
        replaced (kept until the new marks' points are gathered), when those marks still
        hold for segments A–B and ``reach`` with the shell's margin to spare (a point within
        that of a segment moved less than their margin less it lay in a cell they marked for
        it); else None."""
        held, lat = self._held, self._lattice
        if held is None or lat is None or self._index is None:
            return None
        extra = SHELL * lat.cell
        h_ends, margin, h_reach, key, X, bits = held
        if 2 * A.shape[0] != h_ends.shape[0] or not same_reach(reach, h_reach, key):
            return None
        if math.sqrt(max_move2(A, B, h_ends, ends, self._kern)) + extra > margin:
            return None
        return X, bits

    def _candidates(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, cell: float,
                    shell: bool = False, finite: bool | None = None,
                    ends: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`candidates` with each point's bits (bit ``k mod W`` set: the point
        lies in a cell near segment k, W the marks' bits per cell) instead of the mask;
        bits None: every point may be near every segment (``finite``: whether every
        reach is finite, if known; ``ends``: A and B stacked, if at hand)."""
        if shell and finite:
            held = self._held_for(A, B, reach, ends)
            if held is not None:
                self.last_candidates = held[0].shape[0]
                return held
        got = self._marked(A, B, reach, cell, shell, finite, ends)
        if got is None:
            return self._points, np.zeros(self._points.shape[0], dtype=np.uint8)
        lat, m, everything = got
        if everything or self._index is not None or self._scans >= SCANS_BEFORE_INDEX:
            if self._index is None:
                self._build_index(lat)
            assert self._index is not None
            self._last_scanned = False
            if everything:  # every point is a candidate
                self.last_candidates = self._index.points.shape[0]
                return self._index.points, None
            if self._gathered is None or self._gathered[0] != m.stamp:
                self._gathered = (m.stamp, *self._index.gather(m.ukeys, m.ubits, self._kern))
                self._held = None
            X, bits = self._gathered[1], self._gathered[2]
            self.last_candidates = X.shape[0]
            return X, bits
        X, bits = self._scan(lat, m)
        self._scans += 1
        self.last_candidates = X.shape[0]
        return X, bits

    def _scan(self, lat: Lattice, m: Marks) -> tuple[np.ndarray, np.ndarray]:
        """The points in the marked cells and their bits: one pass over all points."""
        t0 = time.perf_counter()
        C = self._cols
        n = C.shape[1]
        if self._buf.shape != C.shape:
            self._buf = np.empty_like(C)
            self._kbuf = np.empty(n)
            self._ibuf = np.empty(n, dtype=np.intp)
        kern = self._kern
        if kern is not None:  # one compiled pass (cloud_kernels.scan_marked)
            if self._obuf.shape[0] != n or self._obuf.dtype != m.table.dtype:
                self._obuf = np.empty(n, dtype=m.table.dtype)
            h = kern.scan_marked(C, self._blocks, m.box, m.seg_boxes, BOUND_BLOCK, lat.inv,
                                 lat.f0, lat.side, m.table, self._ibuf, self._obuf)
            if h >= 0:
                X = C.take(self._ibuf[:h], axis=1).T  # (h, 3), column-major
                bits = self._obuf[:h].copy()
                return self._scanned(X, bits, t0)
        got: list[tuple[int, int]] | np.ndarray | None = None
        if self._cull_wait == 0:
            got = self._cull(m)
            if got is None:
                self._cull_wait = CULL_RETRY
        else:
            self._cull_wait -= 1
        runs = got if isinstance(got, list) else None
        parts: list[np.ndarray]
        if runs is not None:
            parts = [C[:, a:b] for a, b in runs]
        else:
            parts = [C if got is None or isinstance(got, list) else got]
        k = 0
        for S in parts:  # keys part by part into one buffer (no copy of the runs)
            e = k + S.shape[1]
            lat.col_keys(S, self._buf[:, k:e], self._kbuf[k:e], self._ibuf[k:e])
            k = e
        bits_all = m.table.take(self._ibuf[:k])
        hit = np.flatnonzero(bits_all != 0)  # ~4x faster than on the integers
        if runs is None:
            X = parts[0].take(hit, axis=1).T  # (h, 3), column-major
        else:  # positions in the runs' keys -> columns of C
            idx = hit.copy()
            if len(runs) == 1:
                idx += runs[0][0]
            else:
                offs = [0]
                for a, b in runs:
                    offs.append(offs[-1] + b - a)
                cut = [0, *np.searchsorted(hit, offs[1:-1]).tolist(), hit.size]
                for i, (a, _) in enumerate(runs):
                    idx[cut[i]:cut[i + 1]] += a - offs[i]
            X = C.take(idx, axis=1).T
        bits = bits_all.take(hit)
        return self._scanned(X, bits, t0)

    def _scanned(self, X: np.ndarray, bits: np.ndarray, t0: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The end of :meth:`_scan`: the points ``X`` found and their ``bits`` less the
        rows :meth:`_filter` drops, the counters updated (``t0``: when the scan began)."""
        keep = self._filter(X)
        if keep is not None:
            X, bits = X.take(keep, axis=0), bits.take(keep)
        self.scans += 1
        self._last_scanned = True
        self.last_crop_ms = (time.perf_counter() - t0) * 1e3
        return X, bits

    def _cull(self, m: Marks) -> list[tuple[int, int]] | np.ndarray | None:
        """A part of the points holding every point in a marked cell — the column ranges
        (start, stop) of the stretches of blocks whose box meets the marked cells' box and
        the box of some segment's cells (a far block's points cannot lie in a marked cell:
        each of them has a coordinate outside the box), or else the points (3, k) in the
        marked cells' slab along one axis (a tunnel's walls) — or None when neither keeps
        at most CULL_KEEP of them."""
        box, C = m.box, self._cols
        n = C.shape[1]
        if box is None:  # no cell marked: no point can be near
            return []
        if self._blocks is not None:
            blo, bhi = self._blocks
            lo, hi = box
            meets = blo <= hi[:, None]
            meets &= bhi >= lo[:, None]
            sb = m.seg_boxes
            if sb is not None:  # and some segment's own box (k, blocks)
                slo, shi = sb
                each = blo[:, None, :] <= shi[:, :, None]
                each &= bhi[:, None, :] >= slo[:, :, None]
                meets &= each.all(axis=0).any(axis=0)
            near = np.flatnonzero(meets.all(axis=0))
            if near.size <= CULL_KEEP * blo.shape[1]:
                runs = block_runs(near, BOUND_BLOCK, n, RUN_GAP)
                if len(runs) <= MAX_RUNS:
                    return runs
                return C.take(np.concatenate([np.arange(a, b) for a, b in runs]), axis=1)
        assert m.slab is not None
        ax, a, b = m.slab
        col = C[ax]
        inside = col >= a
        inside &= col <= b
        rows = np.flatnonzero(inside)
        return C.take(rows, axis=1) if rows.size <= CULL_KEEP * n else None

    def _filter(self, X: np.ndarray) -> np.ndarray | None:
        """Rows of ``X`` to keep — without zero-range points (``drop_origin``) and, when
        there are more than DEDUP_MIN, without duplicates — or None for all."""
        keep: np.ndarray | None = None
        if self.drop_origin and X.shape[0]:
            at0 = _origin_rows(X)
            n0 = int(np.count_nonzero(at0))
            if n0:
                self._note_origin(n0)
                keep = np.flatnonzero(~at0)
        n = X.shape[0] if keep is None else keep.size
        if n > DEDUP_MIN:
            sub = X if keep is None else X.take(keep, axis=0)
            u = unique_rows(sub)
            self.duplicates_removed = int(n - u.size)
            if u.size < n:
                keep = u if keep is None else keep[u]
        return keep

    def _note_origin(self, n: int) -> None:
        self.origin_points = n
        if not self._warned_origin:
            log.warning("%s: %d point(s) exactly at the cloud frame's origin (zero range, an "
                        "invalid sensor return) are ignored (drop_origin=False keeps them)",
                        self.name, n)
            self._warned_origin = True

    def _build_index(self, lat: Lattice) -> None:
        t0 = time.perf_counter()
        P = self._points
        if self.drop_origin:
            at0 = _origin_rows(P)
            n0 = int(np.count_nonzero(at0))
            if n0:
                self._note_origin(n0)
                P = P[~at0]
        self._index = CellIndex(P, lat)
        self._gathered = None
        self._held = None
        self.duplicates_removed = self._index.removed
        self._note_build(t0, P.shape[0])

    # ------------------------------------------------------------ octree
    def _crop(self, region: Region | None) -> tuple[np.ndarray, Region | None]:
        """Points inside any box of ``region`` (cloud frame, grown by
        ``crop_margin``) when the cloud was just replaced; else all points
        (zero-range points removed when ``drop_origin``)."""
        P = self._points
        if region is None or not self._replaced:
            return self._without_origin(P), None
        lo = np.atleast_2d(region[0]) - self.crop_margin
        hi = np.atleast_2d(region[1]) + self.crop_margin
        cols = self._cols
        idx = np.flatnonzero(_inside(cols, lo.min(axis=0), hi.max(axis=0)))  # union box
        if lo.shape[0] > 1 and idx.size:
            sub = cols.take(idx, axis=1)  # contiguous (3, n)
            keep = _inside(sub, lo[0], hi[0])
            for k in range(1, lo.shape[0]):
                keep |= _inside(sub, lo[k], hi[k])
            idx = idx[keep]
        return self._without_origin(P.take(idx, axis=0)), (lo, hi)

    def _without_origin(self, X: np.ndarray) -> np.ndarray:
        if not self.drop_origin or X.shape[0] == 0:
            return X
        at0 = _origin_rows(X)
        n0 = int(np.count_nonzero(at0))
        if not n0:
            return X
        self._note_origin(n0)
        kept: np.ndarray = X[~at0]
        return kept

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
