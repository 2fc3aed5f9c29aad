"""Look-at task: a tool axis points at a (moving) world point, 2 rows."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from taskqp.stack import Marker, MarkerKind
from taskqp.tasks._frames import ToolAxis, as_point, bound_frame, frame_goal_met, task_options
from taskqp.tasks.base import Task
from taskqp.validation import as_float, as_optional_float, as_vector

if TYPE_CHECKING:
    from taskqp.model.robot import Robot

__all__ = ["LookAtTask"]


class LookAtTask(Task):
    """The frame's tool ``axis`` points at ``target_point``: 2 rows, everything else free.

    With p the frame origin, r = t − p, ρ = |r| (m) and d = r/ρ the line of sight,
    a = R(q)·``axis`` and b1, b2 the frame-fixed basis ⊥ a (:mod:`taskqp.tasks._frames`)::

        e = [b1·φ ; b2·φ]                         φ = θ u takes a to d, θ = ∠(a, d)
        J = [b1ᵀ ; b2ᵀ] (J_ω + S(d) J_v / ρ)       (2, nv)

    Derivation: for a fixed target ḋ = −(I − d dᵀ) ṗ / ρ, so the line of sight turns
    at ω_s = d × ḋ = −(d × ṗ)/ρ, and the axis turns relative to it at
    ω − ω_s = (J_ω + S(d) J_v/ρ) q̇. From cos θ = a·d:
    −sin θ θ̇ = ω·(a × d) − (a − (a·d) d)·ṗ/ρ, and a − (a·d) d = sin θ (d × u), so
    θ̇ = −uᵀ (J_ω + S(d) J_v/ρ) q̇ exactly: the rows above, read along u (e/θ).
    Hence ẋ = bound(``gain`` · e, ``w_max``), the rows met as asked, turns the axis at
    the target with θ̇ = −gain·θ while the frame moves (``gain`` 1/s, ``w_max`` rad/s; e in rad,
    |e| = θ). ė = −J q̇ to first order in θ (the contract's sign).

    A target within ``min_distance`` (m, default 0.01) of the frame origin has no
    line of sight (and the S(d)/ρ term grows as 1/ρ): the task then asks
    nothing — zero rows, zero error — and its goal is not met until the target
    moves away (``degenerate`` is True for that cycle). ``set_target(point,
    velocity=None)`` moves the point; ``velocity`` ṫ (m/s) feeds forward the
    line of sight's own turn Bᵀ(d × ṫ)/ρ. The run's goal: θ within ``tolerance``
    (rad; None: ``simulate``'s ``orientation_tolerance``). Reports
    ``<name>_error`` (θ, rad).
    Task options: :data:`~taskqp.tasks._frames.TASK_OPTIONS`.
    """

    has_goal = True

    def __init__(self, frame: str | None, target_point: Any, axis: Any = (0.0, 0.0, 1.0),
                 gain: float = 1.0, w_max: float | None = None, *,
                 min_distance: float = 0.01, **options: Any) -> None:
        w_max = as_optional_float("w_max", w_max, minimum=0.0, strict=True)  # named as written
        super().__init__(gain=gain, v_max=w_max, **task_options(options, "look_at"))
        self.frame = frame
        self.w_max = self.v_max
        self.tool = ToolAxis(axis, "axis")
        self.axis = self.tool.axis
        self.target_point = as_point("target_point", target_point)
        self.min_distance = as_float("min_distance", min_distance, minimum=0.0, strict=True)
        self.angle = math.nan  # θ of the last cycle (rad)
        self.degenerate = False  # whether the last cycle's target was within min_distance
        self._velocity: np.ndarray | None = None  # ṫ of the feed-forward (m/s)
        self._rows = np.zeros((2, 6))  # J = rows @ [J_v; J_ω]

    def set_target(self, point: Any, velocity: Any = None) -> None:
        """New ``point`` (3,) m to look at, ``velocity`` its own ṫ (3,) m/s (optional
        feed-forward, cleared by every call). Atomic."""
        t = as_point("point", point)
        v = None if velocity is None else as_vector("velocity", velocity, 3)
        self.target_point, self._velocity = t, v
        self.feedforward = None if v is None else np.zeros(2)

    def bind(self, robot: Robot) -> None:
        self.frame = bound_frame(robot, self.frame)

    def _sight(self, robot: Robot) -> tuple[list[float], float]:
        """(d, ρ): the unit line of sight and the distance (m) at the cycle's placement;
        updates the tool axis. d is [nan]*3 when the target is within min_distance."""
        assert self.frame is not None, "bind() not called"
        M = robot.frame_placement(None, self.frame)
        self.tool.update(M.rotation)
        x, y, z = M.translation.tolist()
        tx, ty, tz = self.target_point.tolist()
        rx, ry, rz = tx - x, ty - y, tz - z
        rho = math.sqrt(rx * rx + ry * ry + rz * rz)
        if rho < self.min_distance:
            return [math.nan] * 3, rho
        return [rx / rho, ry / rho, rz / rho], rho

    # ------------------------------------------------------- the two methods
    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """[b1·φ, b2·φ] (2,) rad: the rotation taking the axis to the line of sight."""
        d, rho = self._sight(robot)
        self.degenerate = math.isnan(d[0])
        if self.degenerate:
            self.angle = math.nan
            if self.feedforward is not None:
                self.feedforward[:] = 0.0
            return np.zeros(2)
        e1, e2, self.angle = self.tool.error(d)
        v = self._velocity
        if v is not None and self.feedforward is not None:  # Bᵀ (d × ṫ)/ρ
            w = np.cross(d, v) / rho
            self.feedforward[:] = (float(np.dot(self.tool.b1, w)), float(np.dot(self.tool.b2, w)))
        return np.array([e1, e2])

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """[b1ᵀ; b2ᵀ](J_ω + S(d) J_v/ρ) (2, nv); zeros when the target is too close."""
        assert self.frame is not None, "bind() not called"
        d, rho = self._sight(robot)
        if math.isnan(d[0]):
            return np.zeros((2, robot.nv))
        rows = self._rows
        for i, b in enumerate((self.tool.b1, self.tool.b2)):
            rows[i, 3:] = b
            # bᵀ S(d) v = (b × d)·v
            rows[i, :3] = ((b[1] * d[2] - b[2] * d[1]) / rho, (b[2] * d[0] - b[0] * d[2]) / rho,
                           (b[0] * d[1] - b[1] * d[0]) / rho)
        J: np.ndarray = rows @ robot.frame_jacobian(None, self.frame)
        return J

    # ------------------------------------------------------------- reporting
    def errors(self) -> dict[str, float]:
        """``<name>_error``: the angle θ (rad) between the axis and the line of sight."""
        return {} if self.last_error is None else {f"{self.name}_error": self.angle}

    def goal_met(self, position_tolerance: float, orientation_tolerance: float) -> bool:
        errors = {} if self.last_error is None else {"orientation_error": self.angle}
        return frame_goal_met(errors, self.tolerance, position_tolerance, orientation_tolerance)

    def markers(self) -> list[Marker]:
        return [Marker(MarkerKind.POINT, self.target_point, label="look at")]
