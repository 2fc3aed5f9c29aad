"""Robot models: the pinocchio-backed Robot, DH tables and drilling patterns."""

from taskqp.model.loading import load_robot
from taskqp.model.robot import Robot

__all__ = ["Robot", "load_robot"]
