"""The task base class and the checks of a task stack.

A task turns the current configuration into solver terms
(:mod:`taskqp.terms`): its Jacobian J and desired velocity ẋ as a
least-squares objective, or bounds as a constraint. The same task objects feed
the reference solver (Eq. 3.18) and the QP solver.

Every task takes ``priority`` (int, 0 = highest) and ``weight`` (float > 0,
relative within a priority level). Tasks that can also be hard constraints
take ``hard``: in QP mode a hard task is an equality/inequality its level and
all levels below must respect; the reference law, being closed-form, always
uses the objective form.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from taskqp.errors import InputError
from taskqp.model.robot import Robot
from taskqp.terms import Term
from taskqp.validation import as_float, as_priority


class Task:
    """Base class: a named term generator with a priority level and a weight."""

    def __init__(self, *, priority: int = 0, weight: float = 1.0, name: str | None = None) -> None:
        self.priority = as_priority(priority)
        self.weight = as_float("weight", weight, minimum=0.0, strict=True)
        self.name = name or type(self).__name__

    def bind(self, robot: Robot) -> None:
        """Resolve names against ``robot`` once, before the first cycle."""

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        """The solver terms for this cycle (``robot.update(q)`` has run)."""
        raise NotImplementedError

    def errors(self) -> dict[str, float]:
        """Error measures of the last cycle, for the log (name -> value)."""
        return {}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, priority={self.priority})"


def as_task_list(tasks: Any) -> list[Task]:
    """A task or a sequence of tasks as a non-empty list of Task, or InputError."""
    if isinstance(tasks, Task):
        return [tasks]
    try:
        out = list(tasks)
    except TypeError:
        raise InputError(f"tasks: expected a task or a sequence of tasks, got "
                         f"{type(tasks).__name__}") from None
    if not out:
        raise InputError("tasks: the task stack is empty")
    for i, task in enumerate(out):
        if not isinstance(task, Task):
            raise InputError(f"tasks[{i}]: expected a taskqp Task, got {type(task).__name__}")
    return out


def merged_errors(tasks: Sequence[Task]) -> dict[str, float]:
    """The error measures of every task's last cycle; the first task to report a key wins."""
    out: dict[str, float] = {}
    for task in tasks:
        for key, value in task.errors().items():
            out.setdefault(key, value)
    return out


