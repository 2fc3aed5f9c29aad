"""The reference solver: the closed-form null-space law of the source (Eq. 3.18).

From the terms of one cycle:

* the *goal* is every ordinary objective at the highest priority level
  (lowest ``priority`` number) stacked into J_G, ẋ_G, rows scaled by √weight
  (Eq. 3.14); hard equality constraints (``PoseTask(hard=True)``) count as
  objectives here, the closed form having no constraints;
* the *secondary* terms are each obstacle avoidance point (one block of an
  avoidance objective, Eq. 3.15) and each ordinary objective of a lower level
  (e.g. a posture task): they play the role of the arbitrary vector z of
  Eq. 3.7.

``law="eq318"`` (default) is the source's law exactly::

    q̇ = J̃_G ẋ_G + Σ_i (I − J̃_G J_G) J̃_i ẋ_i                       (3.18)

with J̃ the damped right pseudo-inverse of Eq. 3.6 and one damping λ for all.

``law="task_priority"`` is the classical task-priority form (Maciejewski &
Klein 1985; Chiaverini 1997) that compensates the motion the goal induces on
the secondary task::

    q̇ = J̃_G ẋ_G + (J_S P)~ (ẋ_S − J_S J̃_G ẋ_G),   P = I − J̃_G J_G

with all secondary rows stacked in J_S, ẋ_S.

Joint limits (a ``kind="joint_limits"`` constraint) are applied after the law:
q̇ is scaled uniformly (direction kept) under the velocity limits, then each
joint is clipped to its position-derived bound; the scale is reported in
``info["scale"]``.
Other inequality constraints are ignored by this closed-form solver (the QP
solver enforces them); the avoidance task gives the law its repulsive terms.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from . import laws
from .errors import InputError
from .terms import Constraint, Objective, SolveResult, Term

Law = Literal["eq318", "task_priority"]


def _blocks(term: Objective) -> list[tuple[np.ndarray, np.ndarray]]:
    if term.rows == 0:
        return []
    b = term.block if term.block > 0 else term.rows
    return [(term.J[i : i + b], term.xdot[i : i + b]) for i in range(0, term.rows, b)]


def saturate(
    qdot: np.ndarray, lower: np.ndarray, upper: np.ndarray, velocity: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Scale q̇ uniformly under the velocity limits, then clip into [lower, upper].

    ``velocity`` (nv,) are the |q̇| limits (rad/s or m/s; None: derive the
    scale from the bounds themselves, which stalls every joint when one sits
    at a bound). The scale is the largest s in [0, 1] with |s q̇| ≤ velocity;
    the clip then stops joints at their position bounds. Returns (q̇, s).
    """
    if velocity is None:
        up, lo = upper, lower
    else:
        up, lo = velocity, -velocity
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(
            qdot > 0,
            np.where(up >= 0, up / qdot, np.inf),
            np.where(qdot < 0, np.where(lo <= 0, lo / qdot, np.inf), np.inf),
        )
    scale = float(min(1.0, np.min(ratio))) if ratio.size else 1.0
    scale = max(scale, 0.0)
    return np.clip(qdot * scale, lower, upper), scale


class ReferenceSolver:
    """Eq. 3.18 (or the classical task-priority form) over solver terms."""

    def __init__(self, nv: int, damping: float = 0.01, law: Law = "eq318") -> None:
        if law not in ("eq318", "task_priority"):
            raise InputError(f"law: expected 'eq318' or 'task_priority', got {law!r}")
        if not damping >= 0:
            raise InputError(f"damping: must be >= 0, got {damping}")
        self.nv = int(nv)
        self.damping = float(damping)
        self.law: Law = law

    def split(
        self, terms: list[Term]
    ) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]], Constraint | None]:
        """(J_G, ẋ_G, secondary (J_i, ẋ_i) pairs, joint-limit constraint)."""
        goals: list[Objective] = []
        for term in terms:
            if isinstance(term, Objective) and term.role == "task":
                goals.append(term)
            elif isinstance(term, Constraint) and term.kind == "equality" and term.C is not None:
                goals.append(Objective(term.name, term.C, term.lower, 1.0, term.priority))
        top = min((g.priority for g in goals), default=0)
        rows_J, rows_x = [], []
        secondary: list[tuple[np.ndarray, np.ndarray]] = []
        for g in goals:
            if g.priority == top:
                s = np.sqrt(g.weight)
                rows_J.append(g.J * s if g.weight != 1.0 else g.J)
                rows_x.append(g.xdot * s if g.weight != 1.0 else g.xdot)
        limits: Constraint | None = None
        avoidance: list[tuple[np.ndarray, np.ndarray]] = []
        lower_levels: list[tuple[int, tuple[np.ndarray, np.ndarray]]] = []
        for term in terms:
            if isinstance(term, Objective) and term.role == "avoidance":
                avoidance.extend(_blocks(term))
            elif isinstance(term, Constraint) and term.kind == "joint_limits":
                limits = term if limits is None else _intersect(limits, term)
        for g in goals:
            if g.priority != top and g.rows:
                lower_levels.append((g.priority, (g.J, g.xdot)))
        lower_levels.sort(key=lambda item: item[0])
        secondary = avoidance + [pair for _, pair in lower_levels]
        if rows_J:
            J_G = np.vstack(rows_J)
            x_G = np.concatenate(rows_x)
        else:
            J_G = np.zeros((0, self.nv))
            x_G = np.zeros(0)
        return J_G, x_G, secondary, limits

    def solve(self, terms: list[Term]) -> SolveResult:
        J_G, x_G, secondary, limits = self.split(terms)
        lam = self.damping
        if self.law == "eq318":
            qdot = laws.null_space_law(J_G, x_G, secondary, lam)
        else:
            if secondary:
                J_S = np.vstack([J for J, _ in secondary])
                x_S = np.concatenate([x for _, x in secondary])
            else:
                J_S, x_S = np.zeros((0, self.nv)), np.zeros(0)
            qdot = laws.task_priority_law(J_G, x_G, J_S, x_S, lam)
        info: dict[str, float | int | str] = {"secondary": len(secondary)}
        status = "ok"
        if not np.all(np.isfinite(qdot)):
            qdot = np.zeros(self.nv)
            status = "fallback:safe_stop(non-finite law output)"
        if limits is not None:
            qdot, scale = saturate(qdot, limits.lower, limits.upper, limits.velocity)
            info["scale"] = scale
            if scale < 1.0:
                status = status if status != "ok" else "ok:saturated"
        return SolveResult(qdot, status, info)


def _intersect(a: Constraint, b: Constraint) -> Constraint:
    if a.velocity is None or b.velocity is None:
        velocity = a.velocity if b.velocity is None else b.velocity
    else:
        velocity = np.minimum(a.velocity, b.velocity)
    return Constraint(
        a.name, None, np.maximum(a.lower, b.lower), np.minimum(a.upper, b.upper),
        a.priority, kind="joint_limits", velocity=velocity,
    )
