"""Joint position and velocity limits as bounds on q̇."""

from __future__ import annotations

import numpy as np

from taskqp.errors import InputError
from taskqp.limits.base import Limit
from taskqp.model.robot import Robot
from taskqp.terms import JointBounds, Term
from taskqp.validation import as_float


class JointLimits(Limit):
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
        super().__init__(priority=priority, name=name or "joint_limits")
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
        return [JointBounds(self.name, lower, upper, vmax, self.priority)]
