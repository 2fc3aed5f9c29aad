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
*Narrow phase in C++.* Every pair with a solid obstacle (all kinds but
point clouds) goes to coal through pinocchio: one ``pinocchio.GeometryModel``
holds the robot shapes (on their joints) and the obstacles (on joint 0, their
placements rewritten when they move), with every shape × obstacle pair
(robot first: witness points come back as (robot, obstacle)); each cycle the
pairs to compute are activated, and one ``pin.updateGeometryPlacements`` +
``pin.computeDistances`` computes them (GJK/EPA, analytic for primitive
pairs) with signed distances (``enable_signed_distance``), so that
penetration gives the negative depth. From Python only the distances of the
activated pairs are read (inactive pairs hold stale results), grouped per
(link, obstacle) as they are read, and witness points only for the closest
pair of each group within ρ₀ (coal's normal only at touching contact). Octree
pairs (and every pair, should pinocchio refuse the model) are called one by
one from Python, with coal functors and result objects built once per pair
and reused.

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
numpy call costs ~1 µs there), and the witness points of pinocchio's results
cost ~0.3 µs each to read, hence reading them only for the selected rows.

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
import pinocchio as pin

from taskqp.errors import InputError
from taskqp.geometry.obstacles import Box, Capsule, Cylinder, Obstacle, Plane, PointCloud, Sphere
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.model.robot import Robot
from taskqp.validation import as_float

log = logging.getLogger("taskqp.geometry.distance")

__all__ = ["AvoidancePoints", "DistanceQuery", "avoidance_points", "segment_points_distance"]

_EPS_WITNESS = 1e-7  # m: below this |ρ| the witness difference has no usable direction
_EPS_AXIS = 1e-12  # m: a cloud point this close to a capsule axis has no direction
# coal primitives: a pair of two is cheaper to compute in C++ than to bound in numpy
_PRIMITIVES = frozenset(("sphere", "capsule", "box", "cylinder"))
_PrimitiveObstacle = (Sphere, Box, Capsule, Cylinder, Plane)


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


_Entry = tuple[float, int, Any, int, int]  # (d, group key, payload, shape, obstacle)


class _Batch:
    """Narrow-phase output of one path (pinocchio, coal loop, KD-tree cloud).

    ``dmin``, ``n_neg``, ``n_bad``: the smallest finite distance, the number of
    negative ones and of non-finite ones over the pairs the path computed
    within the horizon (they feed the clearance); ``lb`` the smallest exact
    distance of pairs it computed but culled (primitive pairs beyond the
    horizon); ``pairs``: how many it computed. ``best``: per group key
    (``DistanceQuery._gkey`` of the shape — its link, or itself with
    ``per="shape"`` — times the obstacle count, plus the obstacle) the
    closest candidate — a pair with ``d <= ρ₀`` on a moving joint — as ``(d,
    key, payload, shape, obstacle)``. :meth:`witness` gives, for the payloads
    of the candidates finally selected, ``(p_robot (k, 3), p_obstacle (k, 3),
    n (k, 3), foot_r (k,) | None, used)``: ``n`` is NaN where no direction is
    known yet (the fallbacks fill it); ``foot_r`` the capsule radius of
    point-cloud rows, whose ``p_robot`` is then the axis foot (robot point =
    foot − r n, formed once the normal is final); ``used`` how many rows took
    coal's own normal (a fallback, counted).
    """

    __slots__ = ("best", "dmin", "lb", "n_bad", "n_neg", "pairs")

    def __init__(self, dl: list[float], best: dict[int, _Entry]) -> None:
        self.lb = math.inf  # smallest exact distance of pairs culled beyond the horizon
        total = sum(dl)
        if not dl:
            self.dmin, self.n_neg, self.n_bad = math.inf, 0, 0
        elif total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
            good = [x for x in dl if math.isfinite(x)]
            self.dmin = min(good, default=math.inf)
            self.n_neg = sum(x < 0 for x in good)
            self.n_bad = len(dl) - len(good)
        else:
            self.dmin = min(dl)
            self.n_neg = sum(x < 0 for x in dl) if self.dmin < 0 else 0
            self.n_bad = 0
        self.pairs = len(dl)
        self.best = best

    @staticmethod
    def group(dl: list[float], shapes: list[int], obs: list[int], gkey: list[int], n_o: int,
              rho0: float) -> dict[int, _Entry]:
        """The closest candidate per group; payload = the row index."""
        best: dict[int, _Entry] = {}
        for r, dk in enumerate(dl):
            if -math.inf < dk <= rho0:
                i = shapes[r]
                g = gkey[i]
                if g >= 0:  # the fixed base cannot move away: clearance only
                    key = g * n_o + obs[r]
                    cur = best.get(key)
                    if cur is None or dk < cur[0]:
                        best[key] = (dk, key, r, i, obs[r])
        return best

    def witness(self, payloads: list[Any], d: list[float], obs: list[int],
                query: DistanceQuery) -> _Witness:
        raise NotImplementedError


