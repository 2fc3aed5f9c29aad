"""Scenarios: what a task definition file in ``tasks/`` describes.

A task file defines ``scenario() -> Scenario`` (a fresh one per call: tasks
and obstacles are stateful) and ends with::

    if __name__ == "__main__":
        taskqp.run_main(scenario)

so that ``python FILE`` and ``taskqp run FILE`` behave the same. A file run
as ``python FILE`` that defines ``scenario`` but never runs a Scenario (the
two lines above forgotten) would exit 0 without a word: at exit taskqp then
prints on stderr what to add (:func:`_hint_unrun_task_file`).
:class:`Waypoints` is the callback for a sequence of goals (a drilling
pattern, a path through via-points).
"""

from __future__ import annotations

import atexit
import importlib.util
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from taskqp.controller import Controller
from taskqp.errors import InputError, TaskqpError
from taskqp.model.robot import Robot
from taskqp.sim.profile import CycleProfile
from taskqp.sim.simulate import Callback, SimulationResult, Viewer, simulate
from taskqp.stack import StackItem
from taskqp.tasks.base import Task
from taskqp.tasks.pose import PoseTask
from taskqp.validation import as_float


@dataclass
class Scenario:
    """A robot, a task stack, a start configuration and how long to run.

    ``clearance_margin`` (m) is the clearance the scenario promises to keep
    when it has an avoidance task (checked by the test suite);
    ``controller_options`` are passed to :class:`Controller` (e.g. damping).
    """

    name: str
    robot: Robot
    tasks: list[StackItem]
    q0: np.ndarray
    duration: float
    dt: float = 0.01
    callbacks: list[Callback] = field(default_factory=list)
    description: str = ""
    position_tolerance: float = 1e-3
    orientation_tolerance: float = 1e-2
    clearance_margin: float | None = None
    controller_options: dict[str, Any] = field(default_factory=dict)
    obstacles: list[Any] = field(default_factory=list)

    def controller(self, solver: str = "reference", **options: Any) -> Controller:
        opts = {**self.controller_options, **options}
        return Controller(self.robot, self.tasks, solver=solver, dt=self.dt, **opts)

    def run(
        self,
        solver: str = "reference",
        *,
        dt: float | None = None,
        duration: float | None = None,
        viewer: Viewer | None = None,
        profile: CycleProfile | None = None,
        **options: Any,
    ) -> SimulationResult:
        """Simulate this scenario with the given solver; returns the result.
        ``profile`` times the parts of every cycle (:mod:`taskqp.sim.profile`)."""
        _RAN[0] = True
        ctrl = self.controller(solver, **options)
        if profile is not None:
            profile.attach(ctrl)
        return simulate(
            ctrl,
            self.q0,
            self.duration if duration is None else duration,
            self.dt if dt is None else dt,
            self.callbacks,
            position_tolerance=self.position_tolerance,
            orientation_tolerance=self.orientation_tolerance,
            viewer=viewer,
        )


_RAN = [False]  # whether any Scenario ran in this process (for the exit hint)


def _hint_unrun_task_file(stream: Any = None) -> bool:
    """At interpreter exit: when the main script defines ``scenario()`` and no
    Scenario ran, say on stderr how to run it; returns whether it did. (The
    file is not run behind the user's back: a script may define a ``scenario``
    for another purpose, and an exit handler cannot report a failure.)"""
    main = sys.modules.get("__main__")
    file = sys.argv[0] if sys.argv and sys.argv[0].endswith(".py") else None  # (the
    # main module's __file__ is gone by the time exit handlers run)
    if _RAN[0] or file is None or not callable(getattr(main, "scenario", None)):
        return False
    print(f"taskqp: {file} defines scenario() but nothing ran it. Run it with "
          f"`taskqp run {file}`, or end the file with\n\n"
          "    if __name__ == \"__main__\":\n        taskqp.run_main(scenario)\n",
          file=sys.stderr if stream is None else stream, flush=True)
    return True


atexit.register(_hint_unrun_task_file)


