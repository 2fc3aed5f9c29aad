r"""The cascade of the QP mode: levels, null-space locks, lexicographic relaxation, fallbacks.

:class:`Cascade` solves one QP per priority level over the plan buffers
(:mod:`taskqp.solvers.qp_plan`) with a back-end of :mod:`taskqp.solvers.qp_backends`,
and returns the cycle's :class:`~taskqp.terms.SolveResult`.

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
level by level, ``Z_{k+1} = Z_k · null(A_k Z_k)`` from an SVD, see "Rank"
below), every feasible point is ``q̇ = q̇*_{k−1} + Z_k z`` and level k is the
QP in ``z`` (size n − rank) ::

    min_z  ½ zᵀ (Z_kᵀ A_kᵀ A_k Z_k + d I) z + zᵀ Z_kᵀ (A_kᵀ (A_k q̇*_{k−1} − b_k) + d q̇*_{k−1})
    s.t.   l − C q̇*_{k−1} ≤ C Z_k z ≤ u − C q̇*_{k−1}       (all hard rows of levels ≤ k)

(``Z_kᵀ Z_k = I`` turns ``d ‖q̇*_{k−1} + Z_k z‖²`` into ``d‖z‖²`` plus a
linear term). Eliminating the locks keeps each QP small, free of equality
rows and of rank-deficient lock rows (which active-set back-ends reject), and
makes the locks hold exactly rather than to the solver tolerance. Level 0 has
``Z_0 = I``, ``q̇*_{−1} = 0``: with a single level the problem is one QP, and
with nothing but one objective it is the damped least-squares velocity of
Eq. 3.5, ``q̇ = (JᵀJ + λ²I)⁻¹Jᵀẋ = Jᵀ(JJᵀ + λ²I)⁻¹ẋ = J̃ẋ``.

Rank
----
The SVD is LAPACK's ``dgesdd`` (what ``np.linalg.svd`` calls) on ``A_k Z_k``.
Its singular values at or below ``rank_tol · max(σ_max(A_k Z_k), ‖A_k‖_F/√m_k)``
count as zero (m_k rows). For the first lock (``Z = I``) that is
``rank_tol · σ_max(A_0)``, since ``‖A‖_F/√m ≤ σ_max(A)``. Below it, the floor
``‖A_k‖_F/√m_k`` (a lower bound on σ_max(A_k)) judges the rank against the
scale of the level's own rows. A level whose rows lie in the row space of the
levels above has ``A_k Z_k`` of rounding size (≈ 1e-16 ‖A_k‖); measured against
its own σ_max it would count as rank ≥ 1 and lock a direction of rounding
noise, silently taking that freedom from every level below (the tests in
``tests/solvers/test_qp_cascade_levels.py`` check this against an independent
solve). With one direction left (``n_z = 1``, a 7-DOF arm below a 6-D task)
the singular value is the column's norm and no SVD runs.

One product per level
---------------------
Each level's block of the plan holds ``[A b; √d I 0]`` (``qp_plan.Level``).
With ``P = [Z −q̇*; 0 1]`` ((n + 1) × (n_z + 1)) and ``B`` that block times
``P`` (``[[A Z, b − A q̇*], [√d Z, −√d q̇*]]``), one product ``N = BᵀB`` gives
``H = ZᵀAᵀA Z + d ZᵀZ`` (= the H above), the right-hand side ``−g = (A Z)ᵀ(b −
A q̇*) − d Zᵀq̇*`` and, in its last row, a probe that is NaN/inf when anything in
A or b is (0·NaN = NaN); ``B``'s top-left block is ``A Z`` for the SVD. For the
first level ``P = I`` and ``N`` is the block's product with itself. An infinite entry
makes that NaN through ``0·inf`` or ``inf − inf`` in the products, which numpy reports as
a ``RuntimeWarning`` ("invalid value encountered"); the cycle ends in the safe stop all the
same (checking the rows' finiteness first would cost every cycle a pass over them).

A level below the locks first tries its least-squares step ``q̇ = q̇* + Z z*``
checked in q̇ against the rows as given (``qp_shortcut.lifted_minimiser``),
while every level above was solved by such a minimiser (``_Run.exact``): the
rows in z (``C Z``, ``l − C q̇*``, widened as described at ``_rows``) are formed
only when that check declines.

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
   level above; ``"fallback:dropped_level"``). A level with no hard rows of its
   own cannot be infeasible (the rows above admit their answer): when the
   back-end fails on it, it is retried afresh (a new proxsuite object), then
   solved by an exact active-set back-end (daqp), reported in ``info["rescued"]``;
   only if that fails too is it dropped;
2. level 0 cannot be solved at all, or an input is NaN/inf → safe stop
   ``q̇ = 0`` clipped into the joint-limit box (``"fallback:safe_stop"``);
3. ``time_budget_us``: a level below the first is started only when the time
   spent so far plus the level's predicted cost fits the budget; the levels
   that do not fit are skipped (``"fallback:time_budget"``). A level's predicted
   cost is the largest it took lately (each cycle's figure, or 0.9 × the last
   prediction if that is larger: a one-off spike fades); a level never timed is
   predicted at the dearest level timed so far. So the wall time of a solve stays
   within ``max(budget, level 0's time)`` plus the levels' jitter (level 0 always
   runs: a command is needed).

Finally q̇ is clipped into every identity joint-limit box (``C is None``):
those bounds stop a joint exactly at its limit within one cycle and the clip
removes the solver's tolerance-sized violations, so joint limits hold to
rounding. q̇ is always finite.

The one-level path
------------------
A one-level plan on proxsuite (the common case) goes through
:meth:`Cascade.single`: the same QP assembled into the plan's own buffers with
one product ``[A | b]ᵀ[A | b]``; anything off the plain path (NaN/inf, crossed
bounds, a failed solve, a relaxed level) is handed to :meth:`Cascade.run`,
which does not repeat a solve that just failed. Per cycle the numpy work is a
few stacked products per level; no Python loop runs over joints.

What the one-level path keeps per plan (``_Kept``), each bit for bit the general
code's result (``tests/solvers/test_qp_fastpath.py``): the condition test reads H's
diagonal through a kept view, the held step's LAPACK calls overwrite arrays of their
own (the f2py wrappers then copy nothing), a held-rows
answer is clipped into the joint-limit boxes only when a box row is held (every
other row met its bounds exactly, so the clip would leave q̇ as it is), and the
cycle's ``info`` dict is made only when someone reads it
(:class:`~taskqp.terms.SolveResult` keeps the cycle's values until then).

With numba (the ``fast`` extra) the Gram product and the shortcuts of the one-level
path run in one compiled call (:mod:`taskqp.solvers.qp_kernels`, on the plan's float
arena and an int arena kept beside it): the same routes, held rows and acceptance
tests, q̇ equal to rounding; a refined W stays in the int arena as the next cycle's
guess. Without numba, or with ``TASKQP_NUMBA=0``, the numpy code above serves and
defines it (``tests/solvers/test_qp_kernels.py`` compares the two; ``Cascade._kern =
None`` forces the numpy path).

The multi-level path has its kernel too (:func:`~taskqp.solvers.qp_kernels.cascade_shortcut`,
:meth:`Cascade._run_compiled`): on at most ``CASCADE_MAX_NV`` joints (its dense loops lose
to numpy's BLAS products beyond), when no level is sticky, no time budget is set and the
cycle was not handed over by a failed one-level solve, :meth:`Cascade.run` first tries the
whole cascade in one call — per level the product ``N = BᵀB``, the Cholesky solve, the
lifted step or the shortcuts over the rows in z, and the lock ``Z ← Z · null(A Z)`` with the
rank rule above (the column's norm for one direction; a Householder complement when a
Cholesky factor certifies every singular value far above the threshold, else ``dgesdd``),
then the box clip of :meth:`_finish`. Each level's guess is loaded for the key ``(k, n_z,
rows)`` the level had last cycle. The kernel answers only when every level takes a
shortcut; anything else — NaN/inf, crossed bounds, a level the shortcuts decline, a
singular value within ``qp_kernels.RANK_TIE`` of the threshold, no freedom left with levels
to go, another ``n_z`` than its guess was loaded for — returns a reason and the numpy pass
below runs the cycle from the start, as it did before (``tests/solvers/
test_qp_cascade_kernels.py``). When the level the shortcuts decline is below the first
(rows of its own start to bind), the numpy pass starts at that level instead
(:meth:`Cascade._resume`): the levels above keep the kernel's answers (the routes the numpy
pass takes there) and their books, and their locks are computed by the numpy pass's own
products and SVD, so the declined level's QP is the one the numpy pass poses, in the same
coordinates (its keys and warm starts). The statuses, info, counters and guesses are the
numpy path's; q̇ agrees to rounding where the kernel answers, to the back-end's tolerance
where a back-end ran.
"""

