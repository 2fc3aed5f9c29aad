"""Obstacle avoidance: obstacle avoidance points and the repulsion of Eq. 3.17.

Each cycle :class:`ObstacleAvoidance` queries the distances between the
robot's collision geometry and the obstacles (:mod:`taskqp.geometry.distance`) and,
for every obstacle avoidance point i within the influence distance ρ₀ (one
per link–obstacle pair), builds the secondary task of Eq. 3.15,
``J_Oi q̇ = ẋ_Oi``, with the repulsion of Eq. 3.17::

    ẋ_Oi = µ (1/ρᵢ − 1/ρ₀) (1/ρᵢ²) · nᵢ      for ρᵢ <= ρ₀, else 0      (3.17)

where ρᵢ is the signed distance (m), nᵢ the unit direction of the collision
line from the obstacle towards the robot point, and J_Oi the (3, nv) linear
Jacobian of the robot point, fixed on its link. Points beyond ρ₀ contribute
nothing. µ is in m⁴/s so that ẋ_Oi is in m/s. Contact and penetration
(ρᵢ <= ``rho_min``, default 1 mm) saturate at the finite speed
``µ (1/rho_min − 1/ρ₀)/rho_min²`` (see :func:`taskqp.laws.repulsive_speed`).

Forms, side by side (J_G, ẋ the goal task of Eq. 3.14; ~ the damped
pseudo-inverse of Eq. 3.6; P = I − J̃_G J_G):

=====================================  ===================================================
``form="point"`` with the reference    Eq. 3.18 exactly: q̇ = J̃_G ẋ + Σᵢ P J̃_Oi ẋ_Oi, each
solver (default)                       J̃_Oi the damped pseudo-inverse of the 3×n J_Oi.
                                       The motion the goal causes at the point is not
                                       compensated, so J_Oi q̇ = ẋ_Oi is generally not met.
``form="line"`` with the reference     the same law with the 1×n row nᵢᵀ J_Oi and the
solver                                 scalar speed |ẋ_Oi|: only the component along the
                                       collision line is prescribed, sideways motion of
                                       the point is left free (z_i = (nᵢᵀJ_Oi)~ |ẋ_Oi|).
reference solver with                  the classical task-priority form (Maciejewski &
``law="task_priority"``                Klein 1985; Chiaverini 1997) over the stacked
                                       rows: q̇ = J̃_G ẋ + (J_O P)~ (ẋ_O − J_O J̃_G ẋ). It
                                       compensates the goal-induced motion and meets
                                       ẋ_O exactly in the null space where that has the
                                       rank. On the 8-DOF boom with a 6-D pose task the
                                       null space is 2-D: a 3-D ẋ_O cannot be met, the
                                       1-D line form of one point can.
QP solver, ``hard=False``              the rows as a least-squares objective at
                                       ``priority`` with ``weight``.
QP solver, ``hard=True``               the safety floor, the velocity damper in
                                       discrete time: nᵢᵀ J_Oi q̇ >= −(γ/dt)(ρᵢ − ρ_s)
                                       + nᵢᵀvᵢ + mᵢ/dt, γ = min(1, dt ξ/(ρ₀ − ρ_s)),
                                       one row per shape–obstacle pair, so that the
                                       distance at the *next* cycle stays >= ρ_s (mᵢ
                                       the measured second-order remainder; Eqs (1)–(4)
                                       of :mod:`taskqp.tasks.avoidance_points`). The
                                       objective is emitted (``Use.REFERENCE``) for the
                                       reference law, except in a controller whose QP
                                       alone reads the task (``StackItem.serve``).
=====================================  ===================================================

(Which law the reference solver uses is chosen on the solver / Controller,
not here; this task only supplies the rows.)

Obstacle avoidance points can also be supplied directly as ``(J_Oi, ẋ_Oi)``
pairs (:meth:`ObstacleAvoidance.from_pairs`, :meth:`set_pairs`), bypassing
the distance query.

Logged per cycle (``errors()``): ``clearance`` (min signed distance robot–
obstacles, m; exact below the query horizon, see :mod:`taskqp.geometry.distance`),
``active_points``, ``penetrating`` (pairs with ρ < 0), ``fallback_normals``,
``dropped_constraints`` (rows beyond ``capacity`` left out of the hard
constraint: always 0 unless ``overflow="drop"``), ``max_repulsive_speed``
(m/s), ``floor_margin`` (m), ``empty_obstacles`` and, with ``hard``,
``capacity``. An overlap (a pair with
ρ < 0) is logged once when the episode starts — with the time, the link and
the obstacle of the deepest pair — and once when it ends, with its length in
cycles and its deepest clearance.

The rows, the damper, the capacity and the overlap log are built by
:class:`~taskqp.tasks.avoidance_points.AvoidancePointsTask`, the base this task
shares with :class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance`.
"""

from __future__ import annotations

