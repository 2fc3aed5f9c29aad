"""Self-collision avoidance: link–link pairs of one robot as obstacle avoidance points.

Each cycle :class:`SelfCollisionAvoidance` queries the distances between the
robot's own links (:class:`~taskqp.geometry.self_distance.SelfDistanceQuery`:
adjacent links and the ``exclude`` list left out) and treats every link pair
i within the influence distance ρ₀ as an obstacle avoidance point of the
source's multiple-point law (Eqs 3.15–3.18) — the second link plays the
obstacle, but it moves too. With p_a, p_b the witness points on the two links
(fixed on their bodies), ρᵢ their signed distance and nᵢ the unit normal from
b towards a (``p_a − p_b = ρᵢ nᵢ``), the point's secondary task is the
velocity of p_a *relative to* p_b::

    J_i = J_a(p_a) − J_b(p_b)                   (3, nv)            (3.15, relative)
    ẋ_i = µ (1/ρᵢ − 1/ρ₀) (1/ρᵢ²) · nᵢ          for ρᵢ <= ρ₀      (3.17)

so that ``ρ̇ᵢ = nᵢᵀ J_i q̇``: the repulsion pushes the two links apart along
the collision line, whichever of them moves. The forms are
:class:`~taskqp.tasks.avoidance.ObstacleAvoidance`'s, from the same code
(:mod:`taskqp.tasks.avoidance_points`):

=====================================  ===================================================
reference solver, ``form="point"``     Eq. 3.18: q̇ = J̃_G ẋ + Σᵢ (I − J̃_G J_G) J̃_i ẋ_i
(default)                              with the relative J_i of each link pair
reference solver, ``form="line"``      the same with the row nᵢᵀ J_i and the speed |ẋ_i|
QP solver, ``hard=False``              the rows as a least-squares objective at
                                       ``priority`` with ``weight``
QP solver, ``hard=True``               the safety floor on the pair distance (the
                                       damper in discrete time, one row per shape
                                       pair), ρ̇ᵢ = nᵢᵀ (J_a − J_b) q̇ >= −(γ/dt)(ρᵢ −
                                       ρ_s) + mᵢ/dt (m/s; Eqs (1)–(4) of
                                       :mod:`taskqp.tasks.avoidance_points`), binding
                                       this level and those below; the objective stays
                                       for the reference law (``Use.REFERENCE``)
=====================================  ===================================================

A hard constraint never drops a row: when more rows are active than
``capacity``, the capacity is raised to the number of rows the query can
return (its shape pairs with ``hard=True``), the QP replans once, and a
warning says so (``capacity_growths`` counts it).

*Fixed rows.* When the capacity holds every shape pair — by default, for up to
:data:`FIXED_ROWS_MAX` pairs (the Panda's 42 capsule pairs), and after a
growth — the QP-only floor reserves one row per pair, in pair order: the rows
of pairs within ρ₀ are the damper's, the others padding (a zero row, lower
bound −inf, key −1). The rows then never move as pairs enter and leave ρ₀: no
new index data, no resized rows, and an active-set guess whose rows stay
where they were (a pair that leaves drops out of it by its key). The QP is
the same as with the rows of the pairs within ρ₀ alone.

*The held cycle.* With the compiled kernels, after a cycle of fixed rows
written into the QP plan's offer the task holds its floor: while nothing but q
and t changes (the same geometry, offer and parameters), the next cycle is
pinocchio's distances of every pair and one kernel call
(:func:`~taskqp.geometry.damper_kernels.steady_pair_floor`: the query's tests,
the rows' copy, the damper's rows and bounds with Eq. (4)'s margin), the same
floats and state as the full cycle; anything the kernel cannot take (a
touching contact, a non-finite value) goes the full way. The task has
:mod:`taskqp.replay`'s members, so its stack replays.

Which pairs
-----------
Every pair of links with shapes but adjacent ones (same or parent/child
pinocchio joints; ``adjacent=True`` keeps parent/child pairs) and the
``exclude`` list (SRDF ``disable_collisions`` style, either order). Pairs
that overlap in every posture (Franka's link1/link3 capsules) cannot be
pushed apart and must be excluded: ``SelfDistanceQuery.always_within``
finds them. ``between=(links_a, links_b)`` keeps only pairs with one link in
each group — e.g. the two booms of a twin-boom jumbo, leaving each boom's
own links out (its feed beam overhangs its boom head by design).

Logged per cycle (``errors()``): ``self_clearance`` (m, the minimum signed
link–link distance over the pair set; exact below the query horizon) and the
same value as ``clearance`` — the key the simulation's ``min_clearance`` and
``collisions`` read —, ``active_pairs`` (= ``active_points``), ``penetrating``
(shape pairs with ρ < 0), ``fallback_normals``, ``dropped_constraints``
(always 0), ``max_repulsive_speed`` (m/s), ``floor_margin`` (m, Eq. (4) of
:mod:`taskqp.tasks.avoidance_points`), ``capacity`` (damper rows
reserved) and ``pairs_checked``. An overlap is logged once when it starts and
once when it ends. Markers: the witness points of the closest pairs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from functools import partial
from threading import get_ident
from typing import Any, Literal

import numpy as np

from taskqp import laws
from taskqp.errors import FrameError, InputError
from taskqp.geometry.damper_kernels import DamperKernels, pair_state_views
from taskqp.geometry.damper_kernels import kernels as damper_kernels
from taskqp.geometry.narrow_phase import EPS_WITNESS, PairRows
from taskqp.geometry.results import SelfAvoidancePoints
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.self_distance import SelfDistanceQuery, SelfPairOrder
from taskqp.geometry.self_pairs import LinkPair, SelfPinocchioPairs
from taskqp.geometry.self_pairs import _link_pairs as link_pairs
from taskqp.model.robot import Robot
from taskqp.stack import Marker, MarkerKind
from taskqp.tasks.avoidance_points import (
    AvoidancePointsTask,
    ByArray,
    Form,
    HeldFloor,
    freeze_rows,
)
from taskqp.terms import Constraint, Feed, Offer, Term, Use

log = logging.getLogger("taskqp.tasks.self_collision")

__all__ = ["CAPACITY", "FIXED_ROWS_MAX", "SelfCollisionAvoidance"]

#: the most shape pairs whose rows the default capacity reserves all (fixed rows)
FIXED_ROWS_MAX = 64
#: the default capacity (damper rows) of a task with more pairs than that
CAPACITY = 16


def _exclusions(pairs: Any) -> list[LinkPair]:
    """``exclude`` as (link, link) pairs, checked now rather than at ``bind``."""
    if isinstance(pairs, str):
        raise InputError(f"exclude: expected a sequence of (link, link) pairs, got {pairs!r}")
    try:
        return link_pairs(pairs)
    except TypeError:
        raise InputError(f"exclude: expected a sequence of (link, link) pairs, got "
                         f"{type(pairs).__name__}") from None


def _link_group(name: str, group: Any) -> tuple[str, ...]:
    if isinstance(group, str):
        raise InputError(f"{name}: expected a sequence of link names, got the string {group!r}")
    try:
        links = tuple(group)
    except TypeError:
        raise InputError(f"{name}: expected a sequence of link names, got "
                         f"{type(group).__name__}") from None
    if not links or not all(isinstance(x, str) for x in links):
        raise InputError(f"{name}: expected a non-empty sequence of link names, got {group!r}")
    return links


def _deepest_pair(pts: SelfAvoidancePoints) -> str:
    """The closest pair of ``pts``, named (for the overlap message; rows closest first)."""
    if not len(pts):
        return ""
    return f"links {pts.links_a[0]!r} and {pts.links_b[0]!r}, {pts.distances[0]:.4g} m"


class SelfCollisionAvoidance(AvoidancePointsTask):
    """Repulsion of link–link avoidance points (Eqs 3.15–3.18 with relative Jacobians);
    see the module docstring.

    Parameters
    ----------
    rho0 : float
        Influence distance ρ₀ (m, > 0): link pairs closer than this are avoidance points.
    mu : float
        Repulsion gain µ (m⁴/s, >= 0) of Eq. 3.17.
    hard : bool
        Also emit the velocity damper on the pair distances for the QP.
    rho_s : float | None
        Security distance ρ_s (m, 0 <= ρ_s <= 0.99 ρ₀) of the damper; default 0.2 ρ₀.
    xi : float
        Damper speed ξ (m/s, > 0): the allowed closing speed of a pair at ρ₀.
    form : "point" | "line"
        3 rows J_i per pair (Eq. 3.18 as written) or 1 row nᵢᵀ J_i.
    exclude : sequence of (str, str)
        Link pairs never checked (either order; names are frames of the model).
    between : (sequence of str, sequence of str) | None
        Only check pairs with one link in each group (the groups must not share a link).
    adjacent : bool
        Also check links on parent/child joints (default False).
    capacity : int | None
        Damper rows reserved in the QP; raised when more pairs are active (never dropped).
        None (default): every shape pair's row (fixed rows, the module docstring) when the
        query has at most :data:`FIXED_ROWS_MAX` pairs, else 16.
    geometry : RobotGeometry | dict | None
        The robot's collision geometry, options for one, or None for ``RobotGeometry(robot)``.
    horizon : float | None
        Distance query horizon (m, >= ρ₀, default 2 ρ₀).
    per : "link" | "shape"
        One avoidance point per link pair (default) or per shape pair.
    rho_min : float
        Distance floor (m) of Eq. 3.17 (contact/penetration saturation).
    marked_pairs : int
        How many of the closest pairs the viewer marks (both witness points).
    """

    _feeding = True  # its damper's terms carry a Feed (StackItem.serve)

    def __init__(
        self,
        rho0: float,
        mu: float,
        *,
        hard: bool = False,
        rho_s: float | None = None,
        xi: float = 0.5,
        form: Form = "point",
        exclude: Sequence[LinkPair] = (),
        between: tuple[Sequence[str], Sequence[str]] | None = None,
        adjacent: bool = False,
        capacity: int | None = None,
        geometry: RobotGeometry | dict[str, Any] | None = None,
        horizon: float | None = None,
        per: Literal["link", "shape"] = "link",
        rho_min: float = laws.RHO_MIN,
        marked_pairs: int = 3,
        priority: int = 0,
        weight: float = 1.0,
        name: str | None = None,
    ) -> None:
        super().__init__(rho0, mu, form=form, hard=hard, rho_s=rho_s, xi=xi, rho_min=rho_min,
                         capacity=CAPACITY if capacity is None else capacity, overflow="grow",
                         geometry=geometry,
                         priority=priority, weight=weight, name=name or "self_collision",
                         logger=log, subject="robot links")
        self._auto_capacity = capacity is None  # (decided at bind, from the pair count)
        self.exclude = _exclusions(exclude)
        self.between: tuple[tuple[str, ...], tuple[str, ...]] | None = None
        if between is not None:
            if not isinstance(between, tuple | list) or len(between) != 2:
                raise InputError(f"between: expected two groups of link names, got {between!r}")
            ga, gb = (_link_group(f"between[{i}]", g) for i, g in enumerate(between))
            shared = sorted(set(ga) & set(gb))
            if shared:
                raise InputError(f"between: the groups share the link(s) {shared}")
            self.between = (ga, gb)
        self.adjacent = bool(adjacent)
        if per not in ("link", "shape"):
            raise InputError(f"per: expected 'link' or 'shape', got {per!r}")
        self.per: Literal["link", "shape"] = per
        self.horizon = horizon
        if isinstance(marked_pairs, bool) or not isinstance(marked_pairs, int) \
                or marked_pairs < 0:
            raise InputError(f"marked_pairs: expected an int >= 0, got {marked_pairs!r}")
        self.marked_pairs = marked_pairs
        self.query: SelfDistanceQuery | None = None
        #: the last cycle's points, None after a cycle in pair order (the query's last)
        self._points: SelfAvoidancePoints | None = SelfAvoidancePoints.empty()
        #: (clearance, penetrating, pairs checked) of a cycle in pair order
        self._summary: tuple[float, int, int] = (math.inf, 0, 0)
        self._links_of = ByArray()  # link pairs among a pair-order cycle's rows, by keys
        self._feed = Feed()  # the QP plan's damper rows, when it offers them (floor_compiled)
        #: the compiled floor (None: the numpy path; see pair_floor_compiled)
        self._kernels: DamperKernels | None = damper_kernels()
        self._errors: dict[str, float] | None = None
        #: (shapes_a, shapes_b, keys, groups) of the last cycle's rows (see _row_keys)
        self._keyed: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self._fixed_rows: SelfPairOrder | None = None  # the last cycle of fixed rows
        #: the held floor of a cycle of fixed rows (:meth:`_held_cycle`); None: the full cycle
        self._held: _HeldPairFloor | None = None

    # ------------------------------------------------------------------ task
    def bind(self, robot: Robot) -> None:
        geometry = self.bind_geometry(robot)
        exclude = [*self.exclude, *self._outside_groups(geometry)]
        # the hard floor needs one row per shape pair (avoidance_points: "One row per
        # robot shape"); per="link" then only shapes the repulsion objective
        self.query = SelfDistanceQuery(geometry, self.rho0, exclude=exclude,
                                       adjacent=self.adjacent, horizon=self.horizon,
                                       per="shape" if self.hard else self.per)
        if self._auto_capacity:
            n = len(self.query.pairs)
            self.capacity = n if 0 < n <= FIXED_ROWS_MAX else CAPACITY
            self._reserve_upper()
        self._points = SelfAvoidancePoints.empty()
        self._links_of.clear()
        self._errors = None
        self._keyed = None
        self._margin.reset()
        self._pair_key = self._pair_last = None  # (the compiled floor's state: made anew)
        self._held = None

    def reset(self) -> None:
        super().reset()
        self._held = None

    def _outside_groups(self, geometry: RobotGeometry) -> list[LinkPair]:
        """With ``between``: every link pair of the geometry not joining the two groups."""
        if self.between is None:
            return []
        links = list(geometry.links)
        for i, group in enumerate(self.between):
            unknown = [x for x in group if x not in links]
            if unknown:
                raise FrameError(f"between[{i}]: robot {geometry.robot.name!r} has no link with "
                                 f"shapes called {unknown}; links with shapes: "
                                 + ", ".join(links))
        a, b = (set(g) for g in self.between)
        return [(x, y) for i, x in enumerate(links) for y in links[i + 1:]
                if not ((x in a and y in b) or (x in b and y in a))]

    def capacity_bound(self) -> int:
        """The most rows one cycle can give: the query's shape pairs (link pairs when
        neither ``hard`` nor ``per="shape"``)."""
        assert self.query is not None, "bind() not called"
        pairs = self.query.pairs
        return len(pairs.link_pairs) if self.query.per == "link" else len(pairs)

    @property
    def points(self) -> SelfAvoidancePoints:
        """The avoidance points of the last cycle, closest first (one per shape pair within
        ρ₀ with ``hard``, else per link pair with ``per="link"``)."""
        got = self._points
        if got is None:
            assert self.query is not None
            return self.query.last
        return got

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        if self.query is None or self._nv != robot.nv:
            self.bind(robot)
        assert self.query is not None
        held = self._held
        if held is not None:  # last cycle's fixed rows and offer: one kernel call
            got = self._held_cycle(held, robot, q, t, dt)
            if got is not None:
                return got
        if self.hard and self._serves is Use.QP:  # floor only: the rows in key order
            # fixed rows (a row reserved per pair) when the capacity holds every pair
            fixed = self.capacity >= len(self.query.pairs)
            rows = self.query.compute_in_pair_order(robot, fixed)
            if rows is not None and (k := len(rows)) <= self.capacity:
                return self._floor_terms(rows, k, robot, q, t, dt, fixed)
            self.pair_floor_handover()  # (the numpy path forms the margin this cycle)
            pts = self.query.last
        else:
            pts = self.query.compute(robot)
        self._points = pts
        k = pts.distances.shape[0]
        J3 = pts.relative_jacobians(robot) if k else None  # (k, 3, nv)
        groups = keys = None
        if self.hard and k:
            keys, groups = self._row_keys(pts)
        out = self.point_terms(J3, pts.distances, pts.normals, groups=groups, keys=keys,
                               robot=robot, q=q, t=t, dt=dt)
        self.log_overlap(pts.penetrating, pts.clearance, t,
                         partial(_deepest_pair, pts) if pts.penetrating else "")
        self._errors = None  # errors() builds the dict on demand
        return out

    def _floor_terms(self, rows: SelfPairOrder, k: int, robot: Robot, q: np.ndarray, t: float,
                     dt: float, fixed: bool = False) -> list[Term]:
        """The cycle of a floor-only task (:attr:`floor_only`) whose query gave its ``k``
        rows in pair order (:meth:`SelfDistanceQuery.compute_in_pair_order`): the pair keys
        rise along them, so they are the damper's rows in key order as they come — no sort,
        no permutation; the same terms as the general path (:meth:`floor_in_key_order`), or
        with the compiled kernels the same to rounding (:meth:`pair_floor_compiled`, for a
        robot with nq = nv). ``fixed``: the rows are every pair (the module docstring's
        fixed rows), those beyond ρ₀ padding."""
        self._points = None  # the query's last, built when read
        self._summary = (rows.clearance, rows.penetrating, rows.pairs_checked)
        keys = rows.keys
        points = k  # the objective's points: one per link pair with per="link"
        if fixed:
            points = -1  # (counted when errors() asks: _fixed_points)
            self._fixed_rows = rows
        elif self.per == "link":
            got = self._links_of.get(keys)
            if got is None:
                got = self._link_pairs(rows)
                self._links_of.put(keys, got)
            points = got
        kern = self._kernels
        if kern is not None and robot.nq == robot.nv:
            assert self.query is not None
            n_s = len(self.query.geometry)
            out = self.pair_floor_compiled(kern, rows.w, rows.joint_ids_a, rows.joint_ids_b,
                                           rows.distances, rows.closest, keys, n_s * n_s,
                                           points, robot, q, t, dt, fixed)
            if fixed:
                self._held = self._hold(rows, robot, dt)
        else:
            self.pair_floor_handover()
            J3 = rows.relative_jacobians(robot)  # (k, 3, nv)
            C = np.matmul(rows.normals[:, None, :], J3).reshape(k, -1)  # n_i^T J_i
            if fixed:
                out = self._fixed_floor(C, rows, robot, q, t, dt)
            else:
                out = self.floor_in_key_order(C, rows.distances, rows.closest, keys, points,
                                              None, robot, q, t, dt)
        if rows.penetrating or self._overlap_cycles:  # else log_overlap has nothing to say
            self.log_overlap(rows.penetrating, rows.clearance, t, self._deepest_now)
        self._errors = None
        return out

    def _hold(self, rows: SelfPairOrder, robot: Robot, dt: float) -> _HeldPairFloor | None:
        """After a compiled cycle of fixed rows: what :meth:`_held_cycle` needs to repeat it
        — every pair's rows, written into the QP plan's offer (:class:`~taskqp.terms.Feed`)
        —, else None."""
        feed, term, query = self._feed, self._fed_floor, self.query
        assert feed is not None and query is not None
        offer = feed.written
        pp = query.pinocchio_pairs
        if (offer is None or term is None or term.C is not offer.rows[0] or pp is None
                or rows.rows.pairs is not pp.active_ids or self._pair_state.shape[0] == 0):
            return None
        return _HeldPairFloor(pp, rows.rows, rows.keys, self._support_rows(rows.joint_ids_a),
                              self._support_rows(rows.joint_ids_b), feed, offer, term,
                              self._held_key(dt), self._pair_state, self.inner_below(),
                              self.live_flags(len(rows)), robot.kinematics, self._nv)

    def _held_key(self, dt: float) -> tuple[Any, ...]:
        """What a held floor is made for: the pair floor state's parameters
        (:meth:`_pair_state_of`), the term's name, priority and capacity, the thread, the
        kernels, and what makes the task floor-only."""
        return (dt, self.capacity, self.xi, self.rho0, self.rho_s, self.priority,
                self._damper_name, get_ident(), self.hard, self._serves, self._kernels,
                self._pair_key)

    def _held_cycle(self, held: _HeldPairFloor, robot: Robot, q: np.ndarray, t: float,
                    dt: float) -> list[Term] | None:
        """The cycle of fixed rows of :meth:`_floor_terms` → :meth:`pair_floor_compiled`
        when nothing but the configuration and the clock changed since the last cycle (its
        pairs, offer, floor state and parameters the same): pinocchio's distances of every
        pair (:meth:`SelfDistanceQuery.steady_pairs`), then one kernel call
        (:func:`~taskqp.geometry.damper_kernels.steady_pair_floor`) for the query's tests,
        the rows' copy, and the damper's rows and bounds written into the offer with Eq.
        (4)'s margin — the same floats and the same state kept as the full cycle's (the
        query's result, its normals formed when read). None, the held floor dropped, when
        any of it changed or the kernel finds a pair that needs the full cycle (a touching
        contact, a non-finite value)."""
        feed, offer = held.feed, held.offer
        if (feed.offer is not offer or held.key != self._held_key(dt)
                or self._fed_floor is not held.term or self._live is not held.live):
            self._held = None
            return None
        last = self._pair_last
        if last is None and self._margin.last_rows() is not None:
            self._held = None  # (FloorMargin's memory: the full cycle moves it)
            return None
        query = self.query
        assert query is not None and self._kernels is not None
        pp = held.pp
        dist = query.steady_pairs(robot, pp)
        if dist is None:
            self._held = None
            return None
        again = held.again(t, q)  # (this cycle's again: nothing else changed)
        if again is not None:
            return again
        rows, keys, live = held.rows, held.keys, held.live
        data = robot.kinematics
        J = held.J  # (a view of data.J, which pinocchio writes in place)
        if data is not held.data:
            J = data.J.reshape(6, self._nv)
            held.data, held.J = data, J
        w = np.empty((keys.shape[0], 10))
        C, lower, _ = offer.rows
        # FloorMargin.margin_list's clock: a step 0 < t − t_prev <= 1.5 h of the last dt
        clock = last is not None and 0.0 < t - last[1] <= 1.5 * last[2]
        tick = self._pair_tick + 1.0
        closest, farthest, top, changed = self._kernels.steady_pair_floor(
            pp.table.view, rows.idx, w, EPS_WITNESS, J, held.mask_a, held.mask_b, keys, q,
            held.state, C, lower, tick, clock, held.inner_below, self.rho0, live)
        if closest != closest:  # a pair the full cycle must see (nothing written)
            self._held = None
            return None
        self._pair_tick = tick
        if closest < held.inner_below:  # this cycle's rows kept for the next (in the state)
            self._margin.last_max = top if clock else 0.0
            self._pair_last = (keys, t, dt)
        else:
            self._margin.last_max = 0.0
            self._pair_last = None
            self._pair_tick += 1.0
        got = query.steady_result(pp, rows, w, dist, closest, farthest > query.rho0)
        self._points = None  # the query's last, built when read
        self._summary = (got.clearance, got.penetrating, got.pairs_checked)
        self._fixed_rows = got
        self._cycle = (-1, 0, self._speed(closest))  # (points counted by errors())
        held.t = t
        term = held.term  # (its name, priority and capacity: in the held key)
        term.keys = self.fixed_keys(keys, live, changed)
        feed.written = offer
        if got.penetrating or self._overlap_cycles:
            self.log_overlap(got.penetrating, got.clearance, t, self._deepest_now)
        self._errors = None
        return [term]

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides that :meth:`terms` goes straight to the held floor cycle (its own
    #: checks, made again by :meth:`replay`: the held floor's key, offer and pairs)
    replay_state = ("query", "_nv", "_held", "_feed.offer")

    def replayable(self) -> bool:
        """Whether the last :meth:`terms` wrote the damper's fixed rows into the QP plan's
        offer and left a held floor for the next cycle (:meth:`_held_cycle`), with the
        class's own :meth:`terms` (not a subclass's)."""
        held = self._held
        return (held is not None and held.feed.written is held.offer
                and type(self).terms is SelfCollisionAvoidance.terms)

    def replay(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> bool:
        """The held floor cycle again (:class:`~taskqp.replay.CycleReplay`: the state of
        :attr:`replay_state` the same, so :meth:`terms` would go straight to it), into the
        same offer and term; False, the held floor dropped: :meth:`terms` decides."""
        held = self._held
        return held is not None and self._held_cycle(held, robot, q, t, dt) is not None

    def _fixed_floor(self, C: np.ndarray, rows: SelfPairOrder, robot: Robot, q: np.ndarray,
                     t: float, dt: float) -> list[Term]:
        """The numpy path of fixed rows (``C`` (k, nv) the rows nᵢᵀ J_i of every pair):
        :meth:`floor_in_key_order` of the pairs within ρ₀, in their rows; the other rows
        padding (zero, ``lower = −inf``) — what :meth:`pair_floor_compiled` writes with
        ``fixed``. The term's keys are :meth:`fixed_keys`."""
        k = C.shape[0]
        d = rows.distances
        rho0 = self.rho0
        within = np.fromiter([dk <= rho0 for dk in d], bool, k)
        live = self.live_flags(k)
        changed = not np.array_equal(live[:k], within)
        live[:k] = within
        term_keys = self.fixed_keys(rows.keys, live, changed)
        sel = np.flatnonzero(within)
        inner_keys = rows.keys[sel]  # (a new array: the margin finds its rows by key)
        freeze_rows(inner_keys)
        (term,) = self.floor_in_key_order(C[sel], [d[i] for i in sel.tolist()], rows.closest,
                                          inner_keys, -1, None, robot, q, t, dt)
        assert isinstance(term, Constraint)
        Cf = np.zeros_like(C)
        Cf[sel] = term.C
        lower = np.full(k, -math.inf)
        lower[sel] = term.lower
        return [Constraint(self._damper_name, Cf, lower, self._upper(k), self.priority,
                           capacity=self.capacity, use=Use.QP, keys=term_keys)]

    def _fixed_points(self) -> int:
        """The objective's points of the last cycle of fixed rows: its pairs within ρ₀ (per
        link pair with ``per="link"``)."""
        rows = self._fixed_rows
        assert rows is not None
        if self.per == "link":
            return self._link_pairs(rows, self.rho0)
        return sum(map(self.rho0.__ge__, rows.distances))

    def _link_pairs(self, rows: SelfPairOrder, within: float | None = None) -> int:
        """How many link pairs the shape pairs of ``rows`` join (of those within ``within``
        m when given): the objective's points with ``per="link"``."""
        assert self.query is not None
        li = self.query.geometry.link_index.tolist()
        pr = rows.rows
        pairs: Iterable[tuple[int, int]] = zip(map(li.__getitem__, pr.a_list),
                                               map(li.__getitem__, pr.b_list), strict=True)
        if within is not None:
            pairs = [p for p, dk in zip(pairs, rows.distances, strict=True) if dk <= within]
        return len(set(pairs))

    def _deepest_now(self) -> str:
        return _deepest_pair(self.points)

    def _row_keys(self, pts: SelfAvoidancePoints) -> tuple[np.ndarray, np.ndarray | None]:
        """The floor's pair keys ``a·n + b`` (one per shape pair) and, with
        ``per="link"``, the objective's groups ``link(a)·n + link(b)`` of the rows
        (n the number of shapes); the last cycle's arrays while the rows are the
        same (the query hands on the same read-only ``shapes_a`` then)."""
        sa, sb = pts.shapes_a, pts.shapes_b
        last = self._keyed
        if last is not None and last[0] is sa and last[1] is sb:
            return last[2], last[3]
        assert self.query is not None
        geom = self.query.geometry
        n_s = len(geom)
        keys = sa * n_s + sb  # one per shape pair
        groups = None
        if self.per == "link":
            li = geom.link_index
            groups = li[sa] * n_s + li[sb]
        if not sa.flags.writeable and not sb.flags.writeable:  # shared, read-only: cache
            freeze_rows(keys, groups)
            self._keyed = (sa, sb, keys, groups)
        return keys, groups

    # ------------------------------------------------------------- reporting
    def measures(self) -> tuple[str, ...]:
        return ("self_clearance", "clearance", "active_pairs", "active_points", "penetrating",
                "fallback_normals", "dropped_constraints", "max_repulsive_speed", "floor_margin",
                "capacity", "pairs_checked")

    def errors(self) -> dict[str, float]:
        """``self_clearance`` and ``clearance`` (m), ``active_pairs``/``active_points``,
        ``penetrating``, ``fallback_normals``, ``dropped_constraints``,
        ``max_repulsive_speed`` (m/s), ``capacity`` and ``pairs_checked`` of the last
        cycle (before the first: the clearance is inf)."""
        if self._errors is None:
            pts = self._points
            if self._cycle[0] < 0:  # fixed rows: the points counted now
                self._cycle = (self._fixed_points(), *self._cycle[1:])
            if pts is None:  # a cycle in pair order: its summary (no fallback normal)
                clearance, penetrating, checked = self._summary
                err = self.cycle_errors(clearance, penetrating, 0)
            else:
                err = self.cycle_errors(pts.clearance, pts.penetrating, pts.fallback_normals)
                checked = pts.pairs_checked
            self._errors = {"self_clearance": err["clearance"], **err,
                            "active_pairs": err["active_points"],
                            "capacity": float(self.capacity),
                            "pairs_checked": float(checked)}
        return self._errors

    def markers(self) -> list[Marker]:
        """Both witness points of the ``marked_pairs`` closest pairs of the last cycle."""
        pts = self.points
        out: list[Marker] = []
        for i in range(min(len(pts), self.marked_pairs)):
            label = f"{pts.links_a[i]}–{pts.links_b[i]}"
            out.append(Marker(MarkerKind.POINT, pts.points_a[i].copy(), label=label))
            out.append(Marker(MarkerKind.POINT, pts.points_b[i].copy(), label=label))
        return out

    def __repr__(self) -> str:
        pairs = "unbound" if self.query is None else f"{len(self.query.pairs.link_pairs)} pairs"
        return (f"SelfCollisionAvoidance(name={self.name!r}, {pairs}, rho0={self.rho0:g}, "
                f"mu={self.mu:g}, form={self.form!r}, hard={self.hard})")



