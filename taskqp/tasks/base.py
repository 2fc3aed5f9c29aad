"""The task contract: a task is its error and its Jacobian.

A subclass implements two methods, called after ``robot.update(q)``:

* ``error(robot, q) -> e (m,)`` — desired minus current, in the task's own
  coordinates (m, rad, ...): what the P-control of Eqs 3.8/3.10 multiplies;
* ``jacobian(robot, q) -> J (m, nv)`` — the Jacobian of the current task
  coordinates x(q), so that for a fixed target ė = −J q̇.

The base class does the rest, the same for every task:

* the desired velocity ``ẋ = bound(gain · e + ẋ_ff, v_max)`` (Eqs 3.8/3.10,
  bounded by the largest component as in Eqs 3.12/3.13), per row group when a
  task has groups with their own gains and bounds (a pose: linear rows kv and
  v_max, angular rows kw and w_max); ``feedforward`` is an optional velocity of
  the target's own motion added before the bound;
* the term: ``Objective(J, ẋ)`` at ``priority`` with ``weight``, or, with
  ``hard=True``, the equality ``J q̇ = ẋ`` that the QP's lower levels must
  respect (the closed-form law uses it as a goal objective);
* the log (``errors()``: ``<name>_error`` = ‖e‖ unless a task names its own
  measures), the goal test behind ``simulate``'s ``reached`` (``goal=True``:
  ‖e‖ within ``tolerance``), viewer markers and the peer adapters' mapping
  (pink and mink are handed the same error and Jacobian).

A task that needs something else (obstacle avoidance points: many blocks and a
damper constraint) overrides :meth:`terms` itself.

Every task takes ``priority`` (int, 0 = highest) and ``weight`` (float > 0,
relative within a priority level).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from taskqp import laws
from taskqp.errors import InputError
from taskqp.stack import StackItem
from taskqp.terms import Constraint, Feed, Objective, Offer, Sense, Term
from taskqp.validation import Checked, as_float, as_optional_float, as_vector

if TYPE_CHECKING:
    from taskqp.model.robot import Robot

__all__ = ["Task", "contract_terms", "follows_contract"]

_F = TypeVar("_F", bound=Callable[..., Any])


def contract_terms(fn: _F) -> _F:
    """Mark a subclass's ``terms`` as computing exactly the base class's term from the
    task's own ``error``, ``jacobian`` and ``velocity`` (a one-pass version, falling back
    to the base class's for a subclass that overrides a step), so that code posing a
    task through that contract — the peers' adapters — still may."""
    fn.__taskqp_contract__ = True  # type: ignore[attr-defined]
    return fn


def follows_contract(terms: Callable[..., Any]) -> bool:
    """Whether a class's ``terms`` is :meth:`Task.terms` or marked :func:`contract_terms`."""
    return terms is Task.terms or bool(getattr(terms, "__taskqp_contract__", False))


def _check_weight(task: Task, value: Any) -> float:
    return as_float("weight", value, minimum=0.0, strict=True)


def _check_gain(task: Task, value: Any) -> float:
    return as_float("gain", value, minimum=0.0)


def _check_v_max(task: Task, value: Any) -> float | None:
    return as_optional_float("v_max", value, minimum=0.0, strict=True)


def _check_feedforward(task: Task, value: Any) -> np.ndarray | None:
    return None if value is None else as_vector("feedforward", value,
                                                task.feedforward_rows())


#: One row group of a task's velocity: rows [start, stop), gain (1/s), bound (task units/s).
Group = tuple[int, int, float, float | None]