class Waypoints:
    """Callback visiting goals in turn with one task (a drilling pattern, via-points).

    Each target is the arguments of ``task.set_target``: ``(position, quaternion)``
    for a :class:`~taskqp.tasks.pose.PoseTask` (quaternion None keeps a
    position-only task so), ``(position, direction)`` for an
    :class:`~taskqp.tasks.axis_align.AxisAlignTask`, ``(quaternion,)``,
    ``(point,)``... The task's own ``set_target`` checks every target up front
    (InputError naming ``targets[i]``). Each cycle, when
    ``task.goal_met(position_tolerance, orientation_tolerance)`` (m, rad) — the
    run's own goal test — has held for ``hold`` seconds, the task moves to the
    next target. ``metrics()`` reports ``waypoints_reached`` /
    ``waypoints_total``, ``reached`` (all of them) and ``time_to_reach`` (s, when
    the last one was reached).
    """

    def __init__(
        self,
        task: Task,
        targets: Sequence[Sequence[Any]],
        *,
        position_tolerance: float = 1e-3,
        orientation_tolerance: float = 1e-2,
        hold: float = 0.0,
    ) -> None:
        set_target = getattr(task, "set_target", None)
        if not isinstance(task, Task) or not callable(set_target):
            raise InputError(f"task: expected a Task with a set_target method, got "
                             f"{type(task).__name__}")
        if len(targets) == 0:
            raise InputError("targets: at least one waypoint is needed")
        self.pos_tol = as_float("position_tolerance", position_tolerance, minimum=0, strict=True)
        self.ori_tol = as_float(
            "orientation_tolerance", orientation_tolerance, minimum=0, strict=True
        )
        self.hold = as_float("hold", hold, minimum=0.0)
        self.task = task
        self._set_target: Callable[..., None] = set_target
        self.targets = self._checked(targets)
        self.index = 0
        self.reached_at: list[float] = []
        self._since: float | None = None
        set_target(*self.targets[0])

    def _checked(self, targets: Sequence[Sequence[Any]]) -> list[tuple[Any, ...]]:
        """``targets`` as tuples of arrays, each checked by the task's own ``set_target``
        (which leaves the task at the last one: the caller sets the current one)."""
        out: list[tuple[Any, ...]] = []
        for i, target in enumerate(targets):
            try:
                self._set_target(*target)
            except (InputError, TypeError) as exc:  # TypeError: wrong number of values
                raise InputError(f"targets[{i}]: {exc}") from None
            out.append(tuple(v if v is None else np.array(v, dtype=float) for v in target))
        return out

    def retarget(self, targets: Sequence[Sequence[Any]]) -> None:
        """Replace the targets (same count), keeping the progress; the current one applies."""
        if len(targets) != len(self.targets):
            raise InputError(f"targets: expected {len(self.targets)}, got {len(targets)}")
        self.targets = self._checked(targets)
        if self.index < len(self.targets):
            self._set_target(*self.targets[self.index])

    def __call__(self, t: float, q: np.ndarray) -> None:
        met = self.index < len(self.targets) and self.task.goal_met(self.pos_tol, self.ori_tol)
        since = None if not met else t if self._since is None else self._since
        if since is not None and t - since >= self.hold:  # held long enough: the next goal
            self.reached_at.append(t)
            self.index, since = self.index + 1, None
            if self.index < len(self.targets):
                self._set_target(*self.targets[self.index])
        self._since = since

    def metrics(self) -> dict[str, Any]:
        done, total = len(self.reached_at), len(self.targets)
        return {
            "reached": done == total,
            "time_to_reach": self.reached_at[-1] if done == total else None,
            "waypoints_reached": done,
            "waypoints_total": total,
        }


class PathFollower:
    """Callback moving a PoseTask's target along a path ``path(t)`` each cycle.

    ``path(t)`` returns ``(position, quaternion_or_None)`` or ``(position,
    quaternion_or_None, velocity)`` with ``velocity`` the path's own
    velocity [m/s (; rad/s)] used as feed-forward (see ``PoseTask.set_target``).
    ``metrics()`` reports the position tracking error along the path
    (``tracking_error_rms``, ``tracking_error_max``, m) measured at each cycle
    against the target of that cycle, skipping the first ``settle`` seconds.
    """

    def __init__(self, task: PoseTask, path: Callable[[float], tuple[Any, ...]], *,
                 settle: float = 0.0) -> None:
        if not isinstance(task, PoseTask):
            raise InputError("task: PathFollower drives a PoseTask")
        if not callable(path):
            raise InputError("path: must be a callable t -> (position, quaternion[, velocity])")
        self.task = task
        self.path = path
        self.settle = as_float("settle", settle, minimum=0.0)
        self._sq_sum = 0.0
        self._count = 0
        self._max = 0.0

    def __call__(self, t: float, q: np.ndarray) -> None:
        err = self.task.errors().get("position_error")
        if err is not None and t >= self.settle + 1e-12:
            self._sq_sum += err * err
            self._count += 1
            self._max = max(self._max, err)
        target = self.path(t)
        velocity = target[2] if len(target) > 2 else None
        self.task.set_target(target[0], target[1], velocity=velocity)

    def metrics(self) -> dict[str, Any]:
        rms = float(np.sqrt(self._sq_sum / self._count)) if self._count else None
        return {"tracking_error_rms": rms, "tracking_error_max": self._max if self._count else None}


def load_scenario(path: str | Path) -> Callable[[], Scenario]:
    """The ``scenario`` function of a task definition file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"task file {str(path)!r} does not exist")
    name = f"taskqp_task_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise InputError(f"task file {str(path)!r} cannot be imported")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except TaskqpError:
        raise
    except SystemExit as exc:
        raise InputError(f"task file {str(path)!r} called sys.exit({exc.code!r}) while being "
                         "imported: run it under `if __name__ == \"__main__\":`") from None
    except Exception as exc:
        raise InputError(f"task file {str(path)!r} failed to import: {exc!r}") from exc
    factory = getattr(module, "scenario", None)
    if not callable(factory):
        raise InputError(f"task file {str(path)!r} defines no scenario() function")
    where = str(path)

    def checked() -> Scenario:
        """The file's ``scenario()``, its failures as InputError naming the file."""
        try:
            scen = factory()
        except TaskqpError:
            raise
        except SystemExit as exc:
            raise InputError(f"{where}: scenario() called sys.exit({exc.code!r})") from None
        except Exception as exc:  # user code: any failure is the file's, reported as such
            raise InputError(f"{where}: scenario() raised {exc!r}") from exc
        if not isinstance(scen, Scenario):
            raise InputError(f"{where}: scenario() returned {type(scen).__name__}, expected a "
                             "taskqp.Scenario")
        return scen

    checked.__doc__ = getattr(factory, "__doc__", None) or checked.__doc__
    return checked
