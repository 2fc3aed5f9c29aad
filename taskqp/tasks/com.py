"""Centre-of-mass position task: the whole task in two methods on the Task base."""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from taskqp.model.robot import Robot
from taskqp.tasks.base import Task
from taskqp.validation import as_vector


class ComTask(Task):
    """e = c_d − c(q), J = ∂c/∂q (3, nv): the robot's centre of mass (m) moves to ``target``;
    ``gain`` (1/s), ``v_max`` (m/s), ``priority``, ``weight``, ``hard``, ``goal``,
    ``tolerance`` (m) and ``name`` are the :class:`~taskqp.tasks.base.Task` options.
    """

    def __init__(self, target: Any, **options: Any) -> None:
        super().__init__(**{"name": "com", **options})
        self.target = as_vector("target", target, 3)

    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        e: np.ndarray = self.target - pin.centerOfMass(robot.model, robot.data, pin.POSITION)
        return e

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        return np.array(pin.jacobianCenterOfMass(robot.model, robot.data, False))
