"""Tasks: end-effector pose, posture and joint limits.

A task turns the current configuration into solver terms
(:mod:`taskqp.terms`): its Jacobian J and desired velocity ẋ as a
least-squares objective, or bounds as a constraint. The same task objects feed
the reference solver (Eq. 3.18) and the QP solver.

Every task takes ``priority`` (int, 0 = highest) and ``weight`` (float > 0,
relative within a priority level). Tasks that can also be hard constraints
take ``hard``: in QP mode a hard task is an equality/inequality its level and
all levels below must respect; the reference law, being closed-form, always
uses the objective form.

Obstacle avoidance lives in :mod:`taskqp.avoidance`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from . import laws
from .errors import InputError
from .robot import Robot
from .terms import Constraint, Objective, Term
from .validation import as_float, as_optional_float, as_priority, as_quaternion, as_vector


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


def quaternion_angle(quat: np.ndarray, quat_desired: np.ndarray) -> float:
    """Rotation angle (rad) between two unit quaternions, the short way."""
    c = min(1.0, abs(float(quat @ quat_desired)))
    return 2.0 * float(np.arccos(c))


class PoseTask(Task):
    """End-effector path control, Eqs 3.8–3.13.

    ẋ = [bound(kv (p_d − p), v_max); bound(kw e_O, w_max)] with e_O the
    quaternion error of Eq. 3.9 and the bounds of Eqs 3.12/3.13; J the
    world-aligned frame Jacobian (6 rows, or the 3 linear rows when
    ``quaternion`` is None). ``kv``/``kw`` in 1/s, ``v_max`` in m/s,
    ``w_max`` in rad/s. ``set_target`` moves the goal between cycles (a path
    is a target changed every cycle). ``hard=True`` makes the QP treat
    J q̇ = ẋ as an equality constraint.
    """

    def __init__(
        self,
        frame: str | None,
        position: Any,
        quaternion: Any = None,
        kv: float = 1.0,
        kw: float = 1.0,
        v_max: float | None = None,
        w_max: float | None = None,
        *,
        priority: int = 0,
        weight: float = 1.0,
        hard: bool = False,
        name: str | None = None,
    ) -> None:
        super().__init__(priority=priority, weight=weight, name=name or "pose")
        self.frame = frame
        self.kv = as_float("kv", kv, minimum=0.0)
        self.kw = as_float("kw", kw, minimum=0.0)
        self.v_max = as_optional_float("v_max", v_max, minimum=0.0, strict=True)
        self.w_max = as_optional_float("w_max", w_max, minimum=0.0, strict=True)
        self.hard = bool(hard)
        self.position = as_vector("position", position, 3)
        self.quaternion = None if quaternion is None else as_quaternion("quaternion", quaternion)
        self.feedforward: np.ndarray | None = None
        self._fid = -1
        self._errors: dict[str, float] | None = {}
        self.current_position = np.full(3, np.nan)
        self.current_quaternion = np.full(4, np.nan)

    @property
    def oriented(self) -> bool:
        return self.quaternion is not None

    def set_target(self, position: Any, quaternion: Any = None, *,
                   velocity: Any = None) -> None:
        """New goal: position (3,) m and, for a 6-D task, quaternion (w, x, y, z).

        A task built position-only stays position-only; a 6-D task keeps its
        previous orientation goal when ``quaternion`` is None. ``velocity`` is
        an optional feed-forward of the target's own motion, [ṗ_d (m/s); ω_d
        (rad/s)] (3 or 6 values as the task's rows), added to the P-control
        terms of Eqs 3.8/3.10 before the bounds of 3.12/3.13 — for tracking a
        moving target without the steady lag ṗ_d/kv. None (the default) is the
        source's law exactly; the feed-forward is cleared by every call.
        """
        self.position = as_vector("position", position, 3)
        rows = 3 if self.quaternion is None else 6
        self.feedforward = None if velocity is None else as_vector("velocity", velocity, rows)
        if quaternion is not None:
            if self.quaternion is None:
                raise InputError(
                    f"{self.name}: quaternion given to a position-only PoseTask; "
                    "build it with a quaternion to control orientation"
                )
            self.quaternion = as_quaternion("quaternion", quaternion)

    def bind(self, robot: Robot) -> None:
        if self.frame is None:
            self.frame = robot.ee_frame
        self._fid = robot.frame_id(self.frame)

    def desired_velocity(self, p: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """ẋ of Eq. 3.11 with the bounds of 3.12/3.13, world frame."""
        oriented = self.quaternion is not None
        return laws.pose_velocity(
            p, quat if oriented else None, self.position, self.quaternion,
            self.kv, self.kw, self.v_max, self.w_max, self.feedforward, check=False,
        )

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        p, quat = robot.frame_pose(None, self.frame)  # type: ignore[arg-type]
        self.current_position, self.current_quaternion = p, quat
        xdot = self.desired_velocity(p, quat)
        J = robot.frame_jacobian(None, self.frame)  # type: ignore[arg-type]
        if self.quaternion is None:
            J = J[:3]
        self._errors = None  # computed on demand from the stored pose
        if self.hard:
            return [Constraint(self.name, J, xdot, xdot.copy(), self.priority, kind="equality")]
        return [Objective(self.name, J, xdot, self.weight, self.priority)]

    def errors(self) -> dict[str, float]:
        """``position_error`` (m) and ``orientation_error`` (rad) of the last cycle."""
        if self._errors is None:
            p, quat = self.current_position, self.current_quaternion
            d = self.position - p
            err = {"position_error": float(np.sqrt(d @ d))}
            if self.quaternion is not None:
                err["orientation_error"] = quaternion_angle(quat, self.quaternion)
            self._errors = err
        return self._errors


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


class JointLimits(Task):
    """Joint position and velocity limits as bounds on q̇ (rad/s or m/s).

    lower = clip(gain (q_min + margin − q)/dt, −v_max, v_max) and
    upper = clip(gain (q_max − margin − q)/dt, −v_max, v_max): with gain = 1
    a joint moving at its bound reaches its position limit exactly at the end
    of the cycle, never beyond. Revolute and prismatic joints alike. A
    configuration already beyond a limit gets bounds that move it back.

    In QP mode these are hard inequality rows (always applied, whatever the
    priority). The reference law is closed-form and has no inequalities: it
    applies the bounds after Eq. 3.18 by scaling q̇ uniformly (direction kept)
    until every joint is within them, clipping only where even zero velocity
    is outside (a joint beyond its limit). The scaling is reported in the log.
    """

    def __init__(
        self,
        *,
        position: bool = True,
        velocity: bool = True,
        gain: float = 1.0,
        margin: float = 0.0,
        velocity_scale: float = 1.0,
        priority: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(priority=priority, weight=1.0, name=name or "joint_limits")
        self.position = bool(position)
        self.velocity = bool(velocity)
        self.gain = as_float("gain", gain, minimum=0.0, strict=True)
        if self.gain > 1.0:
            raise InputError(f"gain: must be in (0, 1] (1 stops exactly at the limit), got {gain}")
        self.margin = as_float("margin", margin, minimum=0.0)
        self.velocity_scale = as_float("velocity_scale", velocity_scale, minimum=0.0, strict=True)
        self._vmax = np.empty(0)
        self._vmin = np.empty(0)
        self._limits = np.empty((2, 0))  # rows: q_min + margin, q_max − margin

    def bind(self, robot: Robot) -> None:
        if robot.nq != robot.nv:
            raise InputError(
                f"JointLimits: robot {robot.name!r} has nq={robot.nq} != nv={robot.nv} "
                "(continuous joints); position limits need nq == nv"
            )
        vmax = robot.velocity_limit * self.velocity_scale
        self._vmax = np.where((vmax > 0) & self.velocity, vmax, np.inf)
        self._vmin = -self._vmax
        self._limits = np.vstack([robot.lower + self.margin, robot.upper - self.margin])

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        vmax = self._vmax
        if self.position:
            bounds = self._limits - q  # both rows in one pass
            bounds *= self.gain / dt
            np.minimum(bounds, vmax, out=bounds)
            np.maximum(bounds, self._vmin, out=bounds)
            lower, upper = bounds[0], bounds[1]
        else:
            lower, upper = -vmax, vmax
        return [
            Constraint(self.name, None, lower, upper, self.priority, kind="joint_limits",
                       velocity=vmax)
        ]