from __future__ import annotations

import math
import time
from collections.abc import Set
from operator import le
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack

from taskqp.solvers.qp_backends import Arr, Backend, Key, QPCall, make_backend
from taskqp.solvers.qp_kernels import (
    CASCADE_KEY,
    CASCADE_LEVEL,
    CASCADE_NO_FREEDOM,
    INHERIT_MARGIN,
    ROUTE_FREE,
    ROUTE_GUESS,
    ROUTE_LIFTED,
    ROUTE_NONE,
    ROUTE_REFINED,
    QPKernels,
    arena_views,
    cascade_codes,
    cascade_float_size,
    cascade_int_arena,
    cascade_levels,
    cascade_reached,
    cascade_refined,
    cascade_views,
    codes_of,
    held_codes,
    int_arena,
    kernels,
    load_guess,
    load_level_guess,
)
from taskqp.solvers.qp_plan import IdentitySlot, Level, Plan
from taskqp.solvers.qp_shortcut import (
    REFINE_STEPS,
    ActiveSet,
    carried,
    factored_shortcut,
    guess_active_set,
    kept_minimiser,
    lifted_minimiser,
    shortcut,
)
from taskqp.terms import SolveResult

_I64 = np.dtype(np.int64)

__all__ = ["Cascade"]

# Rows of the levels above, seen from a lower level, admit the level above's answer with
# this margin (rad/s or m/s; far below every back-end's tolerance): at a degenerate vertex
# (more active rows than free variables) an exact active-set solver such as quadprog
# otherwise declares the level infeasible, or not, by the last bits of the data.
# (1e-10, defined beside the compiled kernel that repeats _rows.)
_INHERIT_MARGIN = INHERIT_MARGIN
_SLACK_REG = 1e-9  # weight of ½‖q̇‖² in the slack step (keeps it strictly convex)
_NO_LEVELS: frozenset[int] = frozenset()
_min, _sum = np.minimum.reduce, np.add.reduce  # without ndarray.min/sum's Python wrapper

_gesdd = lapack.dgesdd  # the SVD np.linalg.svd calls, without its Python wrapper
#: the most joints the compiled multi-level pass takes (:meth:`Cascade.run`): its dense
#: loops (the products in Z-coordinates, the locks) beat numpy's BLAS calls on small chains
#: and lose to them on long ones (``taskqp bench --only dof``)
CASCADE_MAX_NV = 30
#: the most cycles the compiled multi-level pass waits before it is tried again after
#: finding no freedom left for a level (:class:`_KeptLevels`: 1, 3, 7, ... cycles while it
#: keeps finding none)
_MAX_BACKOFF = 63
_FEW_ROWS = 48  # up to this many rows, a pass over floats beats numpy's calls (_screen)


def _slack_key(key: Key, lev: Level) -> Key:
    """The key of level ``key``'s slack QP: its own size, ``(n_z + m_new, n_in)``.

    (Keyed by the level's key alone, a new plan with the same ``(level, n_z,
    n_in)`` but another split of old and new rows met a slack QP of the wrong size.)
    """
    return ("slack", key[0], key[1] + lev.m1 - lev.n0, key[2])


class _Slack(NamedTuple):
    """What the slack step of a level gives: ``z`` None when it failed."""

    z: np.ndarray | None
    msg: str
    iters: int
    nrel: int  # rows relaxed


class _Kept:
    """What the one-level path keeps for one plan: ``diag`` a view of H's diagonal in the
    plan's ``M`` (qp_shortcut.kept_minimiser); ``box_rows`` the rows of the joint-limit
    boxes."""

    __slots__ = ("box_rows", "diag", "iw", "loaded", "m", "plan", "x")

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self.diag = plan.AtA.diagonal()
        starts = [slot.start for slot in plan.slots
                  if isinstance(slot, IdentitySlot) and slot.joint_limits]
        self.box_rows = frozenset(i for s in starts for i in range(s, s + plan.nv))
        # the compiled kernel's (qp_kernels.single_shortcut): its int arena, the guess whose
        # codes it holds (``loaded``), the answer's view in the plan's arena
        self.m = m = plan.l.shape[0]
        mo = plan.Jxd.shape[0]
        self.iw = int_arena(plan.nv, mo, m, not plan.c_const, REFINE_STEPS, starts)
        self.loaded: ActiveSet | None = None
        self.x = arena_views(plan.arena, plan.nv, mo, m)[4]