class _HeldPairFloor(HeldFloor):
    """A cycle of fixed rows' fixed parts (:meth:`SelfCollisionAvoidance._hold`): those of
    :class:`~taskqp.tasks.avoidance_points.HeldFloor` (the key of
    :meth:`SelfCollisionAvoidance._held_key`, the pair floor's state), and the query's
    pinocchio pairs, every pair's rows, each side's support rows (k, nv), the fixed
    rows' flags (:meth:`~taskqp.tasks.avoidance_points.AvoidancePointsTask.live_flags`)
    and the joints' Jacobian (6, nv) of pinocchio's data last read (a view, written in
    place by pinocchio)."""

    __slots__ = ("J", "data", "live", "mask_a", "mask_b", "pp", "rows")

    def __init__(self, pp: SelfPinocchioPairs, rows: PairRows, keys: np.ndarray,
                 mask_a: np.ndarray, mask_b: np.ndarray, feed: Feed, offer: Offer,
                 term: Constraint, key: tuple[Any, ...], state: np.ndarray,
                 inner_below: float, live: np.ndarray, data: Any, nv: int) -> None:
        super().__init__(keys, feed, offer, term, key, state, inner_below,
                         pair_state_views(state, nv)[0])
        self.pp, self.rows, self.mask_a, self.mask_b, self.live = pp, rows, mask_a, mask_b, live
        self.data, self.J = data, data.J.reshape(6, nv)
