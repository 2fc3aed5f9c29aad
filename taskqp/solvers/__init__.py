"""Solvers: the closed-form reference law (Eq. 3.18) and the strict-priority QP."""

from taskqp.solvers.qp import BACKENDS, QPSolver
from taskqp.solvers.reference import ReferenceSolver

__all__ = ["BACKENDS", "QPSolver", "ReferenceSolver"]
