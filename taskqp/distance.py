"""Distance queries: robot geometry × obstacles → obstacle avoidance points.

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
*Broad phase.* Every robot shape and obstacle has an enclosing sphere; the
lower bound ``|c_r − c_o| − R_r − R_o`` (for a plane: the signed distance of
``c_r`` minus ``R_r``) culls pairs farther than the **horizon** (default
``2·ρ₀``) before coal is called.

*Narrow phase.* Pairs inside the horizon go to coal (GJK/EPA, analytic for
primitive pairs), with signed distances (``enable_signed_distance``) so that
penetration gives the negative depth. Coal functors and result objects are
built once per pair and reused every cycle.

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
they silently return the previous (smaller) value: every result is
``clear()``-ed before each call. (3) For an octree pair in penetration coal
returns the depth of *one* overlapping cell (the traversal prunes the other
cells once a negative distance is found): negative, but not necessarily the
deepest; the same holds for a mesh surface crossed in several places.

Clearance
---------
``clearance`` is the minimum signed distance over all enabled robot shapes
and all obstacles. It is **exact whenever it is below the horizon** (every
pair that could be that close was computed exactly). Beyond the horizon it
is a lower bound: the smallest broad-phase bound of the culled pairs (or H
for point-cloud pairs with no point within the horizon), never more than the
truth; ``clearance_exact`` says which. With no (non-empty) obstacle it is
``inf``.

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
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import coal
import numpy as np

from .collision import RobotGeometry
from .errors import InputError
from .obstacles import Obstacle, Plane, PointCloud
from .robot import Robot
from .validation import as_float

log = logging.getLogger("taskqp.distance")

__all__ = ["AvoidancePoints", "DistanceQuery", "avoidance_points", "segment_points_distance"]

_EPS_WITNESS = 1e-7  # m: below this |ρ| the witness difference has no usable direction
_EPS_AXIS = 1e-12  # m: a cloud point this close to a capsule axis has no direction
_NAN3 = np.full(3, np.nan)


@dataclass(slots=True)
class AvoidancePoints:
    """Obstacle avoidance points of one cycle (batched; see the module docstring).

    Row i is the closest point pair of link ``links[i]`` and obstacle
    ``obstacle_indices[i]``; rows are sorted by distance, closest first.
    """

    joint_ids: np.ndarray  # (k,) int, pinocchio joint carrying the robot point
    robot_points: np.ndarray  # (k, 3) m, world
    obstacle_points: np.ndarray  # (k, 3) m, world
    distances: np.ndarray  # (k,) m, signed
    normals: np.ndarray  # (k, 3) unit, obstacle -> robot
    geometry_indices: np.ndarray  # (k,) int, index into RobotGeometry.shapes
    obstacle_indices: np.ndarray  # (k,) int, index into the query's obstacle list
    geometry_names: list[str] = field(default_factory=list)
    links: list[str] = field(default_factory=list)
    clearance: float = math.inf  # m, min signed distance robot-obstacles
    clearance_exact: bool = True
    penetrating: int = 0  # shape-obstacle pairs with a negative distance
    fallback_normals: int = 0
    pairs_checked: int = 0  # pairs sent to the narrow phase
    empty_obstacles: int = 0  # point clouds without points (skipped)

    def __len__(self) -> int:
        return int(self.distances.shape[0])

    @classmethod
    def empty(cls, clearance: float = math.inf, exact: bool = True) -> AvoidancePoints:
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, dtype=np.int64)
        return cls(zi, z3, z3.copy(), np.zeros(0), z3.copy(), zi.copy(), zi.copy(),
                   clearance=clearance, clearance_exact=exact)


def segment_points_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Distances (k,) of points (k, 3) to segments a–b ((k, 3) or (3,)) and the
    closest points on the segments (k, 3), m."""
    d = b - a
    L2 = np.einsum("...i,...i->...", d, d)
    w = points - a
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(L2 > 0, np.einsum("...i,...i->...", w, d) / np.where(L2 > 0, L2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    foot = a + t[..., None] * d
    diff = points - foot
    return np.sqrt(np.einsum("ij,ij->i", diff, diff)), foot


def _first_of_runs(sorted_keys: np.ndarray) -> np.ndarray:
    """Boolean mask of the first element of each run of equal keys."""
    first = np.empty(sorted_keys.size, dtype=bool)
    if sorted_keys.size:
        first[0] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    return first


class _PairCache:
    """A coal functor and result object kept for one shape–obstacle pair."""

    __slots__ = ("functor", "key", "octree_first", "result")

    key: tuple[int, int]

    def __init__(self, key: tuple[int, int], functor: Any, octree_first: bool) -> None:
        self.key = key
        self.functor = functor
        self.result = coal.DistanceResult()
        self.octree_first = octree_first


class _SamplingPlan:
    """Axis samples of the capsule/sphere shapes for the point-cloud KD query.

    Fixed per geometry version: every shape is rigid, so its length, radius,
    sample count and search radii never change between cycles.
    """

    def __init__(self, geometry: RobotGeometry, horizon: float, spacing: float | None) -> None:
        idx = np.flatnonzero(geometry.enabled & geometry.segment_like)
        shapes = geometry.shapes_view
        p0 = np.array([shapes[i].p0 for i in idx.tolist()]).reshape(-1, 3)
        p1 = np.array([shapes[i].p1 for i in idx.tolist()]).reshape(-1, 3)
        L = np.linalg.norm(p1 - p0, axis=1)
        r = geometry.radius[idx]
        reach = r + horizon
        sp = 0.4 * reach if spacing is None else np.full(idx.size, spacing)
        # m intervals and m + 1 samples including both ends (a point whose
        # closest axis point is an end is then exactly that far from a sample)
        with np.errstate(invalid="ignore", divide="ignore"):
            m = np.where(L > 0, np.maximum(1, np.ceil(L / sp)), 0)
        m = np.where(np.isfinite(m), m, 1).astype(np.int64)
        s = np.where(m > 0, L / np.maximum(m, 1), 0.0)
        cnt = m + 1
        rep = np.repeat(np.arange(idx.size), cnt)
        start = np.repeat(np.cumsum(cnt) - cnt, cnt)
        self.idx = idx
        self.radius = r
        self.rep = rep
        self.starts = np.cumsum(cnt) - cnt
        self.frac = (np.arange(rep.size) - start) / np.maximum(m, 1)[rep]
        self.half_s2 = (0.25 * s * s)[rep]
        self.s_pos = (s > 0)[rep]
        self.Rq = np.sqrt(reach[rep] ** 2 + self.half_s2)
        self.Rq_max = float(self.Rq.max()) * (1.0 + 1e-12) if rep.size else 0.0
        self.Rq_shape = self.Rq[self.starts] if rep.size else np.zeros(0)
        L2 = L * L
        self.inv_L2 = np.where(L2 > 0, 1.0 / np.where(L2 > 0, L2, 1.0), 0.0)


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
        per: Literal["link", "shape"] = "link",
        sample_spacing: float | None = None,
    ) -> None:
        if not isinstance(geometry, RobotGeometry):
            raise InputError(f"geometry: expected a RobotGeometry, got {type(geometry).__name__}")
        self.geometry = geometry
        self.rho0 = as_float("rho0", rho0, minimum=0.0, strict=True)
        if horizon is None:
            hz = 2.0 * self.rho0
        elif isinstance(horizon, int | float) and horizon == math.inf:
            hz = math.inf
        else:
            hz = as_float("horizon", horizon)
        if hz < self.rho0:
            raise InputError(f"horizon: must be >= rho0 ({self.rho0:g} m), got {hz}")
        self.horizon = hz
        if per not in ("link", "shape"):
            raise InputError(f"per: expected 'link' or 'shape', got {per!r}")
        self.per = per
        self.sample_spacing = None if sample_spacing is None else as_float(
            "sample_spacing", sample_spacing, minimum=0.0, strict=True)
        self.request = coal.DistanceRequest()
        self.request.enable_signed_distance = True
        self._cache: dict[int, tuple[Any, list[_PairCache | None], Any, bool]] = {}
        self._cache_geometry_version = -1
        self._plan: _SamplingPlan | None = None
        self.obstacles: list[Obstacle] = []
        self.set_obstacles(obstacles)
        self.last = AvoidancePoints.empty()
        self._prev = np.zeros((0, 0, 3))
        self._prev_ok = np.zeros((0, 0), dtype=bool)

    # ------------------------------------------------------------- set-up
    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacle list (coal functors are rebuilt on demand)."""
        if isinstance(obstacles, Obstacle):
            obstacles = [obstacles]
        obs = list(obstacles)
        for i, o in enumerate(obs):
            if not isinstance(o, Obstacle):
                raise InputError(f"obstacles[{i}]: expected a taskqp obstacle (Sphere, Box, ...), "
                                 f"got {type(o).__name__}")
        self.obstacles = obs
        self._cache.clear()
        self._prev = np.zeros((0, 0, 3))

    def add_obstacle(self, obstacle: Obstacle) -> None:
        self.set_obstacles([*self.obstacles, obstacle])

    def _table(self, j: int, obstacle_geometry: Any, octree: bool) -> list[_PairCache | None]:
        """Per-shape coal functors of obstacle ``j`` (rebuilt when either side's
        coal geometry changes)."""
        key = (self.geometry.version, self.obstacles[j].geometry_version, id(obstacle_geometry))
        entry = self._cache.get(j)
        if entry is None or entry[0] != key:
            entry = (key, [None] * len(self.geometry), obstacle_geometry, octree)
            self._cache[j] = entry
        return entry[1]

    def _functor(self, i: int, j: int) -> _PairCache:
        _, table, ogeom, octree = self._cache[j]
        g = self.geometry[i].geometry
        functor = coal.ComputeDistance(ogeom, g) if octree else coal.ComputeDistance(g, ogeom)
        pc = _PairCache((i, j), functor, octree)
        table[i] = pc
        return pc

    # ------------------------------------------------------------ per cycle
    def compute(self, robot: Robot | None = None) -> AvoidancePoints:
        """All avoidance points of this cycle (``robot.update(q)`` must have run)."""
        geom = self.geometry
        geom.update(robot)
        if self._cache_geometry_version != geom.version:
            self._cache.clear()
            self._plan = None
            self._cache_geometry_version = geom.version
        obstacles = self.obstacles
        n_s, n_o = len(geom), len(obstacles)
        if self._prev.shape[:2] != (n_s, n_o):
            self._prev = np.zeros((n_s, n_o, 3))
            self._prev_ok = np.zeros((n_s, n_o), dtype=bool)
        if n_s == 0 or n_o == 0:
            self.last = AvoidancePoints.empty()
            return self.last
        hz = self.horizon
        # ---- broad phase, all obstacles at once: lower bounds lbs (n_s, n_o)
        C = np.zeros((n_o, 3))
        Ro = np.zeros(n_o)
        live = np.zeros(n_o, dtype=bool)
        planes: list[int] = []
        clouds: list[int] = []
        empty = 0
        for j, obs in enumerate(obstacles):
            if not obs.enabled:
                continue
            if obs.is_empty:
                empty += 1
                continue
            live[j] = True
            if isinstance(obs, Plane):
                planes.append(j)
            else:
                C[j], Ro[j] = obs.bounding_sphere()
                if isinstance(obs, PointCloud):
                    clouds.append(j)
        diff = geom.centers[:, None, :] - C[None, :, :]
        lbs = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)) - geom.bound_radius[:, None] - Ro
        for j in planes:
            pl = obstacles[j]
            assert isinstance(pl, Plane)
            lbs[:, j] = (pl.offset - geom.centers @ pl.normal) - geom.bound_radius
        mask = geom.enabled[:, None] & live[None, :]
        near = mask & (lbs <= hz)
        far = mask & ~near
        lb_min = float(lbs[far].min()) if far.any() else math.inf
        batches: list[tuple[Any, ...]] = []  # see _assemble
        pairs = 0
        # ---- point clouds: exact KD path for capsules/spheres, octree for the rest
        octree_geoms: dict[int, Any] = {}
        for j in clouds:
            cloud = obstacles[j]
            assert isinstance(cloud, PointCloud)
            col = near[:, j]
            if not col.any():
                continue
            if cloud.method == "kdtree":
                plan = self._sampling_plan()
                if plan.idx.size and col[plan.idx].any():
                    batch, lbc = self._cloud_segments(j, cloud, plan)
                    lb_min = min(lb_min, lbc)
                    if batch is not None:
                        batches.append(batch)
                        pairs += plan.idx.size
                col &= ~geom.segment_like
                if not col.any():
                    continue
            og = cloud.octree(self._cloud_box(cloud, np.flatnonzero(col)))
            if og is None:  # no point anywhere near: nothing within the horizon
                lb_min = min(lb_min, hz)
                col[:] = False
            else:
                octree_geoms[j] = og
        # ---- narrow phase: one coal loop over every remaining pair
        jj, ii = np.nonzero(near.T)  # obstacle-major
        if ii.size:
            batches.append(self._coal_pairs(ii, jj, octree_geoms, planes))
            pairs += ii.size
        self.last = self._assemble(batches, lb_min, empty, pairs)
        return self.last

    # ------------------------------------------------------------- coal path
    def _coal_pairs(self, ii: np.ndarray, jj: np.ndarray, octree_geoms: dict[int, Any],
                    planes: list[int]) -> tuple[Any, ...]:
        """Exact coal distances of the pairs (shape ``ii[k]``, obstacle ``jj[k]``)."""
        geom = self.geometry
        obstacles = self.obstacles
        req = self.request
        rho0 = self.rho0
        transform = geom.transform
        dl: list[float] = []
        p1: list[np.ndarray] = []
        p2: list[np.ndarray] = []
        nl: list[np.ndarray] = []
        j_prev = -1
        table: list[_PairCache | None] = []
        tf_o = None
        octree = False
        for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
            if j != j_prev:
                obs = obstacles[j]
                octree = j in octree_geoms
                table = self._table(j, octree_geoms[j] if octree else obs.geometry, octree)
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
                if dk <= rho0:  # witness points are read only where they are used
                    p2.append(res.getNearestPoint1())
                    p1.append(res.getNearestPoint2())
                    nl.append(res.normal)
                    continue
            else:  # (shape, obstacle): normal robot -> obstacle
                dk = entry.functor(transform(i), tf_o, req, res)
                dl.append(dk)
                if dk <= rho0:
                    p1.append(res.getNearestPoint1())
                    p2.append(res.getNearestPoint2())
                    nl.append(-res.normal)
                    continue
            p1.append(_NAN3)
            p2.append(_NAN3)
            nl.append(_NAN3)
        d = np.array(dl)
        pr = np.array(p1)
        po = np.array(p2)
        nc = np.array(nl)
        if octree_geoms:
            rows = np.flatnonzero(np.isin(jj, list(octree_geoms)))
            if rows.size:
                self._check_octree_order(ii, rows, pr, po, nc)
        n = np.full(pr.shape, np.nan)
        use_w = np.abs(d) > _EPS_WITNESS
        if use_w.any():
            v = (pr[use_w] - po[use_w]) / d[use_w, None]
            norm = np.sqrt(np.einsum("ij,ij->i", v, v))
            n[use_w] = v / np.where(norm > 0, norm, 1.0)[:, None]
        rest = np.flatnonzero(~use_w)
        coal_n = np.zeros(ii.size, dtype=bool)
        if rest.size:  # touching contact: coal's normal when it is a unit vector
            cand = nc[rest]
            norm = np.linalg.norm(cand, axis=1)
            good = np.isfinite(norm) & (np.abs(norm - 1.0) < 1e-3)
            n[rest[good]] = cand[good] / norm[good, None]
            coal_n[rest] = True
        for j in planes:  # a plane's collision line is always its free direction
            rows = jj == j
            if rows.any():
                pl = obstacles[j]
                assert isinstance(pl, Plane)
                n[rows] = pl.free_direction
                coal_n[rows] = False
        return (ii.astype(np.int64), jj.astype(np.int64), d, pr, po, n, np.full(ii.size, np.nan),
                coal_n)

    def _check_octree_order(self, ii: np.ndarray, rows: np.ndarray, pr: np.ndarray,
                            po: np.ndarray, nc: np.ndarray) -> None:
        """Swap witness points (and flip the normal) of octree rows whose robot witness
        lies outside the robot shape's bounding box while the cloud's lies inside."""
        geom = self.geometry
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

    # -------------------------------------------------------- point cloud path
    def _cloud_box(self, cloud: PointCloud, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box (cloud frame) holding every point within the horizon of shapes ``idx``."""
        geom = self.geometry
        c, r = geom.centers[idx], geom.bound_radius[idx] + self.horizon
        lo, hi = (c - r[:, None]).min(axis=0), (c + r[:, None]).max(axis=0)
        if cloud.identity_pose:
            return lo, hi
        corners = np.array([[lo[0] if a else hi[0], lo[1] if b else hi[1], lo[2] if e else hi[2]]
                            for a in (0, 1) for b in (0, 1) for e in (0, 1)])
        local = (corners - cloud.position) @ cloud.rotation
        return local.min(axis=0), local.max(axis=0)

    def _sampling_plan(self) -> _SamplingPlan:
        if self._plan is None:
            self._plan = _SamplingPlan(self.geometry, self.horizon, self.sample_spacing)
        return self._plan

    def _cloud_segments(self, j: int, cloud: PointCloud, plan: _SamplingPlan
                        ) -> tuple[tuple[Any, ...] | None, float]:
        """Exact capsule/sphere distances to the points (KD-tree, two rounds)."""
        geom = self.geometry
        hz = self.horizon
        A = geom.A[plan.idx]
        B = geom.B[plan.idx]
        moved = not cloud.identity_pose
        if moved:  # work in the cloud frame
            Rc, tc = cloud.rotation, cloud.position
            A = (A - tc) @ Rc
            B = (B - tc) @ Rc
        D = B - A
        rep = plan.rep
        S = A[rep] + plan.frac[:, None] * D[rep]
        Rmax = plan.Rq_max
        # one box per shape: its samples grown by their search radius
        st, Rs = plan.starts, plan.Rq_shape[:, None]
        tree, P = cloud.kdtree((np.minimum.reduceat(S, st, axis=0) - Rs,
                                np.maximum.reduceat(S, st, axis=0) + Rs))
        if tree is None:
            return None, hz
        e, nn = tree.query(S, k=1, distance_upper_bound=Rmax)
        hit = e <= plan.Rq
        hs = np.flatnonzero(hit)
        if hs.size == 0:
            return None, hz
        # round 1: exact axis distance of each sample's nearest point -> U per shape
        own = rep[hs]
        X = P[nn[hs]]
        t = np.einsum("ij,ij->i", X - A[own], D[own]) * plan.inv_L2[own]
        np.clip(t, 0.0, 1.0, out=t)
        W = X - (A[own] + t[:, None] * D[own])
        delta1 = np.sqrt(np.einsum("ij,ij->i", W, W))
        per_sample = np.full(rep.size, math.inf)
        per_sample[hs] = delta1
        U = np.minimum.reduceat(per_sample, plan.starts)  # samples are grouped by shape
        # round 2: every point with axis distance <= U lies within sqrt(U^2 + s^2/4)
        # of a sample whose own nearest point is at most that far
        R2 = np.sqrt(U[rep] ** 2 + plan.half_s2)
        ex = np.flatnonzero(hit & plan.s_pos & (e <= R2))
        sph = hs[~plan.s_pos[hs]]  # spheres: the nearest point is the answer
        if ex.size:
            lists = tree.query_ball_point(S[ex], R2[ex], return_sorted=False)
            lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=ex.size)
            found = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64,
                                count=int(lens.sum()))
            owners = np.concatenate((rep[sph], np.repeat(rep[ex], lens)))
            cands = np.concatenate((nn[sph], found))
        else:
            owners, cands = rep[sph], nn[sph]
        X = P[cands]
        t = np.einsum("ij,ij->i", X - A[owners], D[owners]) * plan.inv_L2[owners]
        np.clip(t, 0.0, 1.0, out=t)
        F = A[owners] + t[:, None] * D[owners]
        W = F - X
        delta = np.sqrt(np.einsum("ij,ij->i", W, W))
        order = np.lexsort((delta, owners))
        so = owners[order]
        first = order[_first_of_runs(so)]
        sel = owners[first]
        dl = delta[first]
        n = W[first]
        ok = dl > _EPS_AXIS
        n[ok] /= dl[ok, None]
        n[~ok] = np.nan
        p_obs = X[first]
        foot = F[first]
        if moved:
            n = n @ Rc.T
            p_obs = p_obs @ Rc.T + tc
            foot = foot @ Rc.T + tc
        rr = plan.radius[sel]
        shapes = plan.idx[sel]
        # shapes with no point within the horizon contribute the bound H
        lb = hz if sel.size < plan.idx.size else math.inf
        # robot point = foot - r n, filled in _assemble after any fallback
        return (shapes, np.full(sel.size, j, dtype=np.int64), dl - rr, foot, p_obs, n, rr,
                np.zeros(sel.size, dtype=bool)), lb

    # -------------------------------------------------------------- assembly
    def _assemble(self, batches: list[tuple[Any, ...]], lb_min: float, empty: int,
                  pairs: int) -> AvoidancePoints:
        """Clearance over all computed pairs; avoidance points for the active ones.

        A batch is ``(shapes, obstacles, d, p_robot, p_obstacle, n, foot_radius,
        coal_normal_used)``, one row per pair; witness points and normals may be
        NaN for rows beyond ρ₀ (never read). For point-cloud rows ``p_robot`` is
        the capsule-axis foot and ``foot_radius`` the radius (robot point =
        foot − r n, formed once the normal is final); NaN for coal rows.
        """
        geom = self.geometry
        if not batches:
            out = AvoidancePoints.empty(lb_min, exact=not math.isfinite(lb_min))
            out.empty_obstacles = empty
            return out
        if len(batches) == 1:
            shapes, obs, d, pr, po, n, foot_r, coal_n = batches[0]
        else:
            shapes, obs, d, pr, po, n, foot_r, coal_n = (
                np.concatenate(c) for c in zip(*batches, strict=True))
        finite = np.isfinite(d)
        if not finite.all():  # belt and braces: never hand a NaN on
            log.warning("distance query: %d pair(s) with a non-finite coal distance dropped",
                        int((~finite).sum()))
            d = np.where(finite, d, math.inf)
        # clearance over every computed pair and the bounds of the culled ones
        dmin = float(d.min())
        clearance = min(dmin, lb_min)
        penetrating = int(np.count_nonzero(d < 0))
        # active avoidance points: within rho0, on a moving joint; one per group
        jid = geom.joint_ids[shapes]
        act = np.flatnonzero((d <= self.rho0) & (jid > 0))
        if act.size > 1:
            group = geom.link_index[shapes[act]] if self.per == "link" else shapes[act]
            key = group * len(self.obstacles) + obs[act]
            order = np.lexsort((d[act], key))
            sel = act[order[_first_of_runs(key[order])]]
            sel = sel[np.argsort(d[sel], kind="stable")]
        else:
            sel = act
        pr, po, n, foot_r = pr[sel], po[sel], n[sel], foot_r[sel]
        ok = np.isfinite(po).all(axis=1) & np.isfinite(pr).all(axis=1)
        if not ok.all():
            log.warning("distance query: %d pair(s) with non-finite witness points dropped",
                        int((~ok).sum()))
            sel, pr, po, n, foot_r = sel[ok], pr[ok], po[ok], n[ok], foot_r[ok]
        sh, ob = shapes[sel], obs[sel]
        bad = np.flatnonzero(~np.isfinite(n[:, 0]))
        fallbacks = int(bad.size) + int(np.count_nonzero(coal_n[sel]))
        if bad.size:
            n[bad] = self._fallback(sh[bad], ob[bad])
        from_foot = np.isfinite(foot_r)
        if from_foot.any():
            pr[from_foot] -= foot_r[from_foot, None] * n[from_foot]
        self._prev[sh, ob] = n
        self._prev_ok[sh, ob] = True
        shape_list = geom.shapes_view
        picked = [shape_list[i] for i in sh.tolist()]
        return AvoidancePoints(
            joint_ids=jid[sel],
            robot_points=pr,
            obstacle_points=po,
            distances=d[sel],
            normals=n,
            geometry_indices=sh,
            obstacle_indices=ob,
            geometry_names=[x.name for x in picked],
            links=[x.link for x in picked],
            clearance=clearance,
            clearance_exact=bool(dmin <= lb_min),
            penetrating=penetrating,
            fallback_normals=fallbacks,
            pairs_checked=pairs,
            empty_obstacles=empty,
        )

    def _fallback(self, shapes: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Directions for pairs whose witness points coincide (see the module docstring)."""
        out = np.empty((shapes.size, 3))
        geom = self.geometry
        for k, (i, j) in enumerate(zip(shapes.tolist(), obs.tolist(), strict=True)):
            if self._prev_ok[i, j]:
                out[k] = self._prev[i, j]
                continue
            c_o, _ = self.obstacles[j].bounding_sphere()
            v = geom.centers[i] - c_o
            nv = float(np.linalg.norm(v))
            out[k] = v / nv if nv > 1e-9 else (0.0, 0.0, 1.0)
        log.debug("fallback collision-line direction for %d pair(s)", shapes.size)
        return out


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
