"""End-effector pose task, Eqs 3.8–3.13."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from taskqp import laws
from taskqp.errors import InputError
from taskqp.spatial import quaternion_angle
from taskqp.stack import Marker, MarkerKind
from taskqp.tasks.base import Group, Task
from taskqp.validation import MAX_EXTENT, as_float, as_optional_float, as_quaternion, as_vector

if TYPE_CHECKING:
    from taskqp.model.robot import Robot

__all__ = ["PoseTask"]


def _in_workspace(p: np.ndarray) -> np.ndarray:
    """``p`` (m) if every coordinate is within ±MAX_EXTENT, else InputError (issue 12: a
    target 1e20 m away made every cycle ill-conditioned)."""
    if not (abs(p[0]) <= MAX_EXTENT and abs(p[1]) <= MAX_EXTENT and abs(p[2]) <= MAX_EXTENT):
        raise InputError(f"position: {p.tolist()} lies beyond {MAX_EXTENT:g} m (targets must "
                         "lie within a workspace)")
    return p


class PoseTask(Task):
    """End-effector path control, Eqs 3.8–3.13.

    e = [p_d − p; e_O] with e_O the quaternion error of Eq. 3.9, J the
    world-aligned frame Jacobian (6 rows, or the 3 linear rows when
    ``quaternion`` is None), and ẋ = [bound(kv e_p, v_max); bound(kw e_O,
    w_max)] (Eqs 3.8/3.10 with the bounds of 3.12/3.13). ``kv``/``kw`` in 1/s,
    ``v_max`` in m/s, ``w_max`` in rad/s. ``set_target`` moves the goal between
    cycles (a path is a target changed every cycle). ``hard=True`` makes the QP
    treat J q̇ = ẋ as an equality constraint. The run's goal: position within
    ``position_tolerance`` (m) and orientation within ``orientation_tolerance``
    (rad) of ``simulate``.
    """

    has_goal = True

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
        goal: bool | None = None,
        name: str | None = None,
    ) -> None:
        kv = as_float("kv", kv, minimum=0.0)  # named as the caller wrote it
        super().__init__(gain=kv, v_max=v_max, priority=priority, weight=weight, hard=hard,
                         goal=goal, name=name or "pose")
        self.frame = frame
        self.kv = self.gain
        self.kw = as_float("kw", kw, minimum=0.0)
        self.w_max = as_optional_float("w_max", w_max, minimum=0.0, strict=True)
        self.position = _in_workspace(as_vector("position", position, 3))
        self.quaternion = None if quaternion is None else as_quaternion("quaternion", quaternion)
        self.current_position = np.full(3, np.nan)
        self.current_quaternion = np.full(4, np.nan)

    def _make_groups(self) -> tuple[Group, ...]:
        linear: Group = (0, 3, self.kv, self.v_max)
        if self.quaternion is None:
            return (linear,)
        return (linear, (3, 6, self.kw, self.w_max))

    @property
    def oriented(self) -> bool:
        return self.quaternion is not None

    @property
    def rows(self) -> int:
        return 3 if self.quaternion is None else 6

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
        Atomic: every argument is checked before anything changes.
        """
        p = _in_workspace(as_vector("position", position, 3))
        ff = None if velocity is None else as_vector("velocity", velocity, self.rows)
        quat = self.quaternion
        if quaternion is not None:
            if quat is None:
                raise InputError(
                    f"{self.name}: quaternion given to a position-only PoseTask; "
                    "build it with a quaternion to control orientation"
                )
            quat = as_quaternion("quaternion", quaternion)
        self.position, self.feedforward, self.quaternion = p, ff, quat

    def bind(self, robot: Robot) -> None:
        if self.frame is None:
            self.frame = robot.ee_frame
        robot.frame_id(self.frame)  # raises FrameError for an unknown frame

    # ------------------------------------------------------- the two methods
    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """[p_d − p (m); e_O (Eq. 3.9)] — or p_d − p alone for a position-only task."""
        assert self.frame is not None, "bind() not called"
        p, quat = robot.frame_pose(None, self.frame)
        self.current_position, self.current_quaternion = p, quat
        return self.error_at(p, quat)

    def error_at(self, p: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """The error of :meth:`error` at a given frame pose (p (3,) m, quat w, x, y, z)."""
        x, y, z = np.asarray(p, dtype=np.float64).tolist()
        xd, yd, zd = self.position.tolist()
        e = [xd - x, yd - y, zd - z]
        if self.quaternion is not None:
            e += laws.quaternion_error_floats(np.asarray(quat, dtype=np.float64).tolist(),
                                              self.quaternion.tolist())
        return np.array(e)

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """World-aligned frame Jacobian (6, nv), or its linear rows (3, nv)."""
        assert self.frame is not None, "bind() not called"
        J = robot.frame_jacobian(None, self.frame)
        return J if self.quaternion is not None else J[:3]

    def groups(self) -> tuple[Group, ...]:
        return self._make_groups()

    def desired_velocity(self, p: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """ẋ of Eq. 3.11 with the bounds of 3.12/3.13, world frame, at pose (p, quat)."""
        return self.velocity(self.error_at(p, quat))

    # ------------------------------------------------------------- reporting
    def measures(self) -> tuple[str, ...]:
        return ("position_error",) if self.quaternion is None else (
            "position_error", "orientation_error")

    def errors(self) -> dict[str, float]:
        """``position_error`` (m) and ``orientation_error`` (rad) of the last cycle."""
        e = self.last_error
        if e is None:
            return {}
        err = {"position_error": float(np.sqrt(e[:3] @ e[:3]))}
        if self.quaternion is not None:
            err["orientation_error"] = quaternion_angle(self.current_quaternion, self.quaternion)
        return err

    def goal_met(self, position_tolerance: float, orientation_tolerance: float) -> bool:
        err = self.errors()
        if not err:
            return False
        return err["position_error"] <= position_tolerance and (
            err.get("orientation_error", 0.0) <= orientation_tolerance)

    def markers(self) -> list[Marker]:
        return [Marker(MarkerKind.FRAME, self.position, self.quaternion)]
