"""The solver contract: terms in, a finite joint velocity out, every cycle.

Both solvers are built once per controller (they keep state between cycles:
warm starts, assembly plans) and honour every term meant for them, or raise
:class:`~taskqp.errors.SolverError` naming the term they cannot honour.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from taskqp.terms import SolveResult, Term

__all__ = ["Solver"]


class Solver(Protocol):
    """What a :class:`~taskqp.controller.Controller` drives."""

    nv: int

    def solve(self, terms: Sequence[Term]) -> SolveResult:
        """q̇ (nv,) for this cycle's terms; always finite (a fallback says why in status)."""
        ...

    def reset(self) -> None:
        """Forget the state kept between cycles (warm starts, plans)."""
        ...
