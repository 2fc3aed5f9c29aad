"""taskqp: task-priority control of redundant serial manipulators.

Two interchangeable solvers over the same task objects: the closed-form
null-space law of the source (Eq. 3.18, ``solver="reference"``) and a
strict-priority QP solved with proxsuite (``solver="qp"``).
"""

from __future__ import annotations

from typing import Any

from . import laws
from .controller import Controller
from .errors import FrameError, InputError, ObstacleError, RobotError, SolverError, TaskqpError
from .robot import Robot, load_robot
from .scenario import PathFollower, Scenario, Waypoints, load_scenario, run_main
from .simulate import SimulationResult, simulate
from .tasks import JointLimits, PoseTask, PostureTask, Task
from .terms import Constraint, Objective, SolveResult

_LAZY = {
    # obstacles and avoidance (coal) are imported on first use
    "ObstacleAvoidance": "avoidance",
    "Sphere": "obstacles",
    "Box": "obstacles",
    "Capsule": "obstacles",
    "Cylinder": "obstacles",
    "Plane": "obstacles",
    "ConvexMesh": "obstacles",
    "Mesh": "obstacles",
    "PointCloud": "obstacles",
    "RobotGeometry": "collision",
    "QPSolver": "qp",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'taskqp' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{module}", __name__), name)


__all__ = [
    "Constraint",
    "Controller",
    "FrameError",
    "InputError",
    "JointLimits",
    "Objective",
    "ObstacleError",
    "PathFollower",
    "PoseTask",
    "PostureTask",
    "Robot",
    "RobotError",
    "Scenario",
    "SimulationResult",
    "SolveResult",
    "SolverError",
    "Task",
    "TaskqpError",
    "Waypoints",
    "laws",
    "load_robot",
    "load_scenario",
    "run_main",
    "simulate",
    *_LAZY,
]
