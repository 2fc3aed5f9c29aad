"""What the viewer draws for a task: its markers (goals), and the frame whose path is traced.

Tasks say what to draw through their ``markers()`` hook
(:class:`taskqp.stack.Marker`); this module turns those into what the scene
draws, so the viewer knows no task type. A task's markers are asked for every
frame, so a moving goal moves; a marker is a point, or a frame when it has a
rotation (drawn with x/y/z axes; an axis marker is a frame whose z is the
axis). Positions are world metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from taskqp.spatial import quaternion_to_matrix, z_to_direction
from taskqp.stack import MarkerKind, StackItem
from taskqp.tasks.base import Task
from taskqp.viz.style import GOAL_COLOR

__all__ = ["Marker", "task_markers", "traced_frame"]


@dataclass(frozen=True)
class Marker:
    """A point (``rotation`` None) or a frame a task shows, e.g. its goal.

    ``name`` tells the markers of one task apart; ``label`` is the legend's
    word for it and ``color`` (r, g, b) its colour.
    """

    name: str
    position: np.ndarray
    rotation: np.ndarray | None = None
    label: str = "goal"
    color: tuple[float, float, float] = GOAL_COLOR


def task_markers(task: Any) -> list[Marker]:
    """The markers ``task`` asks for now (its ``markers()`` hook), as the scene draws them."""
    if not isinstance(task, StackItem):
        return []
    out: list[Marker] = []
    for i, m in enumerate(task.markers()):
        R = None
        if m.kind is MarkerKind.FRAME and m.quaternion is not None:
            R = quaternion_to_matrix(m.quaternion)
        elif m.kind is MarkerKind.AXIS and m.direction is not None:
            R = z_to_direction(m.direction)
        name = task.name if i == 0 else f"{task.name}.{i}"
        out.append(Marker(name, np.asarray(m.position, dtype=float), R, m.label or "goal"))
    return out


def traced_frame(tasks: Sequence[Any], robot: Any) -> str:
    """The frame whose path and velocity are drawn: the first goal task's frame, else
    the robot's end effector."""
    for task in tasks:
        if isinstance(task, Task) and task.goal and task.frame is not None:
            return str(task.frame)
    return str(robot.ee_frame)
