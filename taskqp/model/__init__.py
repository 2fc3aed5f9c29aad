"""Robot models: the pinocchio-backed Robot, DH tables and drilling patterns."""

from taskqp.model.robot import Robot, load_robot

__all__ = ["Robot", "load_robot"]
