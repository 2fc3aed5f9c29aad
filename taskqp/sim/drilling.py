"""Drilling a pattern: a drill bit's task and the callback that visits the holes."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from taskqp.errors import InputError
from taskqp.model.patterns import hole_pose
from taskqp.sim.scenario import Waypoints
from taskqp.tasks._frames import as_point, as_unit
from taskqp.tasks.axis_align import AxisAlignTask
from taskqp.tasks.base import Task
from taskqp.tasks.pose import PoseTask

__all__ = ["drill_holes"]


def drill_holes(frame: str | None, holes: Sequence[tuple[Any, Any]], hole_dof: int = 5, *,
                position_tolerance: float = 1e-3, orientation_tolerance: float = 1e-2,
                hold: float = 0.0, **gains: Any) -> tuple[Task, Waypoints]:
    """A drill bit's task and the callback drilling ``holes`` in turn.

    ``holes``: (collar point (3,) m, drilling direction (3,)) pairs, the frame's z the
    drilling axis. ``hole_dof=5`` — what a hole asks: an :class:`AxisAlignTask`, the
    roll about the drilling axis free. ``hole_dof=6`` — a full pose, for comparison: a
    :class:`~taskqp.tasks.pose.PoseTask` whose goal rotation is
    :func:`taskqp.model.patterns.hole_pose`'s (tool x as close to world "down" as the
    direction allows, roll 0). Both visited by a :class:`~taskqp.sim.scenario.Waypoints`; ``gains``
    (``kv``, ``kw``, ``v_max``, ``w_max`` and the Task options), the tolerances (m,
    rad) and ``hold`` (s) are the same for both.
    """
    targets = [(as_point(f"holes[{i}] position", p), as_unit(f"holes[{i}] direction", d))
               for i, (p, d) in enumerate(holes)]
    if not targets:
        raise InputError("holes: at least one hole is needed")
    task: Task
    if hole_dof == 5:
        task = AxisAlignTask(frame, *targets[0], **gains)
    elif hole_dof == 6:
        targets = [hole_pose(p, d) for p, d in targets]
        task = PoseTask(frame, *targets[0], **gains)
    else:
        raise InputError(f"hole_dof: 5 (position and drilling direction) or 6 (full pose), "
                         f"got {hole_dof!r}")
    return task, Waypoints(task, targets, position_tolerance=position_tolerance,
                                orientation_tolerance=orientation_tolerance, hold=hold)