import logging
import math
import weakref
from collections.abc import Sequence
from functools import partial
from threading import get_ident
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from taskqp import laws
from taskqp.errors import InputError
from taskqp.geometry.damper_kernels import HEAD, DamperKernels
from taskqp.geometry.damper_kernels import kernels as damper_kernels
from taskqp.geometry.distance import AvoidancePoints, DistanceQuery, PairOrder
from taskqp.geometry.narrow_phase import EPS_WITNESS, PairRows
from taskqp.geometry.obstacles import Obstacle, PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.model.robot import Robot
from taskqp.tasks.avoidance_points import (
    MIN_DAMPER_BAND,
    AvoidancePointsTask,
    ByArray,
    Form,
    HeldFloor,
    Overflow,
    freeze_rows,
)
from taskqp.terms import Constraint, Feed, Objective, Offer, Role, Term, Use
from taskqp.validation import as_optional_float

log = logging.getLogger("taskqp.tasks.avoidance")

__all__ = ["MIN_DAMPER_BAND", "ObstacleAvoidance"]


class ObstacleAvoidance(AvoidancePointsTask):
    """Repulsion of obstacle avoidance points (Eqs. 3.15–3.17); see the module docstring.

    Parameters
    ----------
    obstacles : Obstacle or sequence of Obstacle
        The obstacles (they may move between cycles: ``set_pose``/``set_points``).
    rho0 : float
        Influence distance ρ₀ (m, > 0).
    mu : float
        Repulsion gain µ (m⁴/s, >= 0) of Eq. 3.17.
    form : "point" | "line"
        3 rows J_Oi per point (Eq. 3.18 as written) or 1 row nᵢᵀ J_Oi.
    hard : bool
        Also emit the velocity-damper constraint for the QP (the objective is
        then for the reference law only).
    rho_s : float | None
        Security distance ρ_s (m, 0 <= ρ_s <= 0.99 ρ₀) of the damper; default 0.2 ρ₀.
    xi : float
        Damper speed ξ (m/s, > 0): the allowed approach speed at ρ₀.
    obstacle_velocity : bool
        Damper only: account for moving obstacles. The distance changes as
        ρ̇ᵢ = nᵢᵀ (J_Oi q̇ − v_i), v_i the obstacle's velocity at its witness
        point, so the bound becomes nᵢᵀ J_Oi q̇ >= −ξ (ρᵢ − ρ_s)/(ρ₀ − ρ_s)
        + nᵢᵀ v_i. v_i is estimated each cycle from the obstacle's pose at
        this cycle and the previous one (linear and angular velocity, m/s
        and rad/s); point clouds count as static. Eq. 3.17's repulsion is
        left as the source writes it.
    max_age : float | None
        Point clouds that received no new points (``set_points``) for more
        than this many seconds of the controller's clock ``t`` count as stale:
        ``errors()`` reports ``stale_obstacles`` and ``max_obstacle_age`` (s)
        and a warning is logged when such an episode starts and ends. Their
        last points stay in use (an obstacle never vanishes because its sensor
        went quiet); acting on it — slowing down, stopping — is the
        application's call. None (default): not watched.
    rho_min : float
        Distance floor (m) of Eq. 3.17 (contact/penetration saturation).
    capacity : int
        Rows reserved for the hard constraint (one per shape–obstacle pair within ρ₀).
    overflow : "grow" | "drop"
        More rows than ``capacity``: "grow" (default) raises the capacity to the
        most rows the task can have (shapes × obstacles) once, with a warning, and
        drops nothing; "drop" (opt-in, fixed QP size) keeps the closest ``capacity``
        rows and leaves the rest out of the hard constraint (``dropped_constraints``).
    geometry : RobotGeometry | dict | None
        The robot's collision geometry: a RobotGeometry, options for one
        (e.g. ``{"source": "fitted"}``), or None for ``RobotGeometry(robot)``.
    horizon : float | None
        Distance query horizon (m, default 2 ρ₀; see :mod:`taskqp.geometry.distance`).
    per : "link" | "shape"
        One avoidance point per link–obstacle pair (default) or per shape, for the
        repulsion objective; the hard floor always takes one row per shape–obstacle
        pair (:mod:`taskqp.tasks.avoidance_points`).
    """

    #: a floor-only cycle's damper rows may be written straight into the QP plan's rows
    #: (:class:`~taskqp.terms.Feed`, :meth:`floor_compiled`)
    _feeding = True

    def __init__(
        self,
        obstacles: Obstacle | Sequence[Obstacle],
        rho0: float,
        mu: float,
        *,
        form: Form = "point",
        hard: bool = False,
        rho_s: float | None = None,
        xi: float = 0.5,
        rho_min: float = laws.RHO_MIN,
        capacity: int = 16,
        overflow: Overflow = "grow",
        geometry: RobotGeometry | dict[str, Any] | None = None,
        horizon: float | None = None,
        per: Literal["link", "shape"] = "link",
        obstacle_velocity: bool = True,
        max_age: float | None = None,
        priority: int = 0,
        weight: float = 1.0,
        name: str | None = None,
    ) -> None:
        super().__init__(rho0, mu, form=form, hard=hard, rho_s=rho_s, xi=xi, rho_min=rho_min,
                         capacity=capacity, overflow=overflow, geometry=geometry,
                         priority=priority, weight=weight, name=name or "obstacle_avoidance",
                         logger=log, subject="robot and obstacle")
        self.obstacle_velocity = bool(obstacle_velocity)
        self._feed = Feed()  # the QP plan's damper rows, when it offers them (floor_compiled)
        self.max_age = as_optional_float("max_age", max_age, minimum=0.0, strict=True)
        self._ages = _CloudAges()
        if per not in ("link", "shape"):
            raise InputError(f"per: expected 'link' or 'shape', got {per!r}")
        self.per = per
        self.horizon = horizon
        if isinstance(obstacles, Obstacle):
            obstacles = [obstacles]
        try:
            self._obstacles: list[Obstacle] = list(obstacles)
        except TypeError:
            raise InputError(f"obstacles: expected an obstacle or a sequence of obstacles, got "
                             f"{type(obstacles).__name__}") from None
        for i, o in enumerate(self._obstacles):
            if not isinstance(o, Obstacle):
                raise InputError(f"obstacles[{i}]: expected a taskqp obstacle (Sphere, Box, "
                                 f"Capsule, Plane, PointCloud, ...), got {type(o).__name__}")
        self.query: DistanceQuery | None = None
        #: the last cycle's points; None: the query's ``last`` (a floor-only cycle in pair
        #: order builds them on first access)
        self._points: AvoidancePoints | None = AvoidancePoints.empty()
        #: (clearance, penetrating, fallback normals, empty obstacles) of a floor-only cycle
        #: in pair order; None: those of ``points``
        self._summary: tuple[float, int, int, int] | None = None
        self._pairs: tuple[np.ndarray, np.ndarray, int, float] | None = None
        self._errors: dict[str, float] | None = {"clearance": math.inf, "active_points": 0.0}
        self._motion = _ObstacleMotion()
        #: (obstacle_indices, n_o, keys, groups) by geometry_indices array
        self._keys_of = ByArray()
        #: the number of link–obstacle groups of a read-only pair-key array (per="link")
        self._groups_of = ByArray()
        self._groups_last: tuple[np.ndarray, int] | None = None  # (keys, groups) last cycle
        #: the compiled damper rows (None: numpy), chosen once here, never in a cycle
        self._kernels: DamperKernels | None = damper_kernels()
        #: the held floor of a steady cycle (:meth:`_held_cycle`); None: the full cycle
        self._held: _HeldFloor | None = None

    # ---------------------------------------------------------- direct pairs
    @classmethod
    def from_pairs(
        cls,
        pairs: Sequence[tuple[Any, Any]],
        *,
        distances: Any = None,
        priority: int = 0,
        weight: float = 1.0,
        name: str | None = None,
    ) -> ObstacleAvoidance:
        """An avoidance task fed with given obstacle avoidance points
        ``[(J_Oi, ẋ_Oi), ...]`` instead of distance queries (see :meth:`set_pairs`)."""
        task = cls([], 1.0, 0.0, priority=priority, weight=weight, name=name)
        task.set_pairs(pairs, distances=distances)
        return task

    def set_pairs(self, pairs: Sequence[tuple[Any, Any]] | None, *, distances: Any = None) -> None:
        """Use these obstacle avoidance points from now on (None: back to distance queries).

        ``pairs`` is a sequence of ``(J_Oi, ẋ_Oi)``: J_Oi (b, nv) — b = 3 for a
        point's linear Jacobian, 1 (or an (nv,) row) along the collision line —
        and ẋ_Oi (b,) m/s; every pair must have the same b. ``distances`` (k,),
        m, optional, only feeds the logged clearance (inf when not given).
        Not available with ``hard=True`` (the damper needs ρᵢ and nᵢ).
        """
        if pairs is None:
            self._pairs = None
            return
        if self.hard:
            raise InputError(f"{self.name}: set_pairs cannot be combined with hard=True (the "
                             "velocity damper needs distances and normals)")
        Js: list[np.ndarray] = []
        xs: list[np.ndarray] = []
        block = 0
        for i, pair in enumerate(pairs):
            try:
                J_O, x_O = pair
            except (TypeError, ValueError):
                raise InputError(f"pairs[{i}]: expected a (J_Oi, xdot_Oi) pair") from None
            J = np.array(J_O, dtype=float)
            if J.ndim == 1:
                J = J.reshape(1, -1)
            x = np.array(x_O, dtype=float).reshape(-1)
            if J.ndim != 2 or x.shape[0] != J.shape[0]:
                raise InputError(f"pairs[{i}]: J_Oi {J.shape} and xdot_Oi {x.shape} do not match")
            if block and J.shape[0] != block:
                raise InputError(f"pairs[{i}]: every J_Oi must have {block} rows, got "
                                 f"{J.shape[0]}")
            if Js and J.shape[1] != Js[0].shape[1]:
                raise InputError(f"pairs[{i}]: J_Oi has {J.shape[1]} columns, pairs[0] has "
                                 f"{Js[0].shape[1]}")
            if not (np.all(np.isfinite(J)) and np.all(np.isfinite(x))):
                raise InputError(f"pairs[{i}]: J_Oi or xdot_Oi contains NaN or inf")
            block = J.shape[0]
            Js.append(J)
            xs.append(x)
        clearance = math.inf
        if distances is not None:
            d = np.array(distances, dtype=float).reshape(-1)
            if d.shape[0] != len(Js) or not np.all(np.isfinite(d)):
                raise InputError(f"distances: expected {len(Js)} finite values, got {d.shape}")
            clearance = float(d.min()) if d.size else math.inf
        nv = Js[0].shape[1] if Js else self._nv
        if self._nv and Js and nv != self._nv:
            raise InputError(f"pairs: J_Oi must have nv = {self._nv} columns, got {nv}")
        J_all = np.vstack(Js) if Js else np.zeros((0, nv))
        x_all = np.concatenate(xs) if xs else np.zeros(0)
        self._pairs = (J_all, x_all, max(block, 1), clearance)

    @property
    def direct_pairs(self) -> bool:
        """True while the task is fed given (J_Oi, ẋ_Oi) pairs instead of distance queries."""
        return self._pairs is not None

    # ------------------------------------------------------------- obstacles
    @property
    def obstacles(self) -> list[Obstacle]:
        return list(self._obstacles)

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacle list between cycles."""
        self._obstacles = list(obstacles)
        self._margin.reset()  # pair keys count obstacles: a new list starts afresh
        self._held = None
        self._keys_of.clear()
        self._groups_of.clear()
        self._groups_last = None
        if self.query is not None:
            self.query.set_obstacles(self._obstacles)

    def reset(self) -> None:
        """Forget earlier cycles: the margin's last rows (the base class), the obstacles'
        last poses (their velocity estimates start afresh) and the held floor cycle."""
        super().reset()
        self._motion = _ObstacleMotion()
        self._held = None

    def add_obstacle(self, obstacle: Obstacle) -> None:
        self.set_obstacles([*self._obstacles, obstacle])

    # ------------------------------------------------------------------ task
    def bind(self, robot: Robot) -> None:
        geometry = self.bind_geometry(robot)
        # the hard floor needs one row per shape (avoidance_points: "One row per robot shape")
        self.query = DistanceQuery(geometry, self._obstacles, self.rho0,
                                   horizon=self.horizon, per="shape" if self.hard else self.per)
        self._margin.reset()
        self._held = None
        self._keys_of.clear()
        self._groups_of.clear()
        self._groups_last = None
        if self._pairs is not None and self._pairs[0].shape[1] != robot.nv:
            raise InputError(f"{self.name}: pairs have {self._pairs[0].shape[1]} columns, robot "
                             f"{robot.name!r} has nv = {robot.nv}")

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        if self.query is None or self._nv != robot.nv:
            self.bind(robot)
        if self._pairs is not None:
            return self._pair_terms()
        assert self.query is not None
        if self.max_age is not None:
            self._watch_ages(t)
        held = self._held
        if held is not None:  # last cycle's pairs, rows and offer: one kernel call
            out = self._held_cycle(held, robot, q, t, dt)
            if out is not None:
                return out
        if self.hard and self.obstacle_velocity:
            self._motion.observe(self._obstacles, t)
        if self.hard and self._serves is Use.QP:  # floor_only: the rows in key order
            rows = self.query.compute_in_pair_order(robot)
            if rows is not None and (k := len(rows)) <= self.capacity:
                return self._floor_terms(rows, k, robot, q, t, dt)
            ap = self.query.last
        else:
            ap = self.query.compute(robot)
        self._points, self._summary = ap, None
        J3 = lines = None
        k = ap.distances.shape[0]
        if k:
            if self.hard and self._serves is Use.QP:  # floor_only: the QP's damper alone,
                # its rows n_i^T J_Oi (no J_Oi)
                lines = self.line_rows(robot, ap.joint_ids, ap.robot_points, ap.normals)
            else:
                J3 = robot.point_jacobians_unchecked(ap.joint_ids, ap.robot_points)  # (k, 3, nv)
        # the obstacles' closing speeds (approach() is None while nothing moves)
        closing = partial(self._motion.approach, ap) \
            if self.obstacle_velocity and self._motion.moving else None
        groups = keys = None
        if self.hard and k:
            keys, groups = self._pair_keys(ap)
        out = self.point_terms(J3, ap.distances, ap.normals, closing, groups=groups, keys=keys,
                               robot=robot, q=q, t=t, dt=dt, lines=lines)
        if ap.penetrating or self._overlap_cycles:  # else log_overlap has nothing to say
            self.log_overlap(ap.penetrating, ap.clearance, t, partial(self._deepest, ap))
        self._errors = None  # errors() builds the dict on demand
        return out

    def _floor_terms(self, rows: PairOrder, k: int, robot: Robot, q: np.ndarray, t: float,
                     dt: float) -> list[Term]:
        """The cycle of a floor-only task (:attr:`floor_only`) whose query gave its ``k``
        rows in pair order (:meth:`DistanceQuery.compute_in_pair_order`): the keys
        ``shape · n_o + obstacle`` rise along them, so they are the damper's rows in
        key order as they come — no sort, no permutation (:meth:`floor_in_key_order`)."""
        self._points = None  # the query's last, built when read
        self._summary = (rows.clearance, rows.penetrating, 0, rows.empty_obstacles)
        c = None
        if self.obstacle_velocity and self._motion.moving:
            c = self._motion.approach(rows, k)
        keys = rows.keys
        groups = k  # the objective's points: one per link–obstacle pair
        if self.per == "link":
            last = self._groups_last  # the last cycle's keys, most often these very ones
            if last is not None and last[0] is keys:
                groups = last[1]
            else:
                got = self._groups_of.get(keys)
                if got is None:
                    assert self.geometry is not None
                    n_o = max(len(self._obstacles), 1)
                    got = len(set((self.geometry.link_index[rows.geometry_indices] * n_o
                                   + rows.obstacle_indices).tolist()))
                    self._groups_of.put(keys, got)
                groups = got
                self._groups_last = None if keys.flags.writeable else (keys, got)
        kern = self._kernels
        if kern is not None:  # rows and bounds in one compiled call
            out = self.floor_compiled(kern, rows.w, rows.joint_ids, rows.distances,
                                      rows.closest, keys, groups, c, robot, q, t, dt)
            self._held = self._hold(rows, groups, dt) if c is None else None
        else:
            C = self.line_rows(robot, rows.joint_ids, rows.robot_points, rows.normals)
            out = self.floor_in_key_order(C, rows.distances, rows.closest, keys, groups,
                                          None if c is None else c.tolist(), robot, q, t, dt)
        if rows.penetrating or self._overlap_cycles:  # else log_overlap has nothing to say
            self.log_overlap(rows.penetrating, rows.clearance, t, self._deepest_now)
        self._errors = None
        return out

    def _hold(self, rows: PairOrder, groups: int, dt: float) -> _HeldFloor | None:
        """After a compiled floor cycle: what :meth:`_held_cycle` needs to repeat it, when
        it can — the rows the query's steady cycle (every pair it computes a row, the same
        :class:`PairRows` while nothing changes), written into the QP plan's offer
        (:class:`~taskqp.terms.Feed`), the support rows kept; else None."""
        feed, term, last = self._feed, self._fed_floor, self._mask_last
        assert self.query is not None
        offer = None if feed is None else feed.written
        if (feed is None or offer is None or term is None or last is None
                or last[0] is not rows.joint_ids or not self.query.is_steady(rows.rows)):
            return None
        k = len(rows)
        buffers = self._row_buffers
        return _HeldFloor(rows.rows, rows.keys, k, groups, last[1], feed, offer, term,
                          self._held_key(dt), self._state, (buffers[0][:k], buffers[1][:k]),
                          self.inner_below())

    def _held_key(self, dt: float) -> tuple[Any, ...]:
        """What a held floor is made for: the floor state's parameters (:meth:`_state_of`),
        the term's name and priority, the thread, and what makes the task floor-only and
        watch its obstacles' motion."""
        return (dt, self.capacity, self.xi, self.rho0, self.rho_s, self.priority,
                self._damper_name, get_ident(), self.hard, self._serves, self.obstacle_velocity)

    def _held_cycle(self, held: _HeldFloor, robot: Robot, q: np.ndarray, t: float,
                    dt: float) -> list[Term] | None:
        """The floor cycle of :meth:`_floor_terms` → :meth:`floor_compiled` when nothing
        but the configuration and the clock changed since the last cycle (its pairs, rows,
        support rows, offer, floor state and parameters the same; every obstacle at rest
        at the last cycle and since: :meth:`_ObstacleMotion.rest`): the query's
        distances (:meth:`DistanceQuery.steady_pairs`), then one kernel call
        (:func:`~taskqp.geometry.damper_kernels.steady_floor`) for the rows' tests,
        copy and normals, the damper's rows and bounds written into the offer, and Eq.
        (4)'s margin — the same floats as the full cycle's two calls, the same state kept
        (the margin's rows, the query's result). None, the held floor dropped, when any of
        it changed or the kernel finds the pairs or the margin need the full cycle."""
        feed, offer = held.feed, held.offer
        query = self.query
        assert query is not None
        if feed.offer is not offer or held.key != self._held_key(dt):
            self._held = None
            return None
        pp = query.steady_pairs(robot, held.rows)
        # no obstacle changed (steady_pairs): the motion's call finds them all at rest
        if pp is None or (self.obstacle_velocity and not self._motion.rest(t)):
            self._held = None
            return None
        again = held.again(t, q)  # (this cycle's again: nothing else changed)
        if again is not None:
            return again
        margin, keys, k = self._margin, held.keys, held.k
        h = margin.usable(q, t, keys, self._kept_by)
        side = 1 - self._side
        w, n = np.empty((k, 10)), np.empty((k, 3))
        C, lower, _ = offer.rows
        J = robot.kinematics.J
        if J.ndim == 1:
            J = J.reshape(6, self._nv)
        assert self._kernels is not None
        closest, top = self._kernels.steady_floor(
            pp.table.view, held.rows.idx, w, n, query.rho0, query.horizon, EPS_WITNESS, J,
            held.mask, q, held.state, C, lower, 0.0 if h is None else h, side,
            held.inner_below, h is not None)
        if closest != closest:  # not every pair a row, or the margin's own decision
            self._held = None
            return None
        self._side = side
        rows = query.steady_result(pp, held.rows, w, n, closest)
        if closest < held.inner_below:  # Eq. (4)'s margin formed: these rows kept for it
            margin.keep_same(q, t, dt, keys, rows.distances, held.buffers[side])
            margin.last_max = top
            self._kept_by = rows.distances
        else:
            margin.reset()
            self._kept_by = None
        self._points = None  # the query's last, built when read
        self._summary = (rows.clearance, rows.penetrating, 0, rows.empty_obstacles)
        self._cycle = (held.points, 0, self._speed(closest))
        held.t = t
        feed.written = offer
        if rows.penetrating or self._overlap_cycles:
            self.log_overlap(rows.penetrating, rows.clearance, t, self._deepest_now)
        self._errors = None
        return [held.term]

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides that :meth:`terms` goes straight to the held floor cycle (its own
    #: checks, made again by :meth:`replay`: the held floor's key, offer, pairs, motion)
    replay_state = ("query", "_nv", "_pairs", "max_age", "_held", "_feed.offer")

    def replayable(self) -> bool:
        """Whether the last :meth:`terms` wrote the damper's rows into the QP plan's offer
        and left a held floor for the next cycle (:meth:`_held_cycle`): the class's own
        :meth:`terms` (not a subclass's), no pair list, no age watch."""
        held = self._held
        return (held is not None and held.feed.written is held.offer
                and type(self).terms is ObstacleAvoidance.terms
                and self._pairs is None and self.max_age is None)

    def replay(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> bool:
        """The held floor cycle again (:class:`~taskqp.replay.CycleReplay`: the state of
        :attr:`replay_state` the same, so :meth:`terms` would go straight to it), into the
        same offer and term; False, the held floor dropped: :meth:`terms` decides."""
        held = self._held
        return held is not None and self._held_cycle(held, robot, q, t, dt) is not None

    @property
    def points(self) -> AvoidancePoints:
        """The avoidance points of the last cycle (closest first; every shape–obstacle
        pair within ρ₀ with ``hard``, else one per link–obstacle pair with ``per="link"``)."""
        got = self._points
        if got is None:
            assert self.query is not None
            return self.query.last
        return got

    def _deepest_now(self) -> str:
        return self._deepest(self.points)

    def _pair_keys(self, ap: AvoidancePoints) -> tuple[np.ndarray, np.ndarray | None]:
        """(keys, groups) of the rows: one key per shape–obstacle pair, and with
        ``per="link"`` one group per link–obstacle pair. The same arrays as before
        while the query hands the same read-only index arrays (the same pairs selected
        in the same order)."""
        gi, oi = ap.geometry_indices, ap.obstacle_indices
        n_o = max(len(self._obstacles), 1)
        got = self._keys_of.get(gi)
        if got is not None and got[0] is oi and got[1] == n_o:
            return got[2], got[3]
        keys = gi * n_o + oi
        groups = None
        if self.per == "link":
            assert self.geometry is not None
            groups = self.geometry.link_index[gi] * n_o + oi
        if not gi.flags.writeable and not oi.flags.writeable:  # shared, read-only: keep
            freeze_rows(keys, groups)
            self._keys_of.put(gi, (oi, n_o, keys, groups))
        return keys, groups

    def _deepest(self, ap: AvoidancePoints) -> str:
        """The closest pair of ``ap``, named (for the overlap message; rows closest first)."""
        if not (ap.penetrating and len(ap)):
            return ""
        j = int(ap.obstacle_indices[0])
        obstacle = self._obstacles[j].name if j < len(self._obstacles) else str(j)
        return (f"link {ap.links[0]!r} (shape {ap.geometry_names[0]!r}) and obstacle "
                f"{obstacle!r} (#{j}), {ap.distances[0]:.4g} m")

    def capacity_bound(self) -> int:
        """The most hard rows one cycle can give: robot shapes × obstacles (one row per
        shape–obstacle pair, a point cloud counting as one obstacle)."""
        n_s = len(self.geometry) if self.geometry is not None else 0
        return max(n_s * len(self._obstacles), 1)

    def _pair_terms(self) -> list[Term]:
        assert self._pairs is not None
        J, xdot, block, clearance = self._pairs
        self._errors = {
            "clearance": clearance,
            "active_points": float(J.shape[0] // block),
            "max_repulsive_speed": float(np.abs(xdot).max()) if xdot.size else 0.0,
        }
        return [Objective(self.name, J, xdot, self.weight, self.priority, Role.AVOIDANCE, block)]

    def errors(self) -> dict[str, float]:
        """``clearance`` (m), ``active_points``, ``penetrating`` pairs,
        ``fallback_normals``, ``dropped_constraints``, ``max_repulsive_speed``
        (m/s), ``floor_margin`` (m), ``empty_obstacles`` and, with ``hard``,
        ``capacity`` (floor rows reserved) of the last cycle."""
        if self._errors is None:
            summary = self._summary
            if summary is None:  # (a pair-order cycle's points are built only when read)
                ap = self.points
                summary = (ap.clearance, ap.penetrating, ap.fallback_normals,
                           ap.empty_obstacles)
            clearance, penetrating, fallbacks, empty = summary
            self._errors = self.cycle_errors(clearance, penetrating, fallbacks)
            self._errors["empty_obstacles"] = float(empty)
            if self.hard:
                self._errors["capacity"] = float(self.capacity)  # floor rows reserved
            if self.max_age is not None:
                self._errors["stale_obstacles"] = float(self._ages.stale)
                self._errors["max_obstacle_age"] = self._ages.oldest
        return self._errors

    def _watch_ages(self, t: float) -> None:
        """Count the point clouds not updated for more than ``max_age`` s; log when a
        stale episode starts and ends (their last points stay in use meanwhile)."""
        ages = self._ages
        was = ages.stale
        assert self.max_age is not None
        ages.observe(self._obstacles, t, self.max_age)
        if ages.stale and not was:
            log.warning("%s: %d point cloud(s) not updated for %.3g s (max_age %g s); their "
                        "last points stay in use", self.name, ages.stale, ages.oldest,
                        self.max_age)
        elif was and not ages.stale:
            log.warning("%s: point clouds updated again", self.name)

    def __repr__(self) -> str:
        return (f"ObstacleAvoidance(name={self.name!r}, {len(self._obstacles)} obstacles, "
                f"rho0={self.rho0:g}, mu={self.mu:g}, form={self.form!r}, hard={self.hard})")


class _CloudAges:
    """How long each point cloud has gone without new points (s, controller clock)."""

    def __init__(self) -> None:
        self._seen: dict[int, tuple[int, float]] = {}  # id -> (points_version, time it changed)
        self.stale = 0  # clouds older than max_age at the last observe
        self.oldest = 0.0  # the largest age, s

    def observe(self, obstacles: Sequence[Obstacle], t: float, max_age: float) -> None:
        stale, oldest = 0, 0.0
        for obs in obstacles:
            if not isinstance(obs, PointCloud):
                continue
            key = id(obs)
            seen = self._seen.get(key)
            if seen is None or seen[0] != obs.points_version or t < seen[1]:  # new points
                self._seen[key] = seen = (obs.points_version, t)  # (or the clock went back)
            age = t - seen[1]
            oldest = max(oldest, age)
            stale += age > max_age
        self.stale, self.oldest = stale, oldest


class _HeldFloor(HeldFloor):
    """A steady floor cycle's fixed parts (:meth:`ObstacleAvoidance._hold`): those of
    :class:`~taskqp.tasks.avoidance_points.HeldFloor` (the key of
    :meth:`ObstacleAvoidance._held_key`), and the query's rows, their count k, the
    objective's point count, the support rows (k, nv) and the floor state's two row
    buffers' first k rows."""

    __slots__ = ("buffers", "k", "mask", "points", "rows")

    def __init__(self, rows: PairRows, keys: np.ndarray, k: int, points: int, mask: np.ndarray,
                 feed: Feed, offer: Offer, term: Constraint, key: tuple[Any, ...],
                 state: np.ndarray, buffers: tuple[np.ndarray, np.ndarray],
                 inner_below: float) -> None:
        super().__init__(keys, feed, offer, term, key, state, inner_below,
                         state[HEAD:HEAD + mask.shape[1]])
        self.rows, self.k, self.points, self.mask, self.buffers = rows, k, points, mask, buffers


class _ObstacleMotion:
    """Velocities of the obstacles, by finite differences of their poses between cycles."""

    def __init__(self) -> None:
        #: id -> (time seen, position (3,) m, rotation (3, 3), version, a weak reference to
        #: the obstacle: an id freed and taken by a new obstacle is not its history)
        self._last: dict[int, tuple[float, np.ndarray, np.ndarray, int,
                                    weakref.ref[Obstacle]]] = {}
        #: the obstacles the rows belong to, in order (held, so their ids stay theirs)
        self._seen: list[Obstacle] = []
        self._versions: list[int] = []  # their versions at the last call
        self.linear = np.zeros((0, 3))  # (n_obstacles, 3) m/s
        self.angular = np.zeros((0, 3))  # (n_obstacles, 3) rad/s
        self.origin = np.zeros((0, 3))  # (n_obstacles, 3) m, where the angular velocity acts
        self.moving = False
        #: the time (s) of the last call while every obstacle of ``_seen`` sat still at the
        #: last calls (their entries' times lag behind it), else None
        self._still: float | None = None

    def rest(self, t: float) -> bool:
        """:meth:`observe`'s call at time ``t`` (s) for a caller that knows the obstacles
        are the last call's, none changed since: True, the time kept, when they were all
        at rest at the last call too; else False (nothing changes: call :meth:`observe`)."""
        if self._still is None:
            return False
        self._still = t
        return True

    def observe(self, obstacles: Sequence[Obstacle], t: float) -> None:
        """Record the poses at time ``t`` (s) and update the velocity estimates.

        An obstacle whose pose version did not change since the last call is at
        rest: its rows are zero (and only rewritten when the list changed or
        something moved in the previous cycle). While the same list (the same
        obstacles, by identity, in the same order) sits still cycle after cycle, only
        the time of the call is kept (the entries' times are brought up to it when
        something changes)."""
        still = self._still
        seen = self._seen
        if still is not None:
            n = len(seen)
            if len(obstacles) == n:  # (a plain index: making a zip or a range object costs
                versions = self._versions  # ~1 µs on this interpreter, 10 times the test)
                i = 0
                while i < n:
                    o = obstacles[i]
                    if o is not seen[i] or o.version != versions[i]:
                        break
                    i += 1
                else:
                    self._still = t  # all at rest, as at the last call
                    return
            last = self._last
            for obs in seen:  # what the calls skipped above: the times seen
                key = id(obs)
                _, p_seen, R_seen, v_seen, ref = last[key]
                last[key] = (still, p_seen, R_seen, v_seen, ref)
            self._still = None
        relist = len(obstacles) != len(seen) or any(
            o is not s for o, s in zip(obstacles, seen, strict=False))
        if relist:
            self._seen = seen = list(obstacles)
            self.linear, self.angular, self.origin = np.zeros((3, len(seen), 3))
        elif self.moving:
            self.linear[:] = 0.0
            self.angular[:] = 0.0
        moving = False
        last = self._last
        versions = []
        for i, obs in enumerate(seen):
            key = id(obs)
            version = obs.version
            versions.append(version)
            prev = last.get(key)
            if prev is not None and prev[4]() is not obs:  # another obstacle's id, now free
                prev = None
            if prev is not None and prev[3] == version:  # not moved since: at rest
                last[key] = (t, prev[1], prev[2], prev[3], prev[4])
                if relist:
                    self.origin[i] = prev[1]
                continue
            p, R = obs.position, obs.rotation
            if prev is not None and t > prev[0] and not isinstance(obs, PointCloud):
                step = t - prev[0]
                self.linear[i] = (p - prev[1]) / step
                self.angular[i] = pin.log3(R @ prev[2].T) / step
                moving = moving or bool(self.linear[i].any() or self.angular[i].any())
            last[key] = (t, p.copy(), R.copy(), version,
                         prev[4] if prev is not None else weakref.ref(obs))
            self.origin[i] = p
        self._versions = versions
        self.moving = moving
        if not moving:  # all at rest: the next calls may skip while nothing changes
            self._still = t

    def approach(self, ap: AvoidancePoints | PairOrder, k: int) -> np.ndarray | None:
        """nᵢᵀ v_i (m/s) for the first ``k`` points: how fast each obstacle closes in
        (None when nothing moves)."""
        if not self.moving:
            return None
        idx = ap.obstacle_indices[:k]
        w, r = self.angular[idx], ap.obstacle_points[:k] - self.origin[idx]
        vel = self.linear[idx] + np.cross(w, r)  # velocity of each witness point
        closing: np.ndarray = np.einsum("ki,ki->k", ap.normals[:k], vel)
        return closing