class _KeptLevels:
    """What the compiled cascade (:meth:`Cascade._run_compiled`) keeps for one plan: the
    kernel's int arena ``iw`` and float arena ``g`` (qp_kernels.cascade_shortcut), the
    per-level block ``lev`` of ``iw``, the guess each level's codes hold (``loaded``), the
    answer's view ``q`` and that of the kernel's q̇* ``qd`` (after a decline: the last level
    it answered); after the kernel found no freedom left for a level, ``skip``:
    cycles left before it is tried again, ``backoff``: the wait after the next such decline
    (doubled each time; both 0 after an answer)."""

    __slots__ = ("backoff", "g", "iw", "keys", "lev", "loaded", "plan", "q", "qd", "skip")

    def __init__(self, plan: Plan, rank_tol: float) -> None:
        self.plan = plan
        n, last = plan.nv, len(plan.levels) - 1
        mo, m = plan.Jxd.shape[0], plan.l.shape[0]
        starts = [slot.start for slot in plan.slots
                  if isinstance(slot, IdentitySlot) and slot.joint_limits]
        self.iw = cascade_int_arena(n, mo, m, not plan.c_const, REFINE_STEPS, starts, [
            (lev.o0, lev.o1, lev.n0, lev.m1, k < last) for k, lev in enumerate(plan.levels)])
        self.lev = cascade_levels(self.iw)
        self.loaded: list[ActiveSet | None] = [None] * len(plan.levels)
        self.g = np.zeros(cascade_float_size(n, mo, m))
        self.g[0] = rank_tol
        self.q, self.qd = cascade_views(self.g, n)
        self.keys: list[Key] = []
        self.skip = self.backoff = 0
        self.rekey()

    def rekey(self) -> None:
        """Each level's key ``(k, n_z, rows)`` for the freedom its guess is loaded for."""
        self.keys = [(k, nz, lev.m1) for k, (nz, lev) in
                     enumerate(zip(self.lev[:, 5].tolist(), self.plan.levels, strict=True))]


class _Run:
    """The state of one pass down the levels (:meth:`Cascade.run`)."""

    __slots__ = (
        "Z",
        "crossed",
        "details",
        "exact",
        "iters",
        "lo",
        "nz",
        "qd",
        "reasons",
        "relaxed_rows",
        "rescued",
        "solved",
        "stop",
        "up",
    )

    def __init__(self, plan: Plan, nv: int, failed: int | None) -> None:
        self.qd = np.zeros(nv)  # q̇*_{k−1}
        self.Z: np.ndarray | None = None  # null-space basis of the locks (None: identity)
        self.nz = nv  # columns of Z: the freedom left
        self.lo, self.up = plan.l, plan.u  # replaced by copies when a level is relaxed
        self.iters = 0 if failed is None else failed
        self.solved = 0
        self.relaxed_rows = 0
        self.reasons: list[str] = []
        self.details: list[str] = []
        self.rescued: list[str] = []  # levels the exact back-end solved for a failed one
        self.crossed: Set[int] = _NO_LEVELS  # levels with rows lower > upper
        self.stop: str | None = None  # why the cascade ends in a safe stop
        #: every level so far was solved by a minimiser that meets its rows as given (not
        #: within a tolerance, not relaxed): a lower level may check its step in q̇
        self.exact = True

    def note(self, reason: str, detail: str) -> None:
        self.reasons.append(reason)
        self.details.append(detail)


