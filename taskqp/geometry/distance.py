"""Distance queries: robot geometry × obstacles → obstacle avoidance points.

(Robot–robot pairs — self-collision and two robots — are
:mod:`taskqp.geometry.self_distance`; both queries share the narrow phase and
the selection below.)

Each cycle (after ``robot.update(q)``), :meth:`DistanceQuery.compute` returns
an :class:`AvoidancePoints`: for every robot link within the influence
distance ρ₀ of an obstacle, *one* obstacle avoidance point per link–obstacle
pair (the closest over that link's shapes) —

* ``robot_points`` (k, 3): the closest point on the link (world, m);
* ``obstacle_points`` (k, 3): the closest point on the obstacle;
* ``distances`` (k,): the signed distance ρᵢ (m), negative when penetrating
  (the penetration depth);
* ``normals`` (k, 3): the unit direction of the collision line, **from the
  obstacle towards the robot** (the direction ẋ_Oi of Eq. 3.17 pushes the
  robot point), with ``robot_point − obstacle_point = ρᵢ · nᵢ``;
* ``joint_ids`` (k,): the pinocchio joint carrying the link, so that
  ``robot.point_jacobians(None, joint_ids, robot_points)`` gives J_Oi.

How distances are computed
--------------------------
*Narrow phase in C++.* Every pair with a solid obstacle (all kinds but
point clouds) goes to coal through pinocchio: one ``pinocchio.GeometryModel``
holds the robot shapes (on their joints) and the obstacles (on joint 0, their
placements rewritten when they move), with every shape × obstacle pair
(robot first: witness points come back as (robot, obstacle)); each cycle the
pairs to compute are activated, and one ``pin.updateGeometryPlacements`` +
``pin.computeDistances`` computes them (GJK/EPA, analytic for primitive
pairs) with signed distances (``enable_signed_distance``), so that
penetration gives the negative depth. The results are read through one
numpy view of coal's result vector (:mod:`taskqp.geometry.result_table`;
coal's accessors when that view cannot be checked): only the distances of
the activated pairs (inactive pairs hold stale results), grouped per (link,
obstacle), and witness points only for the closest pair of each group
within ρ₀, in one gather (coal's normal only at touching contact). Octree
pairs (and every pair when the shapes include an octree, which pinocchio
cannot pair) are called one by one from Python, with coal functors and
result objects built once per pair and reused.

*Horizon.* Pairs farther than the **horizon** (default ``2·ρ₀``) are culled.
A pair of two primitives (sphere, capsule, box, cylinder; a Sphere, Box,
Capsule, Cylinder or Plane obstacle) costs ~0.2 µs in C++, less than a bound
test in numpy: it is computed every cycle and culled on its exact distance.
Every other pair (meshes, convex hulls, point clouds) goes through a
vectorised broad phase first: every robot shape and obstacle has an
enclosing sphere, and the lower bound ``|c_r − c_o| − R_r − R_o`` (for a
plane: the signed distance of ``c_r`` minus ``R_r``) culls the pair before
coal is called. Measured alternatives (``comparisons/bench_distance.py``,
the shapes of the task files): closed forms in numpy for capsule–sphere and
capsule–plane pairs were no faster than this at up to tens of pairs (every
numpy call costs ~1 µs there). Through coal's accessors a witness point
costs ~0.35 µs and a distance ~0.1 µs to read; through the result table one
gather of the selected rows costs ~1.5 µs whatever their number.

*Point clouds* (``PointCloud(method="kdtree")``): capsule and sphere robot
shapes are queried exactly against the points with a KD-tree, in two
rounds: (1) the capsule axis is sampled every ``s`` (about ``0.4 (r + H)``)
including both ends, and each sample's nearest point within ``√((r+H)² + s²/4)`` is found (no hit
for any sample proves the capsule is farther than H: every point within
``r + H`` of the axis lies within that radius of a sample); the best exact
axis distance among those, U, then bounds the answer: (2) only samples whose
nearest point is within ``√(U² + s²/4)`` are searched again with that
radius, and the exact axis distance of every point found is taken. The
result is the exact minimum over the points of ``|p − axis| − r``. Other
robot shapes, and clouds built with ``method="octree"``, go through coal's
OcTree (distances to occupied cells, within ``resolution·√3``).

*Coal pitfalls.* (1) For shape–octree pairs coal returns the witness points
and normal in (octree, shape) order whatever the argument order; octree
pairs are therefore always called with the octree first, and every octree
result is checked against the robot shape's bounding box and swapped if
needed. (2) A ``DistanceResult`` reused between calls keeps its
``min_distance`` and coal's octree and BVH traversals prune against it, so
they silently return the previous (smaller) value: every result of the
Python loop is ``clear()``-ed before each call (pinocchio's computeDistance
clears its own). (3) For an octree pair in penetration coal
returns the depth of *one* overlapping cell (the traversal prunes the other
cells once a negative distance is found): negative, but not necessarily the
deepest; the same holds for a mesh surface crossed in several places.

Clearance
---------
``clearance`` is the minimum signed distance over all enabled robot shapes
and all obstacles. It is **exact whenever it is below the horizon** (every
pair that could be that close was computed exactly). Beyond the horizon it
is a lower bound: the smallest bound of the culled pairs — the broad-phase
bound, the exact distance of a primitive pair, or H for point-cloud pairs
with no point within the horizon — never more than the truth;
``clearance_exact`` says which. ``pairs_checked`` counts the pairs computed
exactly. With no (non-empty) obstacle the clearance is ``inf``.

Normals
-------
``n = (p_robot − p_obstacle) / ρ`` when ``|ρ| > 1e-7 m`` (this holds for
separation and penetration alike); for a plane, always its ``free_direction``
(from the solid into the free side). When the witness points coincide
(touching contact, or a cloud point exactly on a capsule's axis) the
fallbacks are, in order: coal's own normal (when it is a finite unit
vector), the previous cycle's normal of the same pair, the direction from
the obstacle's centre to the robot shape's centre, and finally +z. Each
fallback is counted in ``fallback_normals``.

Code layout
-----------
:class:`DistanceQuery` (here) runs one cycle: the robot–obstacle pair set
and its broad phase (:mod:`taskqp.geometry.obstacle_pairs`), the point-cloud
KD path (:mod:`taskqp.geometry.cloud_distance`), the pinocchio narrow phase
(:mod:`taskqp.geometry.narrow_phase`), the per-pair coal loop
(:mod:`taskqp.geometry.coal_loop`), and the clearance and closest point per
group (:mod:`taskqp.geometry.selection`); results are
:class:`~taskqp.geometry.results.AvoidancePoints`.

*One pass.* When every pair that counts is two primitives (no mesh, no
point cloud: nothing for the broad phase) and pinocchio's results are read
through the result table, :meth:`DistanceQuery._one_pass` does the cycle
without the general path's batches and selection objects: one Python loop
over the distances (none at all when every pair is its own group and none
is beyond the horizon: then one stable sort of the row numbers by distance,
which orders ties as the general path's sort by (distance, group key) when
the keys rise along the pairs, as they do per shape), one gather of the
selected rows, normals ``(p_r − p_o)/ρ`` (coal's witness points of two
primitives are |ρ| apart to rounding: tested). Its result is the general
path's (tests compare the two on random scenes and on tied pairs); at a
touching contact or a non-finite value it hands the same distances to the
general path. The index data of the selected rows (:class:`PairRows`) are
kept per order of pairs (a few dozen): when the rows come back to an order
seen a few cycles before — neighbours swapping places as the robot moves —
the same read-only arrays are handed on, and what the tasks derived from
them is reused.

*Pair order.* A reader that wants the rows in the order of their pair keys
and not closest first — the safety floor of a hard task served by the QP
alone — calls :meth:`DistanceQuery.compute_in_pair_order`: the one pass
without its sort, the rows within ρ₀ as the pairs come (shape-major, so
with ``per="shape"`` the keys ``shape · n_o + obstacle`` rise), the same
read-only index arrays every cycle while the same pairs are within ρ₀
(whatever their distances do), and ``last`` (closest first, the same as
:meth:`~DistanceQuery.compute` gives) built only when read. Once a cycle had every
pair as a row, the next cycles take :meth:`DistanceQuery._steady_cycle` while no
obstacle changed (their change count, :class:`ObstacleState`, the same; a new geometry
version or obstacle list drops it): the layout, the pair set and the obstacles'
placements are then known to be the last cycle's, and the tests on the distances, the
copy of the rows and the normals are one compiled call.

For the Panda against one sphere (12 shape pairs,
``python -m taskqp.eval.bench_qp --real-avoidance``'s scene) a cycle of
:meth:`DistanceQuery.compute` costs ~20 µs alone, ~30 µs inside the
controller loop (colder caches), of which pinocchio and coal ~4 µs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import coal
import numpy as np
import pinocchio as pin

from taskqp.errors import InputError
from taskqp.geometry.cloud_distance import (
    SamplingPlan,
    cloud_box,
    cloud_segments,
    segment_points_distance,
)
from taskqp.geometry.coal_loop import CoalLoop
from taskqp.geometry.damper_kernels import DamperKernels, gather_rows_numpy, steady_rows_numpy
from taskqp.geometry.damper_kernels import kernels as damper_kernels
from taskqp.geometry.narrow_phase import (
    EPS_WITNESS,
    PRIMITIVES,
    ROWS_KEPT,
    Batch,
    InPairOrder,
    PairRows,
    coal_normals,
    pinocchio_supports,
)
from taskqp.geometry.obstacle_pairs import ObstacleLayout, ObstaclePairs, ObstacleState
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.results import AvoidancePoints
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.selection import (
    Per,
    PreviousNormals,
    check_geometry,
    check_per,
    fallback_directions,
    influence_range,
    select,
)
from taskqp.geometry.shapes import Obstacle
from taskqp.model.robot import Robot
from taskqp.validation import as_float

log = logging.getLogger("taskqp.geometry.distance")

__all__ = ["AvoidancePoints", "DistanceQuery", "PairOrder", "avoidance_points",
           "segment_points_distance"]


class PairOrder(InPairOrder):
    """The rows of one cycle in pair order (:meth:`DistanceQuery.compute_in_pair_order`;
    the fields of :class:`~taskqp.geometry.narrow_phase.InPairOrder`, the first side the
    robot, the second the obstacle): every shape–obstacle pair within ρ₀, shape-major, so
    their keys ``shape · n_o + obstacle`` rise; ``empty_obstacles`` as in
    :class:`AvoidancePoints`; ``joint_ids`` (k,) the pinocchio joints carrying the robot
    points, ``keys`` (k,) the pair keys, rising. The index arrays are read-only and the
    same objects while the same pairs are within ρ₀."""

    __slots__ = ("empty_obstacles", "joint_ids", "keys", "normals", "pairs")

    def __init__(self, pairs: ObstaclePairs, rows: PairRows, w: np.ndarray, normals: np.ndarray,
                 distances: list[float], closest: float, clearance: float, penetrating: int,
                 pairs_checked: int, empty_obstacles: int) -> None:
        super().__init__(rows, w, distances, closest, clearance, penetrating, pairs_checked)
        self.normals = normals
        self.pairs = pairs
        cols = rows.cols
        self.joint_ids: np.ndarray = cols[2]
        self.keys: np.ndarray = cols[3]
        self.empty_obstacles = empty_obstacles

    @property
    def robot_points(self) -> np.ndarray:
        """(k, 3) m, world."""
        return self.w[:, 4:7]

    @property
    def obstacle_points(self) -> np.ndarray:
        """(k, 3) m, world."""
        return self.w[:, 7:10]

    @property
    def geometry_indices(self) -> np.ndarray:
        """(k,) indices into the RobotGeometry's shapes."""
        return self.rows.cols[0]

    @property
    def obstacle_indices(self) -> np.ndarray:
        """(k,) indices into the query's obstacle list."""
        return self.rows.cols[1]


