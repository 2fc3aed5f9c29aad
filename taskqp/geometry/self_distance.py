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
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from taskqp.errors import InputError
from taskqp.geometry.narrow_phase import coal_normals
from taskqp.geometry.results import SelfAvoidancePoints
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.selection import (
    Per,
    check_geometry,
    check_per,
    fallback_directions,
    influence_range,
    select,
)
from taskqp.geometry.self_pairs import LinkPair, SelfPairSet, SelfPinocchioPairs
from taskqp.model.robot import Robot
from taskqp.validation import as_float

__all__ = ["SelfAvoidancePoints", "SelfDistanceQuery", "SelfPairSet"]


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
        self._prev = np.zeros((0, 0, 3))  # last normal per shape pair (a, b), NaN = none
        self._links_a: list[str] = []
        self._links_b: list[str] = []
        self.last = SelfAvoidancePoints.empty(two_robots=self.pairs.two_robots)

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
            self._prev = np.full((len(ps.geometry), len(ps.side_b), 3), np.nan)
            self._links_a = [s.link for s in ps.geometry.shapes_view]
            self._links_b = [s.link for s in ps.side_b.shapes_view]
        return self._pp

    def compute(self, robot: Robot | None = None, other: Robot | None = None
                ) -> SelfAvoidancePoints:
        """All robot–robot avoidance points of this cycle (``update(q)`` must
        have run on ``robot`` and, for two robots, on ``other``; defaults:
        the geometries' robots)."""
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
        pb = pp.run(robot.model, robot.data, near, self.rho0, hz)
        sel = select([] if pb is None else [pb], lbs, far, math.inf, hz, coal_normals,
                     self._fallback)
        if sel.a_list is None:
            out = SelfAvoidancePoints.empty(sel.clearance, sel.exact, two_robots=two)
            out.penetrating, out.pairs_checked = sel.penetrating, sel.pairs
            self.last = out
            return out
        sa, sb = sel.a, sel.b
        self._prev[sa, sb] = sel.normals
        self.last = SelfAvoidancePoints(
            joint_ids_a=geom.joint_ids[sa],
            joint_ids_b=gb.joint_ids[sb],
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

    def _fallback(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Directions for shape pairs whose witness points coincide: the previous
        normal, else from b's bounding-sphere centre to a's, else +z."""
        centers_b = self.pairs.side_b.centers
        return fallback_directions(self._prev, a, b, self.geometry.centers,
                                   lambda k: centers_b[k])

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