class Cascade:
    """The strict-priority cascade over a plan (module docstring).

    ``d`` is the damping ``max(λ², ε)``; ``relax_tol`` the slack step's τ.
    ``sticky`` holds the levels relaxed in the last cycle, which go straight
    to the slack step.
    """

    __slots__ = ("_cost", "_cost_version", "_exact", "_kept", "_kept_levels", "_kern",
                 "active_set_shortcuts",
                 "backend",
                 "budget", "clock", "d", "guesses", "nv", "rank_tol",
                 "relax_tol", "shortcut", "shortcuts", "sticky")

    def __init__(
        self,
        nv: int,
        d: float,
        rank_tol: float,
        relax_tol: float,
        budget: float | None,
        backend: Backend,
        shortcut: bool = True,
    ) -> None:
        self.nv, self.d, self.rank_tol, self.relax_tol = nv, d, rank_tol, relax_tol
        self.shortcut = shortcut  # try the feasible unconstrained minimiser first (qp_shortcut)
        self.shortcuts = 0  # QPs answered by the shortcut
        self.active_set_shortcuts = 0  # ... of which by the active-set guess
        #: the binding rows of each QP's last back-end solution (qp_shortcut), by its key
        #: (level, n_z, rows) — the one-level path's QP is level 0's — with the plan version
        #: with the plan version and the row keys' token (qp_plan.RowKeys) it was found at
        self.guesses: dict[Key, tuple[int, ActiveSet, tuple[Arr | None, ...]]] = {}
        self.budget = budget  # time_budget_us
        self.clock = time.perf_counter_ns  # ns; tests inject a fake clock here
        self._cost: list[float] = []  # predicted ns of each level of the current plan
        self._cost_version = -1
        self._exact: Backend | None = None  # the rescue back-end (_exact_qp)
        self._kept: _Kept | None = None  # the one-level path's buffers of the last plan
        self._kept_levels: _KeptLevels | None = None  # the compiled cascade's, likewise
        self.backend = backend
        self.sticky: set[int] = set()
        #: the compiled one-level kernel (qp_kernels; None: the numpy path, which defines it)
        self._kern: QPKernels | None = kernels()

    # ------------------------------------------------------- one-level path
    def single(self, plan: Plan, t0: int, qp: QPCall) -> SolveResult:
        """One level on proxsuite, nothing relaxed: the cascade's level 0, lean.

        The same QP as :meth:`run` for a one-level plan (``H = AᵀA + dI``,
        ``g = −Aᵀb``, every hard row), assembled into the plan's buffers by one
        product (the damping rows below ``[A | b]``, :class:`~taskqp.solvers.qp_plan.Plan`);
        the exact shortcut (:mod:`taskqp.solvers.qp_shortcut`) first. Anything
        off the plain path — NaN/inf, crossed bounds, a failed solve — is handed
        to :meth:`run`, which reports it (a failed solve is not repeated).
        """
        lo, up, C = plan.l, plan.u, plan.C
        if plan.damp != self.d:  # the damping rows [√d I | 0] below [A | b], once
            plan.write_damping(self.d)
        key = plan.key0
        if plan.vacated:
            self.backend.clear_duals((key, _slack_key(key, plan.levels[0])), plan.vacated)
        kern = self._kern if self.shortcut else None
        if kern is not None:  # the Gram product and the shortcuts in one compiled call
            # (qp_kernels.single_shortcut, the same routes; plan.M written either way)
            kept, guess = self.single_guess(plan)
            route, k = kern.single_shortcut(plan.arena, kept.iw)
            done = self.single_answer(route, k, kept, guess, t0)
            if done is not None:
                return done
        else:
            # the Gram product into the kept buffer: ndarray.dot is np.dot's C function
            # without its Python dispatcher (np.dot: ~1.6k instructions more) nor matmul's
            # gufunc dispatch
            plan.JxT.dot(plan.Jxd, plan.M)
        # the exact shortcut first (qp_shortcut): it declines NaN/inf in H, g and the
        # bounds, and crossed bounds (no point meets them); C must be finite for it
        if kern is None and self.shortcut and (plan.c_const or math.isfinite(_sum(C, None))):
            kept = self._kept if self._kept is not None and self._kept.plan is plan else \
                self._keep(plan)
            found = kept_minimiser(plan.AtA, kept.diag, plan.neg_g, self.d)
            if found is not None:
                # the rows that bound last cycle held, else the unconstrained minimiser
                guess = self._guess(key, plan)
                z, held = factored_shortcut(found[0], found[1], found[2],
                                            None if plan.c_eye else C, lo, up, guess)
                if z is not None:
                    self._count(key, plan, guess, held)
                    if held is None:  # no row binds (no box clip needed either)
                        self.guesses.pop(key, None)
                    elif not kept.box_rows.isdisjoint(held.row_list):
                        # held box rows: at the bound, not 1e-16 past (every other row
                        # met its bounds exactly: the clip leaves it as it is)
                        for bl, bu in plan.boxes:
                            np.maximum(z, bl, out=z)
                            np.minimum(z, bu, out=z)
                    return SolveResult(z, "ok", None, (
                        _info, self.backend, 1, 1, 0, 0, t0, self.clock(), self.backend.rebuilds))
        if lo.shape[0]:
            width = plan.width
            np.subtract(up, lo, out=width)
            if not _min(width) >= 0.0:  # NaN or crossed bounds
                return self.run(plan, t0, qp)
            if not (plan.c_const or math.isfinite(_sum(C, None))):
                return self.run(plan, t0, qp)
        if not math.isfinite(_sum(plan.M_last)):  # NaN/inf anywhere in A or b (0·NaN = NaN)
            return self.run(plan, t0, qp)
        H = plan.H  # the back-end gets a contiguous copy
        H[...] = plan.AtA
        z, iters = qp(key, H, -plan.neg_g, C, lo, up, not plan.c_const, plan.version, None)
        if z is None or not math.isfinite(_sum(z)):
            self.guesses.pop(key, None)
            return self.run(plan, t0, qp, failed=iters)
        for bl, bu in plan.boxes:
            np.maximum(z, bl, out=z)
            np.minimum(z, bu, out=z)
        self._remember(key, plan, None if plan.c_eye else C, z, lo, up)
        return SolveResult(z, "ok", None, (_info, self.backend, 1, 1, iters, 0, t0, self.clock(),
                                             self.backend.rebuilds))

    def single_guess(self, plan: Plan) -> tuple[_Kept, ActiveSet | None]:
        """The one-level path's kept buffers for ``plan`` and the guess, its codes loaded
        into their int arena (what the compiled kernel reads: :meth:`single`, and a
        replayed cycle's one call, :mod:`taskqp.replay`)."""
        kept = self._kept if self._kept is not None and self._kept.plan is plan else \
            self._keep(plan)
        guess = self._guess(plan.key0, plan)
        if guess is not kept.loaded:  # (a refined W the kernel put there itself)
            codes = None
            if guess is not None and guess.m == kept.m:
                codes = guess.codes
                if codes is None:
                    codes = guess.codes = codes_of(guess.rows, guess.upper, guess.free_sign)
            load_guess(kept.iw, codes)
            kept.loaded = guess
        return kept, guess

    def single_answer(self, route: int, k: int, kept: _Kept, guess: ActiveSet | None,
                      t0: int) -> SolveResult | None:
        """The answer of the compiled kernel's ``route`` (k rows held) after
        :meth:`single_guess`, booked; None when no shortcut answered (the back-end)."""
        if route < ROUTE_FREE or route == ROUTE_NONE:
            return None
        plan = kept.plan
        key = plan.key0
        z = kept.x.copy()
        held = None
        if route == ROUTE_GUESS:
            held = guess
        elif route == ROUTE_REFINED:
            held = ActiveSet.of_codes(held_codes(kept.iw, k), kept.m)
        kept.loaded = held  # (the kernel cleared its guess after the free minimiser)
        self._count(key, plan, guess, held)
        if held is None:
            self.guesses.pop(key, None)
        return SolveResult(z, "ok", None, (
            _info, self.backend, 1, 1, 0, 0, t0, self.clock(), self.backend.rebuilds))

    def _keep(self, plan: Plan) -> _Kept:
        """The one-level path's kept buffers for ``plan`` (made once per plan)."""
        kept = self._kept = _Kept(plan)
        return kept

    def _count(self, key: Key, plan: Plan, guess: ActiveSet | None,
               held: ActiveSet | None) -> None:
        """Book a QP answered by a shortcut: ``held`` the rows held at their bounds (None:
        the unconstrained minimiser); a refinement of ``guess`` is the next cycle's guess."""
        self.shortcuts += 1
        if held is not None:
            self.active_set_shortcuts += 1
            if held is not guess:
                self.guesses[key] = (plan.version, held, plan.row_keys.token)

    def _guess(self, key: Key, plan: Plan) -> ActiveSet | None:
        """The rows that bound at this QP's last solution, if it was this plan's; moved
        where their keys went when the rows moved since (qp_shortcut.carried)."""
        kept = self.guesses.get(key)
        if kept is None or kept[0] != plan.version:
            return None
        ids = plan.row_keys
        if kept[2] is ids.token:
            return kept[1]
        moves = ids.moves(kept[2])
        guess = self._carried(kept[1], moves) if moves else kept[1]
        if guess is None:
            del self.guesses[key]
        else:
            self.guesses[key] = (plan.version, guess, ids.token)
        return guess

    def _carried(self, guess: ActiveSet, moves: list[tuple[int, int, Arr, Arr]]
                 ) -> ActiveSet | None:
        """qp_shortcut.carried; for one block of int64 keys and a guess kept as codes, by
        the compiled :func:`~taskqp.solvers.qp_kernels.carry_codes` (the same set)."""
        kern, codes = self._kern, guess.codes
        if kern is not None and codes is not None and len(moves) == 1:
            start, k, old, new = moves[0]
            if old.dtype == _I64 and new.dtype == _I64 and codes.dtype == _I64:
                out = np.empty(codes.shape[0], dtype=np.int64)
                n = kern.carry_codes(codes, start, old, new, k, out)
                return ActiveSet.of_codes(out[:n], guess.m) if n else None
        return carried(guess, moves)

    def _remember(self, key: Key, plan: Plan, C: Arr | None, z: Arr, lo: Arr, up: Arr) -> None:
        """After a back-end solve: the next cycle first tries the rows that bind at ``z``."""
        if not self.shortcut:
            return
        found = guess_active_set(C, z, lo, up)
        if found is None:
            self.guesses.pop(key, None)
        else:
            self.guesses[key] = (plan.version, found, plan.row_keys.token)

    # --------------------------------------------------------------- levels
    def run(self, plan: Plan, t0: int, qp: QPCall, failed: int | None = None) -> SolveResult:
        """Every level in turn (module docstring). ``failed``: level 0's QP was just
        tried by :meth:`single` and failed after that many iterations."""
        if plan.damp != self.d:  # the damping rows [√d I | 0] of every level, once
            plan.write_damping(self.d)
        kern = self._kern
        if (kern is not None and failed is None and self.shortcut and not self.sticky
                and self.budget is None and self.nv <= CASCADE_MAX_NV):
            done = self._run_compiled(kern, plan, t0, qp)
            if done is not None:
                return done
        r = _Run(plan, self.nv, failed)
        why = self._screen(plan, r)
        if why is not None:
            return self.safe_stop(plan, t0, why, r.iters)
        return self._descend(plan, t0, qp, failed, r, 0)

    def _descend(self, plan: Plan, t0: int, qp: QPCall, failed: int | None, r: _Run,
                 first: int) -> SolveResult:
        """The levels from ``first`` down (those above it booked in ``r``), and the result."""
        budget = self.budget
        levels = plan.levels
        last = len(levels) - 1
        clock = self.clock
        cost = self._level_costs(plan)
        for k in range(first, last + 1):
            lev = levels[k]
            start = clock()
            if k and budget is not None:
                predicted = cost[k] if cost[k] > 0.0 else max(cost)
                if (start - t0 + predicted) * 1e-3 > budget:
                    r.note("time_budget", f"levels {k}..{last} skipped (budget {budget:g} us, "
                           f"{(start - t0) * 1e-3:.0f} us spent, level {k} predicted "
                           f"{predicted * 1e-3:.0f} us)")
                    break
            if r.nz == 0:  # no freedom left: only check the new rows
                self._check_only(k, lev, plan, r)
                continue
            solved = self._solve_level(k, lev, plan, r, qp, failed, k < last)
            cost[k] = max(float(clock() - start), 0.9 * cost[k])
            if not solved:
                if r.stop is not None:
                    return self.safe_stop(plan, t0, r.stop, r.iters)
                break  # this level and all below dropped
        return self._finish(plan, t0, r)

    def _run_compiled(self, kern: QPKernels, plan: Plan, t0: int, qp: QPCall
                      ) -> SolveResult | None:
        """:meth:`run` in one call of the compiled cascade
        (:func:`~taskqp.solvers.qp_kernels.cascade_shortcut`) when every level is answered
        by a shortcut, with the same routes, guesses and books; when a level below the
        first is the one the shortcuts decline, the numpy pass from that level on
        (:meth:`_resume`); None for the numpy pass from the start (anything else: level 0
        declined, NaN/inf, crossed bounds, a rank decision at its threshold, a freedom
        unlike the one the guesses were loaded for)."""
        kept = self._kept_levels
        if kept is None or kept.plan is not plan:
            kept = self._kept_levels = _KeptLevels(plan, self.rank_tol)
        if kept.skip:  # it declined lately: the numpy pass, without the kernel's try first
            kept.skip -= 1
            return None
        lev, iw, loaded, keys = kept.lev, kept.iw, kept.loaded, kept.keys
        levels = plan.levels
        guesses: list[ActiveSet | None] = []
        for k, key in enumerate(keys):
            guess = self._guess(key, plan)
            if guess is not loaded[k]:
                codes = None
                if guess is not None:
                    codes = guess.codes
                    if codes is None:
                        codes = guess.codes = codes_of(guess.rows, guess.upper, guess.free_sign)
                load_level_guess(iw, k, codes)
                loaded[k] = guess
            guesses.append(guess)
        status = kern.cascade_shortcut(plan.arena, kept.g, iw)
        if status:
            if status == CASCADE_LEVEL:
                first = cascade_reached(iw)  # the level the shortcuts declined
                if first:
                    return self._resume(kept, plan, t0, qp, first, guesses)
            elif status == CASCADE_KEY:  # the freedom each level reached: its next key
                lev[:, 5] = np.where(lev[:, 9] >= 0, lev[:, 9], lev[:, 5])
                kept.rekey()
            elif status == CASCADE_NO_FREEDOM:  # a level above leaves no freedom: a
                # structure that lasts, whose every cycle would pay for the kernel's try and
                # the numpy pass (the other declines, rows binding that no shortcut answers,
                # come and go within a few cycles: the kernel is tried again at once)
                kept.backoff = min(2 * kept.backoff + 1, _MAX_BACKOFF)
                kept.skip = kept.backoff
            return None
        kept.backoff = 0
        if plan.vacated:
            for key, level in zip(keys, levels, strict=True):
                self.backend.clear_duals((key, _slack_key(key, level)), plan.vacated)
        for k, (route, size) in enumerate(lev[:, 7:9].tolist()):
            guess = guesses[k]
            held = None
            if route == ROUTE_GUESS:
                held = guess
            elif route == ROUTE_REFINED:
                held = ActiveSet.of_codes(cascade_codes(iw, k)[:size].copy(), levels[k].m1)
                loaded[k] = held
            self._count(keys[k], plan, guess, held)
        nl = len(levels)
        return SolveResult(kept.q.copy(), "ok", None, (
            _info, self.backend, nl, nl, 0, 0, t0, self.clock(), self.backend.rebuilds))

    def _resume(self, kept: _KeptLevels, plan: Plan, t0: int, qp: QPCall, first: int,
                guesses: list[ActiveSet | None]) -> SolveResult | None:
        """The numpy pass from level ``first`` on, the kernel having answered the levels
        above it by their shortcuts (the routes the numpy pass takes there): their q̇*
        from the kernel, their locks ``Z ← Z · null(A Z)`` computed as the numpy pass
        computes them (its own products and ``dgesdd``: the same Z, so level ``first``'s
        QP is the numpy pass's in the same coordinates, with the same keys and warm
        starts), their books as the kernel's answer books them. None (the numpy pass from
        the start) if those locks leave another freedom than the kernel's."""
        levels = plan.levels
        lev_iw = kept.lev
        r = _Run(plan, self.nv, None)
        below_lock = []  # whether level k had a lock above it (Z not None)
        for k in range(first):
            level = levels[k]
            below_lock.append(r.Z is not None)
            if level.o1 > level.o0:  # (k < first ≤ last: every level above locks)
                if r.Z is None:
                    B = None
                else:
                    P, PZ, Pq = level.lift(r.nz)
                    PZ[...] = r.Z
                    Pq[...] = 0.0  # (B's block A Z does not depend on it)
                    B = level.Abd @ P
                self._lock_level(r, level, B, r.nz)
        if r.nz != int(lev_iw[first, 9]):  # pragma: no cover - the kernel's tie test
            return None
        r.qd = kept.qd.copy()  # q̇*_{first−1}
        r.solved = first
        exact = True  # (qp_kernels._cascade's: the lifted step keeps it, else the free
        # minimiser of the first level solved)
        keys = kept.keys
        if plan.vacated:
            for k in range(first):
                self.backend.clear_duals((keys[k], _slack_key(keys[k], levels[k])),
                                         plan.vacated)
        for k, (route, size) in enumerate(lev_iw[:first, 7:9].tolist()):
            guess = guesses[k]
            held = None
            if route == ROUTE_GUESS:
                held = guess
            elif route == ROUTE_REFINED:  # (not loaded: the kernel left the old W's codes)
                w = cascade_refined(kept.iw, k)[:size].copy()
                held = ActiveSet(w >> 2, (w & 2) != 0, (w & 1) != 0, levels[k].m1)
                held.codes = w
            if route != ROUTE_LIFTED:
                exact = exact and not below_lock[k] and route == ROUTE_FREE
            self._count(keys[k], plan, guess, held)
        r.exact = exact
        return self._descend(plan, t0, qp, None, r, first)

    def _level_costs(self, plan: Plan) -> list[float]:
        """The predicted cost (ns) of each level of ``plan`` (module docstring, item 3)."""
        if self._cost_version != plan.version or len(self._cost) != len(plan.levels):
            self._cost = [0.0] * len(plan.levels)
            self._cost_version = plan.version
        return self._cost

    def _screen(self, plan: Plan, r: _Run) -> str | None:
        """Why to stop at once (NaN bounds, NaN/inf rows), else None; crossed bounds.

        Objectives are checked per level, through H and g.
        """
        lo, up = plan.l, plan.u
        m = lo.shape[0]
        if m <= _FEW_ROWS and all(map(le, lo.tolist(), up.tolist())):  # no NaN, none crossed
            gap = 0.0
        else:
            gap = float(_min(np.subtract(up, lo, out=plan.width))) if m else 0.0
        if math.isnan(gap) or not (plan.c_const or math.isfinite(_sum(plan.C, None))):
            return f"nonfinite:{plan.nonfinite_terms()}"
        if gap < 0.0:
            r.crossed = self._uncross(plan, r)
        return None

    @staticmethod
    def _uncross(plan: Plan, r: _Run) -> set[int]:
        """Joint-limit rows with lower > upper go to their midpoint; the levels whose
        own rows cross (they go straight to the slack step)."""
        lo, up = plan.l, plan.u
        rows = np.flatnonzero(up < lo)
        box_rows = rows[plan.in_boxes(rows)]
        if box_rows.size:  # joint limits are never relaxed: meet halfway
            mid = 0.5 * (lo[box_rows] + up[box_rows])
            lo[box_rows] = mid
            up[box_rows] = mid
            r.note("inconsistent_bounds", "joint limits lower > upper: " + plan.owners(box_rows))
        return {
            k for k, lev in enumerate(plan.levels) if np.any((rows >= lev.n0) & (rows < lev.m1))
        }

    def _check_only(self, k: int, lev: Level, plan: Plan, r: _Run) -> None:
        """A level with no freedom left: its new rows are only checked."""
        if lev.m1 > lev.n0:
            c = plan.C[lev.n0 : lev.m1] @ r.qd
            v = np.maximum(r.lo[lev.n0 : lev.m1] - c, c - r.up[lev.n0 : lev.m1])
            if float(v.max()) > self.relax_tol:
                r.note("relaxed", f"level {k} ({', '.join(lev.names)}): no freedom left")

    def _solve_level(
        self, k: int, lev: Level, plan: Plan, r: _Run, qp: QPCall, failed: int | None, lock: bool
    ) -> bool:
        """Level k's QP, relaxed if need be; False when the cascade ends here
        (``r.stop`` set: safe stop; else the level and those below are dropped).

        The level's QP in z (module docstring, "One product per level"): ``N = BᵀB``
        with ``B = [A b; √d I 0] P``, ``P = [Z −q̇*; 0 1]``, gives H, the right-hand
        side ``−g`` and, in its last row, a probe of NaN/inf anywhere in A or b
        (0·NaN = NaN). The probe is read before anything but the shortcuts, which
        decline such data themselves: NaN/inf in A reaches H's diagonal, in b the
        right-hand side."""
        Z = r.Z
        if Z is None:  # the first level solved (Z = I, q̇*_{−1} = 0): the QP in q̇, P = I
            nz = self.nv
            N = lev.M
            lev.AbdT.dot(lev.Abd, N)  # (as in single)
            B = None
            H, rhs = lev.K, lev.c
        else:
            nz = r.nz
            P, PZ, Pq = lev.lift(nz)
            PZ[...] = Z
            np.negative(r.qd, out=Pq)
            B = lev.Abd @ P  # [[A Z, b − A q̇*], [√d Z, −√d q̇*]]
            N = B.T @ B
            H, rhs = N[:nz, :nz], N[:nz, nz]
        key = (k, nz, lev.m1)
        z = None
        exact = False  # solved by a minimiser checked against the rows as given
        g = None
        if k not in self.sticky and k not in r.crossed and (k or failed is None):
            if plan.vacated:
                self.backend.clear_duals((key, _slack_key(key, lev)), plan.vacated)
            guess = self._guess(key, plan) if self.shortcut else None
            tried = False  # the unconstrained minimiser was tried over the level's rows
            if self.shortcut and guess is None and r.exact:
                # the (least-squares step in the null space as a) minimiser meeting the rows
                # as given, checked in q̇ (qp_shortcut)
                held = None
                if Z is None:
                    q, held = shortcut(H, rhs, lev.Cs, lev.l, lev.u, self.d)
                    tried = True  # (r.exact: the rows are the plan's, unrelaxed)
                else:
                    q = lifted_minimiser(H, rhs, self.d, r.qd, Z, lev.Cs, lev.l, lev.u)
                if q is not None:
                    self._count(key, plan, None, held)  # held: a refinement from W = ∅
                    return self._done(r, q, held is None, lock, lev, B, nz)
            if not math.isfinite(_sum(N[nz])):
                return self._nonfinite(plan, r)
            Cz, lz, uz, c_changed = self._rows(lev, plan, r)
            Cs = lev.Cs if Z is None else Cz  # (None: identity rows, for the shortcuts)
            if self.shortcut and not tried:  # the step in the null space, if no row binds
                z, held = shortcut(H, rhs, Cs, lz, uz, self.d, guess)
                if z is not None:
                    self._count(key, plan, guess, held)
                    exact = Z is None and held is None  # rows of the first level: as given
            if z is None:
                H, g = np.array(H), np.negative(rhs)  # the back-end gets contiguous copies
                z, it = qp(key, H, g, Cz, lz, uz, c_changed, plan.version, None)
                r.iters += it
                if z is None:
                    self.guesses.pop(key, None)
                else:
                    self._remember(key, plan, Cs, z, lz, uz)
        if z is None:  # infeasible (or failed): lexicographic relaxation of its new rows
            if g is None:
                if not math.isfinite(_sum(N[nz])):
                    return self._nonfinite(plan, r)
                H, g = np.array(H), np.negative(rhs)
            if r.lo is plan.l:
                r.lo, r.up = plan.l.copy(), plan.u.copy()
            c_changed = Z is not None or not plan.c_const
            z = self._settle(k, plan, r, self._relax(lev, plan, r, qp, key, H, g, c_changed))
            if z is None:
                return False
        return self._done(r, z if Z is None else r.qd + Z @ z, exact, lock, lev, B, nz)

    @staticmethod
    def _nonfinite(plan: Plan, r: _Run) -> bool:
        """NaN/inf in the level's objective rows: the cascade ends in a safe stop."""
        r.stop = f"nonfinite:{plan.nonfinite_terms()}"
        return False

    def _done(self, r: _Run, qd: Arr, exact: bool, lock: bool, lev: Level, B: Arr | None,
              nz: int) -> bool:
        """Book a solved level: ``q̇*``, and its lock for the levels below."""
        r.qd = qd
        r.exact = r.exact and exact
        r.solved += 1
        if lock and lev.o1 > lev.o0:  # lock this level for the ones below
            self._lock_level(r, lev, B, nz)
        return True

    def _lock_level(self, r: _Run, lev: Level, B: Arr | None, nz: int) -> None:
        """Lock level ``lev`` (objective rows, ``B`` its block times ``P``: None for Z = I)."""
        if B is None:
            self._lock(r, lev.A, 0.0)
        else:  # A Z, and the scale of A's rows (a lower bound on σ_max(A))
            A = lev.A
            self._lock(r, B[: lev.o1 - lev.o0, :nz], math.sqrt(_sum(A * A, None) / A.shape[0]))

    @staticmethod
    def _rows(lev: Level, plan: Plan, r: _Run) -> tuple[Arr, Arr, Arr, bool]:
        """The level's hard rows in its variable z: ``(C Z, l − C q̇*, u − C q̇*, C changed)``
        (for the first level solved, the rows ``[0, m1)`` as they are)."""
        Z, m1 = r.Z, lev.m1
        if Z is None:
            if r.lo is plan.l:
                return lev.C, lev.l, lev.u, not plan.c_const
            return lev.C, r.lo[:m1], r.up[:m1], not plan.c_const
        Ck = lev.C
        cq = Ck @ r.qd
        lz = r.lo[:m1] - cq
        uz = r.up[:m1] - cq
        # The rows of the levels above hold at qd to the solver's tolerance, not
        # exactly: on another CPU (FMA, BLAS kernel) qd may sit 1e-13 outside an
        # active bound, and an exact active-set back-end (quadprog) then declares
        # this level infeasible at z = 0. The level's feasible set must contain
        # the answer of the level above, so those rows are widened to admit z = 0.
        n0 = lev.n0
        np.minimum(lz[:n0], -_INHERIT_MARGIN, out=lz[:n0])
        np.maximum(uz[:n0], _INHERIT_MARGIN, out=uz[:n0])
        return Ck @ Z, lz, uz, True

    def _lock(self, r: _Run, AZ: np.ndarray, scale: float) -> None:
        """``Z ← Z · null(A_k Z)``: singular values of ``A_k Z`` at or below ``rank_tol ·
        max(σ_max(A_k Z), scale)`` are zero, ``scale`` = ‖A_k‖_F / √m_k ≤ σ_max(A_k) (0 for
        the first lock, Z = I; module docstring, "Rank")."""
        if AZ.shape[1] == 1:  # one direction left: its singular value is the column's norm
            col = AZ[:, 0].tolist()
            sigma = math.sqrt(math.fsum(v * v for v in col))
            if sigma > 0.0 and self.rank_tol * max(sigma, scale) < sigma:
                r.Z = np.zeros((self.nv, 0))  # the level takes it
                r.nz = 0
            return  # (else the level cannot move it: Z unchanged)
        _, S, Vt, info = _gesdd(AZ, compute_uv=1, full_matrices=1)
        if info:  # pragma: no cover - LAPACK's divide and conquer did not converge
            _, S, Vt = np.linalg.svd(AZ, full_matrices=True)
        s = S.tolist()
        rank = 0
        if s and s[0] > 0.0:
            tol = self.rank_tol * max(s[0], scale)
            rank = len([v for v in s if tol < v])
        N = Vt[rank:].T
        r.Z = N if r.Z is None else r.Z @ N
        r.nz = r.Z.shape[1]

    def _finish(self, plan: Plan, t0: int, r: _Run) -> SolveResult:
        qd = r.qd
        if not math.isfinite(sum(qd.tolist())):
            return self.safe_stop(plan, t0, "nonfinite solution", r.iters)
        if not r.exact:  # (a minimiser that met every row met the boxes: nothing to clip)
            for bl, bu in plan.boxes:
                qd = np.minimum(np.maximum(qd, bl), bu)
        status = "ok" if not r.reasons else "fallback:" + "+".join(dict.fromkeys(r.reasons))
        info = self.info(t0, len(plan.levels), r.solved, r.iters, r.relaxed_rows)
        if r.details:
            info["fallback"] = "; ".join(r.details)
        if r.rescued:
            info["rescued"] = "; ".join(r.rescued)
        return SolveResult(qd, status, info)

    # ----------------------------------------------------------- relaxation
    def _settle(self, k: int, plan: Plan, r: _Run, rel: _Slack) -> np.ndarray | None:
        """Book level k's slack step; its z, or None when the level cannot be solved
        (``r.stop`` set for level 0)."""
        r.iters += rel.iters
        if rel.z is None:
            if k == 0:
                r.stop = f"level 0 ({rel.msg})"
            else:
                r.note("dropped_level", f"levels {k}..{len(plan.levels) - 1} dropped: {rel.msg}")
            return None
        if rel.nrel:
            self.sticky.add(k)
            r.note("relaxed", f"level {k}: {rel.msg}")
            r.relaxed_rows += rel.nrel
        else:
            self.sticky.discard(k)
            if rel.msg:
                r.note("slack_only", f"level {k}: {rel.msg}")
        return rel.z

    def _relax(
        self, lev: Level, plan: Plan, r: _Run, qp: QPCall, key: Key, H: Arr, g: Arr, c_changed: bool
    ) -> _Slack:
        """Slack step of the level; relaxes ``r.lo``/``r.up`` in place, then re-solves."""
        n0, m1 = lev.n0, lev.m1
        Z = r.Z
        resend = c_changed or Z is not None
        if m1 == n0:  # nothing to relax: retry once afresh (the failure marked it), then exact
            z, it = self._resolve(plan, r, qp, key, H, g, m1, resend)
            if z is None:
                # the level above's answer is feasible here by construction (its rows are
                # widened to admit it): a failure is the iterative back-end's, not the
                # stack's. An exact active-set solve of this small QP settles it.
                z, extra = self._resolve(plan, r, self._exact_qp(), key, H, g, m1, True)
                it += extra
                if z is None:
                    return _Slack(None, "QP failed (no hard rows of its own to relax; the "
                                        "exact back-end failed too)", it, 0)
                r.rescued.append(f"level {key[0]}: {self.backend.name} failed, solved by "
                                 "the exact active-set back-end (daqp)")
            return _Slack(z, "", it, 0)
        Zm = np.eye(self.nv) if Z is None else Z
        Cnew, cq_new = plan.C[n0:m1] @ Zm, plan.C[n0:m1] @ r.qd
        zs, iters = self._slack_qp(lev, plan, r, qp, key, Zm, Cnew, cq_new)
        if zs is None:
            return _Slack(None, "slack QP failed", iters, 0)
        z_slack = zs[: Zm.shape[1]]
        nrel, msg = self._widen(lev, plan, r, cq_new + Cnew @ z_slack)
        spoilt = self.backend.spoilt(key)  # the failed attempt spoilt the warm start
        z, it = self._resolve(plan, r, qp, key, H, g, m1, resend, z_slack if spoilt else None)
        iters += it
        if z is None:
            note = "re-solve after relaxation failed: objective of the level skipped"
            return _Slack(z_slack, (msg + "; " if msg else "") + note, iters, nrel)
        return _Slack(z, msg, iters, nrel)

    @staticmethod
    def _slack_qp(
        lev: Level,
        plan: Plan,
        r: _Run,
        qp: QPCall,
        key: Key,
        Zm: np.ndarray,
        Cnew: np.ndarray,
        cq_new: np.ndarray,
    ) -> tuple[np.ndarray | None, int]:
        """``min ½‖w‖² + ½ε_s‖q̇‖²`` over (z, w), the level's new rows softened by w."""
        n0, m1 = lev.n0, lev.m1
        m, nz = m1 - n0, Zm.shape[1]
        C, qd, lo, up = plan.C, r.qd, r.lo, r.up
        Cold, cq_old = C[:n0] @ Zm, C[:n0] @ qd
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
        if r.Z is not None:  # below a lock: the rows above admit z = 0 (as in _rows)
            np.minimum(ls[:n0], -_INHERIT_MARGIN, out=ls[:n0])
            np.maximum(us[:n0], _INHERIT_MARGIN, out=us[:n0])
        return qp(_slack_key(key, lev), Hs, gs, Cs, ls, us, True, plan.version, None)

    def _widen(self, lev: Level, plan: Plan, r: _Run, c: np.ndarray) -> tuple[int, str]:
        """Move each violated bound of the level's new rows to ``c* ± τ``; (rows, message)."""
        sl = slice(lev.n0, lev.m1)
        lo, up, tol = r.lo, r.up, self.relax_tol
        below = c < lo[sl] - tol
        above = c > up[sl] + tol
        viol = below | above
        nrel = int(np.count_nonzero(viol))
        if not nrel:
            return 0, ""
        lo[sl] = np.where(below, c - tol, lo[sl])
        up[sl] = np.where(above, c + tol, up[sl])
        # rows given with lower > upper but met by the slack step at c
        crossed = lo[sl] > up[sl]
        if np.any(crossed):
            lo[sl] = np.where(crossed, np.minimum(lo[sl], c - tol), lo[sl])
            up[sl] = np.where(crossed, np.maximum(up[sl], c + tol), up[sl])
        rows = np.flatnonzero(viol) + lev.n0
        worst = np.maximum(plan.l[sl] - c, c - plan.u[sl])
        return nrel, (
            f"relaxed {nrel} row(s) of {plan.owners(rows)} "
            f"(violation up to {float(worst.max()):.3g})"
        )

    @staticmethod
    def _resolve(
        plan: Plan, r: _Run, qp: QPCall, key: Key, H: Arr, g: Arr, m1: int, c_changed: bool,
        x0: Arr | None = None,
    ) -> tuple[Arr | None, int]:
        """The level's QP again, over rows ``[0, m1)`` with the (relaxed) bounds."""
        Ck = plan.C[:m1]
        if r.Z is None:
            return qp(key, H, g, Ck, r.lo[:m1], r.up[:m1], c_changed, plan.version, x0)
        cq = Ck @ r.qd
        return qp(key, H, g, Ck @ r.Z, r.lo[:m1] - cq, r.up[:m1] - cq, c_changed, plan.version, x0)

    # -------------------------------------------------------------- helpers
    def _exact_qp(self) -> QPCall:
        """The exact active-set back-end (daqp through qpsolvers) for a level the
        iterative back-end failed on although it is feasible; created on first use."""
        if self._exact is None:
            self._exact = make_backend("daqp", 1e-9, 1000, 0.0)
        return self._exact.solve

    def safe_stop(self, plan: Plan, t0: int, why: str, iters: int) -> SolveResult:
        """``q̇ = 0`` clipped into the joint-limit boxes (``"fallback:safe_stop"``)."""
        qd = np.zeros(self.nv)
        for bl, bu in plan.boxes:
            qd = np.minimum(np.maximum(qd, bl), bu)
        if not np.all(np.isfinite(qd)):
            qd = np.zeros(self.nv)
        info = self.info(t0, len(plan.levels), 0, iters, 0)
        info["fallback"] = f"safe stop: {why}"
        return SolveResult(qd, "fallback:safe_stop", info)

    def info(
        self, t0: int, levels: int, solved: int, iters: int, relaxed_rows: int
    ) -> dict[str, float | int | str]:
        """The cycle's ``SolveResult.info`` (``solve_us`` measured from ``t0``, ns)."""
        return _info(self.backend, levels, solved, iters, relaxed_rows, t0, self.clock())


def _info(backend: Backend, levels: int, solved: int, iters: int, relaxed_rows: int, t0: int,
          t1: int, rebuilds: int | None = None) -> dict[str, float | int | str]:
    """``SolveResult.info`` of a cycle solved from ``t0`` to ``t1`` (ns); ``rebuilds`` the
    back-end's count then (None: now). The one-level path hands these arguments to
    :class:`~taskqp.terms.SolveResult`, which makes the dict when it is read."""
    return {
        "backend": backend.name,
        "levels": levels,
        "levels_solved": solved,
        "iterations": iters,
        "rebuilds": backend.rebuilds if rebuilds is None else rebuilds,
        "relaxed_rows": relaxed_rows,
        "solve_us": (t1 - t0) * 1e-3,
    }
