"""What obstacle avoidance and self-collision avoidance share: avoidance points as terms.

:class:`AvoidancePointsTask` is the base of
:class:`~taskqp.tasks.avoidance.ObstacleAvoidance` (robot–obstacle pairs) and
:class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance` (link–link pairs
of one robot). A subclass measures the distances each cycle and hands the base
class, for its k avoidance points,

* ``J`` (k, 3, nv): the linear Jacobian of the first witness point's velocity
  *relative to* the second's — the robot point's own J_Oi against an obstacle
  (Eq. 3.15), ``J_a(p_a) − J_b(p_b)`` between two links;
* ``ρᵢ`` (k,): the signed distances (m), closest first;
* ``nᵢ`` (k, 3): unit normals from the second body towards the first, so
  that ``ρ̇ᵢ = nᵢᵀ J_i q̇`` (minus the obstacle's own motion, see ``closing``).

and :meth:`AvoidancePointsTask.point_terms` turns them into solver terms, the
same for both::

    ẋ_i = µ (1/ρᵢ − 1/ρ₀) (1/ρᵢ²) · nᵢ    for ρᵢ <= ρ₀ (Eq. 3.17), ρᵢ floored at rho_min

* ``form="point"``: the rows ``J_i`` and ``ẋ_i`` (3 per point, Eq. 3.18 as
  written); ``form="line"``: ``nᵢᵀ J_i`` and ``|ẋ_i|`` (1 per point) — an
  :class:`~taskqp.terms.Objective` of :attr:`~taskqp.terms.Role.AVOIDANCE`;
* ``hard=True``: the velocity damper for the QP (:attr:`~taskqp.terms.Use.QP`)::

      nᵢᵀ J_i q̇ >= −ξ (ρᵢ − ρ_s) / (ρ₀ − ρ_s) + cᵢ                (m/s)

  with ``cᵢ`` the closing speed of a moving obstacle (0 for links), and the
  objective kept for the closed-form law only (:attr:`~taskqp.terms.Use.REFERENCE`).

Capacity
--------
The damper's rows are reserved in the QP (``capacity``) so that a changing
number of points changes no size. When more points are active than
``capacity``, ``overflow="drop"`` keeps the closest ``capacity`` of them (the
rest counted in ``dropped_constraints``; ObstacleAvoidance's behaviour) and
``overflow="grow"`` raises ``capacity`` to :meth:`capacity_bound` — the most
points the task can ever have — so the QP replans once and no row is ever
left out (logged as a warning).

Also shared: the parameter checks (same messages for both tasks), the robot
geometry a task is given (a RobotGeometry, options for one, or None), and the
log of overlap episodes (one warning when an overlap starts, one when it ends
with its length in cycles and its deepest clearance).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from taskqp.errors import InputError
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.model.robot import Robot
from taskqp.tasks.base import Task
from taskqp.terms import Constraint, Objective, Role, Term, Use
from taskqp.validation import as_float

__all__ = ["MIN_DAMPER_BAND", "AvoidancePointsTask", "Form", "Overflow"]

Form = Literal["point", "line"]
Overflow = Literal["drop", "grow"]

#: Smallest damper band ρ₀ − ρ_s as a fraction of ρ₀ (keeps the damper's slope ≤ 100 ξ/ρ₀).
MIN_DAMPER_BAND = 0.01

#: ``closing(k)``: nᵢᵀ vᵢ (m/s) of the first k points, or None when nothing moves.
Closing = Callable[[int], np.ndarray | None]


class AvoidancePointsTask(Task):
    """Avoidance points as solver terms (see the module docstring); a base class.

    Parameters
    ----------
    rho0, mu : float
        Influence distance ρ₀ (m, > 0) and repulsion gain µ (m⁴/s, >= 0) of Eq. 3.17.
    form : "point" | "line"
        3 rows per point or 1 row along the collision line.
    hard : bool
        Also emit the velocity damper for the QP.
    rho_s : float | None
        Security distance ρ_s (m, 0 <= ρ_s <= 0.99 ρ₀) of the damper; default 0.2 ρ₀.
    xi : float
        Damper speed ξ (m/s, > 0): the allowed approach speed at ρ₀.
    rho_min : float
        Distance floor (m) of Eq. 3.17 (contact/penetration saturation).
    capacity : int
        Rows reserved for the damper.
    overflow : "drop" | "grow"
        What happens to points beyond ``capacity`` (see the module docstring).
    geometry : RobotGeometry | dict | None
        The robot's collision geometry, options for one, or None for ``RobotGeometry(robot)``.
    logger : logging.Logger
        Where the overlap and capacity messages go (the subclass's module logger).
    subject : str
        What overlaps, for the messages ("robot and obstacle", "robot links").
    """

    def __init__(
        self,
        rho0: float,
        mu: float,
        *,
        form: Form,
        hard: bool,
        rho_s: float | None,
        xi: float,
        rho_min: float,
        capacity: int,
        overflow: Overflow,
        geometry: RobotGeometry | dict[str, Any] | None,
        priority: int,
        weight: float,
        name: str,
        logger: logging.Logger,
        subject: str,
    ) -> None:
        super().__init__(priority=priority, weight=weight, name=name)
        self._log = logger
        self._subject = subject
        if form not in ("point", "line"):
            raise InputError(f"form: expected 'point' or 'line', got {form!r}")
        self.form: Form = form
        self.hard = bool(hard)
        self.rho0 = as_float("rho0", rho0, minimum=0.0, strict=True)
        self.mu = as_float("mu", mu, minimum=0.0)
        self.rho_min = as_float("rho_min", rho_min, minimum=0.0, strict=True)
        if self.rho_min >= self.rho0:
            raise InputError(f"rho_min: must be < rho0 ({self.rho0:g} m), got {self.rho_min:g}")
        self.rho_s = 0.2 * self.rho0 if rho_s is None else as_float("rho_s", rho_s, minimum=0.0)
        if self.rho_s > (1.0 - MIN_DAMPER_BAND) * self.rho0:
            # the damper's slope ξ/(ρ₀ − ρ_s) would make the QP arbitrarily stiff (issue 12:
            # ρ_s = ρ₀ − 1e-12 took seconds per cycle)
            raise InputError(f"rho_s: must be <= {1.0 - MIN_DAMPER_BAND:g} rho0 "
                             f"({(1.0 - MIN_DAMPER_BAND) * self.rho0:g} m), got {self.rho_s:g}")
        self.xi = as_float("xi", xi, minimum=0.0, strict=True)
        if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer) \
                or capacity < 0:
            raise InputError(f"capacity: expected an int >= 0, got {capacity!r}")
        self.capacity = int(capacity)
        if overflow not in ("drop", "grow"):
            raise InputError(f"overflow: expected 'drop' or 'grow', got {overflow!r}")
        self.overflow: Overflow = overflow
        if geometry is not None and not isinstance(geometry, RobotGeometry | dict):
            raise InputError(f"geometry: expected a RobotGeometry, a dict of options or None, got "
                             f"{type(geometry).__name__}")
        self._geometry_spec = geometry
        self.geometry: RobotGeometry | None = geometry if isinstance(geometry,
                                                                     RobotGeometry) else None
        self._nv = 0
        self._cycle: tuple[int, int, float] = (0, 0, 0.0)  # active, dropped, max speed
        self._overlap_cycles = 0  # length of the current overlap episode (0: none)
        self._overlap_min = math.inf
        self._warned_capacity = False
        self.capacity_growths = 0  #: times ``overflow="grow"`` raised the capacity

    # ------------------------------------------------------------- binding
    def bind_geometry(self, robot: Robot) -> RobotGeometry:
        """The task's RobotGeometry for ``robot`` (given, built from options, or the
        default), and the per-cycle buffers for its nv."""
        self._nv = robot.nv
        spec = self._geometry_spec
        if isinstance(spec, RobotGeometry):
            if spec.robot.model.nv != robot.nv or spec.robot.model.njoints != robot.model.njoints:
                raise InputError(f"{self.name}: the RobotGeometry was built for robot "
                                 f"{spec.robot.name!r}, not {robot.name!r}")
            self.geometry = spec
        elif isinstance(spec, dict):
            self.geometry = RobotGeometry(robot, **spec)
        else:
            self.geometry = RobotGeometry(robot)
        self._empty_J = np.zeros((0, robot.nv))
        self._reserve_upper()
        self._damper_name = f"{self.name}.damper"
        self._empty_x = np.zeros(0)
        return self.geometry

    def _reserve_upper(self) -> None:
        self._no_upper = np.full(self.capacity, np.inf)  # the damper's rows are one-sided
        self._no_upper.flags.writeable = False

    def capacity_bound(self) -> int:
        """The most avoidance points the task can have in one cycle (``overflow="grow"``
        raises the capacity to it); subclasses that grow override it."""
        raise NotImplementedError(f"{type(self).__name__}.capacity_bound")

    # ----------------------------------------------------------- the rows
    def point_terms(self, J3: np.ndarray | None, distances: np.ndarray, normals: np.ndarray,
                    closing: Closing | None = None) -> list[Term]:
        """The objective (and with ``hard`` the damper) of k avoidance points:
        ``J3`` (k, 3, nv) relative point Jacobians (None when k = 0), ``distances``
        (k,) m closest first, ``normals`` (k, 3) unit; ``closing`` the obstacles'
        closing speeds for the damper (see the module docstring)."""
        k = int(distances.shape[0])
        nv = self._nv
        if k and J3 is not None:
            # Eq. 3.17 as laws.repulsive_speed (the parameters were checked at
            # construction and the distances are finite): a few rows, plain floats
            rmin, inv0, mu = self.rho_min, 1.0 / self.rho0, self.mu
            dist = distances.tolist()
            speeds = [mu * max(1.0 / r - inv0, 0.0) / (r * r)
                      for r in (x if x > rmin else rmin for x in dist)]
            speed = np.array(speeds)
            if self.form == "point":
                J = J3.reshape(3 * k, nv)
                xdot = (speed[:, None] * normals).reshape(-1)
            else:
                J = np.einsum("ki,kin->kn", normals, J3)
                xdot = speed
            vmax = max(speeds)
        else:
            J3 = None
            J, xdot, vmax = self._empty_J, self._empty_x, 0.0
        block = 3 if self.form == "point" else 1
        use = Use.REFERENCE if self.hard else Use.BOTH  # hard: the QP takes the damper instead
        out: list[Term] = [Objective(self.name, J, xdot, self.weight, self.priority,
                                     Role.AVOIDANCE, block, use)]
        dropped = 0
        if self.hard:
            if k > self.capacity and self.overflow == "grow":
                self._grow(k)
            kc = min(k, self.capacity)
            dropped = k - kc
            if kc:
                assert J3 is not None
                # n_i^T J_i: the collision-line rows of the damper
                C = np.matmul(normals[:kc, None, :], J3[:kc]).reshape(kc, -1)
                scale, rs = -self.xi / (self.rho0 - self.rho_s), self.rho_s
                lower = distances[:kc] - rs
                lower *= scale
                if closing is not None:
                    approach = closing(kc)
                    if approach is not None:
                        lower += approach
                upper = self._no_upper[:kc]
                if upper.shape[0] < kc:  # capacity raised after bind
                    upper = np.full(kc, np.inf)
            else:
                C, lower, upper = self._empty_J, self._empty_x, self._empty_x
            out.append(Constraint(self._damper_name, C, lower, upper, self.priority,
                                  capacity=self.capacity, use=Use.QP))
        if dropped and not self._warned_capacity:
            self._log.warning("%s: %d active points, capacity %d: the farthest %d are left out "
                              "of the hard constraint", self.name, k, self.capacity, dropped)
            self._warned_capacity = True
        self._cycle = (k, dropped, vmax)
        return out

    def _grow(self, k: int) -> None:
        """Raise the capacity to the task's bound (at least ``k``): the QP replans once."""
        old = self.capacity
        self.capacity = max(k, self.capacity_bound())
        self._reserve_upper()
        self.capacity_growths += 1
        self._log.warning("%s: %d active points exceed the capacity of %d rows; capacity "
                          "raised to %d (the QP replans once)", self.name, k, old, self.capacity)

    # -------------------------------------------------------------- logging
    def log_overlap(self, penetrating: int, clearance: float) -> None:
        """One warning when an overlap episode starts and one message when it ends
        (with its length in cycles and its deepest clearance), not one per cycle."""
        if penetrating > 0:
            if self._overlap_cycles == 0:
                self._log.warning("%s: %s overlap (clearance %.4g m, %d pair(s)); the "
                                  "repulsion saturates at rho_min = %g m", self.name,
                                  self._subject, clearance, penetrating, self.rho_min)
                self._overlap_min = clearance
            self._overlap_cycles += 1
            self._overlap_min = min(self._overlap_min, clearance)
        elif self._overlap_cycles:
            self._log.warning("%s: overlap ended after %d cycle(s) (deepest clearance %.4g m); "
                              "clearance now %.4g m", self.name, self._overlap_cycles,
                              self._overlap_min, clearance)
            self._overlap_cycles = 0

    def cycle_errors(self, clearance: float, penetrating: int, fallback_normals: int
                     ) -> dict[str, float]:
        """The measures both tasks report: ``clearance`` (m), ``active_points``,
        ``penetrating``, ``fallback_normals``, ``dropped_constraints`` and
        ``max_repulsive_speed`` (m/s) of the last cycle."""
        k, dropped, vmax = self._cycle
        return {
            "clearance": float(clearance),
            "active_points": float(k),
            "penetrating": float(penetrating),
            "fallback_normals": float(fallback_normals),
            "dropped_constraints": float(dropped),
            "max_repulsive_speed": vmax,
        }

