"""What a task hands to a solver each cycle: objective and constraint terms.

Both solvers consume the same terms. A task never talks to a solver directly
and a solver never reaches back into pinocchio or coal: kinematics and distance
queries happen inside the tasks, the solvers only see matrices.

All velocities are in the units of the task space: m/s for linear rows, rad/s
for angular rows, and the joint's own unit (rad/s or m/s) for joint rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Role = Literal["task", "avoidance"]


@dataclass(slots=True)
class Objective:
    """A least-squares term ``weight * ||J qdot - xdot||^2``.

    ``role == "task"``: an ordinary task (pose, posture, ...).
    ``role == "avoidance"``: obstacle avoidance points of Eq. 3.15; rows come
    in consecutive blocks of ``block`` rows, one block per point (3 rows for
    the point form J_Oi, 1 row for the form along the collision line). The
    reference solver applies a separate damped pseudo-inverse to each block
    (Eq. 3.18); the QP treats the stacked rows as one least-squares term.

    ``qp`` is False for terms that only the reference law uses (an avoidance
    task whose QP form is a hard constraint emits both, see ObstacleAvoidance).
    """

    name: str
    J: np.ndarray  # (m, nv)
    xdot: np.ndarray  # (m,)
    weight: float = 1.0
    priority: int = 0
    role: Role = "task"
    block: int = 0  # rows per avoidance point; 0 = not split
    qp: bool = True

    @property
    def rows(self) -> int:
        return int(self.xdot.shape[0])


@dataclass(slots=True)
class Constraint:
    """Linear inequalities ``lower <= C qdot <= upper`` on the joint velocity.

    ``C is None`` means the identity (a box on qdot itself, e.g. joint limits);
    use ``-inf``/``inf`` for an unbounded side. ``capacity`` is the number of
    rows the solver should reserve for this constraint (a term whose row count
    varies between cycles, like obstacle avoidance points, pads to it so the
    QP is not rebuilt when the count changes). ``kind`` is informational and
    lets the reference solver recognise joint limits ("joint_limits").
    """

    name: str
    C: np.ndarray | None  # (m, nv) or None for identity
    lower: np.ndarray  # (m,)
    upper: np.ndarray  # (m,)
    priority: int = 0
    kind: str = "general"
    capacity: int = 0
    velocity: np.ndarray | None = None  # joint_limits only: the pure |q̇| bound (nv,)

    @property
    def rows(self) -> int:
        return int(self.lower.shape[0])


Term = Objective | Constraint


@dataclass(slots=True)
class SolveResult:
    """What a solver returns each cycle.

    ``status`` is ``"ok"`` or ``"fallback:<reason>"`` when a documented
    fallback was taken (relaxed level, safe stop, saturation, ...); ``info``
    carries solver details for the cycle log (iterations, levels, scaling).
    ``qdot`` is always finite.
    """

    qdot: np.ndarray
    status: str = "ok"
    info: dict[str, float | int | str] | None = None