class DistanceQuery:
    """Per-cycle distance query of a robot geometry against obstacles.

    Parameters
    ----------
    geometry : RobotGeometry
    obstacles : sequence of Obstacle
    rho0 : float
        Influence distance ρ₀ (m, > 0): pairs closer than this give avoidance points.
    horizon : float | None
        Pairs farther than this (m, >= ρ₀) are culled (default ``2·ρ₀``);
        ``math.inf`` computes every pair exactly (slow for point clouds).
    per : "link" | "shape"
        One avoidance point per link–obstacle pair (default) or per shape.
    sample_spacing : float | None
        Axis sample spacing (m) of the point-cloud KD query (default
        ``0.4 (r + horizon)`` per capsule, the fastest in the benchmark;
        smaller = more samples and smaller search balls).
    """

    def __init__(
        self,
        geometry: RobotGeometry,
        obstacles: Sequence[Obstacle],
        rho0: float,
        *,
        horizon: float | None = None,
        per: Per = "link",
        sample_spacing: float | None = None,
    ) -> None:
        self.geometry = check_geometry("geometry", geometry)
        self.rho0, self.horizon = influence_range(rho0, horizon)
        self.per = check_per(per)
        self.sample_spacing = None if sample_spacing is None else as_float(
            "sample_spacing", sample_spacing, minimum=0.0, strict=True)
        self.request = coal.DistanceRequest()
        self.request.enable_signed_distance = True
        self._coal = CoalLoop(geometry, self.request)  # octree pairs, and the fallback
        self._cache_geometry_version = -1
        self._plan: SamplingPlan | None = None
        self._pairs: ObstaclePairs | None = None
        self._unsupported: tuple[Any, ...] | None = None  # key pinocchio cannot take
        self._layout: ObstacleLayout | None = None
        self._layout_key: tuple[int, int] | None = None
        self._jid = np.zeros(0, dtype=np.int64)
        self._gkey: list[int] = []
        self._names: list[str] = []
        self._links: list[str] = []
        self._prim: list[bool] = []
        self._named: tuple[list[int], list[str], list[str]] = ([], [], [])
        #: (rows, their shape names, their link names) by id of the one-pass rows
        self._names_of: dict[int, tuple[PairRows, list[str], list[str]]] = {}
        self._empty = True  # no shape or no obstacle
        self.obstacles: list[Obstacle] = []
        self._last: AvoidancePoints | None = None
        self._lazy: PairOrder | None = None  # a pair-order cycle whose last is not built
        #: the steady pair-order cycle (:meth:`_steady_cycle`): the pair set and the rows of
        #: every pair it computes, valid while the obstacles' change count is the one below
        #: (a new geometry version or obstacle list drops it: both make the next cycle
        #: call _reread)
        self._steady: tuple[ObstaclePairs, PairRows] | None = None
        self._steady_changes = -1
        self._use_steady = True  # (tests set False: every cycle the general pair order)
        self.set_obstacles(obstacles)
        self.last = AvoidancePoints.empty()
        self._prev = PreviousNormals(0, 0)  # last normal per (shape, obstacle)
        #: the compiled row kernels (None: numpy), chosen once here, never in a cycle
        self._kernels: DamperKernels | None = damper_kernels()

    # ------------------------------------------------------------- set-up
    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacle list (coal objects are rebuilt on demand)."""
        if isinstance(obstacles, Obstacle):
            obstacles = [obstacles]
        obs = list(obstacles)
        for i, o in enumerate(obs):
            if not isinstance(o, Obstacle):
                raise InputError(f"obstacles[{i}]: expected a taskqp obstacle (Sphere, Box, ...), "
                                 f"got {type(o).__name__}")
        self._materialise()
        self.obstacles = obs
        self._coal.clear()
        self._state = ObstacleState(obs)
        self._pairs = None
        self._unsupported = None
        self._layout = None
        self._prev = PreviousNormals(0, 0)
        self._cache_geometry_version = -1  # compute() re-reads the shapes' tables

    def add_obstacle(self, obstacle: Obstacle) -> None:
        self.set_obstacles([*self.obstacles, obstacle])

    def _pinocchio_pairs(self) -> ObstaclePairs | None:
        """The pinocchio narrow phase for the current shapes and solid obstacles
        (rebuilt when either changes; None if pinocchio cannot take the
        geometry, in which case the per-pair coal loop is used)."""
        st = self._state
        pp = self._pairs
        if pp is not None and pp.stamp == (self.geometry.version, st.pose_stamp):
            return pp  # nothing moved or changed since the key was last checked
        key = (self.geometry.version, *(st.geometry_id[j] for j in st.solid.tolist()))
        if pp is not None and pp.key == key:
            pp.stamp = (self.geometry.version, st.pose_stamp)
            return pp
        self._pairs = None
        if self._unsupported == key:
            return None
        geometries = [s.geometry for s in self.geometry.shapes_view if s.enabled]
        geometries += [self.obstacles[j].geometry for j in st.solid.tolist()]
        if not pinocchio_supports(geometries):
            log.warning("distance query: pinocchio narrow phase unavailable (an octree among "
                        "the shapes); using the per-pair coal loop")
            self._unsupported = key
            return None
        self._pairs = ObstaclePairs(self.geometry, self.obstacles, st.solid, key, self._gkey,
                                    st.primitive)
        self._pairs.stamp = (self.geometry.version, st.pose_stamp)
        return self._pairs

    def _current_layout(self) -> ObstacleLayout:
        geom, st = self.geometry, self._state
        key = (geom.version, st.stamp)
        lay = self._layout
        if lay is None or self._layout_key != key:
            lay = self._layout = ObstacleLayout(geom, st)
            self._layout_key = key
        if lay.pose_stamp != st.pose_stamp:
            lay.refresh(st)
        return lay

    # ------------------------------------------------------------ per cycle
    @property
    def last(self) -> AvoidancePoints:
        """The avoidance points of the last cycle (closest first). After
        :meth:`compute_in_pair_order` they are built on first access."""
        got = self._last
        if got is None:
            lazy = self._lazy
            assert lazy is not None
            got = self._last = self._sorted_points(lazy)
            self._lazy = None
        return got

    @last.setter
    def last(self, value: AvoidancePoints) -> None:
        self._last, self._lazy = value, None

    def _materialise(self) -> None:
        """Build :attr:`last` now if a pair-order cycle left it unbuilt (before the tables
        it reads — shape names, obstacle list — change)."""
        if self._lazy is not None:
            self._last = self._sorted_points(self._lazy)
            self._lazy = None

    def compute(self, robot: Robot | None = None) -> AvoidancePoints:
        """All avoidance points of this cycle (``robot.update(q)`` must have run)."""
        out = self._run(robot or self.geometry.robot, False)
        assert isinstance(out, AvoidancePoints)
        return out

    def compute_in_pair_order(self, robot: Robot | None = None) -> PairOrder | None:
        """The cycle of :meth:`compute` for a reader that takes the rows in pair order
        (shape-major, then obstacle: the rising order of the pair keys ``shape · n_o +
        obstacle``) and has no use for them closest first — the safety floor served by
        the QP alone. It applies where :meth:`_one_pass` does (every pair two
        primitives, pinocchio's result table in use), with ``per="shape"``, no plane,
        some pair within the horizon and no touching contact: the rows within ρ₀ in pair
        order, no sort, and the same index data (:class:`PairRows`) every cycle while
        the same pairs are within ρ₀. :attr:`last` — closest first, what
        :meth:`compute` gives — is then built on first access. None when it does not
        apply: :meth:`compute` has run instead (read :attr:`last`)."""
        out = self._run(robot or self.geometry.robot, self.per == "shape")
        return out if isinstance(out, PairOrder) else None

    def _run(self, robot: Robot, in_pair_order: bool) -> AvoidancePoints | PairOrder:
        """One cycle: the rows in pair order when asked and possible, else the avoidance
        points (kept as :attr:`last` either way)."""
        geom = self.geometry
        geom.update(robot)
        if self._cache_geometry_version != geom.version:
            self._reread(geom)
        if self._empty:  # no shape or no obstacle
            out: AvoidancePoints = AvoidancePoints.empty()
            self._last, self._lazy = out, None
            return out
        st = self._state
        st.sync(self.obstacles)
        dist: list[float] | None = None  # the pinocchio pairs' distances, once computed
        steady = self._steady
        if steady is not None and in_pair_order and st.changes == self._steady_changes:
            got = self._steady_cycle(steady, robot, st)
            if isinstance(got, PairOrder):  # (kept as last by steady_result)
                return got
            dist = got  # not every pair a row this cycle: the general pair order decides
        lay = self._current_layout()
        if not lay.bound_any and st.all_solid and lay.always_any:
            # every pair two primitives (the common case): one pass when it can
            pp0 = self._pinocchio_pairs()
            if pp0 is not None:
                if dist is None:
                    dist = pp0.compute(robot.model, robot.kinematics, lay.always)
                if pp0.table.ok:
                    if in_pair_order and not st.any_plane:
                        rows = self._pair_order(pp0, dist, st)
                        if rows is not None:
                            self._last, self._lazy = None, rows
                            return rows
                    one = self._one_pass(pp0, dist, st)
                    if one is not None:
                        self._last, self._lazy = one, None
                        return one
        out = self._general(robot, lay, dist)
        self._last, self._lazy = out, None
        return out

    def _reread(self, geom: RobotGeometry) -> None:
        """The per-shape tables, after the geometry changed."""
        self._materialise()
        self._coal.clear()
        self._plan = None
        self._cache_geometry_version = geom.version
        self._jid = geom.joint_ids
        # group of each shape (its link or itself), -1 on the fixed base
        groups = geom.link_index.tolist() if self.per == "link" else range(len(geom))
        self._gkey = [g if jid > 0 else -1
                      for g, jid in zip(groups, self._jid.tolist(), strict=True)]
        self._names = [s.name for s in geom.shapes_view]
        self._links = [s.link for s in geom.shapes_view]
        self._prim = [s.kind in PRIMITIVES for s in geom.shapes_view]
        self._named = ([], [], [])  # (shape rows, their names, their links) of the last cycle
        self._names_of.clear()
        self._steady = None
        shape = (len(geom), len(self.obstacles))
        if self._prev.shape != shape:
            self._prev = PreviousNormals(*shape)
        self._empty = 0 in shape

    def _general(self, robot: Robot, lay: ObstacleLayout, dist: list[float] | None
                 ) -> AvoidancePoints:
        """The general path of :meth:`compute` (``dist``: the pinocchio pairs' distances
        when they were computed this cycle already)."""
        geom = self.geometry
        obstacles = self.obstacles
        n_o = len(obstacles)
        hz = self.horizon
        st = self._state
        # ---- broad phase of the bounded pairs, all at once: lower bounds lbs (n_s, n_o)
        lbs: np.ndarray | None = None
        far: np.ndarray | None = None
        if lay.bound_any:
            centers = geom.centers
            diff = centers[:, None, :] - st.center
            lbs = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
            lbs -= lay.rsum
            if lay.planes.size:  # a plane's bound: the signed distance of the centre minus R
                lbs[:, lay.planes] = lay.plane_off - centers @ lay.plane_nt - lay.rplane
            near = lbs <= hz
            far = ~near  # the culled pairs (the others have an infinite bound)
            near |= lay.always
        else:  # primitive pairs only: all computed (read only below)
            near = lay.always
        lb_min = math.inf  # culled point-cloud pairs count as H
        batches: list[Batch] = []
        # ---- point clouds: exact KD path for capsules/spheres, octree for the rest
        octree_geoms: dict[int, Any] = {}
        for j in st.clouds:
            cloud = obstacles[j]
            assert isinstance(cloud, PointCloud)
            col = near[:, j]
            if not col.any():
                continue
            if cloud.method == "kdtree":
                plan = self._sampling_plan()
                if plan.idx.size and col[plan.idx].any():
                    cb, lbc = cloud_segments(geom, plan, j, cloud, hz, self.rho0, self._gkey,
                                             n_o)
                    lb_min = min(lb_min, lbc)
                    if cb is not None:
                        batches.append(cb)
                col &= ~geom.segment_like
                if not col.any():
                    continue
            og = cloud.octree(cloud_box(geom, cloud, np.flatnonzero(col), hz))
            if og is None:  # no point anywhere near: nothing within the horizon
                lb_min = min(lb_min, hz)
                col[:] = False
            else:
                octree_geoms[j] = og
        # ---- solid obstacles: coal in C++ through pinocchio
        rest = bool(octree_geoms)
        if st.solid.size:
            sub = near if st.all_solid else near[:, st.solid]
            live = lay.always_any if sub is lay.always else sub.any()
            pp = self._pinocchio_pairs() if live else None
            if pp is not None:
                pb = pp.run(robot.model, robot.kinematics, sub, self.rho0, hz, dist)
                if pb is not None:
                    batches.append(pb)
                if rest:
                    near[:, st.solid] = False
            elif self._unsupported is not None:
                rest = True
        # ---- octree pairs (and solid pairs pinocchio cannot take): coal from Python
        if rest:
            jj, ii = np.nonzero(near.T)  # obstacle-major
            if ii.size:
                batches.append(self._coal.run(ii, jj, obstacles, octree_geoms, self._prim,
                                              st.primitive, self._gkey, self.rho0, hz))
        return self._assemble(batches, lbs, far, lb_min, st.n_empty)

    def _one_pass(self, pp: ObstaclePairs, dist: list[float], st: ObstacleState
                  ) -> AvoidancePoints | None:
        """The cycle of :meth:`compute` when pinocchio computed every pair that
        counts (two primitives each) and its result table is in use: the same
        result as the general path (``run`` + ``select`` + ``_assemble``) in
        one pass. None when a row needs more (a non-finite value, a touching
        contact): the general path then takes the same ``dist``."""
        total = sum(dist)
        if total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
            return None
        hz, rho0 = self.horizon, self.rho0
        dmin = min(dist, default=math.inf)
        dmax = max(dist, default=0.0)
        if pp.single_keys and dmax <= hz:  # no group, nothing culled
            clearance, exact = dmin, True
            if pp.keys_rise:
                # sorted by (distance, key) = by distance, ties in pair order (keys rise
                # along it): one stable sort of the row numbers
                order = sorted(range(len(dist)), key=dist.__getitem__)
                if dmax > rho0:
                    order = [r for r in order if dist[r] <= rho0]
                ids = pp.active_ids
                chosen = order if pp.all_active else [ids[r] for r in order]
                d_sel = [dist[r] for r in order] if order and dist[order[0]] <= EPS_WITNESS \
                    else None
            else:
                picks = sorted([(dk, key, p) for (p, key), dk in zip(pp.active_keys, dist,
                                                                     strict=True) if dk <= rho0])
                chosen = [e[2] for e in picks]
                d_sel = [e[0] for e in picks]
        else:
            best: dict[int, tuple[float, int, int]] = {}
            get = best.get
            lb = dmin = math.inf
            for (p, key), dk in zip(pp.active_keys, dist, strict=True):
                if dk > hz:  # culled on its exact distance (every pair is cheap here)
                    if dk < lb:
                        lb = dk
                    continue
                if dk < dmin:
                    dmin = dk
                if key >= 0 and dk <= rho0:  # in pair order: ties in a group go to the first
                    cur = get(key)
                    if cur is None or dk < cur[0]:
                        best[key] = (dk, key, p)
            if dmin <= hz:  # as select(): exact within the horizon, else the culled bound
                clearance, exact = dmin, True
            else:
                clearance, exact = min(dmin, lb), dmin <= lb
            picks = sorted(best.values())  # by distance, then group
            chosen = [e[2] for e in picks]
            d_sel = [e[0] for e in picks]
        n_neg = sum(x < 0 for x in dist) if dmin < 0 else 0
        if not chosen:
            return AvoidancePoints.empty(clearance, exact, n_neg, len(dist), st.n_empty)
        # closest first: only a closest row within EPS_WITNESS can start a touching contact
        if d_sel is not None and d_sel[0] <= EPS_WITNESS \
                and min(abs(x) for x in d_sel) <= EPS_WITNESS:
            return None  # touching: coal's normal or a fallback
        got = self._chosen_rows(pp, chosen)
        if got is None:
            return None
        rows, w, n = got
        pr, po = w[:, 4:7], w[:, 7:10]
        if st.any_plane:  # a plane's collision line is its free direction
            is_plane, free = st.is_plane, st.free_direction
            for r, j in enumerate(rows.b_list):
                if is_plane[j]:
                    n[r] = free[j]
        self._prev.write_rows(rows, rows.cols[3], n)
        geometry_names, link_names = self._row_names(rows)
        return AvoidancePoints(rows.cols[2], pr, po, w[:, 0], n, rows.cols[0], rows.cols[1],
                               list(geometry_names), list(link_names), clearance, exact, n_neg,
                               0, len(dist), st.n_empty)

    def _chosen_rows(self, pp: ObstaclePairs, chosen: list[int]
                     ) -> tuple[PairRows, np.ndarray, np.ndarray] | None:
        """The rows of the pairs ``chosen`` (in that order): their index data, a (k, 10)
        copy of pinocchio's results (ρ, coal's normal, p_r, p_o; m) and the unit normals
        (p_r − p_o) / ρ — coal's witness points of two primitives are |ρ| apart to
        rounding (tests), so this is coal_normals' unit vector. None when a normal is
        NaN, inf or huge. With the compiled kernels one call
        (:func:`~taskqp.geometry.damper_kernels.gather_rows`, the same values bit for
        bit), else :func:`~taskqp.geometry.damper_kernels.gather_rows_numpy`."""
        rows = pp.pair_rows(chosen)
        kern = self._kernels
        if kern is None:
            w, n, s = gather_rows_numpy(pp.table.view, rows.idx)
        else:
            k = len(chosen)
            w, n = np.empty((k, 10)), np.empty((k, 3))
            s = kern.gather_rows(pp.table.view, rows.idx, w, n)
        if not math.isfinite(s):
            return None
        return rows, w, n

    def _pair_order(self, pp: ObstaclePairs, dist: list[float], st: ObstacleState
                    ) -> PairOrder | None:
        """:meth:`_one_pass` in pair order (see :meth:`compute_in_pair_order`): the same
        rows, distances and normals, not sorted. With ``per="shape"`` every pair off the
        fixed base is its own group and the keys rise along the pairs. None when a row
        needs more (a non-finite value, a touching contact, no row within ρ₀)."""
        total = sum(dist)
        if total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
            return None
        rho0 = self.rho0
        dmin = min(dist)
        if dmin > self.horizon:  # every pair culled: no row, the clearance a bound
            return None
        # pairs beyond the horizon (culled on their exact distance) are beyond rho0: no
        # row, and the clearance is dmin, exact, as the general path finds
        dmax = max(dist)
        steady = pp.single_keys and dmax <= rho0
        if steady:  # every pair a row (the steady state)
            chosen, d_sel, closest = pp.active_ids, dist, dmin
        else:  # the pairs within rho0 (not those of the fixed base, key < 0)
            ids = pp.active_ids
            sel = [r for r, ((_, key), dk) in enumerate(zip(pp.active_keys, dist, strict=True))
                   if key >= 0 and dk <= rho0]
            if not sel:
                return None
            chosen, d_sel = [ids[r] for r in sel], [dist[r] for r in sel]
            closest = min(d_sel)
        if closest <= EPS_WITNESS and min(map(abs, d_sel)) <= EPS_WITNESS:
            return None  # touching: coal's normal or a fallback
        got = self._chosen_rows(pp, chosen)
        if got is None:
            return None
        rows, w, n = got
        n.flags.writeable = False  # (this cycle's own normals: held, not copied)
        self._prev.write_rows(rows, rows.cols[3], n, copy=False)
        n_neg = sum(x < 0 for x in dist) if dmin < 0 else 0
        if steady and self._use_steady:  # the next cycles' path while nothing changes
            self._steady, self._steady_changes = (pp, rows), st.changes
        return PairOrder(pp, rows, w, n, d_sel, closest, dmin, n_neg, len(dist), st.n_empty)

    def _steady_cycle(self, steady: tuple[ObstaclePairs, PairRows], robot: Robot,
                      st: ObstacleState) -> PairOrder | list[float]:
        """:meth:`_pair_order`'s steady cycle — every computed pair a row — once a cycle
        found it and while nothing changed since (the obstacles' change count the same,
        the geometry's version too — a new one re-reads the shapes and drops the steady
        state; then the layout, the pair set, its active pairs and the obstacles'
        placements are the last cycle's: no check, no placement written): the two
        pinocchio calls and, with the compiled kernels, one call
        (:func:`~taskqp.geometry.damper_kernels.steady_rows`) for the tests on the
        distances, the copy and the normals; else
        :func:`~taskqp.geometry.damper_kernels.steady_rows_numpy`. The same result as
        :meth:`_pair_order` (tests); the distances of the pairs when not every pair is a
        row (the general code then takes them)."""
        pp, rows = steady
        pin.updateGeometryPlacements(robot.model, robot.kinematics, pp.gm, pp.gd)
        pin.computeDistances(pp.gm, pp.gd)
        view = pp.table.view
        kern = self._kernels
        if kern is None:
            dist = pp.distances()
            got = steady_rows_numpy(view, rows.idx, dist, self.rho0, self.horizon, EPS_WITNESS)
            if got is None:
                return dist
            w, n, closest = got
        else:
            k = len(rows.a_list)
            w, n = np.empty((k, 10)), np.empty((k, 3))
            closest = kern.steady_rows(view, rows.idx, w, n, self.rho0, self.horizon,
                                       EPS_WITNESS)
            if closest != closest:
                return pp.distances()
            dist = None  # (steady_result: the same floats as the rows' column 0)
        return self.steady_result(pp, rows, w, n, closest, dist)

    def steady_result(self, pp: ObstaclePairs, rows: PairRows, w: np.ndarray, n: np.ndarray,
                      closest: float, dist: list[float] | None = None) -> PairOrder:
        """The steady cycle's result from its rows ``w`` (k, 10) and unit normals ``n``
        (k, 3) — written by :meth:`_steady_cycle` or, after :meth:`steady_pairs`, by the
        reader's own kernel — and min ρ ``closest`` (m); ``dist``: the ρᵢ as floats when
        already made. Kept as :attr:`last` (built on first access)."""
        if dist is None:  # (the table's column when every pair is computed: no slice made)
            dist = pp.table.d.tolist() if pp.all_active else w[:, 0].tolist()
        n.flags.writeable = False  # (this cycle's own normals: held, not copied)
        self._prev.write_rows(rows, rows.cols[3], n, copy=False)
        n_neg = sum(x < 0 for x in dist) if closest < 0 else 0
        got = PairOrder(pp, rows, w, n, dist, closest, closest, n_neg, len(dist),
                        self._state.n_empty)
        self._last, self._lazy = None, got
        return got

    def steady_pairs(self, robot: Robot, rows: PairRows) -> ObstaclePairs | None:
        """For a reader that forms the steady cycle's rows itself (the held floor of
        :meth:`~taskqp.tasks.avoidance.ObstacleAvoidance._held_cycle`): the cycle's start
        as :meth:`compute_in_pair_order` makes it — the geometry marked, the obstacles
        re-read — then, when the steady state of ``rows`` still holds (the same geometry
        version, no obstacle changed), pinocchio's placements and distances of its pairs,
        and the pair set (its result table: ``pp.table.view``); the reader then hands its
        rows to :meth:`steady_result`. None when it does not hold (nothing else run:
        :meth:`compute_in_pair_order` then takes the cycle)."""
        geom = self.geometry
        geom.update(robot)
        self._state.sync(self.obstacles)
        if not self.is_steady(rows) or self._cache_geometry_version != geom.version:
            return None
        assert self._steady is not None
        pp = self._steady[0]
        pin.updateGeometryPlacements(robot.model, robot.kinematics, pp.gm, pp.gd)
        pin.computeDistances(pp.gm, pp.gd)
        return pp

    def is_steady(self, rows: PairRows) -> bool:
        """True when ``rows`` are the steady cycle's (:meth:`_steady_cycle`: every pair the
        query computes a row) and that state still holds (no obstacle changed since)."""
        steady = self._steady
        return (steady is not None and steady[1] is rows
                and self._state.changes == self._steady_changes)

    def _sorted_points(self, got: PairOrder) -> AvoidancePoints:
        """The :class:`AvoidancePoints` of a pair-order cycle, closest first: what
        :meth:`_one_pass` gives for the same distances (ties in pair order, as its sort
        by (distance, key) orders them: the keys rise along the pairs)."""
        d = got.distances
        order = sorted(range(len(d)), key=d.__getitem__)
        chosen = got.rows.pairs
        rows = got.pairs.pair_rows([chosen[i] for i in order])
        w, n = got.w.take(order, axis=0), got.normals.take(order, axis=0)
        geometry_names, link_names = self._row_names(rows)
        return AvoidancePoints(rows.cols[2], w[:, 4:7], w[:, 7:10], w[:, 0], n, rows.cols[0],
                               rows.cols[1], list(geometry_names), list(link_names),
                               got.clearance, True, got.penetrating, 0, got.pairs_checked,
                               got.empty_obstacles)

    def _row_names(self, rows: PairRows) -> tuple[list[str], list[str]]:
        """The shape and link names of ``rows`` (kept per rows object)."""
        named = self._names_of.get(id(rows))
        if named is None or named[0] is not rows:  # the names of rows not seen before
            sh_l, names, links = rows.a_list, self._names, self._links
            if len(self._names_of) >= ROWS_KEPT:  # (the oldest made goes first)
                del self._names_of[next(iter(self._names_of))]
            named = self._names_of[id(rows)] = (rows, [names[i] for i in sh_l],
                                                [links[i] for i in sh_l])
        return named[1], named[2]

    def _plane_normals(self, d: list[float], obs: list[int], pr: np.ndarray, po: np.ndarray,
                       nc: np.ndarray | None) -> tuple[np.ndarray, int]:
        """:func:`~taskqp.geometry.narrow_phase.coal_normals` when there are planes:
        a plane's collision line is always its free direction (coal's own
        normal is not used for planes)."""
        st = self._state
        is_plane = st.is_plane
        n, used = coal_normals(d, obs, pr, po, nc, is_plane)
        if any(is_plane[j] for j in obs):
            free = st.free_direction
            for r, j in enumerate(obs):
                if is_plane[j]:
                    n[r] = free[j]
        return n, used

    # -------------------------------------------------------- point cloud path
    def _sampling_plan(self) -> SamplingPlan:
        if self._plan is None:
            self._plan = SamplingPlan(self.geometry, self.horizon, self.sample_spacing)
        return self._plan

    # -------------------------------------------------------------- assembly
    def _assemble(self, batches: list[Batch], lbs: np.ndarray | None, far: np.ndarray | None,
                  lb_clouds: float, empty: int) -> AvoidancePoints:
        """Clearance over all computed pairs and the culled bounds; avoidance
        points for the closest candidate of each group (see :class:`Batch`)."""
        normals = self._plane_normals if self._state.any_plane else coal_normals
        sel = select(batches, lbs, far, lb_clouds, self.horizon, normals, self._fallback)
        if sel.a_list is None:
            return AvoidancePoints.empty(sel.clearance, sel.exact, sel.penetrating, sel.pairs,
                                         empty)
        sh, ob, sh_l = sel.a, sel.b, sel.a_list
        sides = sel.sides
        if sides is None:
            self._prev.write(sh, ob, sel.normals)
            jid = self._jid[sh]
        else:  # pinocchio rows: (shape, obstacle, joint, shape * n_o + obstacle)
            self._prev.write_rows(sides, sides.cols[3], sel.normals)
            jid = sides.cols[2]
        if sh_l is not self._named[0] and sh_l != self._named[0]:  # the names of the rows
            names, links = self._names, self._links
            self._named = (sh_l, [names[i] for i in sh_l], [links[i] for i in sh_l])
        _, geometry_names, link_names = self._named
        return AvoidancePoints(jid, sel.pa, sel.pb, sel.distances, sel.normals, sh, ob,
                               list(geometry_names), list(link_names), sel.clearance, sel.exact,
                               sel.penetrating, sel.fallbacks, sel.pairs, empty)

    def _fallback(self, shapes: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Directions for pairs whose witness points coincide (see the module docstring)."""
        obstacles = self.obstacles
        return fallback_directions(self._prev.table, shapes, obs, self.geometry.centers,
                                   lambda j: obstacles[j].bounding_sphere()[0])


def avoidance_points(
    robot: Robot,
    obstacles: Sequence[Obstacle] | Obstacle,
    rho0: float,
    *,
    geometry: RobotGeometry | None = None,
    horizon: float | None = None,
) -> AvoidancePoints:
    """One-shot convenience: the avoidance points of ``robot`` at its current
    configuration (``robot.update(q)`` must have run). For a control loop keep
    a :class:`DistanceQuery` instead (it reuses coal objects between cycles)."""
    obs = [obstacles] if isinstance(obstacles, Obstacle) else list(obstacles)
    query = DistanceQuery(geometry or RobotGeometry(robot), obs, rho0, horizon=horizon)
    return query.compute(robot)
