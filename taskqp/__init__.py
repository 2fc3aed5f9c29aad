"""taskqp: task-priority control of redundant serial manipulators.

Two interchangeable solvers over the same task objects: the closed-form
null-space law of the source (Eq. 3.18, ``solver="reference"``) and a
strict-priority QP solved with proxsuite (``solver="qp"``).
"""

from __future__ import annotations

from . import laws
from .avoidance import ObstacleAvoidance
from .collision import RobotGeometry
from .controller import Controller
from .errors import FrameError, InputError, ObstacleError, RobotError, SolverError, TaskqpError
from .obstacles import Box, Capsule, ConvexMesh, Cylinder, Mesh, Obstacle, Plane, PointCloud, Sphere
from .qp import QPSolver
from .robot import Robot, load_robot
from .scenario import PathFollower, Scenario, Waypoints, load_scenario, run_main
from .simulate import SimulationResult, simulate
from .tasks import JointLimits, PoseTask, PostureTask, Task
from .terms import Constraint, Objective, SolveResult

__all__ = [
    "Box",
    "Capsule",
    "Constraint",
    "Controller",
    "ConvexMesh",
    "Cylinder",
    "FrameError",
    "InputError",
    "JointLimits",
    "Mesh",
    "Objective",
    "Obstacle",
    "ObstacleAvoidance",
    "ObstacleError",
    "PathFollower",
    "Plane",
    "PointCloud",
    "PoseTask",
    "PostureTask",
    "QPSolver",
    "Robot",
    "RobotError",
    "RobotGeometry",
    "Scenario",
    "SimulationResult",
    "SolveResult",
    "SolverError",
    "Sphere",
    "Task",
    "TaskqpError",
    "Waypoints",
    "laws",
    "load_robot",
    "load_scenario",
    "run_main",
    "simulate",
]
