r"""QP mode: a strict-priority cascade of warm-started QPs over solver terms.

:class:`QPSolver` turns the terms of one control cycle
(:class:`~taskqp.terms.Objective`, :class:`~taskqp.terms.Constraint`) into a
joint velocity q̇ (n,) by solving one QP per priority level. It keeps the
solver objects alive between cycles (proxsuite dense QPs, updated and warm
started; no rebuild while the sizes are unchanged).

The parts, each documented in its own module:

* :mod:`taskqp.solvers.qp_plan` — the assembly plan: where each term's rows
  go in stacked, preallocated buffers, the levels, padding to a capacity, and
  the explicit test of whether a cycle's terms still fit the plan;
* :mod:`taskqp.solvers.qp_cascade` — the cascade: the math of the levels
  and of the null-space locks, the worked example against Eq. 3.18, the
  lexicographic relaxation of infeasible levels, the fallback chain and the
  lean one-level path;
* :mod:`taskqp.solvers.qp_shortcut` — the exact shortcuts: a QP whose
  unconstrained minimiser meets every row has it as its solution (one
  Cholesky solve instead of an iterative one), and on the one-level path the
  rows that bound last cycle, held at their bounds, give the solution in
  closed form when the KKT conditions confirm it;
* :mod:`taskqp.solvers.qp_kernels` — the optional compiled kernel (numba) of the
  one-level path's Gram product and shortcuts, whose numpy twin is the code above;
* :mod:`taskqp.solvers.qp_backends` — the back-ends: persistent proxsuite
  QPs with warm start and the settings chosen for control, or a qpsolvers
  back-end by name.

Each cycle :meth:`QPSolver.solve` fills the current plan
(:meth:`~taskqp.solvers.qp_plan.Plan.fill`); when the terms no longer fit it
(another class, priority, use, shape, form of ``C``, or more rows than
reserved) it builds a new plan, which validates the terms. A one-level plan on
proxsuite (the common case) goes through the one-level path, anything else
through the cascade. On the Panda benchmark (``taskqp/eval/bench_qp.py``) the
whole control cycle takes ≈ 50 µs, of which ≈ 24 µs is ``solve`` (≈ 12 in
proxsuite).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from taskqp.errors import InputError, SolverError
from taskqp.solvers.qp_backends import BACKENDS, BIG, Backend, Key, QPCall, make_backend
from taskqp.solvers.qp_cascade import Cascade
from taskqp.solvers.qp_plan import Plan, build_plan
from taskqp.terms import SolveResult, Term
from taskqp.validation import as_float

__all__ = ["BACKENDS", "BIG", "QPSolver"]

#: Largest relative singular-value threshold of the null-space locks (above it, directions a
#: level really constrains count as free and strict priority is silently lost).
MAX_RANK_TOL = 1e-2
#: Largest absolute tolerance handed to a back-end (rad/s or m/s residuals).
MAX_EPS_ABS = 1e-2


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise InputError(f"{name}: expected an int >= 1, got {value!r}")
    return int(value)


class QPSolver:
    """Strict-priority QP solver over :mod:`taskqp.terms` (see the module docstring).

    Parameters
    ----------
    nv : int
        Number of joint velocities (the QP variable q̇, rad/s or m/s).
    damping : float
        λ >= 0 of Eq. 3.5: every level adds ``λ² ‖q̇‖²``.
    backend : str
        ``"proxsuite"`` (persistent, warm-started dense QPs; default) or a
        qpsolvers back-end: ``"daqp"``, ``"osqp"``, ``"quadprog"``, ``"proxqp"``.
    eps_abs : float
        Absolute tolerance handed to the back-end (primal and dual residuals).
    max_iter : int
        Iteration cap per QP (proxsuite; osqp uses ``max(max_iter, 20000)``).
    time_budget_us : float or None
        Wall-time budget of one :meth:`solve` (µs): a level below the first is
        started only when its predicted cost fits what is left, the others are
        skipped (``status = "fallback:time_budget"``; the rule is in
        :mod:`taskqp.solvers.qp_cascade`). Level 0 always runs. May be changed
        between cycles.
    regularization : float
        ε: the damping used is ``max(λ², ε)``, so every QP is strictly convex.
    rank_tol : float
        Relative singular-value threshold for the null-space basis of the locks.
    mu_in : float
        proxsuite's inequality proximal parameter, reset at every update.
    shortcut : bool
        Try each QP's unconstrained minimiser first and take it when it meets
        every row (exact; :mod:`taskqp.solvers.qp_shortcut`); False sends every
        QP to the back-end.
    """

    def __init__(
        self,
        nv: int,
        damping: float = 0.01,
        backend: str = "proxsuite",
        *,
        eps_abs: float = 1e-7,
        max_iter: int = 50,
        time_budget_us: float | None = None,
        regularization: float = 1e-10,
        rank_tol: float = 1e-9,
        mu_in: float = 1e-5,
        shortcut: bool = True,
    ) -> None:
        self.nv = _count("nv", nv)
        self._damping = as_float("damping", damping, minimum=0.0)
        self.eps_abs = as_float("eps_abs", eps_abs, minimum=0.0, strict=True)
        if self.eps_abs > MAX_EPS_ABS:  # q̇ = 0 would pass as optimal ("ok") at eps_abs = 1
            raise InputError(f"eps_abs: must be <= {MAX_EPS_ABS:g} (rad/s-level residuals), "
                             f"got {eps_abs!r}")
        self.max_iter = _count("max_iter", max_iter)
        budget = self._budget(time_budget_us)
        self.regularization = as_float("regularization", regularization, minimum=0.0)
        self.rank_tol = as_float("rank_tol", rank_tol, minimum=0.0, strict=True)
        if self.rank_tol >= MAX_RANK_TOL:  # a larger one counts real directions as null:
            raise InputError(f"rank_tol: must be < {MAX_RANK_TOL:g} (relative singular value; "
                             f"the default is 1e-9), got {rank_tol!r}")  # strict priority lost
        self.mu_in = as_float("mu_in", mu_in, minimum=0.0, strict=True)
        d = self._damping_term(self._damping)
        if not isinstance(backend, str) or backend.lower() not in BACKENDS:
            raise SolverError(
                f"backend: unknown QP back-end {backend!r}; choose one of {', '.join(BACKENDS)}"
            )
        self.backend = backend.lower()
        self._backend: Backend = make_backend(self.backend, self.eps_abs, self.max_iter, self.mu_in)
        # a row counts as violated by the slack step beyond this, and relaxed rows are
        # widened by it (lower levels may use that much more; keeps the re-solve non-degenerate)
        relax_tol = max(1e-7, 100.0 * self.eps_abs)
        self.shortcut = bool(shortcut)
        self._cascade = Cascade(self.nv, d, self.rank_tol, relax_tol, budget, self._backend,
                                self.shortcut)
        self._sticky = self._cascade.sticky  # levels relaxed last cycle (the same set)
        #: Every QP of the cascade goes through this callable, ``min ½xᵀHx + gᵀx s.t.
        #: lo <= Cx <= up`` → ``(x or None, iterations)``: the back-end's ``solve``, bound
        #: here, so the hot path pays no forwarding call. The one seam where tests inject
        #: back-end faults (they replace it on the instance).
        self._qp: QPCall = self._backend.solve
        self.replans = 0  #: assembly plans built (structure of the terms changed)
        self.cycles = 0
        self._caps: dict[tuple[int, str], int] = {}  # sticky row reservations
        self._plan: Plan | None = None
        self._plan_version = 0

    def _damping_term(self, damping: float) -> float:
        """d = max(λ², ε) of every level (Eq. 3.5), or InputError when it would be 0."""
        d = max(damping**2, self.regularization)
        if d <= 0.0:
            raise InputError(
                "damping and regularization are both 0: the QPs would not be "
                "strictly convex; give regularization > 0"
            )
        return d

    @property
    def damping(self) -> float:
        """λ >= 0 of Eq. 3.5; may be changed between cycles (every level's damping rows
        are written again at the next solve)."""
        return self._damping

    @damping.setter
    def damping(self, value: float) -> None:
        lam = as_float("damping", value, minimum=0.0)
        self._cascade.d = self._damping_term(lam)
        self._damping = lam

    @staticmethod
    def _budget(value: Any) -> float | None:
        if value is None:
            return None
        return as_float("time_budget_us", value, minimum=0.0, strict=True)

    # ---------------------------------------------------------------- public
    @property
    def rebuilds(self) -> int:
        """QP objects created (proxsuite ``init``; 0 for the qpsolvers back-ends)."""
        return self._backend.rebuilds

    @property
    def shortcuts(self) -> int:
        """QPs answered by an exact shortcut (:mod:`taskqp.solvers.qp_shortcut`) so far."""
        return self._cascade.shortcuts

    @property
    def active_set_shortcuts(self) -> int:
        """Of :attr:`shortcuts`, those answered by the last cycle's binding rows (the
        active-set shortcut of :mod:`taskqp.solvers.qp_shortcut`)."""
        return self._cascade.active_set_shortcuts

    @property
    def time_budget_us(self) -> float | None:
        """Wall-time budget of one :meth:`solve` (µs), None for none."""
        return self._cascade.budget

    @time_budget_us.setter
    def time_budget_us(self, value: float | None) -> None:
        self._cascade.budget = self._budget(value)

    @property
    def plan(self) -> Plan | None:
        """The assembly plan in use (read only; None before the first solve)."""
        return self._plan

    @property
    def qp_objects(self) -> dict[Key, Any]:
        """The persistent proxsuite QPs, keyed by (level, n_z, n_in) (a copy of the dict)."""
        return dict(self._backend.qps)

    def settings(self) -> dict[str, Any]:
        """The settings in force (for logs and reports)."""
        return {
            "backend": self.backend,
            "damping": self.damping,
            "eps_abs": self.eps_abs,
            "eps_rel": 0.0,
            "max_iter": self.max_iter,
            "time_budget_us": self.time_budget_us,
            "regularization": self.regularization,
            "rank_tol": self.rank_tol,
            "mu_in": self.mu_in,
            "shortcut": self.shortcut,
        }

    def reset(self) -> None:
        """Forget every QP object, warm start and plan (the next solve rebuilds)."""
        self._backend.reset()
        self._cascade.sticky.clear()
        self._cascade.guesses.clear()
        self._plan = None

    def solve(self, terms: Sequence[Term]) -> SolveResult:
        """Joint velocity q̇ (nv,) for this cycle's terms; always finite.

        Raises :class:`~taskqp.errors.InputError` for terms of the wrong type or
        shape; NaN/inf values give a safe stop instead (reported in status).
        """
        t0 = self._cascade.clock()
        plan = self._plan
        if plan is None or not plan.fill(terms):  # the structure changed: replan
            plan = self._replan(terms)
        return self._solve_plan(plan, t0)

    def _solve_plan(self, plan: Plan, t0: int) -> SolveResult:
        """The filled ``plan``'s answer (started at ``t0``, ns): the one-level path, or
        the cascade when it has levels below or one was relaxed last cycle."""
        self.cycles += 1
        try:
            if plan.single and not self._sticky:
                return self._cascade.single(plan, t0, self._qp)
            return self._cascade.run(plan, t0, self._qp)
        finally:
            plan.vacated.clear()

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides the replayed solve besides the plan's rows (the plan itself, the seam
    #: every QP goes through, the shortcut switch and the cascade)
    replay_state = ("_plan", "_qp", "shortcut", "_cascade", "backend")

    def replayable(self) -> bool:
        """Whether the last fill found every term's rows written by its producer, on a plan
        whose every slot feeds (none copies from its term; a padded constraint's slot took
        the producer's rows as they were, :attr:`~taskqp.solvers.qp_plan.RowsSlot.fed_last`):
        the next such cycle needs no fill."""
        plan = self._plan  # (filled_fed is only ever set on a plan some slot of which feeds)
        return plan is not None and plan.filled_fed and plan.rest_fed()

    def replay(self, terms: Sequence[Term]) -> SolveResult:
        """:meth:`solve` of the last cycle's ``terms`` after they wrote their rows again:
        of the fill of a plan whose every slot is fed, only the padded constraints' slots
        (:attr:`~taskqp.solvers.qp_plan.Plan.rest`), which take the terms' row keys (a
        fixed row's key changes as its pair comes within reach or leaves it) and copy
        nothing while their producers wrote their offers; :meth:`solve` when one does not
        fit."""
        t0 = self._cascade.clock()
        plan = self._plan
        assert plan is not None
        for i, fill in plan.rest:
            if not fill(terms[i]):
                return self.solve(terms)
        return self._solve_plan(plan, t0)

    # -------------------------------------------------------------- internals
    def _replan(self, terms: Sequence[Term]) -> Plan:
        """A new plan for ``terms`` (validated), filled with their values."""
        version = self._plan_version + 1
        plan = build_plan(terms, self.nv, self._caps, version, self.backend == "proxsuite")
        if not plan.fill(terms):  # pragma: no cover - build_plan and fill disagree: a bug
            raise SolverError("internal error: the terms do not fit the plan built from them")
        self._plan_version = version
        self.replans += 1
        self._plan = plan
        self._cascade.sticky.clear()
        return plan
