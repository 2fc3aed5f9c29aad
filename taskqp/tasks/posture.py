"""Joint-space posture task."""

from __future__ import annotations

from typing import Any

import numpy as np

from taskqp.errors import InputError
from taskqp.model.robot import Robot
from taskqp.tasks.base import Task
from taskqp.terms import Objective, Term
from taskqp.validation import as_float, as_vector


class PostureTask(Task):
    """Joint-space attraction: ẋ = gain (q_target − q), J = I (gain in 1/s).

    Used at a low priority (or a small weight) to resolve redundancy.
    """

    def __init__(
        self,
        target_q: Any,
        gain: float = 1.0,
        *,
        priority: int = 0,
        weight: float = 1.0,
        name: str | None = None,
    ) -> None:
        super().__init__(priority=priority, weight=weight, name=name or "posture")
        self.target_q = as_vector("target_q", target_q)
        self.gain = as_float("gain", gain, minimum=0.0)
        self._eye: np.ndarray | None = None
        self._dq: np.ndarray | None = None

    def bind(self, robot: Robot) -> None:
        if self.target_q.shape != (robot.nq,):
            raise InputError(
                f"target_q: expected shape ({robot.nq},) for robot {robot.name!r}, "
                f"got {self.target_q.shape}"
            )
        self._eye = np.eye(robot.nv)

    def set_target(self, target_q: Any) -> None:
        self.target_q = as_vector("target_q", target_q, self.target_q.shape[0])

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        if robot.nq == robot.nv:
            dq = self.target_q - q
        else:
            dq = robot.difference(q, self.target_q)
        self._dq = dq
        assert self._eye is not None, "bind() not called"
        return [Objective(self.name, self._eye, self.gain * dq, self.weight, self.priority)]

    def errors(self) -> dict[str, float]:
        """``posture_error``: |q_target − q| of the last cycle (rad or m)."""
        dq = self._dq
        return {} if dq is None else {"posture_error": float(np.sqrt(dq @ dq))}


