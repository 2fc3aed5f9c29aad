r"""QP mode: a strict-priority cascade of warm-started QPs over solver terms.

:class:`QPSolver` turns the terms of one control cycle
(:class:`~taskqp.terms.Objective`, :class:`~taskqp.terms.Constraint`) into a
joint velocity q̇ (n,) by solving one QP per priority level. It keeps the
solver objects alive between cycles (proxsuite dense QPs, updated and warm
started; no rebuild while the sizes are unchanged).

Notation
--------
Level ``k`` (k = 0 is the highest priority) is the k-th smallest distinct
``priority`` among the terms. For level ``k``:

* ``A_k q̇ ≈ b_k``: the stacked objective rows of level k, each objective
  scaled by the square root of its weight (``A = √w J``, ``b = √w ẋ``), so
  ``‖A_k q̇ − b_k‖² = Σ_w w ‖J q̇ − ẋ‖²``;
* ``l_k ≤ C_k q̇ ≤ u_k``: the hard constraints *introduced* at level k;
* ``l_L ≤ C_L q̇ ≤ u_L``: joint-limit constraints (:class:`~taskqp.terms.JointBounds`),
  which apply at every level whatever their priority;
* ``d = max(λ², ε)``: the damping λ of Eq. 3.5 squared, floored by
  ``regularization`` ε so that every QP is strictly convex.

The cascade
-----------
Level k solves ::

    q̇*_k = argmin_q̇  ½‖A_k q̇ − b_k‖² + ½ d ‖q̇‖²
           s.t.   A_j q̇ = A_j q̇*_{k−1}             for every level j < k   (locks)
                  l'_j ≤ C_j q̇ ≤ u'_j                for every level j ≤ k
                  l_L ≤ C_L q̇ ≤ u_L

The locks keep the task velocity each higher level achieved (``A_j q̇*`` is
unique for a least-squares level, even when q̇* is not). They are not handed
to the QP as equality rows: they are eliminated. With ``Z_k`` an orthonormal
basis of the null space of the stacked lock rows ``[A_0; …; A_{k−1}]`` (built
level by level, ``Z_{k+1} = Z_k · null(A_k Z_k)`` from an SVD, singular
values below ``rank_tol · σ_max`` counting as zero), every feasible point is
``q̇ = q̇*_{k−1} + Z_k z`` and level k is the QP in ``z`` (size n − rank) ::

    min_z  ½ zᵀ (Z_kᵀ A_kᵀ A_k Z_k + d I) z + zᵀ Z_kᵀ (A_kᵀ (A_k q̇*_{k−1} − b_k) + d q̇*_{k−1})
    s.t.   l − C q̇*_{k−1} ≤ C Z_k z ≤ u − C q̇*_{k−1}       (all hard rows of levels ≤ k)

(``Z_kᵀ Z_k = I`` turns ``d ‖q̇*_{k−1} + Z_k z‖²`` into ``d‖z‖²`` plus a
linear term). Eliminating the locks keeps each QP small, free of equality
rows and of rank-deficient lock rows (which active-set back-ends reject), and
makes the locks hold exactly rather than to the solver tolerance. Level 0 has
``Z_0 = I``, ``q̇*_{−1} = 0``: with a single level the problem is one QP, and
with nothing but one objective it is the damped least-squares velocity of
Eq. 3.5, ``q̇ = (JᵀJ + λ²I)⁻¹Jᵀẋ = Jᵀ(JJᵀ + λ²I)⁻¹ẋ = J̃ẋ``.

With λ = 0 and no active inequality, two levels give
``q̇ = J₁⁺ẋ₁ + Z(J₂Z)⁺(ẋ₂ − J₂J₁⁺ẋ₁)``, and ``Z(J₂Z)⁺ = (J₂P₁)⁺`` for
``P₁ = ZZᵀ = I − J₁⁺J₁``: the classical task-priority solution (Maciejewski &
Klein; Chiaverini). It is *not* Eq. 3.18, ``q̇ = J̃₁ẋ₁ + (I − J̃₁J₁)J̃₂ẋ₂``,
which projects the secondary velocity resolved on its own and does not
compensate the secondary-task motion the primary term causes.

Example (``tests/test_qp.py::test_qp_hierarchy_differs_from_eq_318``): the
8-DOF drill boom at q = (0.3, −0.2, 0.9, 0.5, 0.3, −0.4, 1.0, 0.2), a 6-D pose
task ẋ₁ = (0.05, −0.1, 0.08 m/s; 0.05, −0.02, 0.1 rad/s) at level 0 and a
point 0.2 m above the ``feed_tilt`` joint asked to move at ẋ_O = (0, 0, 0.15)
m/s at level 1 (λ = 0). The pose term alone drags the point at
(0.053, −0.216, 0.060) m/s. Eq. 3.18 leaves that drag in place: the point
moves at (0.042, −0.217, 0.068) m/s, an error ‖J_O q̇ − ẋ_O‖ = 0.236 m/s,
larger than ‖ẋ_O‖ itself. The QP hierarchy compensates it within the 2-D
null space: (0.001, −0.0005, 0.152) m/s, error 0.0025 m/s; both keep the pose
task exactly; the joint velocities differ by ‖Δq̇‖ = 1.44 (the QP needs
‖q̇‖ = 1.45 against 0.16, beyond this boom's velocity limits; with
``JointLimits`` in the stack the QP stays within them and the error is
0.13 m/s). For the 1-D task along the collision line, nᵀJ_O q̇ = 0.15 m/s,
which the null space can meet: the QP meets it exactly, Eq. 3.18 gives
0.061 m/s (``test_qp_hierarchy_meets_line_task_eq_318_does_not``).
With damping λ = 0.01 the figures change in the third digit. With λ > 0 the
damping acts at every level on the whole q̇; the
locks keep the (damped) task velocity of the levels above, not their full
objective value (which with damping has a unique minimiser and would leave
no freedom to the levels below).

A level with hard constraints but no objective is merged into the next level
that has an objective (its constraints join that level's new rows); trailing
constraint-only levels form a last level whose objective is the damping only.
Once the locks use up every degree of freedom (``rank = n``), the remaining
levels are not solved; their hard rows are only checked.

Infeasible levels (lexicographic relaxation)
--------------------------------------------
Hard rows are hard *within their level*: if level k's QP fails because its
new rows ``l_k ≤ C_k q̇ ≤ u_k`` cannot hold together with everything above,
the standard HQP slack step runs: ::

    min_{z, w}  ½‖w‖² + ½ ε_s ‖q̇‖²   s.t.  rows of levels < k and joint limits on q̇,
                                           l_k ≤ C_k q̇ − w ≤ u_k,  q̇ = q̇*_{k−1} + Z_k z

(``ε_s = 1e-9``; always feasible, and ``w*`` is unique). Each violated row's
bound is moved to the value ``c* = C_k q̇`` it reached (``l' = min(l, c*)``,
``u' = max(u, c*)``, widened by ``τ = max(1e-7, 100·eps_abs)``; rows violated
by less than τ count as met) and level k is solved again with the relaxed
bounds, warm-started from the slack solution; every lower level keeps them.
The level's objective is thus minimised among the least-violating points, as
in the lexicographic HQP. The result reports ``status = "fallback:relaxed"``
and names the relaxed terms and the violation in ``info["fallback"]``.
Detecting infeasibility costs proxsuite its iteration cap (≈ 1–2 ms with
``max_iter = 50``, once), so a level relaxed in one cycle goes straight to the
slack step in the next (≈ 0.15–0.3 ms a cycle) until its rows hold again.
Rows with ``lower > upper`` are sent to the slack step directly (joint-limit
rows with ``lower > upper`` are set to their midpoint:
``"fallback:inconsistent_bounds"``).

Fallback chain when something else fails (reported in ``status``/``info``):

1. the slack QP or the re-solve fails → the level keeps the slack solution,
   or, if there is none, the level and all below are dropped (q̇ of the
   level above; ``"fallback:dropped_level"``);
2. level 0 cannot be solved at all, or an input is NaN/inf → safe stop
   ``q̇ = 0`` clipped into the joint-limit box (``"fallback:safe_stop"``);
3. ``time_budget_us`` exceeded → the levels not yet solved are skipped
   (``"fallback:time_budget"``).

Finally q̇ is clipped into every identity joint-limit box (``C is None``):
those bounds stop a joint exactly at its limit within one cycle and the clip
removes the solver's tolerance-sized violations, so joint limits hold to
rounding. q̇ is always finite.

Solver engineering
------------------
* One persistent proxsuite ``dense.QP`` per (level, n_z, n_in). It is built
  (``init``) on first use; afterwards each cycle calls
  ``update(H, g, [C,] l, u)`` and a warm-started ``solve()``
  (``InitialGuess.WARM_START_WITH_PREVIOUS_RESULT``). ``C`` is passed only
  when it changed (a single level of identity joint limits never resends it).
* A constraint whose row count varies (obstacle avoidance points) is padded
  to its ``capacity`` with zero rows bounded by ±1e20, so a changing number
  of active points changes no size. A term that outgrows its capacity grows
  the reservation once (sticky), then stays.
* Joint limits are plain inequality rows ``I q̇``, not proxsuite box
  constraints (those looped forever in proxsuite 0.8.0, see NOTES.md).
* Settings chosen for control (measured on the Panda problem of
  ``taskqp/bench_qp.py``):

  - ``eps_abs = 1e-7``, ``eps_rel = 0``: against an exact active-set
    solution (quadprog) q̇ is off by ≤ 3e-6 rad/s on the benchmark run
    (≤ 2e-5 in badly conditioned directions, H's smallest eigenvalue being
    λ² = 1e-4), far below anything a drive resolves; warm solves take one
    iteration. 1e-9 costs a second iteration (≈ +4 µs) for 2e-8 rad/s.
    Tests that check formulas pass ``eps_abs = 1e-12``.
  - ``max_iter = 50``: warm solves take 1–3 iterations, cold ones ≈ 10; the
    cap bounds the cost of detecting an infeasible level.
  - ``check_duality_gap = True`` (``eps_duality_gap_abs = eps_abs``): without
    it proxsuite 0.8.0 accepts a warm start as optimal after a bound loosens
    (a stale active row leaves both residuals at zero: 0 iterations, wrong x).
  - ``eps_primal_inf = 1e-8``: the default 1e-4 declared feasible but thin
    relaxed QPs infeasible.
  - ``mu_in = 1e-5`` passed at every ``update`` (proxsuite otherwise restarts
    the inequality proximal parameter at 0.1 and needs 3–5 more iterations).
  - no preconditioner (the rows are in m/s and rad/s already; the
    equilibration would be computed at ``init`` only; without it the proximal
    iterations from zero give the minimum-norm q̇ in directions nothing
    determines, so undamped cascades reproduce the pseudo-inverse formulas).
  - ``solve(x, y, z)`` (used to re-seed a warm start) leaves proxsuite's
    ``initial_guess`` at ``WARM_START``, which would restart every later
    solve from that seed; it is set back to
    ``WARM_START_WITH_PREVIOUS_RESULT`` each time. When rows turn into
    padding their multipliers are zeroed in the seed (a zero row's stale
    multiplier is never corrected and made proxsuite report infeasibility).
  - ``time_budget_us`` (default None) bounds the cascade; no timings, no
    verbosity.
* Other back-ends by name through ``qpsolvers.solve_qp``: ``"daqp"``,
  ``"osqp"``, ``"quadprog"``, ``"proxqp"``; the same cascade, a fresh solve
  per QP (warm-started with the previous primal solution where the back-end
  accepts one), failure = ``None``/exception. Rows with equal bounds go in
  as equalities, one-sided rows as ``G x ≤ h``. osqp (first order) runs at
  ``max(eps_abs, 1e-6)`` with polishing and up to 20000 iterations;
  ``"proxqp"`` gets the duality-gap check too, but qpsolvers gives no access
  to ``eps_primal_inf``, so its re-solve after a relaxation may fail and
  keep the slack solution (reported).
* Per cycle the numpy work is a few stacked products per level; terms are
  copied into preallocated buffers, no Python loop runs over joints, and the
  assembly plan is rebuilt only when the structure of the terms changes.
  A one-level plan on proxsuite (the common case) goes through
  ``_solve_single``: the same QP assembled into the plan's own buffers with
  one product ``[A | b]ᵀ[A | b]``; anything off the plain path (NaN/inf,
  crossed bounds, a failed solve, a relaxed level) is handed to the cascade,
  which does not repeat a solve that just failed. On the Panda benchmark the
  whole cycle takes ≈ 50 µs, of which ≈ 24 µs is ``solve`` (≈ 12 in proxsuite).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from taskqp.errors import InputError, SolverError
from taskqp.terms import Constraint, JointBounds, Objective, SolveResult, Term, Use
from taskqp.validation import as_float

__all__ = ["BACKENDS", "BIG", "QPSolver"]

#: Magnitude standing in for an infinite bound in the QP (proxsuite convention).
BIG = 1e20
_HALF_BIG = 0.5 * BIG

#: Back-end names :class:`QPSolver` accepts.
# Rows of the levels above, seen from a lower level, admit the level above's answer with
# this margin (rad/s or m/s; far below every back-end's tolerance): at a degenerate vertex
# (more active rows than free variables) an exact active-set solver such as quadprog
# otherwise declares the level infeasible, or not, by the last bits of the data.
_INHERIT_MARGIN = 1e-10

BACKENDS = ("proxsuite", "proxqp", "daqp", "osqp", "quadprog")

_OBJ, _CON, _SKIP = 0, 1, 2
_PRECONDITION = False  # see "Settings" in the module docstring
_NO_LEVELS: frozenset[int] = frozenset()
_SLACK_REG = 1e-9  # weight of ½‖q̇‖² in the slack step (keeps it strictly convex)
_min, _sum = np.minimum.reduce, np.add.reduce  # without ndarray.min/sum's Python wrapper


class _ReplanError(Exception):
    """The terms do not fit the current assembly plan."""


class _Level:
    """Row ranges of one level of the cascade inside the plan buffers."""

    __slots__ = ("m1", "n0", "names", "o0", "o1", "priority")

    def __init__(self, o0: int, o1: int, n0: int, m1: int, priority: int, names: list[str]) -> None:
        self.o0, self.o1 = o0, o1  # objective rows [o0, o1)
        self.n0, self.m1 = n0, m1  # new constraint rows [n0, m1); all rows [0, m1)
        self.priority = priority
        self.names = names  # names of the constraints introduced here


class _Plan:
    """Where each term's rows go in the stacked buffers, and the levels.

    ``Jx = [J | x]`` holds the objective rows already scaled by √weight (``J``
    and ``x`` are views of it, so ``Jxᵀ Jx`` gives ``AᵀA`` and ``Aᵀb`` at once); ``C``,
    ``l``, ``u`` the constraint rows (joint limits first, then by level).
    ``specs[i]`` describes term i, with views into the buffers for its rows.
    """

    __slots__ = (
        "AtA",
        "C",
        "H",
        "J",
        "Jx",
        "JxT",
        "M",
        "M_last",
        "boxes",
        "c_const",
        "key0",
        "l",
        "levels",
        "n_terms",
        "names",
        "neg_g",
        "nv",
        "row_owner",
        "single",
        "specs",
        "u",
        "vacated",
        "version",
        "width",
        "x",
    )

    def __init__(self) -> None:
        self.specs: list[list[Any]] = []
        self.levels: list[_Level] = []
        self.boxes: list[tuple[np.ndarray, np.ndarray]] = []  # identity joint-limit bounds
        self.names: list[str] = []
        self.version = 0
        self.n_terms = 0
        self.vacated: list[int] = []  # rows turned into padding this cycle


def _as_matrix(name: str, value: Any, rows: int | None, cols: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
        want = f"({'m' if rows is None else rows}, {cols})"
        raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def _as_rows(name: str, value: Any, rows: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (rows,):
        raise InputError(f"{name}: expected shape ({rows},), got {arr.shape}")
    return arr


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
        Wall-time budget of one :meth:`solve`; levels not started when it is
        exceeded are skipped (``status = "fallback:time_budget"``).
    regularization : float
        ε: the damping used is ``max(λ², ε)``, so every QP is strictly convex.
    rank_tol : float
        Relative singular-value threshold for the null-space basis of the locks.
    mu_in : float
        proxsuite's inequality proximal parameter, reset at every update.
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
    ) -> None:
        if isinstance(nv, bool) or not isinstance(nv, int | np.integer) or nv < 1:
            raise InputError(f"nv: expected an int >= 1, got {nv!r}")
        self.nv = int(nv)
        self.damping = self._positive("damping", damping, allow_zero=True)
        self.eps_abs = self._positive("eps_abs", eps_abs)
        if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise InputError(f"max_iter: expected an int >= 1, got {max_iter!r}")
        self.max_iter = int(max_iter)
        self.time_budget_us = (
            None if time_budget_us is None else self._positive("time_budget_us", time_budget_us)
        )
        self.regularization = self._positive("regularization", regularization, allow_zero=True)
        self.rank_tol = self._positive("rank_tol", rank_tol)
        self.mu_in = self._positive("mu_in", mu_in)
        self._d = max(self.damping**2, self.regularization)
        self._dI0 = self._d * np.eye(self.nv)
        # a row counts as violated by the slack step beyond this, and relaxed rows are
        # widened by it (lower levels may use that much more; keeps the re-solve non-degenerate)
        self._relax_tol = max(1e-7, 100.0 * self.eps_abs)
        if self._d <= 0.0:
            raise InputError(
                "damping and regularization are both 0: the QPs would not be "
                "strictly convex; give regularization > 0"
            )
        if not isinstance(backend, str) or backend.lower() not in BACKENDS:
            raise SolverError(
                f"backend: unknown QP back-end {backend!r}; choose one of {', '.join(BACKENDS)}"
            )
        self.backend = backend.lower()
        if self.backend == "proxsuite":
            try:
                from proxsuite import proxqp
            except ImportError as exc:  # pragma: no cover - proxsuite is a dependency
                raise SolverError(f"backend 'proxsuite' is not importable: {exc}") from None
            self._proxqp = proxqp
            self._solved = proxqp.QPSolverOutput.PROXQP_SOLVED
            self._max_iter_reached = proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED
        else:
            import qpsolvers

            if self.backend not in qpsolvers.available_solvers:
                raise SolverError(
                    f"backend {self.backend!r} is not installed for qpsolvers "
                    f"(available: {', '.join(qpsolvers.available_solvers)})"
                )
            self._qpsolvers = qpsolvers
        self.rebuilds = 0  #: QP objects created (proxsuite ``init``)
        self.replans = 0  #: assembly plans built (structure of the terms changed)
        self.cycles = 0
        self._qps: dict[tuple[Any, ...], Any] = {}
        self._c_sent: dict[tuple[Any, ...], int] = {}
        self._cold: set[tuple[Any, ...]] = set()
        self._warm: dict[tuple[Any, ...], np.ndarray] = {}
        self._seed: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._sticky: set[int] = set()
        self._caps: dict[tuple[int, str], int] = {}
        self._plan: _Plan | None = None
        self._plan_version = 0
        self._eye: dict[int, np.ndarray] = {}

    @staticmethod
    def _positive(name: str, value: Any, allow_zero: bool = False) -> float:
        return as_float(name, value, minimum=0.0, strict=not allow_zero)

    # ---------------------------------------------------------------- public
    @property
    def qp_objects(self) -> dict[tuple[Any, ...], Any]:
        """The persistent proxsuite QPs, keyed by (level, n_z, n_in) (a copy of the dict)."""
        return dict(self._qps)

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
        }

    def reset(self) -> None:
        """Forget every QP object, warm start and plan (the next solve rebuilds)."""
        self._qps.clear()
        self._c_sent.clear()
        self._cold.clear()
        self._warm.clear()
        self._seed.clear()
        self._sticky.clear()
        self._plan = None

    def solve(self, terms: Sequence[Term]) -> SolveResult:
        """Joint velocity q̇ (nv,) for this cycle's terms; always finite.

        Raises :class:`~taskqp.errors.InputError` for terms of the wrong type or
        shape; NaN/inf values give a safe stop instead (reported in status).
        """
        t0 = time.perf_counter_ns()
        plan = self._plan
        try:
            if plan is None or len(terms) != plan.n_terms:
                raise _ReplanError
            self._fill(plan, terms)
        except (_ReplanError, AttributeError, TypeError, ValueError):
            plan = self._build_plan(terms)
            self._fill(plan, terms)
        self.cycles += 1
        try:
            if plan.single and not self._sticky:
                return self._solve_single(plan, t0)
            return self._cascade(plan, t0)
        finally:
            plan.vacated.clear()

    # ------------------------------------------------------------- assembly
    def _build_plan(self, terms: Sequence[Term]) -> _Plan:
        """Validate the terms and lay out their rows (on a change of structure)."""
        n = self.nv
        if not isinstance(terms, Sequence):
            raise InputError(
                f"terms: expected a list of Objective/Constraint, got {type(terms).__name__}"
            )
        objs: dict[int, list[tuple[int, int]]] = {}  # priority -> [(term index, rows)]
        cons: dict[int, list[tuple[int, int]]] = {}
        limits: list[tuple[int, int]] = []
        for i, t in enumerate(terms):
            if isinstance(t, Objective):
                if t.use is Use.REFERENCE:
                    continue
                J = _as_matrix(f"{t.name}: J", t.J, None, n)
                _as_rows(f"{t.name}: xdot", t.xdot, J.shape[0])
                self._positive(f"{t.name}: weight", t.weight, allow_zero=True)
                objs.setdefault(self._priority(t), []).append((i, J.shape[0]))
            elif isinstance(t, Constraint | JointBounds):
                if isinstance(t, Constraint) and t.use is Use.REFERENCE:
                    continue
                C = t.C if isinstance(t, Constraint) else None
                lower = np.asarray(t.lower, dtype=np.float64)
                if lower.ndim != 1:
                    raise InputError(f"{t.name}: lower: expected a 1-D array, got {lower.shape}")
                m = lower.shape[0]
                _as_rows(f"{t.name}: upper", t.upper, m)
                if C is None:
                    if m != n:
                        raise InputError(
                            f"{t.name}: identity bounds (C is None) but lower has {m} "
                            f"rows, expected nv={n}"
                        )
                    rows = n
                else:
                    assert isinstance(t, Constraint)
                    _as_matrix(f"{t.name}: C", C, m, n)
                    key = (i, t.name)
                    rows = max(int(t.capacity or 0), m, self._caps.get(key, 0))
                    self._caps[key] = rows
                if isinstance(t, JointBounds):
                    limits.append((i, rows))
                else:
                    cons.setdefault(self._priority(t), []).append((i, rows))
            else:
                raise InputError(
                    f"terms[{i}]: expected an Objective or a Constraint, got {type(t).__name__}"
                )

        plan = _Plan()
        plan.n_terms = len(terms)
        specs: list[list[Any]] = [[_SKIP] for _ in terms]
        names: list[str] = []
        row_owner: list[int] = []
        mc = 0

        def place_constraint(i: int, rows: int) -> None:
            nonlocal mc
            t = terms[i]
            assert isinstance(t, Constraint | JointBounds)
            ident = not isinstance(t, Constraint) or t.C is None
            # code, priority, identity, capacity, start, stop, term class, rows last cycle
            specs[i] = [_CON, t.priority, ident, rows, mc, mc + rows, t.__class__, -1]
            row_owner.extend([i] * rows)
            mc += rows

        for i, rows in limits:
            place_constraint(i, rows)
        mo = 0
        levels: list[_Level] = []
        pending_from = mc
        pending_names: list[str] = []
        for p in sorted(set(objs) | set(cons)):
            for i, rows in cons.get(p, []):
                place_constraint(i, rows)
                pending_names.append(terms[i].name)
            if p in objs:
                o0 = mo
                for i, rows in objs[p]:
                    t = terms[i]
                    # code, priority, J shape, xdot shape, start, stop (+ views below)
                    specs[i] = [_OBJ, t.priority, (rows, n), (rows,), mo, mo + rows]
                    mo += rows
                levels.append(_Level(o0, mo, pending_from, mc, p, pending_names))
                pending_from, pending_names = mc, []
        if pending_names or not levels:
            p = max(cons) if cons else 0
            levels.append(_Level(mo, mo, pending_from, mc, p, pending_names))
        for t in terms:
            names.append(getattr(t, "name", "?"))

        plan.specs = specs
        plan.levels = levels
        plan.nv = n
        plan.Jx = np.zeros((mo, n + 1))
        plan.J = plan.Jx[:, :n]
        plan.x = plan.Jx[:, n]
        plan.C = np.zeros((mc, n))
        plan.l = np.full(mc, -BIG)
        plan.u = np.full(mc, BIG)
        plan.boxes = []
        eye = np.eye(n)
        for sp in specs:
            if sp[0] == _OBJ:
                sp.extend([plan.J[sp[4] : sp[5]], plan.x[sp[4] : sp[5]]])
            elif sp[0] == _CON:
                s, e = sp[4], sp[5]
                sp.extend([plan.l[s:e], plan.u[s:e], plan.C[s:e]])
                if sp[2]:
                    plan.C[s:e] = eye
                    if sp[6] is JointBounds:
                        plan.boxes.append((plan.l[s:e], plan.u[s:e]))
        plan.c_const = all(sp[0] != _CON or sp[2] for sp in specs)
        # one level on the persistent proxsuite QP: _solve_single's buffers
        plan.single = len(levels) == 1 and self.backend == "proxsuite"
        plan.JxT = plan.Jx.T
        plan.M = np.empty((n + 1, n + 1))  # Jxᵀ Jx = [[AᵀA, Aᵀb], [bᵀA, bᵀb]]
        plan.AtA = plan.M[:n, :n]
        plan.neg_g = plan.M[:n, n]  # Aᵀb = −g
        plan.M_last = plan.M[n]
        plan.H = np.empty((n, n))
        plan.width = np.empty(mc)  # u − l
        plan.key0 = (0, n, mc)
        plan.row_owner = np.asarray(row_owner, dtype=int)
        plan.names = names
        self._plan_version += 1
        plan.version = self._plan_version
        self.replans += 1
        self._plan = plan
        self._sticky.clear()
        return plan

    @staticmethod
    def _priority(t: Term) -> int:
        p = t.priority
        if isinstance(p, bool) or not isinstance(p, int | np.integer) or p < 0:
            raise InputError(f"{t.name}: priority: expected an int >= 0, got {p!r}")
        return int(p)

    def _fill(self, plan: _Plan, terms: Sequence[Term]) -> None:
        """Copy this cycle's term values into the plan's buffers (raises _ReplanError).

        Objective rows are written scaled by √weight (``A = √w J``, ``b = √w ẋ``).
        """
        mul = np.multiply
        for t, sp in zip(terms, plan.specs, strict=True):
            code = sp[0]
            if code == _OBJ:
                if t.__class__ is not Objective or t.priority != sp[1] or t.use is Use.REFERENCE:
                    raise _ReplanError
                Jt, xt = t.J, t.xdot
                if Jt.shape != sp[2] or xt.shape != sp[3]:
                    raise _ReplanError
                w = t.weight
                if w == 1.0:
                    sp[6][...] = Jt
                    sp[7][...] = xt
                else:
                    sw = math.sqrt(w)
                    mul(Jt, sw, out=sp[6])
                    mul(xt, sw, out=sp[7])
            elif code == _CON:
                if (
                    t.__class__ is not sp[6]
                    or t.priority != sp[1]
                    or (sp[6] is Constraint and (t.C is None) != sp[2])
                ):
                    raise _ReplanError
                lt, ut = t.lower, t.upper
                m = lt.shape[0]
                if m == sp[3]:
                    if ut.shape != lt.shape:
                        raise _ReplanError
                    sp[8][...] = lt
                    sp[9][...] = ut
                    if not sp[2]:
                        if t.C.shape != (m, plan.nv):
                            raise _ReplanError
                        sp[10][...] = t.C
                else:  # fewer rows than reserved: pad with zero rows, ±BIG bounds
                    if m > sp[3] or ut.shape != lt.shape or t.C.shape != (m, plan.nv):
                        raise _ReplanError
                    sp[8][:m] = lt
                    sp[9][:m] = ut
                    sp[10][:m] = t.C
                    if m != sp[7]:
                        if m < sp[7]:
                            plan.vacated.extend(range(sp[4] + m, sp[4] + sp[7]))
                        sp[8][m:] = -BIG
                        sp[9][m:] = BIG
                        sp[10][m:] = 0.0
                sp[7] = m
            elif getattr(t, "use", None) is not Use.REFERENCE:
                raise _ReplanError

    # -------------------------------------------------------------- cascade
    def _solve_single(self, plan: _Plan, t0: int) -> SolveResult:
        """One level on proxsuite, nothing relaxed: the cascade's level 0, lean.

        The same QP as :meth:`_cascade` for a one-level plan (``H = AᵀA + dI``,
        ``g = −Aᵀb``, every hard row), assembled into the plan's buffers. Anything
        off the plain path — NaN/inf, crossed bounds, a failed solve — is handed
        to :meth:`_cascade`, which reports it (a failed solve is not repeated).
        """
        lo, up, C = plan.l, plan.u, plan.C
        if lo.shape[0]:
            width = plan.width
            np.subtract(up, lo, out=width)
            if not _min(width) >= 0.0:  # NaN or crossed bounds
                return self._cascade(plan, t0)
            if not (plan.c_const or math.isfinite(_sum(C, None))):
                return self._cascade(plan, t0)
        np.matmul(plan.JxT, plan.Jx, out=plan.M)
        if not math.isfinite(_sum(plan.M_last)):  # NaN/inf anywhere in A or b (0·NaN = NaN)
            return self._cascade(plan, t0)
        H = plan.H
        np.add(plan.AtA, self._dI0, out=H)
        key = plan.key0
        if plan.vacated:
            self._clear_duals(key, plan.vacated)
        z, iters = self._qp(key, H, -plan.neg_g, C, lo, up, not plan.c_const, plan.version)
        if z is None or not math.isfinite(_sum(z)):
            return self._cascade(plan, t0, failed=iters)
        for bl, bu in plan.boxes:
            np.maximum(z, bl, out=z)
            np.minimum(z, bu, out=z)
        return SolveResult(z, "ok", self._info(t0, 1, 1, iters, 0))

    def _cascade(self, plan: _Plan, t0: int, failed: int | None = None) -> SolveResult:
        """Every level in turn (module docstring). ``failed``: level 0's QP was just
        tried by :meth:`_solve_single` and failed after that many iterations."""
        n, d = self.nv, self._d
        reasons: list[str] = []
        details: list[str] = []
        iters = 0 if failed is None else failed
        relaxed_rows = 0
        lo, up, C = plan.l, plan.u, plan.C
        Jx = plan.Jx
        m_all = lo.shape[0]

        # NaN in the bounds or NaN/inf in the rows (objectives are checked per level,
        # through H and g), or bounds that cross
        gap = float((up - lo).min()) if lo.shape[0] else 0.0
        if math.isnan(gap) or not (plan.c_const or math.isfinite(float(C.sum()))):
            return self._safe_stop(plan, t0, f"nonfinite:{self._nonfinite_terms(plan)}", iters)
        crossed: set[int] = _NO_LEVELS
        if gap < 0.0:
            crossed = set()
            rows = np.flatnonzero(up < lo)
            box_rows = rows[self._in_boxes(plan, rows)]
            if box_rows.size:  # joint limits are never relaxed: meet halfway
                mid = 0.5 * (lo[box_rows] + up[box_rows])
                lo[box_rows] = mid
                up[box_rows] = mid
                reasons.append("inconsistent_bounds")
                details.append("joint limits lower > upper: " + self._owners(plan, box_rows))
            for k, lev in enumerate(plan.levels):
                if np.any((rows >= lev.n0) & (rows < lev.m1)):
                    crossed.add(k)
        lo_eff, up_eff = lo, up  # replaced by copies when a level is relaxed

        qd = np.zeros(n)
        Z: np.ndarray | None = None
        budget = self.time_budget_us
        solved = 0
        n_levels = len(plan.levels)
        for k, lev in enumerate(plan.levels):
            if k and budget is not None and (time.perf_counter_ns() - t0) * 1e-3 > budget:
                reasons.append("time_budget")
                details.append(f"levels {k}..{len(plan.levels) - 1} skipped (budget {budget:g} us)")
                break
            m1 = lev.m1
            nz = n if Z is None else Z.shape[1]
            if nz == 0:  # no freedom left: only check the new rows
                if lev.m1 > lev.n0:
                    c = C[lev.n0 : m1] @ qd
                    v = np.maximum(lo_eff[lev.n0 : m1] - c, c - up_eff[lev.n0 : m1])
                    if float(v.max()) > self._relax_tol:
                        reasons.append("relaxed")
                        details.append(f"level {k} ({', '.join(lev.names)}): no freedom left")
                continue
            Ab = Jx[lev.o0 : lev.o1]  # [A | b]
            full = m1 == m_all
            if Z is None:
                M = Ab.T @ Ab  # [[AᵀA, Aᵀb], [bᵀA, bᵀb]]
                H = M[:n, :n] + self._dI0
                g = np.negative(M[:n, n])
                last = M[n]  # NaN/inf anywhere in A or b shows here (0·NaN = NaN)
                if full:
                    Cz, lz, uz = C, lo_eff, up_eff
                else:
                    Cz, lz, uz = C[:m1], lo_eff[:m1], up_eff[:m1]
                c_changed = not plan.c_const
                AZ = Ab[:, :n]
            else:
                A, b = Ab[:, :n], Ab[:, n]
                AZ = A @ Z
                H = AZ.T @ AZ + self._dI(nz)
                g = Z.T @ (A.T @ (A @ qd - b) + d * qd)
                last = g
                Ck = C if full else C[:m1]
                Cz = Ck @ Z
                cq = Ck @ qd
                lz = (lo_eff if full else lo_eff[:m1]) - cq
                uz = (up_eff if full else up_eff[:m1]) - cq
                # The rows of the levels above hold at qd to the solver's tolerance, not
                # exactly: on another CPU (FMA, BLAS kernel) qd may sit 1e-13 outside an
                # active bound, and an exact active-set back-end (quadprog) then declares
                # this level infeasible at z = 0. The level's feasible set must contain
                # the answer of the level above, so those rows are widened to admit z = 0.
                n0 = lev.n0
                np.minimum(lz[:n0], -_INHERIT_MARGIN, out=lz[:n0])
                np.maximum(uz[:n0], _INHERIT_MARGIN, out=uz[:n0])
                c_changed = True
            if not math.isfinite(float(last.sum())):
                return self._safe_stop(plan, t0, f"nonfinite:{self._nonfinite_terms(plan)}", iters)
            key = (k, nz, m1)
            z = None
            if k not in self._sticky and k not in crossed and (k or failed is None):
                if plan.vacated:
                    self._clear_duals(key, plan.vacated)
                z, it = self._qp(key, H, g, Cz, lz, uz, c_changed, plan.version)
                iters += it
            if z is None:
                # infeasible (or failed): lexicographic relaxation of the level's new rows
                if lo_eff is lo:
                    lo_eff, up_eff = lo.copy(), up.copy()
                rel = self._relax(k, lev, plan, qd, Z, lo_eff, up_eff, key, H, g, c_changed)
                iters += rel[2]
                if rel[0] is None:
                    if k == 0:
                        return self._safe_stop(plan, t0, f"level 0 ({rel[1]})", iters)
                    reasons.append("dropped_level")
                    details.append(f"levels {k}..{len(plan.levels) - 1} dropped: {rel[1]}")
                    break
                z, msg, _, nrel = rel
                if nrel:
                    self._sticky.add(k)
                    reasons.append("relaxed")
                    relaxed_rows += nrel
                    details.append(f"level {k}: {msg}")
                else:
                    self._sticky.discard(k)
                    if msg:
                        reasons.append("slack_only")
                        details.append(f"level {k}: {msg}")
            qd = z if Z is None else qd + Z @ z
            solved += 1
            if k < n_levels - 1 and lev.o1 > lev.o0:  # lock this level for the ones below
                _, S, Vt = np.linalg.svd(AZ, full_matrices=True)
                r = int(np.count_nonzero(self.rank_tol * S[0] < S)) if S.size and S[0] > 0 else 0
                N = Vt[r:].T
                Z = N if Z is None else Z @ N

        if not math.isfinite(float(qd.sum())):
            return self._safe_stop(plan, t0, "nonfinite solution", iters)
        for bl, bu in plan.boxes:
            qd = np.minimum(np.maximum(qd, bl), bu)
        status = "ok" if not reasons else "fallback:" + "+".join(dict.fromkeys(reasons))
        info = self._info(t0, len(plan.levels), solved, iters, relaxed_rows)
        if details:
            info["fallback"] = "; ".join(details)
        return SolveResult(qd, status, info)

    # ------------------------------------------------------------ relaxation
    def _relax(
        self,
        k: int,
        lev: _Level,
        plan: _Plan,
        qd: np.ndarray,
        Z: np.ndarray | None,
        lo: np.ndarray,
        up: np.ndarray,
        key: tuple[Any, ...],
        H: np.ndarray,
        g: np.ndarray,
        c_changed: bool,
    ) -> tuple[Any, ...]:
        """Slack step of level k; relaxes ``lo``/``up`` in place.

        Returns ``(z, message, iterations, relaxed_rows)`` or ``(None, reason, iterations)``.
        """
        n0, m1 = lev.n0, lev.m1
        m = m1 - n0
        C = plan.C
        iters = 0
        nz = self.nv if Z is None else Z.shape[1]
        if m == 0:  # nothing to relax: retry once from a cold start (the failure marked it)
            z, it = self._qp(
                key,
                H,
                g,
                *self._level_rows(plan, qd, Z, lo, up, m1),
                c_changed or Z is not None,
                plan.version,
            )
            if z is None:
                return None, "QP failed (no hard rows of its own to relax)", iters + it
            return z, "", iters + it, 0
        Zm = np.eye(self.nv) if Z is None else Z
        Cold, Cnew = C[:n0] @ Zm, C[n0:m1] @ Zm
        cq_old, cq_new = C[:n0] @ qd, C[n0:m1] @ qd
        Hs = np.zeros((nz + m, nz + m))
        Hs.flat[:: nz + m + 1] = 1.0
        Hs.flat[: nz * (nz + m + 1) : nz + m + 1] = _SLACK_REG
        gs = np.zeros(nz + m)
        gs[:nz] = _SLACK_REG * (Zm.T @ qd)
        Cs = np.zeros((m1, nz + m))
        Cs[:n0, :nz] = Cold
        Cs[n0:, :nz] = Cnew
        Cs[n0:, nz:] = -np.eye(m)
        ls = np.concatenate([lo[:n0] - cq_old, lo[n0:m1] - cq_new])
        us = np.concatenate([up[:n0] - cq_old, up[n0:m1] - cq_new])
        zs, it = self._qp(("slack", *key), Hs, gs, Cs, ls, us, True, plan.version)
        iters += it
        if zs is None:
            return None, "slack QP failed", iters
        z_slack = zs[:nz]
        c = cq_new + Cnew @ z_slack
        tol = self._relax_tol
        below = c < lo[n0:m1] - tol
        above = c > up[n0:m1] + tol
        viol = below | above
        nrel = int(np.count_nonzero(viol))
        if nrel:
            sl = slice(n0, m1)
            lo[sl] = np.where(below, c - tol, lo[sl])
            up[sl] = np.where(above, c + tol, up[sl])
            # rows given with lower > upper but met by the slack step at c
            crossed = lo[sl] > up[sl]
            if np.any(crossed):
                lo[sl] = np.where(crossed, np.minimum(lo[sl], c - tol), lo[sl])
                up[sl] = np.where(crossed, np.maximum(up[sl], c + tol), up[sl])
            rows = np.flatnonzero(viol) + n0
            worst = np.maximum(plan.l[sl] - c, c - plan.u[sl])
            msg = (
                f"relaxed {nrel} row(s) of {self._owners(plan, rows)} "
                f"(violation up to {float(worst.max()):.3g})"
            )
        else:
            msg = ""
        z, it = self._qp(
            key,
            H,
            g,
            *self._level_rows(plan, qd, Z, lo, up, m1),
            c_changed or Z is not None,
            plan.version,
            z_slack if key in self._cold else None,  # the failed attempt spoilt the warm start
        )
        iters += it
        if z is None:
            note = "re-solve after relaxation failed: objective of the level skipped"
            return z_slack, (msg + "; " if msg else "") + note, iters, nrel
        return z, msg, iters, nrel

    # --------------------------------------------------------------- solvers
    def _qp(
        self,
        key: tuple[Any, ...],
        H: np.ndarray,
        g: np.ndarray,
        C: np.ndarray,
        lo: np.ndarray,
        up: np.ndarray,
        c_changed: bool,
        version: int,
        x0: np.ndarray | None = None,
    ) -> tuple[np.ndarray | None, int]:
        """Solve ``min ½xᵀHx + gᵀx s.t. lo <= Cx <= up``; None when not solved.

        ``x0``: a primal warm start to use instead of the previous result.
        """
        if self.backend != "proxsuite":
            return self._qp_generic(key, H, g, C, lo, up, x0)
        qp = self._qps.get(key)
        nin = C.shape[0]
        proxqp = self._proxqp
        if qp is None:
            qp = self._new_qp(key, H, g, C, lo, up, version)
            qp.solve()  # a fresh object starts from zeros
            return self._qp_result(key, qp)
        if not nin:
            qp.update(H=H, g=g)
        elif c_changed or self._c_sent.get(key) != version:
            qp.update(H=H, g=g, C=C, l=lo, u=up, mu_in=self.mu_in)
            self._c_sent[key] = version
        else:
            qp.update(H=H, g=g, l=lo, u=up, mu_in=self.mu_in)
        seed = self._seed.pop(key, None) if self._seed else None
        if x0 is not None or seed is not None or key in self._cold:
            self._cold.discard(key)
            if x0 is not None:
                seed = (x0, np.zeros(nin))
            elif seed is None:
                seed = (np.zeros(H.shape[0]), np.zeros(nin))
            qp.solve(seed[0], None, seed[1])
            # solve(x, y, z) leaves initial_guess at WARM_START (restart from that
            # guess every later solve); put the warm start from the last result back
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        else:
            qp.solve()  # steady state: warm start from the last result
        return self._qp_result(key, qp)

    def _new_qp(
        self,
        key: tuple[Any, ...],
        H: np.ndarray,
        g: np.ndarray,
        C: np.ndarray,
        lo: np.ndarray,
        up: np.ndarray,
        version: int,
    ) -> Any:
        """A proxsuite dense QP with the control settings of the module docstring."""
        proxqp = self._proxqp
        nin = C.shape[0]
        qp = proxqp.dense.QP(H.shape[0], 0, nin)
        s = qp.settings
        s.eps_abs = self.eps_abs
        s.eps_rel = 0.0
        s.max_iter = self.max_iter
        s.verbose = False
        s.compute_timings = False
        # without the duality-gap test a warm start is accepted as optimal when a bound
        # loosens (stale active rows: primal and dual residuals are both zero)
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self.eps_abs
        s.eps_duality_gap_rel = 0.0
        s.eps_primal_inf = 1e-8  # the default 1e-4 flags feasible, degenerate QPs
        s.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        if nin:
            qp.init(H, g, None, None, C, lo, up, _PRECONDITION, mu_in=self.mu_in)
        else:
            qp.init(H, g, None, None, None, None, None, _PRECONDITION)
        self._qps[key] = qp
        self._c_sent[key] = version
        self.rebuilds += 1
        return qp

    def _qp_result(self, key: tuple[Any, ...], qp: Any) -> tuple[np.ndarray | None, int]:
        """(x, iterations) of a proxsuite solve, x = None when it did not succeed."""
        res = qp.results
        info = res.info
        status = info.status
        if status == self._solved or (
            status == self._max_iter_reached
            and info.pri_res <= 1e3 * self.eps_abs
            and info.dua_res <= 1e3 * self.eps_abs
        ):
            return np.array(res.x), info.iter
        self._cold.add(key)  # the warm start is now garbage
        return None, info.iter

    def _qp_generic(
        self,
        key: tuple[Any, ...],
        H: np.ndarray,
        g: np.ndarray,
        C: np.ndarray,
        lo: np.ndarray,
        up: np.ndarray,
        x0: np.ndarray | None = None,
    ) -> tuple[np.ndarray | None, int]:
        """One QP through ``qpsolvers.solve_qp`` (G x <= h, A x = b form)."""
        eq = (up - lo) <= 0.0
        hi = (up < _HALF_BIG) & ~eq
        lw = (lo > -_HALF_BIG) & ~eq
        G = np.vstack([C[hi], -C[lw]]) if (hi.any() or lw.any()) else None
        h = np.concatenate([up[hi], -lo[lw]]) if G is not None else None
        A = C[eq] if eq.any() else None
        b = 0.5 * (lo[eq] + up[eq]) if A is not None else None
        name = self.backend
        kw: dict[str, Any] = {}
        if name == "daqp":
            kw = {"primal_tol": max(self.eps_abs, 1e-12)}
        elif name == "osqp":
            kw = {
                "eps_abs": max(self.eps_abs, 1e-6),  # first-order: 1e-9 often ends at max_iter
                "eps_rel": 0.0,
                "max_iter": max(self.max_iter, 20000),
                "polish": True,
                "verbose": False,
            }
        elif name == "proxqp":
            kw = {
                "eps_abs": self.eps_abs,
                "eps_rel": 0.0,
                "max_iter": max(self.max_iter, 1000),
                "check_duality_gap": True,
                "eps_duality_gap_abs": self.eps_abs,
                "eps_duality_gap_rel": 0.0,
            }
        if x0 is None:
            x0 = self._warm.get(key)
        if name != "quadprog" and x0 is not None and x0.shape == g.shape:
            kw["initvals"] = x0
        qps = self._qpsolvers
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qps.solve_problem(qps.Problem(H, g, G, h, A, b), solver=name, **kw)
        except Exception:  # back-ends raise assorted errors on infeasible input
            sol = None
        x = self._judge(sol)
        if x is None:
            self._warm.pop(key, None)
            return None, 0
        self._warm[key] = x
        return x, 0

    def _judge(self, sol: Any) -> np.ndarray | None:
        """The solution's x if its residuals say it solves the QP, else None.

        The back-end's status flag alone is not the judge: at a degenerate vertex
        (more active rows than free variables, the common case in a lower level of
        the cascade) proxqp's infeasibility test, whose threshold the qpsolvers
        route cannot set, flags QPs it has solved to ``pri_res = 0``,
        ``dua_res = 1e-12``. A solution not flagged as found is accepted when the
        back-end reports KKT residuals (and duality gap) within the tolerance. The
        primal residual is then recomputed here, the same for every back-end (osqp
        stopping at max_iter on an infeasible problem also reports a solution).
        """
        if sol is None or sol.x is None:
            return None
        tol = 1e3 * max(self.eps_abs, 1e-9)
        if not sol.found:
            info = sol.extras.get("info") if isinstance(sol.extras, dict) else None
            pri = getattr(info, "pri_res", getattr(info, "prim_res", None))
            dua = getattr(info, "dua_res", getattr(info, "dual_res", None))
            gap = getattr(info, "duality_gap", 0.0)
            if pri is None or dua is None or not max(abs(pri), abs(dua), abs(gap)) <= tol:
                return None
        x = np.asarray(sol.x, dtype=np.float64)
        if not np.all(np.isfinite(x)):
            return None
        pb = sol.problem
        if pb.G is not None and float((pb.G @ x - pb.h).max()) > tol:
            return None
        if pb.A is not None and float(np.abs(pb.A @ x - pb.b).max()) > tol:
            return None
        return x

    # ---------------------------------------------------------------- helpers
    def _clear_duals(self, key: tuple[Any, ...], rows: list[int]) -> None:
        """Zero the warm-start multipliers of rows that became padding (zero rows).

        A zero row's multiplier does not enter ``Hx + g + Cᵀz``, so a stale
        positive value is never corrected and makes proxsuite report the QP
        infeasible. The warm start is re-seeded with the previous x and z.
        """
        for k in (key, ("slack", *key)):
            qp = self._qps.get(k)
            if qp is None:
                continue
            z = np.array(qp.results.z)
            idx = [r for r in rows if r < z.shape[0]]
            if idx and np.any(z[idx] != 0.0):
                z[idx] = 0.0
                self._seed[k] = (np.array(qp.results.x), z)

    def _dI(self, n: int) -> np.ndarray:
        """``d·I`` (n, n), cached."""
        dI = self._eye.get(n)
        if dI is None:
            dI = self._eye[n] = self._d * np.eye(n)
        return dI

    @staticmethod
    def _level_rows(
        plan: _Plan, qd: np.ndarray, Z: np.ndarray | None, lo: np.ndarray, up: np.ndarray, m1: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows ``[0, m1)`` of the constraints in the level's variable z."""
        Ck = plan.C[:m1]
        if Z is None:
            return Ck, lo[:m1], up[:m1]
        cq = Ck @ qd
        return Ck @ Z, lo[:m1] - cq, up[:m1] - cq

    def _safe_stop(self, plan: _Plan, t0: int, why: str, iters: int) -> SolveResult:
        qd = np.zeros(self.nv)
        for bl, bu in plan.boxes:
            qd = np.minimum(np.maximum(qd, bl), bu)
        if not np.all(np.isfinite(qd)):
            qd = np.zeros(self.nv)
        info = self._info(t0, len(plan.levels), 0, iters, 0)
        info["fallback"] = f"safe stop: {why}"
        return SolveResult(qd, "fallback:safe_stop", info)

    def _info(self, t0: int, levels: int, solved: int, iters: int, relaxed_rows: int
              ) -> dict[str, float | int | str]:
        """The cycle's ``SolveResult.info`` (``solve_us`` measured from ``t0``, ns)."""
        return {
            "backend": self.backend,
            "levels": levels,
            "levels_solved": solved,
            "iterations": iters,
            "rebuilds": self.rebuilds,
            "relaxed_rows": relaxed_rows,
            "solve_us": (time.perf_counter_ns() - t0) * 1e-3,
        }

    @staticmethod
    def _in_boxes(plan: _Plan, rows: np.ndarray) -> np.ndarray:
        mask = np.zeros(rows.shape, dtype=bool)
        for i in np.unique(plan.row_owner[rows]):
            sp = plan.specs[int(i)]
            if sp[6] is JointBounds:
                mask |= plan.row_owner[rows] == i
        return mask

    @staticmethod
    def _owners(plan: _Plan, rows: np.ndarray) -> str:
        owners = dict.fromkeys(int(i) for i in plan.row_owner[rows])
        return ", ".join(plan.names[i] for i in owners)

    @staticmethod
    def _nonfinite_terms(plan: _Plan) -> str:
        bad: list[str] = []
        for i, sp in enumerate(plan.specs):
            if sp[0] == _OBJ:
                s, e = sp[4], sp[5]
                ok = np.isfinite(plan.J[s:e]).all() and np.isfinite(plan.x[s:e]).all()
            elif sp[0] == _CON:
                s, e = sp[4], sp[5]
                ok = (
                    np.isfinite(plan.C[s:e]).all()
                    and not np.isnan(plan.l[s:e]).any()
                    and not np.isnan(plan.u[s:e]).any()
                )
            else:
                continue
            if not ok:
                bad.append(plan.names[i])
        return ", ".join(bad) or "?"
