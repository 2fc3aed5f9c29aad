"""What a controller's stack is made of: tasks and limits, and what they share.

:class:`StackItem` is the contract the :class:`~taskqp.controller.Controller`,
the simulation, the viewer and the peer adapters rely on: a name, a priority
level, ``bind(robot)`` once, ``terms(robot, q, t, dt)`` every cycle, the error
measures of the last cycle for the log, and markers for the viewer. Its two
families are :class:`taskqp.tasks.Task` (an error and a Jacobian: objectives,
or hard equalities) and :class:`taskqp.limits.Limit` (pure constraints).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any

import numpy as np

from taskqp.errors import InputError
from taskqp.terms import Feed, Use
from taskqp.validation import as_priority

if TYPE_CHECKING:
    from taskqp.model.robot import Robot
    from taskqp.terms import Term

__all__ = ["Marker", "MarkerKind", "StackItem", "as_stack", "merged_errors"]


class MarkerKind(Enum):
    """What a viewer draws for a marker."""

    FRAME = "frame"  #: a coordinate frame at ``position`` with ``quaternion``
    POINT = "point"  #: a small sphere at ``position``
    AXIS = "axis"  #: an arrow from ``position`` along ``direction``


@dataclass(frozen=True, slots=True)
class Marker:
    """Something a task asks the viewer to draw (its goal, typically), world frame, m."""

    kind: MarkerKind
    position: np.ndarray  # (3,) m
    quaternion: np.ndarray | None = None  # (4,) w, x, y, z (FRAME)
    direction: np.ndarray | None = None  # (3,) unit (AXIS)
    label: str = ""


class StackItem:
    """Base of everything a controller's stack holds (see the module docstring)."""

    #: which solver reads the terms, as :meth:`serve` heard it (None: never told)
    _serves: Use | None = None
    #: an item whose terms may be written straight into a solver's rows sets this True
    #: and ``_feed = Feed()`` in its constructor (:class:`~taskqp.terms.Feed`)
    _feeding = False
    _feed: Feed | None = None

    def __init__(self, *, priority: int = 0, name: str | None = None) -> None:
        self.priority = as_priority(priority)
        self.name = name or type(self).__name__

    def bind(self, robot: Robot) -> None:
        """Resolve names against ``robot`` once, before the first cycle."""

    def serve(self, use: Use) -> None:
        """Hear which solver will read this item's terms: ``Use.QP`` (the QP solver) or
        ``Use.REFERENCE`` (the closed form). The controller calls it for every item of its
        stack when it binds the stack. An item may then leave out the terms that solver
        would skip (a hard avoidance task served by the QP alone builds no repulsion
        objective); an item told both (held by controllers of both kinds), or never told
        (called outside a controller), builds every term. Recorded in ``_serves`` (the
        use told, or ``Use.BOTH`` once told both); a feeding item's terms carry a
        :class:`~taskqp.terms.Feed` whichever solver reads them (the QP plan's slots and
        the reference solver's goal slots offer their rows alike; an item held by both is
        fed by copies, each slot finding the other's offer written)."""
        got = self._serves
        self._serves = use if got is None or got is use else Use.BOTH
        if self._feeding and self._feed is None:
            self._feed = Feed()

    def reset(self) -> None:
        """Forget what earlier cycles left behind (a previous command, an obstacle's last
        pose); :meth:`Controller.reset <taskqp.controller.Controller.reset>` calls it. The
        targets and parameters stay."""

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        """The solver terms for this cycle (``robot.update(q)`` has run)."""
        raise NotImplementedError(f"{type(self).__name__}.terms")

    def errors(self) -> dict[str, float]:
        """Error measures of the last cycle, for the log (name -> value)."""
        return {}

    def markers(self) -> list[Marker]:
        """What the viewer draws for this item (goal frames, points, axes)."""
        return []

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, priority={self.priority})"


def as_stack(items: Any) -> list[StackItem]:
    """A task/limit or a sequence of them as a non-empty list, or InputError."""
    if isinstance(items, StackItem):
        return [items]
    try:
        out = list(items)
    except TypeError:
        raise InputError(f"tasks: expected a task or a sequence of tasks, got "
                         f"{type(items).__name__}") from None
    if not out:
        raise InputError("tasks: the task stack is empty")
    for i, item in enumerate(out):
        if not isinstance(item, StackItem):
            raise InputError(f"tasks[{i}]: expected a taskqp Task or Limit, got "
                             f"{type(item).__name__}")
    return out


def merged_errors(items: Sequence[StackItem]) -> dict[str, float]:
    """The error measures of every item's last cycle; the first item to report a key wins."""
    out: dict[str, float] = {}
    for item in items:
        for key, value in item.errors().items():
            out.setdefault(key, value)
    return out
