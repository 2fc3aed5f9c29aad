"""Robot–robot distance queries: self-collision of one robot, or two robots.

API
---
::

    geom = RobotGeometry(robot)                     # the robot's collision shapes
    query = SelfDistanceQuery(geom, 0.1, exclude=[("panda_link5", "panda_hand")])
    robot.update(q)
    pts = query.compute(robot)                      # SelfAvoidancePoints
    pts.distances, pts.normals                      # (k,), (k, 3)
    pts.points_a, pts.joint_ids_a                   # side a: witness point and its joint
    pts.points_b, pts.joint_ids_b                   # side b
    J = pts.relative_jacobians(robot)               # (k, 3, nv): J_a(p_a) − J_b(p_b)
    rows = pts.distance_jacobians(robot)            # (k, nv): ρ̇ = rows @ q̇

Two robots (e.g. two booms on one carrier), each with its own pinocchio model::

    query = SelfDistanceQuery(geom_a, 0.3, other=geom_b)
    robot_a.update(qa); robot_b.update(qb)
    pts = query.compute(robot_a, robot_b)
    J = pts.relative_jacobians(robot_a, robot_b)    # (k, 3, nv_a + nv_b) over (q̇_a, q̇_b)

Pairs and conventions
---------------------
The pairs are a :class:`~taskqp.geometry.self_pairs.SelfPairSet`
(``query.pairs``): for one robot every pair of shapes on different links
but adjacent ones (the same or parent/child pinocchio joints; kept with
``adjacent=True``) and the ``exclude`` list of link pairs (SRDF
``disable_collisions`` style, either order); for two robots every shape of
the first × every shape of the second but the excluded ``(link of the
first, link of the second)`` pairs. ``query.pairs.excluded()`` says which
link pairs were left out and why; ``query.always_within(configurations)``
lists the link pairs that overlap in every configuration given (SRDF's
"always in collision": candidates for ``exclude``).

Side **a** is a shape of ``geometry``, side **b** a shape of ``other`` (for
self-collision: of ``geometry``, listed after a). Each row is the closest
pair of one link pair (``per="link"``, default) or shape pair
(``per="shape"``) within ρ₀, closest first, with

* ``points_a``, ``points_b`` (k, 3): the witness points (world, m),
* ``distances`` (k,): the signed distance ρ (m, negative = penetration depth),
* ``normals`` (k, 3): unit, **from b towards a**: ``points_a − points_b = ρ n``
  (the convention of :class:`~taskqp.geometry.results.AvoidancePoints` with b
  the obstacle), so ``ρ̇ = nᵀ (J_a(p_a) − J_b(p_b)) q̇``,
* ``joint_ids_a``, ``joint_ids_b``: the pinocchio joints carrying the points
  (of the first robot, and of the second robot or the first),
* ``shapes_a``, ``shapes_b``, ``links_a``, ``links_b``: which shapes and links.

Per cycle
---------
As :class:`~taskqp.geometry.distance.DistanceQuery`: one pinocchio
GeometryModel holds the pairs (built when the geometry changes, never per
cycle); pairs of two primitives are computed every cycle in C++ and culled
beyond the ``horizon`` (default 2 ρ₀) on their exact distance, the others
(meshes, convex hulls) are culled on their bounding spheres first (one
vectorised bound over those pairs); one ``pin.updateGeometryPlacements`` +
``pin.computeDistances`` computes the active pairs with signed distances,
and witness points are read only for the selected rows. For two robots the
second robot's shapes sit on joint 0 of that model and their world
placements are written each cycle (one write per shape). ``clearance`` is
the minimum signed distance over the pair set, exact below the horizon and a
lower bound beyond it (``clearance_exact``). Where the witness points
coincide (touching contact) the normal falls back to coal's normal, the
previous cycle's normal of the same shape pair, the direction between the
shapes' bounding-sphere centres, then +z (counted in ``fallback_normals``).

*One pass.* When every pair is two primitives (no mesh: nothing for the
broad phase) and pinocchio's results are read through the result table
(:mod:`taskqp.geometry.result_table`), :meth:`SelfDistanceQuery._one_pass`
does the cycle without the general path's batch and selection objects: the
clearance is the smallest distance (every pair is culled on its exact
distance), one Python pass picks the candidates (none per group when every
pair is its own group), one gather reads the selected rows, the normals are
the unit differences of the witness points. Its result is the general
path's, bit for bit (tests compare the two on random Panda and UR5
configurations); at a touching contact or a non-finite value it hands the
same distances to the general path. While the same pairs stay selected the
index arrays of the result (shapes, joints) are the same read-only objects
from cycle to cycle; points, distances and normals are fresh. For the
Panda's 42 capsule pairs of ``taskqp bench --only selfcol`` a cycle of
:meth:`SelfDistanceQuery.compute` costs ~27 µs alone (~40 µs inside the
controller loop), of which pinocchio and coal ~3 µs.

*In pair order.* A reader that takes the rows in pair order — the hard damper served by
the QP alone, whose rows go in the order of their pair keys ``a · n_b + b``, which rise
along the pairs — calls :meth:`SelfDistanceQuery.compute_in_pair_order` instead: where the
one pass applies, with ``per="shape"`` and one robot, the rows within ρ₀ in pair order
(:class:`SelfPairOrder`), not sorted, so their index data (:class:`PairRows`) changes only
when a pair enters or leaves ρ₀, not when two rows swap their distance order. With
``every_pair=True`` the rows are every pair of the set, within ρ₀ or not (``padded``: some
are not), so their index data never changes: the fixed rows of a damper that reserves a row
per pair. :attr:`SelfDistanceQuery.last` — closest first, what
:meth:`~SelfDistanceQuery.compute` gives, bit for bit — is then built when first read (the
pairs within ρ₀ only).

*Held.* A reader that forms the rows of every pair itself (the held floor of
:class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance`) asks
:meth:`SelfDistanceQuery.steady_pairs` for pinocchio's distances alone while the pairs
stay the same, makes the pair-order cycle's tests in its own kernel, and hands the rows
to :meth:`SelfDistanceQuery.steady_result`: the same :class:`SelfPairOrder`, whose unit
normals are formed when first read.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

from taskqp.errors import InputError
from taskqp.geometry.narrow_phase import EPS_WITNESS, InPairOrder, PairRows, coal_normals
from taskqp.geometry.results import SelfAvoidancePoints, relative_jacobians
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
from taskqp.geometry.self_pairs import LinkPair, SelfPairSet, SelfPinocchioPairs
from taskqp.model.robot import Robot
from taskqp.validation import as_float

__all__ = ["SelfAvoidancePoints", "SelfDistanceQuery", "SelfPairOrder", "SelfPairSet"]


def unit_normals(w: np.ndarray) -> np.ndarray:
    """The unit normals b → a (k, 3) of result rows ``w`` (k, 10: ρ, coal's normal, p_a,
    p_b; m): the witness points' unit difference ``(p_a − p_b)/|p_a − p_b|`` (a new
    array; non-finite where the points coincide)."""
    n: np.ndarray = w[:, 4:7] - w[:, 7:10]
    n /= np.sqrt(np.vecdot(n, n))[:, None]
    return n


class SelfPairOrder(InPairOrder):
    """The rows of one cycle in pair order (:meth:`SelfDistanceQuery.compute_in_pair_order`;
    the fields of :class:`~taskqp.geometry.narrow_phase.InPairOrder`, sides a and b):
    every shape pair within ρ₀ — or, asked for every pair, every pair of the set
    (``padded``: some of them beyond ρ₀; ``closest`` is then the smallest distance of all)
    —, side a major, so their keys ``a · n_b + b`` rise; the ``clearance`` exact when
    some pair is within the horizon (always, unless ``padded``);
    ``joint_ids_a``/``joint_ids_b`` (k,) the joints carrying the points, ``keys`` (k,) the
    pair keys, rising (read-only, and the same objects while the same pairs are rows).
    ``normals`` given as None are formed from ``w`` when first read
    (:func:`unit_normals`: the same floats as when given)."""

    __slots__ = ("_normals", "joint_ids_a", "joint_ids_b", "keys", "padded")

    def __init__(self, rows: PairRows, w: np.ndarray, normals: np.ndarray | None,
                 distances: list[float], closest: float, clearance: float, penetrating: int,
                 pairs_checked: int, padded: bool = False) -> None:
        super().__init__(rows, w, distances, closest, clearance, penetrating, pairs_checked)
        self._normals = normals
        self.padded = padded
        cols = rows.cols  # (a, b, joint of a, joint of b, a · n_b + b)
        self.joint_ids_a: np.ndarray = cols[2]
        self.joint_ids_b: np.ndarray = cols[3]
        self.keys: np.ndarray = cols[4]

    @property
    def normals(self) -> np.ndarray:
        """(k, 3) unit, b → a (read-only)."""
        n = self._normals
        if n is None:
            n = self._normals = unit_normals(self.w)
            n.flags.writeable = False
        return n

    @normals.setter
    def normals(self, value: np.ndarray) -> None:
        self._normals = value

    def normals_later(self) -> np.ndarray:
        """:attr:`normals` (a callable for a reader that may never need them)."""
        return self.normals

    @property
    def points_a(self) -> np.ndarray:
        """(k, 3) m, world."""
        return self.w[:, 4:7]

    @property
    def points_b(self) -> np.ndarray:
        """(k, 3) m, world."""
        return self.w[:, 7:10]

    def relative_jacobians(self, robot: Robot) -> np.ndarray:
        """``J_a(p_a) − J_b(p_b)`` (k, 3, nv) (:meth:`SelfAvoidancePoints.relative_jacobians`)."""
        return relative_jacobians(robot, self.joint_ids_a, self.joint_ids_b, self.points_a,
                                  self.points_b)


class SelfDistanceQuery:
    """Per-cycle distance query between robot shapes (see the module docstring).

    Parameters
    ----------
    geometry : RobotGeometry
    rho0 : float
        Influence distance ρ₀ (m, > 0): pairs closer than this give avoidance points.
    other : RobotGeometry | None
        A second robot's geometry; None = self-collision of ``geometry``.
    exclude : iterable of (str, str)
        Link pairs never checked.
    adjacent : bool
        Self-collision: also check links on parent/child joints (default False).
    horizon : float | None
        Pairs farther than this (m, >= ρ₀) are culled (default ``2·ρ₀``).
    per : "link" | "shape"
        One avoidance point per link pair (default) or per shape pair.
    """

    def __init__(self, geometry: RobotGeometry, rho0: float, *,
                 other: RobotGeometry | None = None, exclude: Iterable[LinkPair] = (),
                 adjacent: bool = False, horizon: float | None = None,
                 per: Per = "link") -> None:
        self.geometry = check_geometry("geometry", geometry)
        self.other = None if other is None else check_geometry("other", other)
        self.rho0, self.horizon = influence_range(rho0, horizon)
        self.per = check_per(per)
        self.pairs = SelfPairSet(self.geometry, self.other, exclude=exclude, adjacent=adjacent,
                                 per=self.per)
        self._pp: SelfPinocchioPairs | None = None
        self._always = np.zeros(0, dtype=bool)
        self._prev = PreviousNormals(0, 0)  # last normal per shape pair (a, b)
        self._links_a: list[str] = []
        self._links_b: list[str] = []
        # the rows of the last one-pass result and their link names
        self._named: tuple[PairRows | None, list[str], list[str]] = (None, [], [])
        self._last: SelfAvoidancePoints | None = SelfAvoidancePoints.empty(
            two_robots=self.pairs.two_robots)
        self._lazy: SelfPairOrder | None = None  # the rows last returned in pair order

    @property
    def last(self) -> SelfAvoidancePoints:
        """The avoidance points of the last cycle, closest first (built on first read after
        a cycle in pair order: :meth:`compute_in_pair_order`)."""
        got = self._last
        if got is None:
            lazy = self._lazy
            assert lazy is not None
            got = self._last = self._sorted(lazy)
        return got

    @last.setter
    def last(self, value: SelfAvoidancePoints) -> None:
        self._last, self._lazy = value, None

    @property
    def pinocchio_pairs(self) -> SelfPinocchioPairs | None:
        """The pairs' pinocchio GeometryModel and result table of the last cycle (None
        before the first; made anew when a geometry changes)."""
        return self._pp

    def _narrow_phase(self) -> SelfPinocchioPairs:
        """The pinocchio pairs, rebuilt when a geometry changed."""
        ps = self.pairs
        if ps.stale():
            ps.build()
            self._pp = None
        if self._pp is None:
            self._pp = SelfPinocchioPairs(ps)
            # the mask of the pairs computed every cycle: the same object each
            # cycle (never written), so the active pairs are set once
            self._always = ps.cheap.copy()
            self._prev = PreviousNormals(len(ps.geometry), len(ps.side_b))
            self._links_a = [s.link for s in ps.geometry.shapes_view]
            self._links_b = [s.link for s in ps.side_b.shapes_view]
            self._named = (None, [], [])
        return self._pp

    def compute(self, robot: Robot | None = None, other: Robot | None = None
                ) -> SelfAvoidancePoints:
        """All robot–robot avoidance points of this cycle (``update(q)`` must
        have run on ``robot`` and, for two robots, on ``other``; defaults:
        the geometries' robots)."""
        out = self._run(robot, other, False)
        assert isinstance(out, SelfAvoidancePoints)
        return out

    def compute_in_pair_order(self, robot: Robot | None = None, every_pair: bool = False
                              ) -> SelfPairOrder | None:
        """The cycle of :meth:`compute` for a reader that takes the rows in pair order and
        has no use for them closest first (the module docstring): where the one pass
        applies (every pair two primitives, the result table in use), for one robot with
        ``per="shape"``, some pair within ρ₀ and no touching contact, the rows within ρ₀
        in pair order; :attr:`last` is then built when first read. ``every_pair``: every
        pair of the set is a row, within ρ₀ or not, and no pair within ρ₀ is needed. None
        when it does not apply: :meth:`compute` has run instead (read :attr:`last`)."""
        out = self._run(robot, None, self.per == "shape" and self.other is None, every_pair)
        return out if isinstance(out, SelfPairOrder) else None

    def _run(self, robot: Robot | None, other: Robot | None, in_pair_order: bool,
             every_pair: bool = False) -> SelfAvoidancePoints | SelfPairOrder:
        """One cycle: the rows in pair order when asked and possible, else the avoidance
        points (kept as :attr:`last` either way)."""
        geom = self.geometry
        robot = robot or geom.robot
        geom.update(robot)
        gb = geom
        if self.other is not None:
            gb = self.other
            gb.update(other or gb.robot)
        pp = self._narrow_phase()
        ps = self.pairs
        two = ps.two_robots
        if len(ps) == 0:
            self.last = SelfAvoidancePoints.empty(two_robots=two)
            return self.last
        hz = self.horizon
        lbs: np.ndarray | None = None
        far: np.ndarray | None = None
        dist: list[float] | None = None  # the pairs' distances, once computed
        if not ps.bounded.size:  # every pair two primitives: one pass when it can
            dist = pp.compute(robot.model, robot.kinematics, self._always)
            if in_pair_order and pp.table.ok and pp.single_keys and pp.keys_rise:
                rows = self._pair_order(pp, dist, every_pair)
                if rows is not None:
                    self._last, self._lazy = None, rows
                    return rows
            out = self._one_pass(pp, dist) if pp.table.ok else None
            if out is not None:
                self.last = out
                return out
        if ps.bounded.size:  # bounding-sphere bound of the non-primitive pairs
            ia, ib = ps.a[ps.bounded], ps.b[ps.bounded]
            diff = geom.centers[ia] - gb.centers[ib]
            lbs = np.sqrt(np.einsum("ij,ij->i", diff, diff)) - ps.bound_rsum
            keep = lbs <= hz
            far = ~keep
            near = self._always.copy()
            near[ps.bounded] = keep
        else:
            near = self._always
        pb = pp.run(robot.model, robot.kinematics, near, self.rho0, hz, dist)
        sel = select([] if pb is None else [pb], lbs, far, math.inf, hz, coal_normals,
                     self._fallback)
        if sel.a_list is None:
            out = SelfAvoidancePoints.empty(sel.clearance, sel.exact, two, sel.penetrating,
                                            sel.pairs)
            self.last = out
            return out
        sa, sb = sel.a, sel.b
        sides = sel.sides
        if sides is None:
            self._prev.write(sa, sb, sel.normals)
            ja, jb = geom.joint_ids[sa], gb.joint_ids[sb]
        else:  # pinocchio rows: (a, b, joint of a, joint of b, a * n_b + b, ...)
            self._prev.write_rows(sides, sides.cols[4], sel.normals)
            ja, jb = sides.cols[2], sides.cols[3]
        self.last = SelfAvoidancePoints(
            joint_ids_a=ja,
            joint_ids_b=jb,
            points_a=sel.pa,
            points_b=sel.pb,
            distances=sel.distances,
            normals=sel.normals,
            shapes_a=sa,
            shapes_b=sb,
            links_a=[self._links_a[i] for i in sel.a_list],
            links_b=[self._links_b[k] for k in sb.tolist()],
            clearance=sel.clearance,
            clearance_exact=sel.exact,
            penetrating=sel.penetrating,
            fallback_normals=sel.fallbacks,
            pairs_checked=sel.pairs,
            two_robots=two,
        )
        return self.last

    def _pair_order(self, pp: SelfPinocchioPairs, dist: list[float], every_pair: bool = False
                    ) -> SelfPairOrder | None:
        """:meth:`_one_pass` in pair order (every pair its own group, the keys rising along
        the pairs): the same rows, distances and normals, not sorted; ``every_pair``: every
        pair a row (the previous normals then kept for every pair). None when a row needs
        more (a non-finite value, a touching contact, no row within ρ₀ unless
        ``every_pair``)."""
        total = sum(dist)
        if total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
            return None
        rho0 = self.rho0
        dmin = min(dist)
        padded = False
        if every_pair:  # every pair a row, within ρ₀ or not
            chosen, d_sel, closest = pp.active_ids, dist, dmin
            padded = max(dist) > rho0
        elif dmin > rho0:  # no row (the clearance exact or a bound: the one pass says)
            return None
        elif max(dist) <= rho0:  # every pair a row
            chosen, d_sel, closest = pp.active_ids, dist, dmin
        else:
            sel = [r for r, dk in enumerate(dist) if dk <= rho0]
            ids = pp.active_ids
            chosen, d_sel = [ids[r] for r in sel], [dist[r] for r in sel]
            closest = min(d_sel)
        if closest <= EPS_WITNESS and min(map(abs, d_sel)) <= EPS_WITNESS:
            return None  # touching: coal's normal or a fallback
        got = self._gather(pp, chosen, closest, lambda: d_sel)
        if got is None:
            return None
        rows, w, n = got
        n.flags.writeable = False  # (this cycle's own normals: held, not copied)
        self._prev.write_rows(rows, rows.cols[4], n, copy=False)
        n_neg = sum(x < 0 for x in dist) if dmin < 0 else 0
        return SelfPairOrder(rows, w, n, d_sel, closest, dmin, n_neg, len(dist), padded)

    def steady_pairs(self, robot: Robot, pp: SelfPinocchioPairs
                     ) -> list[float] | None:
        """For a reader that forms the rows of every pair itself (the held floor of
        :meth:`~taskqp.tasks.self_collision.SelfCollisionAvoidance._held_cycle`): the
        cycle's start as :meth:`compute_in_pair_order` makes it — the geometry marked —,
        then, while ``pp`` is still the query's pinocchio pairs (no geometry changed),
        pinocchio's distances of every pair (m, in pair order; the rows in ``pp.table``).
        None when it is not (nothing computed: :meth:`compute_in_pair_order` then takes
        the cycle)."""
        self.geometry.update(robot)
        if pp is not self._pp or self.pairs.stale():
            return None
        return pp.compute(robot.model, robot.kinematics, self._always)

    def steady_result(self, pp: SelfPinocchioPairs, rows: PairRows, w: np.ndarray,
                      dist: list[float], closest: float, padded: bool) -> SelfPairOrder:
        """The result of a cycle of every pair (``compute_in_pair_order(every_pair=True)``)
        from the rows ``w`` (k, 10) the reader copied out of ``pp.table`` after
        :meth:`steady_pairs` (``rows`` every pair's, ``dist`` their ρ, ``closest`` the
        smallest, ``padded`` whether some ρ > ρ₀; the reader's kernel made
        :meth:`_pair_order`'s tests): the same
        :class:`SelfPairOrder`, its normals formed when read while no pair is within
        :data:`~taskqp.geometry.narrow_phase.EPS_WITNESS`, and the pairs' last normals
        with it. Kept as :attr:`last` (built on first access)."""
        normals = None  # (all apart: the unit differences, when read)
        if closest <= EPS_WITNESS:  # some penetrating, none touching (the reader's test)
            normals, _ = coal_normals(dist, rows.b_list, w[:, 4:7], w[:, 7:10], None)
            normals.flags.writeable = False
        n_neg = sum(x < 0 for x in dist) if closest < 0 else 0
        got = SelfPairOrder(rows, w, normals, dist, closest, closest, n_neg, len(dist), padded)
        self._prev.write_rows(rows, rows.cols[4],
                              got.normals_later if normals is None else normals, copy=False)
        self._last, self._lazy = None, got
        return got

    def _sorted(self, po: SelfPairOrder) -> SelfAvoidancePoints:
        """:attr:`last` of a cycle in pair order: its rows closest first (a stable sort by
        distance: ties in key order, the one pass's order), as :meth:`_one_pass` gives
        them (the rows within ρ₀ of a padded cycle)."""
        d = po.distances
        if po.padded:
            rho0 = self.rho0
            order = sorted([i for i, dk in enumerate(d) if dk <= rho0], key=d.__getitem__)
            if not order:  # (the one pass's result without a row)
                return SelfAvoidancePoints.empty(po.clearance, po.clearance <= self.horizon,
                                                 False, po.penetrating, po.pairs_checked)
        else:
            order = sorted(range(len(d)), key=d.__getitem__)
        pp = self._pp
        assert pp is not None
        pairs = po.rows.pairs
        rows = pp.pair_rows([pairs[i] for i in order], last=False)
        idx = np.array(order, dtype=np.intp)
        w, n = po.w.take(idx, 0), po.normals.take(idx, 0)
        links_a, links_b = self._link_names(rows)
        c = rows.cols
        return SelfAvoidancePoints(c[2], c[3], w[:, 4:7], w[:, 7:10], w[:, 0], n, c[0], c[1],
                                   list(links_a), list(links_b), po.clearance, True,
                                   po.penetrating, 0, po.pairs_checked, False)

    def _fallback(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Directions for shape pairs whose witness points coincide: the previous
        normal, else from b's bounding-sphere centre to a's, else +z."""
        centers_b = self.pairs.side_b.centers
        return fallback_directions(self._prev.table, a, b, self.geometry.centers,
                                   lambda k: centers_b[k])

    def _one_pass(self, pp: SelfPinocchioPairs, dist: list[float]) -> SelfAvoidancePoints | None:
        """The cycle of :meth:`compute` when every pair is two primitives (all
        computed by pinocchio, culled on their exact distance) and the result
        table is in use: the general path's result (``run`` + ``select``),
        bit for bit, in one pass. None when a row needs more (no pair, a
        non-finite value, a touching contact): the general path then takes
        the same ``dist``."""
        if not dist:
            return None
        total = sum(dist)
        if total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
            return None
        hz, rho0 = self.horizon, self.rho0
        dmin = min(dist)
        # every pair is culled on its exact distance, so the clearance is the
        # smallest distance: exact when within the horizon (select()'s rule:
        # no pair within -> the smallest culled one, a lower bound)
        clearance, exact = dmin, dmin <= hz
        if pp.single_keys:  # every pair its own group: no reduction
            picks = sorted([(dk, key, p) for (p, key), dk in zip(pp.active_keys, dist,
                                                                 strict=True) if dk <= rho0])
        else:
            best: dict[int, tuple[float, int, int]] = {}
            get = best.get
            for (p, key), dk in zip(pp.active_keys, dist, strict=True):
                # in pair order: ties in a group go to the first; key < 0: clearance only
                if key >= 0 and dk <= rho0:
                    cur = get(key)
                    if cur is None or dk < cur[0]:
                        best[key] = (dk, key, p)
            picks = sorted(best.values())  # by distance, then group
        n_neg = sum(x < 0 for x in dist) if dmin < 0 else 0
        two = self.pairs.two_robots
        if not picks:
            return SelfAvoidancePoints.empty(clearance, exact, two, n_neg, len(dist))
        d0 = picks[0][0]
        if d0 <= EPS_WITNESS and min(abs(e[0]) for e in picks) <= EPS_WITNESS:
            return None  # touching: coal's normal or a fallback
        got = self._gather(pp, [e[2] for e in picks], d0, lambda: [e[0] for e in picks])
        if got is None:
            return None
        rows, w, n = got
        self._prev.write_rows(rows, rows.cols[4], n)
        links_a, links_b = self._link_names(rows)
        c = rows.cols
        return SelfAvoidancePoints(c[2], c[3], w[:, 4:7], w[:, 7:10], w[:, 0], n, c[0], c[1],
                                   list(links_a), list(links_b), clearance, exact, n_neg, 0,
                                   len(dist), two)

    def _gather(self, pp: SelfPinocchioPairs, pairs: list[int], closest: float,
                distances: Callable[[], list[float]]
                ) -> tuple[PairRows, np.ndarray, np.ndarray] | None:
        """The rows of ``pairs`` (none touching; ``closest`` their smallest distance, m):
        ``(their index data, their (k, 10) results copied from the table — ρ, coal's
        normal, p_a, p_b —, the unit normals b → a)``: the witness points' unit
        difference when all are apart, else :func:`coal_normals` on ``distances()``
        (their distances, asked for only then). None when a normal is not finite."""
        rows = pp.pair_rows(pairs)
        w = pp.table.view.take(rows.idx, 0)
        if closest > EPS_WITNESS:  # all apart: the unit difference (coal_normals' first case)
            n = unit_normals(w)
        else:  # some penetrating, none touching
            n, _ = coal_normals(distances(), rows.b_list, w[:, 4:7], w[:, 7:10], None)
        if not math.isfinite(float(np.add.reduce(n, None))):
            return None
        return rows, w, n

    def _link_names(self, rows: PairRows) -> tuple[list[str], list[str]]:
        """The links of sides a and b of ``rows`` (kept for the last rows named)."""
        if rows is not self._named[0]:
            la, lb = self._links_a, self._links_b
            self._named = (rows, [la[i] for i in rows.a_list], [lb[k] for k in rows.b_list])
        return self._named[1], self._named[2]

    def always_within(self, configurations: Iterable[np.ndarray], distance: float = 0.0,
                      robot: Robot | None = None) -> list[LinkPair]:
        """Link pairs of the pair set closer than ``distance`` (m, <= ρ₀; 0 =
        overlapping) at every configuration given — SRDF's "always in
        collision", candidates for ``exclude`` (e.g. Franka's link1–link3
        capsules overlap in every posture). One robot only; the robot is left
        at the last configuration."""
        if self.other is not None:
            raise InputError("always_within: for the pairs of one robot (other is set)")
        d = as_float("distance", distance)
        if d > self.rho0:
            raise InputError(f"distance: must be <= rho0 ({self.rho0:g} m), got {d}")
        robot = robot or self.geometry.robot
        common: set[LinkPair] | None = None
        for k, q in enumerate(configurations):
            robot.update(robot.check_configuration(q, f"configurations[{k}]"))
            pts = self.compute(robot)
            close = {(a, b) for a, b, dk in zip(pts.links_a, pts.links_b, pts.distances.tolist(),
                                                strict=True) if dk <= d}
            common = close if common is None else common & close
        return [p for p in self.pairs.link_pairs if common is not None and p in common]

    def __repr__(self) -> str:
        return f"SelfDistanceQuery({self.pairs!r}, rho0={self.rho0:g}, per={self.per!r})"