class Task(StackItem):
    """Base class of tasks (see the module docstring for the two methods to implement).

    Parameters
    ----------
    gain : float
        Proportional gain (1/s) of the error, Eqs 3.8/3.10.
    v_max : float or None
        Bound of the desired velocity's largest component (task units/s), Eqs 3.12/3.13.
    priority, weight : int, float
        Strict level (0 = highest) and weight within the level.
    hard : bool
        QP mode: an equality ``J q̇ = ẋ`` instead of an objective.
    goal : bool or None
        Whether ``simulate``'s ``reached`` waits for this task (None: the class default,
        True for frame tasks, False for posture-like tasks).
    tolerance : float or None
        Goal tolerance on ‖e‖ (task units; None: ``simulate``'s position tolerance).

    ``weight``, ``gain``, ``v_max`` and ``feedforward`` (None, or ẋ_ff of the task's
    rows, task units/s) may be assigned between cycles; each assignment is checked
    (:class:`~taskqp.validation.Checked`: an :class:`~taskqp.errors.InputError` naming
    the attribute, nothing changed).
    """

    weight = Checked(_check_weight)
    gain = Checked(_check_gain)
    v_max = Checked(_check_v_max)
    feedforward = Checked(_check_feedforward)
    # (their values, as the cycle reads them)
    _weight: float
    _gain: float
    _v_max: float | None
    _feedforward: np.ndarray | None

    #: class default of ``goal``: does reaching the run's goal mean driving this error to zero?
    has_goal = False
    #: the robot frame the task moves, if it is a frame task (viewers trace its path)
    frame: str | None = None
    #: the term of the cycles fed straight into a solver's rows (:meth:`_fed_objective`)
    _fed: Objective | None = None

    def __init__(
        self,
        *,
        gain: float = 1.0,
        v_max: float | None = None,
        priority: int = 0,
        weight: float = 1.0,
        hard: bool = False,
        goal: bool | None = None,
        tolerance: float | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__(priority=priority, name=name)
        self.weight = weight  # (each checked by its Checked property)
        self.gain = gain
        self.v_max = v_max
        self.hard = bool(hard)
        self.goal = type(self).has_goal if goal is None else bool(goal)
        self.tolerance = as_optional_float("tolerance", tolerance, minimum=0.0, strict=True)
        self.feedforward = None
        self.last_error: np.ndarray | None = None  # e of the last cycle
        self._row_gains: tuple[tuple[Group, ...], np.ndarray] | None = None

    # ------------------------------------------------------- the two methods
    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """e (m,): desired minus current task coordinates (``robot.update(q)`` has run)."""
        raise NotImplementedError(f"{type(self).__name__}.error")

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """J (m, nv): Jacobian of the current task coordinates (ė = −J q̇, fixed target)."""
        raise NotImplementedError(f"{type(self).__name__}.jacobian")

    # ----------------------------------------------------------- base class
    def _fed_objective(self, J: np.ndarray, xdot: np.ndarray, weight: float, feed: Feed,
                       offer: Offer) -> list[Term]:
        """The term of a cycle whose rows the task wrote into ``offer`` itself
        (:class:`~taskqp.terms.Feed`, step 2): one Objective kept across cycles and set to
        this cycle's ``J``, ``xdot`` and ``weight``, and the feed told it was written."""
        term = self._fed
        if term is None:
            term = self._fed = Objective(self.name, J, xdot, weight, self.priority, feed=feed)
        else:
            term.name, term.J, term.xdot, term.weight, term.priority = (
                self.name, J, xdot, weight, self.priority)
        feed.written = offer
        return [term]

    def feedforward_rows(self) -> int | None:
        """The length a ``feedforward`` must have (the task's rows), None when it is known
        only at the first cycle (:meth:`velocity` then checks it)."""
        return None

    def groups(self) -> tuple[Group, ...] | None:
        """Row groups with their own gain and bound; None: one group (``gain``, ``v_max``)."""
        return None

    def velocity(self, e: np.ndarray) -> np.ndarray:
        """ẋ = bound(gain · e + ẋ_ff, v_max) per row group (Eqs 3.8/3.10, 3.12/3.13)."""
        groups = self.groups()
        ff = self._feedforward
        if ff is not None and ff.shape != e.shape:  # (a length the task knew only now)
            raise InputError(f"{self.name}: feedforward of shape {ff.shape}, the task has "
                             f"{e.shape[0]} rows")
        if groups is None:
            if self._v_max is None:
                xdot = self._gain * e
                return xdot if ff is None else xdot + ff
            groups = ((0, e.shape[0], self._gain, self._v_max),)
        elif all(g[3] is None for g in groups):  # no bound: per-row gains, one array op
            cached = self._row_gains
            if cached is None or cached[0] != groups:
                gains = np.empty(e.shape[0])
                for start, stop, gain, _ in groups:
                    gains[start:stop] = gain
                self._row_gains = cached = (groups, gains)
            scaled: np.ndarray = cached[1] * e
            return scaled if ff is None else scaled + ff
        vals = e.tolist()
        ffl = None if ff is None else ff.tolist()
        out: list[float] = []
        for start, stop, k, vmax in groups:
            if ffl is None:
                v = [k * c for c in vals[start:stop]]
            else:
                v = [k * c + f for c, f in zip(vals[start:stop], ffl[start:stop], strict=True)]
            out += v if vmax is None else laws.bound_floats(v, vmax)
        return np.array(out)

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        e = self.error(robot, q)
        J = self.jacobian(robot, q)
        self.last_error = e
        xdot = self.velocity(e)
        if self.hard:
            return [Constraint(self.name, J, xdot, xdot, self.priority, Sense.EQUALITY)]
        return [Objective(self.name, J, xdot, self._weight, self.priority)]

    def measures(self) -> tuple[str, ...]:
        """The keys :meth:`errors` reports (known before the first cycle)."""
        return (f"{self.name}_error",)

    def errors(self) -> dict[str, float]:
        """``<name>_error``: ‖e‖ of the last cycle (task units)."""
        e = self.last_error
        return {} if e is None else {f"{self.name}_error": float(np.sqrt(e @ e))}

    def goal_met(self, position_tolerance: float, orientation_tolerance: float) -> bool:
        """Whether the last cycle's error is within the goal tolerance."""
        e = self.last_error
        if e is None:
            return False
        tol = position_tolerance if self.tolerance is None else self.tolerance
        return float(np.sqrt(e @ e)) <= tol