_Witness = tuple[np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None", int]


class _PinBatch(_Batch):
    """pinocchio results: the payloads are result proxies, read on selection."""

    __slots__ = ()

    def witness(self, payloads: list[Any], d: list[float], obs: list[int],
                query: DistanceQuery) -> _Witness:
        # robot first: point 1 on the robot, normal robot -> obstacle
        pr = np.array([x.getNearestPoint1() for x in payloads])
        po = np.array([x.getNearestPoint2() for x in payloads])
        nc = None  # coal's normal is only needed at touching contact
        if min(map(abs, d)) <= _EPS_WITNESS:
            nc = -np.array([x.normal for x in payloads])
        n, used = query._coal_normals(d, obs, pr, po, nc)
        return pr, po, n, None, used


class _CoalBatch(_Batch):
    """Coal results of the Python loop: witness points and coal's normal
    (oriented obstacle -> robot) as arrays over the candidates."""

    __slots__ = ("nc", "po", "pr")

    def __init__(self, dl: list[float], best: dict[int, _Entry], pr: np.ndarray,
                 po: np.ndarray, nc: np.ndarray) -> None:
        super().__init__(dl, best)
        self.pr, self.po, self.nc = pr, po, nc

    def witness(self, payloads: list[Any], d: list[float], obs: list[int],
                query: DistanceQuery) -> _Witness:
        pr, po, nc = self.pr[payloads], self.po[payloads], self.nc[payloads]
        n, used = query._coal_normals(d, obs, pr, po, nc)
        return pr, po, n, None, used


class _CloudBatch(_Batch):
    """Exact point-cloud rows (KD-tree path), as arrays over the shapes found."""

    __slots__ = ("foot", "n", "p_obs", "radius")

    def __init__(self, dl: list[float], best: dict[int, _Entry], pairs: int, foot: np.ndarray,
                 p_obs: np.ndarray, n: np.ndarray, radius: np.ndarray) -> None:
        super().__init__(dl, best)
        self.pairs = pairs
        self.foot, self.p_obs, self.n, self.radius = foot, p_obs, n, radius

    def witness(self, payloads: list[Any], d: list[float], obs: list[int],
                query: DistanceQuery) -> _Witness:
        return (self.foot[payloads], self.p_obs[payloads], self.n[payloads],
                self.radius[payloads], 0)


class _ObstacleState:
    """Broad-phase data of the obstacle list, re-read per obstacle when its
    ``version`` (pose or shape) changes. ``stamp`` counts changes of the set
    of live obstacles (enabled and not empty), ``pose_stamp`` any change."""

    def __init__(self, obstacles: list[Obstacle]) -> None:
        n = len(obstacles)
        self.stamp = 0
        self.pose_stamp = 0
        self.version = [-1] * n
        self.enabled: list[bool | None] = [None] * n  # None: not read yet
        self.geometry_id = [0] * n
        self.center = np.zeros((n, 3))
        self.radius = np.zeros(n)
        self.empty = np.zeros(n, dtype=bool)
        self.is_cloud = np.array([isinstance(o, PointCloud) for o in obstacles], dtype=bool)
        self.is_plane = [isinstance(o, Plane) for o in obstacles]
        self.any_plane = any(self.is_plane)
        self.primitive = np.array([isinstance(o, _PrimitiveObstacle) for o in obstacles],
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


class _Layout:
    """Broad-phase masks, fixed until the shapes or the set of live obstacles
    change; :meth:`refresh` re-reads what depends on the obstacles' poses.

    ``always``: pairs of two primitives (sphere, capsule, box, cylinder,
    plane), computed exactly every cycle — in C++ one costs less than its
    bound test in numpy — and culled on their exact distance. ``bounded``:
    the other pairs that count (meshes, convex hulls, point clouds), culled
    on the bounding-sphere bound; ``bound_any`` says whether there are any.
    """

    def __init__(self, geom: RobotGeometry, st: _ObstacleState) -> None:
        en = geom.enabled
        prim = np.array([s.kind in _PRIMITIVES for s in geom.shapes_view], dtype=bool)
        pairs = en[:, None] & st.live  # the pairs that count
        self.always = pairs & prim[:, None] & st.primitive
        self.bounded = pairs & ~self.always
        self.bound_any = bool(self.bounded.any())
        is_plane = np.array(st.is_plane, dtype=bool)
        self.planes = np.flatnonzero(is_plane & self.bounded.any(axis=0))
        self.bound_radius = geom.bound_radius[:, None]
        self.rplane = np.where(en & ~prim, geom.bound_radius, -math.inf)[:, None]
        self.pose_stamp = -1

    def refresh(self, st: _ObstacleState) -> None:
        # R_r + R_o for the bounded pairs, -inf for the rest (primitive pairs,
        # disabled shapes, disabled or empty obstacles): their bound becomes
        # +inf, never near and never the smallest culled bound
        self.rsum = np.where(self.bounded, self.bound_radius + st.radius, -math.inf)
        self.plane_nt = st.plane_normal[self.planes].T.copy()
        self.plane_off = st.plane_offset[self.planes]
        self.pose_stamp = st.pose_stamp


class _PinocchioPairs:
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
        for s in shapes:
            gm.addGeometryObject(pin.GeometryObject(s.name, s.joint_id, pin.SE3(s.placement),
                                                    s.geometry))
        n_s, n_o = len(shapes), len(obstacles)
        self.cols = cols.tolist()
        self.obstacles = [obstacles[j] for j in self.cols]
        n_p = len(self.obstacles)
        for p, o in enumerate(self.obstacles):
            gm.addGeometryObject(pin.GeometryObject(f"obstacle:{self.cols[p]}:{o.name}", 0,
                                                    pin.SE3(o.rotation, o.position), o.geometry))
        for i in range(n_s):
            for p in range(n_p):
                gm.addCollisionPair(pin.CollisionPair(i, n_s + p))
        gd = gm.createData()
        for req in gd.distanceRequests:
            req.enable_signed_distance = True
        self.gm, self.gd = gm, gd
        # per pair: (shape, obstacle) and its group key (-1: on the fixed base)
        self.pair_ij = [(i, j) for i in range(n_s) for j in self.cols]
        self.pair_key = [gkey[i] * n_o + j if gkey[i] >= 0 else -1 for i, j in self.pair_ij]
        # primitive pairs: computed whatever their bound, culled on their distance
        prim_s = [s.kind in _PRIMITIVES for s in shapes]
        self.pair_cheap = [prim_s[i] and bool(primitive[j]) for i, j in self.pair_ij]
        # element proxies: they read the current result on access (~5x cheaper
        # than indexing gd.distanceResults every cycle)
        self.results = list(gd.distanceResults)
        self.objects = [gm.geometryObjects[n_s + p] for p in range(n_p)]
        self.versions = [o.version for o in self.obstacles]
        self.active = np.zeros((gm.ngeoms, gm.ngeoms), dtype=bool)
        self.pairs_block = self.active[:n_s, n_s:]  # (n_s, n_p) view: pair (i, p)
        self._near: np.ndarray | None = None  # the mask of the last run and its pair ids
        self._pids: list[int] = []
        self._rows: list[tuple[Any, bool, int, int, int]] = []

    def run(self, robot: Robot, near: np.ndarray, rho0: float, horizon: float
            ) -> _PinBatch | None:
        """Exact distances of the pairs ``near`` (n_s, n_p) marks."""
        gm, gd = self.gm, self.gd
        if near is self._near:  # the same mask object as last cycle (the layout's, never
            pids = self._pids  # written): the active pairs are already set
        else:
            pids = np.flatnonzero(near).tolist()  # shape-major = pair index i * n_p + p
            self.pairs_block[...] = near
            gd.setActiveCollisionPairs(gm, self.active)
            self._near, self._pids = near, pids
            # per active pair: (result proxy, culled on its distance?, group key, shape, obstacle)
            self._rows = [(self.results[p], self.pair_cheap[p], self.pair_key[p], *self.pair_ij[p])
                          for p in pids]
        if not pids:
            return None
        versions = self.versions
        for p, o in enumerate(self.obstacles):
            if o.version != versions[p]:  # moved: rewrite its placement
                versions[p] = o.version
                self.objects[p].placement = pin.SE3(o.rotation, o.position)
        pin.updateGeometryPlacements(robot.model, robot.data, gm, gd)
        pin.computeDistances(gm, gd)
        dl: list[float] = []
        best: dict[int, _Entry] = {}
        lb = math.inf
        for x, cheap, key, i, j in self._rows:  # shape-major: ties in a group go to the first
            dk = x.min_distance
            if dk > horizon and cheap:  # culled on its exact distance
                if dk < lb:
                    lb = dk
                continue
            dl.append(dk)
            # witness points are read later, if selected; key < 0: on the fixed base
            if key >= 0 and -math.inf < dk <= rho0:
                cur = best.get(key)
                if cur is None or dk < cur[0]:
                    best[key] = (dk, key, x, i, j)
        batch = _PinBatch(dl, best)
        batch.lb, batch.pairs = lb, len(pids)
        return batch


_Z3 = np.zeros((0, 3))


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
        self._pairs: _PinocchioPairs | None = None
        self._pairs_failed: tuple[Any, ...] | None = None
        self._layout: _Layout | None = None
        self._layout_key: tuple[int, int] | None = None
        self._jid_list: list[int] = []
        self._gkey: list[int] = []
        self._names: list[str] = []
        self._links: list[str] = []
        self._prim: list[bool] = []
        self.obstacles: list[Obstacle] = []
        self.set_obstacles(obstacles)
        self.last = AvoidancePoints.empty()
        self._prev = np.zeros((0, 0, 3))  # last normal per (shape, obstacle), NaN = none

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
        self.obstacles = obs
        self._cache.clear()
        self._state = _ObstacleState(obs)
        self._pairs = None
        self._pairs_failed = None
        self._layout = None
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

    def _pinocchio_pairs(self) -> _PinocchioPairs | None:
        """The pinocchio narrow phase for the current shapes and solid obstacles
        (rebuilt when either changes; None if pinocchio refuses the model, in
        which case the per-pair coal loop is used)."""
        st = self._state
        pp = self._pairs
        if pp is not None and pp.stamp == (self.geometry.version, st.pose_stamp):
            return pp  # nothing moved or changed since the key was last checked
        key = (self.geometry.version, *(st.geometry_id[j] for j in st.solid.tolist()))
        if pp is not None and pp.key == key:
            pp.stamp = (self.geometry.version, st.pose_stamp)
            return pp
        self._pairs = None
        if self._pairs_failed == key:
            return None
        try:
            self._pairs = _PinocchioPairs(self.geometry, self.obstacles, st.solid, key,
                                          self._gkey, st.primitive)
            self._pairs.stamp = (self.geometry.version, st.pose_stamp)
        except (RuntimeError, ValueError, TypeError) as exc:  # pinocchio/coal refused a pair
            log.warning("distance query: pinocchio narrow phase unavailable (%s); using the "
                        "per-pair coal loop", exc)
            self._pairs_failed = key
        return self._pairs

    def _current_layout(self) -> _Layout:
        geom, st = self.geometry, self._state
        key = (geom.version, st.stamp)
        lay = self._layout
        if lay is None or self._layout_key != key:
            lay = self._layout = _Layout(geom, st)
            self._layout_key = key
        if lay.pose_stamp != st.pose_stamp:
            lay.refresh(st)
        return lay

    # ------------------------------------------------------------ per cycle
    def compute(self, robot: Robot | None = None) -> AvoidancePoints:
        """All avoidance points of this cycle (``robot.update(q)`` must have run)."""
        geom = self.geometry
        robot = robot or geom.robot
        geom.update(robot)
        if self._cache_geometry_version != geom.version:
            self._cache.clear()
            self._plan = None
            self._cache_geometry_version = geom.version
            self._jid_list = geom.joint_ids.tolist()
            # group of each shape (its link or itself), -1 on the fixed base
            groups = geom.link_index.tolist() if self.per == "link" else range(len(geom))
            self._gkey = [g if jid > 0 else -1
                          for g, jid in zip(groups, self._jid_list, strict=True)]
            self._names = [s.name for s in geom.shapes_view]
            self._links = [s.link for s in geom.shapes_view]
            self._prim = [s.kind in _PRIMITIVES for s in geom.shapes_view]
        obstacles = self.obstacles
        n_s, n_o = len(geom), len(obstacles)
        if self._prev.shape[:2] != (n_s, n_o):
            self._prev = np.full((n_s, n_o, 3), np.nan)
        if n_s == 0 or n_o == 0:
            self.last = AvoidancePoints.empty()
            return self.last
        hz = self.horizon
        st = self._state
        st.sync(obstacles)
        lay = self._current_layout()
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
        batches: list[_Batch] = []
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
                    cb, lbc = self._cloud_segments(j, cloud, plan)
                    lb_min = min(lb_min, lbc)
                    if cb is not None:
                        batches.append(cb)
                col &= ~geom.segment_like
                if not col.any():
                    continue
            og = cloud.octree(self._cloud_box(cloud, np.flatnonzero(col)))
            if og is None:  # no point anywhere near: nothing within the horizon
                lb_min = min(lb_min, hz)
                col[:] = False
            else:
                octree_geoms[j] = og
        # ---- solid obstacles: coal in C++ through pinocchio
        rest = bool(octree_geoms)
        if st.solid.size:
            sub = near if st.all_solid else near[:, st.solid]
            pp = self._pinocchio_pairs() if sub.any() else None
            if pp is not None:
                pb = pp.run(robot, sub, self.rho0, hz)
                if pb is not None:
                    batches.append(pb)
                if rest:
                    near[:, st.solid] = False
            elif self._pairs_failed is not None:
                rest = True
        # ---- octree pairs (and solid pairs if pinocchio refused them): coal from Python
        if rest:
            jj, ii = np.nonzero(near.T)  # obstacle-major
            if ii.size:
                batches.append(self._coal_pairs(ii, jj, octree_geoms))
        self.last = self._assemble(batches, lbs, far, lb_min, st.n_empty)
        return self.last

    def _coal_normals(self, d: list[float], obs: list[int], pr: np.ndarray, po: np.ndarray,
                      nc: np.ndarray | None) -> tuple[np.ndarray, int]:
        """Unit normals (obstacle → robot) of coal rows: from the witness points,
        ``(p_r − p_o)/ρ``; where |ρ| is too small for a direction, coal's own
        normal ``nc`` (oriented obstacle → robot) when it is a finite unit
        vector, else NaN (for the later fallbacks); for a plane always its free
        direction. Returns ``(n, number of rows that took coal's normal)``."""
        n = pr - po
        is_plane = self._state.is_plane
        used = 0
        if min(map(abs, d)) > _EPS_WITNESS:
            norm = np.sqrt(np.add.reduce(n * n, 1))
            if min(d) < 0:  # (p_r - p_o)/rho: flip the penetrating rows
                norm *= np.sign(d)
            n /= norm[:, None]
        else:
            assert nc is not None
            for r, dr in enumerate(d):
                if abs(dr) > _EPS_WITNESS:
                    n[r] /= math.copysign(math.sqrt(float(n[r] @ n[r])), dr)
                    continue
                c = nc[r]  # touching contact: coal's normal when it is a unit vector
                cn = math.sqrt(float(c @ c))
                if math.isfinite(cn) and abs(cn - 1.0) < 1e-3 and not is_plane[obs[r]]:
                    n[r] = c / cn
                    used += 1
                else:
                    n[r] = np.nan
        if self._state.any_plane and any(is_plane[j] for j in obs):
            # a plane's collision line is its free direction
            free = self._state.free_direction
            for r, j in enumerate(obs):
                if is_plane[j]:
                    n[r] = free[j]
        return n, used

    # ------------------------------------------------------------- coal path
    def _coal_pairs(self, ii: np.ndarray, jj: np.ndarray, octree_geoms: dict[int, Any]
                    ) -> _CoalBatch:
        """Exact coal distances of the pairs (shape ``ii[k]``, obstacle ``jj[k]``),
        one coal call from Python each: octree pairs, and every pair when the
        pinocchio narrow phase is unavailable."""
        obstacles = self.obstacles
        req = self.request
        rho0, hz = self.rho0, self.horizon
        prim, prim_o = self._prim, self._state.primitive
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
        best = _Batch.group(cd, cs, co, self._gkey, len(obstacles), rho0)
        if not cd:
            batch = _CoalBatch(dl, best, _Z3, _Z3, _Z3)
        else:
            pr, po, nc = np.array(p1), np.array(p2), np.array(nl)
            if oct_rows:
                self._check_octree_order(np.array(cs), np.array(oct_rows), pr, po, nc)
            batch = _CoalBatch(dl, best, pr, po, nc)
        batch.lb, batch.pairs = lb, ii.size
        return batch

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
                        ) -> tuple[_Batch | None, float]:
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
        # robot point = foot - r n, formed in _assemble after any fallback
        d = (dl - rr).tolist()
        best = _Batch.group(d, shapes.tolist(), [j] * len(d), self._gkey, len(self.obstacles),
                            self.rho0)
        return _CloudBatch(d, best, plan.idx.size, foot, p_obs, n, rr), lb

    # -------------------------------------------------------------- assembly
    def _empty(self, clearance: float, exact: bool, penetrating: int, pairs: int,
               empty: int) -> AvoidancePoints:
        out = AvoidancePoints.empty(clearance, exact=exact)
        out.penetrating, out.pairs_checked, out.empty_obstacles = penetrating, pairs, empty
        return out

    def _assemble(self, batches: list[_Batch], lbs: np.ndarray | None, far: np.ndarray | None,
                  lb_clouds: float, empty: int) -> AvoidancePoints:
        """Clearance over all computed pairs and the culled bounds; avoidance
        points for the closest candidate of each group (see :class:`_Batch`)."""
        if not batches:
            dmin, penetrating, pairs, n_bad = math.inf, 0, 0, 0
        elif len(batches) == 1:
            b0 = batches[0]
            dmin, penetrating, pairs, n_bad = b0.dmin, b0.n_neg, b0.pairs, b0.n_bad
        else:
            dmin = min(b.dmin for b in batches)
            penetrating = sum(b.n_neg for b in batches)
            pairs = sum(b.pairs for b in batches)
            n_bad = sum(b.n_bad for b in batches)
        if n_bad:  # belt and braces: never hand a NaN on
            log.warning("distance query: %d pair(s) with a non-finite coal distance dropped",
                        n_bad)
        # clearance over every computed pair and the bounds of the culled ones
        # (> H, and H for point-cloud pairs without a point within H): the
        # bounds are needed only when no computed pair is within the horizon
        if dmin <= self.horizon:
            clearance, exact = dmin, True
        else:
            lb_min = min(lb_clouds, min((b.lb for b in batches), default=math.inf))
            if lbs is not None:
                lb_min = min(lb_min, float(lbs.min(initial=math.inf, where=far)))
            clearance, exact = min(dmin, lb_min), bool(dmin <= lb_min)
        if not batches:
            out = AvoidancePoints.empty(clearance, exact=not math.isfinite(clearance))
            out.empty_obstacles = empty
            return out
        # the closest candidate per (link or shape, obstacle) group, closest first
        if len(batches) == 1:
            b0 = batches[0]
            sel = sorted(b0.best.values())  # by distance, then group (keys are unique)
            if not sel:
                return self._empty(clearance, exact, penetrating, pairs, empty)
            dist_l, _, payloads, sh_l, ob_l = (list(c) for c in zip(*sel, strict=True))
            pr, po, n, foot_r, used = b0.witness(payloads, dist_l, ob_l, self)
        else:  # a group may span paths (a cloud's KD and octree rows): the first wins ties
            merged: dict[int, tuple[_Entry, int]] = {}
            for bi, b in enumerate(batches):
                for key, v in b.best.items():
                    cur = merged.get(key)
                    if cur is None or v[0] < cur[0][0]:
                        merged[key] = (v, bi)
            picks = sorted(merged.values())
            if not picks:
                return self._empty(clearance, exact, penetrating, pairs, empty)
            sel = [v for v, _ in picks]
            dist_l = [s[0] for s in sel]
            ob_l = [s[4] for s in sel]
            parts, order = [], []
            for bi, b in enumerate(batches):
                mine = [k for k, (_, pb) in enumerate(picks) if pb == bi]
                if mine:
                    parts.append(b.witness([sel[k][2] for k in mine], [dist_l[k] for k in mine],
                                           [ob_l[k] for k in mine], self))
                    order.extend(mine)
            inv = np.argsort(order)
            pr, po, n = (np.concatenate([x[c] for x in parts])[inv] for c in range(3))
            foot_r = None
            if any(x[3] is not None for x in parts):
                foot_r = np.concatenate([x[3] if x[3] is not None else np.zeros(x[0].shape[0])
                                         for x in parts])[inv]
            used = sum(x[4] for x in parts)
            sh_l = [s[3] for s in sel]
        jid_of = self._jid_list
        ints = np.array([sh_l, ob_l, [jid_of[i] for i in sh_l]], dtype=np.int64)
        sh, ob, jid = ints[0], ints[1], ints[2]
        dist = np.array(dist_l)
        fallbacks = used
        if not math.isfinite(float(np.add.reduce(n, None))):
            # NaN witness points (never seen) give NaN normals: drop those rows
            ok = np.isfinite(po).all(axis=1) & np.isfinite(pr).all(axis=1)
            if not ok.all():
                log.warning("distance query: %d pair(s) with non-finite witness points dropped",
                            int((~ok).sum()))
                sh, ob, jid, dist = sh[ok], ob[ok], jid[ok], dist[ok]
                pr, po, n = pr[ok], po[ok], n[ok]
                foot_r = foot_r[ok] if foot_r is not None else None
                sh_l = sh.tolist()
                if not sh_l:
                    return self._empty(clearance, exact, penetrating, pairs, empty)
            bad = np.flatnonzero(~np.isfinite(n).all(axis=1))
            if bad.size:
                fallbacks += int(bad.size)
                n[bad] = self._fallback(sh[bad], ob[bad])
        if foot_r is not None:  # point-cloud rows: robot point = foot - r n
            pr = pr - foot_r[:, None] * n
        self._prev[sh, ob] = n
        names, links = self._names, self._links
        return AvoidancePoints(
            joint_ids=jid,
            robot_points=pr,
            obstacle_points=po,
            distances=dist,
            normals=n,
            geometry_indices=sh,
            obstacle_indices=ob,
            geometry_names=[names[i] for i in sh_l],
            links=[links[i] for i in sh_l],
            clearance=clearance,
            clearance_exact=exact,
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
            if not math.isnan(self._prev[i, j, 0]):  # the previous cycle's normal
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
