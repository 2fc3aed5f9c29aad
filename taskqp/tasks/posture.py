"""Joint-space posture task."""

from __future__ import annotations

import math
from threading import get_ident
from typing import TYPE_CHECKING, Any

import numpy as np

from taskqp.errors import InputError
from taskqp.tasks.base import Task, contract_terms
from taskqp.terms import Feed, Objective, Term
from taskqp.validation import Checked, as_vector

if TYPE_CHECKING:
    from taskqp.model.robot import Robot

__all__ = ["PostureTask"]


def _check_target(task: PostureTask, value: Any) -> np.ndarray:
    return as_vector("target_q", value, task._nq)


class PostureTask(Task):
    """Joint-space attraction: e = q_target ⊖ q, J = I, ẋ = gain e (gain in 1/s).

    Used at a low priority (or a small weight) to resolve redundancy; not a
    goal of the run unless built with ``goal=True``. ``target_q`` (nq,) may be assigned
    between cycles as :meth:`set_target` sets it, checked on assignment (of the robot's
    nq once bound), and ``feedforward`` is of the robot's nv.
    """

    target_q = Checked(_check_target)
    _target_q: np.ndarray
    _nq: int | None = None  # the robot's nq (bind): target_q's length
    _nv: int | None = None  # the robot's nv (bind): feedforward's length

    _feeding = True  # its terms carry a Feed (StackItem.serve)

    def __init__(
        self,
        target_q: Any,
        gain: float = 1.0,
        *,
        priority: int = 0,
        weight: float = 1.0,
        goal: bool | None = None,
        tolerance: float | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__(gain=gain, priority=priority, weight=weight, goal=goal,
                         tolerance=tolerance, name=name or "posture")
        self.target_q = target_q  # (checked by its Checked property)
        self._eye = np.empty((0, 0))
        cls = type(self)
        self._plain = (cls.error is PostureTask.error and cls.jacobian is PostureTask.jacobian
                       and cls.velocity is Task.velocity and cls.groups is Task.groups)
        self._feed = Feed()  # the solver's rows, when it offers them (terms; StackItem.serve)
        self._root = (math.nan, np.empty(0))  # (w, √w in every row) of the fed rows
        # a subclass with its own terms (which may change the term after this one) is not fed
        self._feeds = cls.terms is PostureTask.terms

    def bind(self, robot: Robot) -> None:
        if self._target_q.shape != (robot.nq,):
            raise InputError(
                f"target_q: expected shape ({robot.nq},) for robot {robot.name!r}, "
                f"got {self._target_q.shape}"
            )
        if self._feedforward is not None and self._feedforward.shape != (robot.nv,):
            raise InputError(f"feedforward: expected shape ({robot.nv},) for robot "
                             f"{robot.name!r}, got {self._feedforward.shape}")
        self._nq, self._nv = robot.nq, robot.nv
        self._eye = np.eye(robot.nv)
        self._eye.flags.writeable = False  # a constant J (the QP plan copies it once)
        self._root = (math.nan, np.empty(0))  # made again for these rows (terms)

    def set_target(self, target_q: Any) -> None:
        """New target (nq,): of the length of the one it replaces."""
        self._target_q = as_vector("target_q", target_q, self._target_q.shape[0])

    def feedforward_rows(self) -> int | None:
        return self._nv

    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """q_target ⊖ q (nv,), rad or m (pinocchio ``difference`` when nq != nv)."""
        e: np.ndarray = (self._target_q - q if robot.nq == robot.nv
                         else robot.difference(q, self._target_q))
        return e

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        return self._eye

    @contract_terms
    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        """The base class's term for J = I, ẋ = gain e (+ ẋ_ff), without the general
        path's group logic (a subclass overriding a step gets the base class's terms).

        Offered the QP plan's rows (:class:`~taskqp.terms.Feed`) while they hold √w I for
        this J and weight, √w ẋ is written straight into them (the product the plan's fill
        makes) and the term is the same object every such cycle."""
        feed = self._feed
        if feed is not None:
            feed.written = None  # until the rows are written below
        if not self._plain or self._v_max is not None or self.hard:
            return super().terms(robot, q, t, dt)
        e = self._target_q - q if robot.nq == robot.nv else robot.difference(q, self._target_q)
        self.last_error = e
        # ẋ may be e itself: nothing writes into a term's arrays or into last_error
        xdot = e * self._gain if self._gain != 1.0 else e
        if self._feedforward is not None:
            xdot = xdot + self._feedforward
        w, eye = self._weight, self._eye
        if feed is None:  # the closed form alone reads the term
            return [Objective(self.name, eye, xdot, w, self.priority)]
        offer = feed.offer
        held = None if offer is None else offer.held
        if offer is not None and held is not None and held[0] is eye and held[1] == w \
                and w.__class__ is float and w > 0.0 and self._feeds \
                and offer.priority == self.priority \
                and offer.thread == get_ident():  # rows [√w I | √w ẋ] of the solver (Feed)
            root = self._root
            if root[0] != w:
                root = self._root = (w, np.full(self._eye.shape[0], math.sqrt(w)))
            np.multiply(xdot, root[1], offer.rows[1])  # (out positional: fewer steps)
            return self._fed_objective(eye, xdot, w, feed, offer)
        return [Objective(self.name, eye, xdot, w, self.priority, feed=feed)]

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides the fed rows besides the target, the gain and the feed-forward (read
    #: afresh by :meth:`replay`, as :meth:`terms` reads them)
    replay_state = ("_v_max", "hard", "_weight", "_weight.__class__", "priority", "name",
                    "_eye", "_feed.offer")

    def replayable(self) -> bool:
        """Whether the last :meth:`terms` wrote the offered rows."""
        feed = self._feed
        return feed is not None and feed.written is not None and feed.written is feed.offer

    def replay(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> bool:
        """The fed rows of the last cycle again, into the same rows and term
        (:class:`~taskqp.replay.CycleReplay`: the state of :attr:`replay_state` the same)."""
        # (terms()' fed cycle: the same operations)
        e = self._target_q - q if robot.nq == robot.nv else robot.difference(q, self._target_q)
        self.last_error = e
        xdot = e * self._gain if self._gain != 1.0 else e
        if self._feedforward is not None:
            xdot = xdot + self._feedforward
        np.multiply(xdot, self._root[1], self._feed.offer.rows[1])  # type: ignore[union-attr]
        self._fed.xdot = xdot  # type: ignore[union-attr]
        return True

    @property
    def replay_root(self) -> np.ndarray:
        """√w in every row (nv,): the factor of the fed rows while the weight stays."""
        return self._root[1]

    def replayed(self, e: np.ndarray, xdot: np.ndarray) -> None:
        """A replayed cycle's outputs kept: e (:attr:`last_error`) and the term's ẋ."""
        self.last_error = e
        self._fed.xdot = xdot  # type: ignore[union-attr]

    def measures(self) -> tuple[str, ...]:
        return ("posture_error",)

    def errors(self) -> dict[str, float]:
        """``posture_error``: |q_target ⊖ q| of the last cycle (rad or m)."""
        e = self.last_error
        return {} if e is None else {"posture_error": float(np.sqrt(e @ e))}
