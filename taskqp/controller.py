"""The control cycle: kinematics → tasks → terms → solver → q̇.

``Controller(robot, tasks, solver="reference" | "qp")`` uses exactly the
tasks it is given (nothing is added behind the user's back). One cycle:

1. ``robot.update(q)``: FK, joint Jacobians, frame placements (once);
2. every task turns that state into terms (its J and ẋ, or bounds);
3. the solver turns the terms into q̇ — the closed-form law of Eq. 3.18
   (:mod:`taskqp.solvers.reference`) or the strict-priority QP (:mod:`taskqp.solvers.qp`).

The command is always finite: a solver that cannot produce one takes its
documented fallback, reported in ``controller.last_status``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from taskqp.errors import InputError
from taskqp.model.robot import Robot
from taskqp.solvers.base import Solver
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.reference import ReferenceSolver
from taskqp.stack import StackItem, as_stack, merged_errors
from taskqp.terms import SolveResult, Term
from taskqp.validation import as_float

SOLVERS = ("reference", "qp")


class Controller:
    """Turns a task stack into joint velocities each cycle.

    Parameters
    ----------
    robot: the Robot to control.
    tasks: the stack: tasks (PoseTask, PostureTask, ObstacleAvoidance, ...) and limits
        (JointLimits).
    solver: ``"reference"`` (Eq. 3.18, closed form) or ``"qp"`` (proxsuite cascade).
    damping: λ of the damped pseudo-inverse (Eq. 3.6) / the QP's λ²‖q̇‖² term.
    dt: control period (s), used by joint position limits (stop within one cycle).
    law: reference mode only, ``"eq318"`` or ``"task_priority"``.
    backend: QP mode only, ``"proxsuite"`` (persistent, warm-started) or a
        qpsolvers back-end name (``"daqp"``, ``"osqp"``, ``"quadprog"``, ...).
    solver_options: passed to the QP solver (tolerances, iteration cap, ...).
    """

    def __init__(
        self,
        robot: Robot,
        tasks: Sequence[StackItem],
        solver: str = "reference",
        damping: float = 0.01,
        *,
        dt: float = 0.01,
        law: str = "eq318",
        backend: str = "proxsuite",
        **solver_options: Any,
    ) -> None:
        if not isinstance(robot, Robot):
            raise InputError(f"robot: expected a taskqp Robot, got {type(robot).__name__}")
        tasks = as_stack(tasks)
        if solver not in SOLVERS:
            raise InputError(f"solver: expected one of {SOLVERS}, got {solver!r}")
        self.robot = robot
        self.tasks = tasks
        self.solver_name = solver
        self.damping = as_float("damping", damping, minimum=0.0)
        self.dt = as_float("dt", dt, minimum=0.0, strict=True)
        for task in tasks:
            task.bind(robot)
        self.solver: Solver
        if solver == "reference":
            if solver_options:
                raise InputError(
                    f"solver options {sorted(solver_options)} apply to solver='qp' only"
                )
            self.solver = ReferenceSolver(robot.nv, self.damping, law)  # type: ignore[arg-type]
        else:
            self.solver = QPSolver(robot.nv, self.damping, backend, **solver_options)
        self.last_terms: list[Term] = []
        self.last_result: SolveResult | None = None

    @property
    def last_status(self) -> str:
        return self.last_result.status if self.last_result is not None else "none"

    def terms(self, q: Any, t: float = 0.0) -> list[Term]:
        """The terms of every task at ``q`` (runs the kinematics once)."""
        q = self.robot.check_configuration(q)
        self.robot.update(q)
        out: list[Term] = []
        dt = self.dt
        for task in self.tasks:
            out.extend(task.terms(self.robot, q, t, dt))
        return out

    def step(self, q: Any, t: float = 0.0) -> np.ndarray:
        """Joint velocity (nv,) for configuration ``q`` at time ``t`` (s)."""
        if not isinstance(t, int | float | np.floating) or not math.isfinite(t):
            raise InputError(f"t: expected a finite time in seconds, got {t!r}")
        terms = self.terms(q, float(t))
        result = self.solver.solve(terms)
        # solvers guarantee a finite command; belt and braces (a sum overflowing to inf
        # means entries near 1e308, an unbounded command, and takes the safe stop too)
        if not math.isfinite(result.qdot.sum()):
            result = SolveResult(np.zeros(self.robot.nv), "fallback:safe_stop(non-finite)", {})
        self.last_terms = terms
        self.last_result = result
        return result.qdot

    def errors(self) -> dict[str, float]:
        """The error measures every task reported in the last cycle."""
        return merged_errors(self.tasks)

    def __repr__(self) -> str:
        return (
            f"Controller({self.robot.name!r}, {len(self.tasks)} tasks, solver={self.solver_name!r})"
        )
