"""End-effector pose task, Eqs 3.8–3.13."""

from __future__ import annotations

from typing import Any

import numpy as np

from taskqp import laws
from taskqp.errors import InputError
from taskqp.model.robot import Robot
from taskqp.spatial import quaternion_angle
from taskqp.tasks.base import Task
from taskqp.terms import Constraint, Objective, Term
from taskqp.validation import as_float, as_optional_float, as_quaternion, as_vector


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


