"""Tasks: the base class and one module per task."""

from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.tasks.base import Task
from taskqp.tasks.com import ComTask
from taskqp.tasks.pose import PoseTask
from taskqp.tasks.posture import PostureTask

__all__ = ["ComTask", "ObstacleAvoidance", "PoseTask", "PostureTask", "Task"]
