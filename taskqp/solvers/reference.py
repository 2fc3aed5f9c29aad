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

Joint bounds (:class:`~taskqp.terms.JointBounds`) are applied after the law:
q̇ is scaled uniformly (direction kept) under the velocity limits, then each
joint is clipped to its position-derived bound; the scale is reported in
``info["scale"]``. Terms marked ``Use.QP`` are the QP's alone (a hard
avoidance task's damper: its ``Use.REFERENCE`` repulsion objective stands in
for it here). An inequality constraint meant for this solver is something a
closed form cannot honour: :class:`~taskqp.errors.SolverError`, never a
silently dropped row.

A cycle whose terms have the structure of the last one is filled through the last
cycle's layout; under Eq. 3.18 with a fixed λ > 0 and at most one JointBounds (the
common case) a short path does that with the same arithmetic as the general one
(one product and one in-place Cholesky call for the n × n system, the bound scale on
floats and one clip, a constant lower-level J̃ kept between cycles and applied as its
diagonal when it is one, the avoidance blocks' small solves batched in one gufunc call), so
the same q̇, status and info. With numba (the ``fast`` extra) that short path is one compiled
call (:mod:`taskqp.solvers.reference_kernels`: the goal rows of up to three slots, the
secondary blocks, the n × n solve and the bounds), the same decisions and the q̇ to
rounding; what it does not decide goes to the numpy path, which defines it.

The goal objectives' rows and the joint bounds are offered to the terms' producers
(:class:`~taskqp.terms.Feed`, as the QP plan offers its rows): the pose, posture and joint
limit tasks write them straight into the solver's buffer and float arena, so that a cycle
whose producers all did is checked by one identity comparison and solved by one kernel
call on the arena (nothing copied; the same arithmetic as the copies: q̇ bit-identical on
the numpy path). Terms that moved between slots, or a task that two solvers hold, are
copied as before.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Sequence
from itertools import repeat
from threading import get_ident
from typing import Any, Literal

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from taskqp import laws
from taskqp.errors import InputError, SolverError
from taskqp.solvers.objective_slot import ObjectiveSlot, is_constant
from taskqp.solvers.redundancy import RedundancyWatch
from taskqp.solvers.reference_kernels import (
    DONE,
    HEAD,
    LAW,
    MAX_BLOCK,
    MAX_SLOTS,
    SATURATED,
    Kernels,
    arena_size,
    kernels,
)
from taskqp.terms import (
    Constraint,
    JointBounds,
    Objective,
    Offer,
    Role,
    Sense,
    SolveResult,
    Term,
    Use,
)
from taskqp.ufuncs import clip as _clip

Law = Literal["eq318", "task_priority"]

_fmax = np.fmax.reduce  # the largest entry, NaN skipped


def _stacked_solve() -> Any:
    """The gufunc behind ``np.linalg.solve`` (numpy-private), or None where a numpy keeps it
    elsewhere (then the public wrapper serves)."""
    try:
        return importlib.import_module("numpy.linalg._umath_linalg").solve
    except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
        return None


_solve_stacked = _stacked_solve()
_F64 = np.dtype(np.float64)
# the members the per-cycle checks compare with (an Enum member read from its class costs
# ~0.1 µs in Python 3.11, a module global a tenth of that)
_TASK, _QP, _EQUALITY = Role.TASK, Use.QP, Sense.EQUALITY
# C-level loops of _Layout.fill's first test: each term's feed, then what it says was written
_FEED, _WRITTEN, _NONE = repeat("feed"), repeat("written"), repeat(None)


#: secondary rows (J (k·b, n), ẋ (k·b,), b): k consecutive blocks of b rows, each one
#: term of Eq. 3.18's sum (an avoidance point; a lower-level objective is one block)
Group = tuple[np.ndarray, np.ndarray, int]


def _groups(term: Objective) -> list[Group]:
    """An avoidance objective's blocks of ``term.block`` rows as groups (a last, shorter
    block on its own)."""
    rows = term.rows
    if rows == 0:
        return []
    b = term.block if term.block > 0 else rows
    full = rows - rows % b
    J = term.J
    if full == rows and J.shape[0] == rows:  # whole blocks (the common case): no views
        return [(J, term.xdot, b)]
    out: list[Group] = []
    if full:
        out.append((term.J[:full], term.xdot[:full], b))
    if full < rows:
        out.append((term.J[full:rows], term.xdot[full:], rows - full))
    return out


def _pairs(groups: list[Group]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (J_i, ẋ_i) of each block of ``groups``."""
    return [(J, x) if b == J.shape[0] else (J[i : i + b], x[i : i + b])
            for J, x, b in groups for i in range(0, J.shape[0], b)]


def _count(groups: list[Group]) -> int:
    """The number of blocks in ``groups`` (a loop: a comprehension makes a function)."""
    count = 0
    for J, _, b in groups:
        count += J.shape[0] // b
    return count


def saturate(
    qdot: np.ndarray, lower: np.ndarray, upper: np.ndarray, velocity: np.ndarray | None = None,
    inverse_velocity: np.ndarray | None = None, *, in_place: bool = False,
    ratio: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Scale q̇ uniformly under the velocity limits, then clip into [lower, upper].

    ``velocity`` (nv,) are the |q̇| limits (rad/s or m/s, inf = none). The
    scale is the largest s in [0, 1] with |s q̇| ≤ velocity (direction kept);
    the clip then stops joints at their position-derived bounds. Without
    ``velocity`` the scale comes from the bounds themselves (a joint sitting
    at a bound then stops every joint). ``inverse_velocity`` = 1/velocity, when the
    caller has it (saves a division). ``in_place``: the result is written into
    ``qdot`` (a caller's own fresh array); ``ratio`` (nv,): a scratch buffer to use.
    Returns (q̇, s).
    """
    if velocity is not None and inverse_velocity is not None:
        ratio = np.abs(qdot, out=ratio)
        np.multiply(ratio, inverse_velocity, out=ratio)  # 0·inf = NaN: not > 1, as 0/0
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            if velocity is not None:
                ratio = np.abs(qdot)
                np.divide(ratio, velocity, out=ratio)
            else:
                # |q̇| over the room towards the bound it moves to (a bound at or past 0:
                # no room, an infinite ratio: every joint stops), the same on both sides
                speed = np.abs(qdot)
                ratio = np.where(qdot > 0, speed / np.abs(np.maximum(upper, 0.0)),
                                 np.where(qdot < 0, speed / np.abs(np.minimum(lower, 0.0)), 0.0))
    # NaN ratios (0/0: a joint at rest with a zero limit) are skipped, not the whole scale
    peak = float(_fmax(ratio)) if ratio.shape[0] else 0.0
    scale = 1.0 / peak if peak > 1.0 else 1.0
    if in_place:
        out = qdot
        if scale != 1.0:
            out *= scale
    else:
        out = qdot * scale if scale != 1.0 else qdot.copy()
    _clip(out, lower, upper, out=out)  # max(·, lower) then min(·, upper), in one pass
    return out, scale


class ReferenceSolver:
    """Eq. 3.18 (or the classical task-priority form) over solver terms.

    ``damping_law`` (optional) makes λ vary with the goal Jacobian each cycle:
    ``λ = damping_law(J_G)``, e.g. ``functools.partial(laws.singular_value_damping,
    threshold=0.05, damping_max=0.1)`` (λ² = λ₀²(1 − (σ_min/ε)²) below ε, Chiaverini
    1997; 0 away from singularities, so tracking there is exact). A λ that is not
    finite and ≥ 0 is replaced by the fixed ``damping`` and reported in
    ``info["damping_law"]``.
    """

    def __init__(self, nv: int, damping: float = 0.01, law: Law = "eq318",
                 damping_law: Callable[[np.ndarray], float] | None = None) -> None:
        if law not in ("eq318", "task_priority"):
            raise InputError(f"law: expected 'eq318' or 'task_priority', got {law!r}")
        if not damping >= 0:
            raise InputError(f"damping: must be >= 0, got {damping}")
        if damping_law is not None and not callable(damping_law):
            raise InputError(f"damping_law: expected a callable J -> λ, got {damping_law!r}")
        self.nv = int(nv)
        self.damping = float(damping)
        self.law: Law = law
        self.damping_law = damping_law
        self._allocate(0)  # the buffer [J_G | ẋ_G] then the damping rows, λ they hold
        self._eye = np.eye(self.nv)
        self._redundancy = RedundancyWatch()  # warns once when J_G leaves no null space
        self._vel: np.ndarray | None = None  # the last bounds' |q̇| limits, and 1/them
        self._inv_vel = np.zeros(0)
        self._inv_list: list[float] | None = None  # 1/v as floats when all finite (nv of them)
        self._shape = (self.nv,)
        self._layout: _Layout | None = None  # where the last cycle's terms went
        self._ratio = np.empty(self.nv)  # |q̇| / v_max, reused by saturate
        self._z_zero = False  # the damping rows' right-hand side holds 0 (no secondary)
        # BᵀB[:, :nv] of _eq318_damped: rows [0, nv) G = JᵀJ + λ²I, row nv (Jᵀẋ + λ²z)ᵀ
        self._P = np.empty((self.nv + 1, self.nv))
        self._G, self._G_F, self._g = self._P[: self.nv], self._P[: self.nv].T, self._P[self.nv]
        self._G_diag = self._P.reshape(-1)[: self.nv * self.nv : self.nv + 1]  # G's diagonal
        #: J̃ of the constant secondary Jacobians, by position (:func:`_secondary_sum`)
        self._kept: list[_Kept | None] = []
        #: the compiled short path (:mod:`taskqp.solvers.reference_kernels`), None: numpy's
        self._kernels: Kernels | None = kernels()
        self._none = np.zeros(0)  # the kernel's "none" (no bounds, no z0, no velocity)
        self._no_rows = np.zeros((0, self.nv))  # and no secondary blocks
        #: a read-only constant S and its writable copy (:meth:`_writable_rows`)
        self._ro_rows: tuple[np.ndarray, np.ndarray] | None = None
        self._fed_cycle = False  # the last solve was answered by _solve_fed (replayable)

    def _allocate(self, rows: int) -> None:
        """A zero buffer of ``rows`` × (nv + 1), stored column-major (its transpose is
        C-contiguous, so the product of :meth:`_normal_solve` is one BLAS call on it and
        lands in a layout LAPACK takes without a copy), at the end of one float arena
        (:data:`~taskqp.solvers.reference_kernels.HEAD`: λ, m, flags, then the joint
        bounds' rows ``[lower; upper]`` offered to their producer, 1/v, then Bᵀ) that the
        compiled kernel takes as one argument (:meth:`_solve_compiled`)."""
        n = self.nv
        W = self._arena = np.zeros(arena_size(n, rows))
        W[1] = max(rows - n, 0)  # m
        self._LU = W[HEAD : HEAD + 2 * n].reshape(2, n)
        self._arena_inv = W[HEAD + 2 * n : HEAD + 3 * n]
        #: what the arena's header and 1/v hold: λ, flags, the velocity limits
        self._arena_lam, self._arena_flags = math.nan, -1
        self._arena_vel: np.ndarray | None = None
        Bt = W[HEAD + 3 * n :].reshape(n + 1, rows)
        self._buf = Bt.T
        self._prod = (Bt, Bt[:n].T)  # Bᵀ and B[:, :nv]
        self._buf_lam = math.nan  # the damping rows are not written yet
        self._z_zero = False

    def split(
        self, terms: Sequence[Term]
    ) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]], JointBounds | None]:
        """(J_G, ẋ_G, secondary (J_i, ẋ_i) pairs, joint bounds); raises SolverError for a
        term this closed-form law cannot honour."""
        buf, m, groups, limits = self._split(terms)
        n = self.nv
        return buf[:m, :n].copy(), buf[:m, n].copy(), _pairs(groups), limits

    def _split(
        self, terms: Sequence[Term]
    ) -> tuple[np.ndarray, int, list[Group], JointBounds | None]:
        """:meth:`split` with the goal rows stacked into the solver's buffer: rows [0, m) are
        ``[J_G | ẋ_G]``, rows [m, m + nv) are left for the damping (:func:`_eq318_damped`).
        Returns (buffer, m, secondary groups, bounds); the buffer is reused by the next cycle.

        A cycle whose terms have the structure of the last one (classes, uses, roles,
        priorities, goal shapes) is filled through the last cycle's layout (:class:`_Layout`);
        the first cycle and any change build a new layout from the terms first."""
        lay = self._layout
        out = lay.fill(terms) if lay is not None else None
        if out is None:  # the first cycle, or another structure: classify and lay out
            n = self.nv
            fed = lay is not None and lay.expect is not None
            self._layout = None
            lay = _Layout.build(terms, n)  # raises SolverError for a term it cannot honour
            # a fed layout's terms may hold views of its rows (their producers wrote there,
            # Feed): a new buffer, so that filling it cannot overwrite what it copies
            if fed or self._buf.shape[0] != lay.m + n:
                self._allocate(lay.m + n)
            lay.bind(self._buf, self._LU)
            self._layout = lay
            out = lay.fill(terms)
            if out is None:  # pragma: no cover - a layout that does not fit its own terms
                raise SolverError("internal error: the terms do not fit the layout built "
                                  "from them")
        assert lay is not None
        return self._buf, lay.m, out[0], out[1]

    def reset(self) -> None:
        """Nothing to forget: the closed form keeps no state between cycles."""

    def solve(self, terms: Sequence[Term]) -> SolveResult:
        lay = self._layout  # the short path needs a layout of the common case (_Layout.common)
        self._fed_cycle = False
        if lay is not None and self._arena_flags == 3 and lay.tail is not None:
            # (the arena answered the last cycle; the terms: goals and at most the bounds)
            result = self._solve_fed(terms, lay)
            if result is not None:
                self._fed_cycle = True
                return result
        short = self.nv > 0 and self.damping_law is None and self.law == "eq318"
        if lay is not None and lay.common and short:
            result = self._solve_fast(terms, lay)
            if result is not None:
                return result
        buf, m, groups, limits = self._split(terms)
        new = self._layout
        if short and self._kernels is not None and new is not lay and new is not None \
                and new.common:
            # a new layout's first cycle on the compiled path too, so that every cycle of a
            # layout has the same arithmetic (the kernel's sums differ from BLAS's in the
            # last bits); None: the rows are written again, the same, for the general path
            result = self._solve_fast(terms, new)
            if result is not None:
                return result
        n = self.nv
        Jx = buf[:m]
        if m >= n and groups and new is not None and new.avoid and not self._redundancy.warned:
            self._redundancy.check(Jx[:, :n], terms)  # (warns only for an avoidance objective)
        lam = self.damping
        note = None
        if self.damping_law is not None:
            lam, note = self._variable_damping(Jx[:, :n])
        if self.law == "eq318":
            if lam * lam > 0.0:
                qdot = self._eq318_damped(buf, m, groups, lam)
            else:
                qdot = laws.null_space_law(Jx[:, :n], Jx[:, n], _pairs(groups), lam)
        else:
            if groups:
                J_S = np.vstack([J for J, _, _ in groups])
                x_S = np.concatenate([x for _, x, _ in groups])
            else:
                J_S, x_S = np.zeros((0, n)), np.zeros(0)
            qdot = laws.task_priority_law(Jx[:, :n], Jx[:, n], J_S, x_S, lam)
        info: dict[str, float | int | str] = {"secondary": _count(groups)}
        if self.damping_law is not None:
            info["damping"] = lam
            if note is not None:
                info["damping_law"] = note
        return self._finish(qdot, limits, info)

    def _finish(self, qdot: np.ndarray, limits: JointBounds | None,
                info: dict[str, float | int | str]) -> SolveResult:
        """The cycle's result from the law's q̇ (this cycle's own array): the safe stop for a
        non-finite q̇, then the joint bounds (:func:`saturate`, the scale in ``info``)."""
        status = "ok"
        if not math.isfinite(sum(qdot.tolist())):
            qdot = np.zeros(self.nv)
            status = "fallback:safe_stop(non-finite law output)"
        if limits is not None:
            velocity = limits.velocity
            if velocity is not None and velocity is not self._vel:  # 1/v once per array
                self._set_velocity(velocity)
            # q̇ is this cycle's own array (the law's solve): clipped in place
            qdot, scale = saturate(qdot, limits.lower, limits.upper, velocity,
                                   self._inv_vel if velocity is not None else None,
                                   in_place=True, ratio=self._ratio)
            info["scale"] = scale
            if scale < 1.0 and status == "ok":
                status = "ok:saturated"
        return SolveResult(qdot, status, info)

    def _set_velocity(self, velocity: np.ndarray) -> None:
        """Keep 1/v of the bounds' |q̇| limits (once per array), and as floats when there are
        nv of them, all finite (the peak of :meth:`_solve_fast`)."""
        with np.errstate(divide="ignore"):
            self._vel, self._inv_vel = velocity, 1.0 / velocity
        inv = self._inv_vel
        listed = inv.tolist() if inv.shape == self._shape and inv.dtype is _F64 else None
        self._inv_list = listed if listed is not None and math.isfinite(sum(listed)) else None

    def _solve_fast(self, terms: Sequence[Term], lay: _Layout) -> SolveResult | None:
        """A cycle of ``law="eq318"`` with a fixed λ > 0 and at most one
        :class:`~taskqp.terms.JointBounds` (goal objectives and hard equalities at the top
        level, avoidance blocks, lower levels, terms marked ``Use.QP``) in fewer steps than
        the general path and with the same arithmetic (:func:`_secondary_sum`,
        :meth:`_normal_solve`, :func:`saturate`'s operations), so the same q̇, status and
        info. None when the terms do not fit the last layout (the general path then lays
        them out again)."""
        lam = self.damping
        if not lam * lam > 0.0:
            return None
        kern = self._kernels
        # with the kernel, the goal rows are written by it (sources: what to write)
        sources: list[Any] | None = [] if kern is not None and lay.slots is not None else None
        out = lay.fill(terms, sources)
        if out is None:
            return None
        groups, limits = out
        buf, n, m = self._buf, self.nv, lay.m
        if kern is not None:
            result = self._solve_compiled(kern, lay, terms, sources, groups, limits, lam)
            if result is not None:
                return result
        if lay.avoid and groups and m >= n and not self._redundancy.warned:  # (it warns once,
            self._redundancy.check(buf[:m, :n], terms)  # only for an avoidance objective)
        if groups:
            z = _secondary_sum(groups, lam * lam, n, self._kept)
            count = _count(groups)
        else:
            z, count = None, 0
        if z is not None or lam != self._buf_lam or not self._z_zero:
            self._damping_rows(buf, m, z, lam)
        x = self._normal_solve(lam * lam)
        if x is None:  # ill-conditioned: the general law (its m × m form)
            return self._finish(self._eq318_damped(buf, m, groups, lam), limits,
                                {"secondary": count})
        q = x.tolist()
        if limits is None or not math.isfinite(sum(q)) or limits.velocity is None:
            return self._finish(x.copy(), limits, {"secondary": count})
        if limits.velocity is not self._vel:
            self._set_velocity(limits.velocity)
        inv = self._inv_list
        if inv is None:
            return self._finish(x.copy(), limits, {"secondary": count})
        # saturate(): the scale from |q̇|/v on the floats (|a| as −a for a < 0, exact; a loop,
        # not max() over a comprehension: fewer calls), the clip in numpy (the same operation)
        peak = 0.0  # (only a peak > 1 scales)
        for i, a in enumerate(q):
            r = (a if a >= 0.0 else -a) * inv[i]
            if r > peak:
                peak = r
        if peak > 1.0:
            scale = 1.0 / peak
            qd: np.ndarray = x * scale
            _clip(qd, limits.lower, limits.upper, out=qd)
            return SolveResult(qd, "ok:saturated", {"secondary": count, "scale": scale})
        qd = _clip(x, limits.lower, limits.upper)
        if qd.shape != self._shape or qd.dtype is not _F64:  # bounds saturate refuses
            return self._finish(x.copy(), limits, {"secondary": count})
        return SolveResult(qd, "ok", {"secondary": count, "scale": 1.0})

    def _solve_compiled(self, kern: Kernels, lay: _Layout, terms: Sequence[Term],
                        sources: list[Any] | None, groups: list[Group],
                        limits: JointBounds | None, lam: float) -> SolveResult | None:
        """The rest of :meth:`_solve_fast` in one call of a compiled kernel
        (:mod:`taskqp.solvers.reference_kernels`): the goal rows written from ``sources``
        (the slots' ``accept`` answers; None or empty: :meth:`_Layout.fill` or the terms'
        producers wrote them), the secondary sum, the law and the bounds, with the same
        decisions, status and info and q̇ to rounding. None when the kernel leaves the
        cycle to the numpy path (its conditioning tests, arrays it does not take), the goal
        rows written either way. One secondary group of blocks of at most ``MAX_BLOCK``
        rows is solved in the kernel, several are summed by :func:`_secondary_sum` first.
        With the goal rows in the buffer, the bounds none or written by their producer into
        the arena's rows (:attr:`_Layout.bounds_offer`), the kernel reads everything from
        the arena (:meth:`_arena_flags_for`) but the one group of secondary blocks, if any
        (:meth:`Kernels.block`: four arguments instead of eleven), or their sum
        (:meth:`Kernels.summed`, three)."""
        n, none = self.nv, self._none
        qd = np.empty(n)
        feed = None if limits is None else limits.feed
        if not sources and (limits is None or (feed is not None
                                               and feed.written is lay.bounds_offer)):
            W = self._arena
            if lam != self._arena_lam:
                W[0] = self._arena_lam = lam
            if limits is None:
                flags = 0
            else:  # (1/v in the arena: 3 at once)
                v = limits.velocity
                flags = 3 if v is self._arena_vel and v is not None else self._arena_flags_for(v)
            if flags != self._arena_flags:
                W[2] = self._arena_flags = flags
            if not groups:
                code, scale = kern.arena(W, qd)
                return self._compiled_result(code, scale, qd, limits, 0)
            S, sx, b = groups[0]
            try:
                if len(groups) == 1 and b <= MAX_BLOCK:
                    if S.shape[1] != n or sx.shape[0] != S.shape[0]:
                        return self._unfilled(lay, terms, sources)
                    if not S.flags.writeable:  # (the kept copy at once: _writable_rows)
                        kept = self._ro_rows
                        S = kept[1] if kept is not None and kept[0] is S \
                            else self._writable_rows(S)
                    if W[3] != b:
                        W[3] = b
                    code, scale = kern.block(W, S, sx, qd)
                    count = S.shape[0] // b
                else:
                    z = _secondary_sum(groups, lam * lam, n, self._kept)
                    assert z is not None  # (groups: blocks)
                    code, scale = kern.summed(W, z, qd)
                    count = _count(groups)
            except TypeError:  # arrays of a dtype the kernel does not take: the numpy path
                return self._unfilled(lay, terms, sources)
            m = lay.m
            if lay.avoid and m >= n and not self._redundancy.warned:  # (it warns once, only
                self._redundancy.check(self._buf[:m, :n], terms)  # for an avoidance objective)
            if code == DONE and limits is not None:  # (_compiled_result's common answers)
                return SolveResult(qd, "ok", None, (_info_scaled, count, 1.0))
            if code == SATURATED:
                return SolveResult(qd, "ok:saturated", None, (_info_scaled, count, scale))
            return self._compiled_result(code, scale, qd, limits, count)
        S, sx, b, z0 = self._no_rows, none, 1, none
        if groups:
            if len(groups) == 1 and groups[0][2] <= MAX_BLOCK:
                S, sx, b = groups[0]
                if S.shape[1] != n or sx.shape[0] != S.shape[0]:
                    return self._unfilled(lay, terms, sources)
                if not S.flags.writeable:
                    S = self._writable_rows(S)
            else:
                z = _secondary_sum(groups, lam * lam, n, self._kept)
                if z is not None:
                    z0 = z
        if limits is None:
            lower = upper = inv = none
        else:
            velocity = limits.velocity
            if velocity is not None and velocity is not self._vel:
                self._set_velocity(velocity)
            lower, upper = limits.lower, limits.upper
            inv = none if velocity is None else self._inv_vel
        m = lay.m
        try:
            if not sources:  # (None: the fill wrote the rows; []: their producers did)
                code, scale = kern.eq318(self._prod[0], m, lam, S, sx, b, z0, lower, upper,
                                         inv, qd)
            elif len(sources) == 2:  # (the common goal: a pose and a posture)
                code, scale = kern.filled[2](self._prod[0], m, lam, *sources[0], *sources[1],
                                             S, sx, b, z0, lower, upper, inv, qd)
            elif len(sources) == 1:
                code, scale = kern.filled[1](self._prod[0], m, lam, *sources[0], S, sx, b, z0,
                                             lower, upper, inv, qd)
            else:
                code, scale = kern.filled[len(sources)](
                    self._prod[0], m, lam, *[a for got in sources for a in got], S, sx, b, z0,
                    lower, upper, inv, qd)
        except TypeError:  # arrays of a dtype the kernel does not take: the numpy path
            return self._unfilled(lay, terms, sources)
        if lay.avoid and groups and m >= n and not self._redundancy.warned:  # (it warns once,
            self._redundancy.check(self._buf[:m, :n], terms)  # only for an avoidance objective)
        return self._compiled_result(code, scale, qd, limits, _count(groups) if groups else 0)

    def _solve_fed(self, terms: Sequence[Term], lay: _Layout) -> SolveResult | None:
        """:meth:`_solve_fast`'s cycle through the arena kernel in fewer steps, when every
        term was written into its offer (the goal rows and the joint bounds, with the
        velocity limits whose 1/v the arena holds, under the λ it holds): the same kernel
        call on the same arena, so the same answer; None for anything else (and for a
        kernel answer other than :data:`DONE` or :data:`SATURATED`), which the short path
        then takes from the start."""
        tail, kern = lay.tail, self._kernels
        if (tail is None or tail < 0 or kern is None or self.damping != self._arena_lam
                or self.damping_law is not None or self.law != "eq318"
                or list(map(getattr, map(getattr, terms, _FEED, _NONE), _WRITTEN, _NONE))
                != lay.expect):  # (as many terms as the layout's, or the lists differ)
            return None
        t = terms[tail]
        if t.__class__ is not JointBounds or t.velocity is not self._arena_vel:
            return None
        return self.replay()

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides :meth:`_solve_fed`'s way besides the terms' rows (their producers
    #: wrote them into the layout's offers: their own state holds the offers)
    replay_state = ("damping", "damping_law", "law", "_kernels", "_arena", "_arena_lam",
                    "_arena_flags", "_arena_vel", "_layout")

    def replayable(self) -> bool:
        """Whether the last :meth:`solve` was answered from the arena (:meth:`_solve_fed`)."""
        return self._fed_cycle

    def replay(self, terms: Sequence[Term] | None = None) -> SolveResult | None:
        """The answer of :meth:`_solve_fed` from the arena as it stands: the kernel's q̇
        when it is plain or saturated, else None (:meth:`solve` then decides; ``terms``,
        the cycle's, are not read: the arena holds their rows)."""
        qd = np.empty(self.nv)
        code, scale = self._kernels.arena(self._arena, qd)  # type: ignore[union-attr]
        return self.arena_answer(code, scale, qd)

    @staticmethod
    def arena_answer(code: int, scale: float, qd: np.ndarray) -> SolveResult | None:
        """The result of the arena kernel's (code, scale) and q̇ ``qd``: :data:`DONE` and
        :data:`SATURATED` answer; None for the other codes (:meth:`solve` decides)."""
        if code == DONE:  # (info_src positional: fewer steps than a keyword)
            return SolveResult(qd, "ok", None, (_info_scaled, 0, 1.0))
        if code == SATURATED:
            return SolveResult(qd, "ok:saturated", None, (_info_scaled, 0, scale))
        return None

    @property
    def arena(self) -> np.ndarray:
        """The float arena the compiled short path reads
        (:mod:`~taskqp.solvers.reference_kernels`: λ, m, flags, b, the bounds' rows, 1/v,
        then the buffer Bᵀ of (nv + 1) × (m + nv)); the goal slots' and the bounds' offers
        are views of it."""
        return self._arena

    def _arena_flags_for(self, velocity: np.ndarray | None) -> int:
        """The arena's flags for joint bounds with velocity limits ``velocity`` (1: bounds,
        3: with velocity limits, their 1/v copied into the arena once per array)."""
        if velocity is None:
            return 1
        if velocity is not self._arena_vel:
            if velocity is not self._vel:
                self._set_velocity(velocity)
            self._arena_inv[...] = self._inv_vel
            self._arena_vel = velocity
        return 3

    def _compiled_result(self, code: int, scale: float, qd: np.ndarray,
                         limits: JointBounds | None, count: int) -> SolveResult | None:
        """The result of a kernel's ``code`` (:data:`DONE`, :data:`SATURATED`, :data:`LAW`:
        the numpy path's bounds, or None: the numpy path's cycle); the info made when it is
        read (:class:`~taskqp.terms.SolveResult`'s ``info_src``)."""
        if code == DONE:
            if limits is None:
                return SolveResult(qd, "ok", info_src=(_info, count))
            return SolveResult(qd, "ok", info_src=(_info_scaled, count, 1.0))
        if code == SATURATED:
            return SolveResult(qd, "ok:saturated", info_src=(_info_scaled, count, scale))
        if code == LAW:  # a non-finite q̇ or bounds without velocity limits: as numpy's
            return self._finish(qd, limits, {"secondary": count})
        return None

    def _writable_rows(self, S: np.ndarray) -> np.ndarray:
        """A writable copy of read-only secondary rows ``S`` (a lower level's constant J,
        e.g. a posture's identity) for the kernel, whose signatures take writable arrays
        (a read-only one would send every call through numba's search for a signature,
        ~0.2 ms); kept while ``S`` is constant (:func:`is_constant`) and the same array."""
        kept = self._ro_rows
        if kept is not None and kept[0] is S:
            return kept[1]
        copy = np.array(S, order="C")
        self._ro_rows = (S, copy) if is_constant(S) else None
        return copy

    @staticmethod
    def _unfilled(lay: _Layout, terms: Sequence[Term], sources: list[Any] | None) -> None:
        """The goal rows the kernel was to write (``sources``), written by numpy's fill (the
        slots' ``accept`` left them as fill finds them: a changed constant J copied)."""
        if sources is not None and lay.fill(terms) is None:  # pragma: no cover
            raise SolverError("internal error: the terms no longer fit the layout")

    def _eq318_damped(
        self, buf: np.ndarray, m: int, groups: list[Group], lam: float
    ) -> np.ndarray:
        """Eq. 3.18 for λ > 0: q̇ = J̃ ẋ + (I − J̃ J) z, z = Σ_i J̃_i ẋ_i.

        Evaluated in the n × n form: with G = JᵀJ + λ²I, J̃ = Jᵀ(JJᵀ + λ²I)⁻¹ =
        G⁻¹Jᵀ (push-through identity) and I − J̃J = G⁻¹(G − JᵀJ) = λ²G⁻¹, so
        ``q̇ = G⁻¹ (Jᵀẋ + λ² z)``: one Cholesky solve of the n × n system. G and
        the right-hand side come from one product Bᵀ B[:, :n] of the buffer
        B = [J ẋ; λI λz] ((m + n) × (n + 1)): its leading block is JᵀJ + λ²I and
        its last row (Jᵀẋ + λ²z)ᵀ (:meth:`_normal_solve`). G's eigenvalues lie in
        [λ², tr G], so the solve loses at most tr G/λ² of precision; beyond
        :data:`taskqp.laws.MAX_CONDITION` (tiny λ) the m × m form J̃ = Jᵀ(JJᵀ + λ²I)⁻¹ is
        used instead. The secondary blocks' pseudo-inverses are batched by block size, a
        constant block's kept between cycles (:func:`_secondary_sum`).
        """
        n = self.nv
        lam2 = lam * lam
        z = _secondary_sum(groups, lam2, n, self._kept)
        self._damping_rows(buf, m, z, lam)
        solved = self._normal_solve(lam2)
        if solved is not None:
            return solved.copy()
        # tiny damping: the m × m form
        J, x = buf[:m, :n], buf[:m, n]
        A = J @ J.T
        A.flat[:: m + 1] += lam2
        Jp: np.ndarray = laws.spd_solve(A, J).T
        qdot: np.ndarray = Jp @ x
        if z is not None:
            qdot += z - Jp @ (J @ z)  # (I − J̃ J) z without forming the projector
        return qdot

    def _damping_rows(self, buf: np.ndarray, m: int, z: np.ndarray | None, lam: float) -> None:
        """Rows [m, m + n) of the buffer: [λI | λz] (z None: 0), written when they change."""
        n = self.nv
        if lam != self._buf_lam:
            np.multiply(self._eye, lam, out=buf[m:, :n])
            self._buf_lam = lam
            self._z_zero = False
        if z is None:
            if not self._z_zero:
                buf[m:, n] = 0.0
                self._z_zero = True
        else:
            np.multiply(z, lam, out=buf[m:, n])
            self._z_zero = False

    def _normal_solve(self, lam2: float) -> np.ndarray | None:
        """``q̇ = G⁻¹ (Jᵀẋ + λ² z)`` from the buffer B = [J ẋ; λI λz] (:meth:`_eq318_damped`),
        or None when G is not well conditioned (:func:`taskqp.laws.well_conditioned`). One
        product ``Bᵀ B[:, :n]`` gives G (rows [0, n)) and the right-hand side (row n),
        solved in place by one Cholesky call (LAPACK dposv); a G that is not numerically
        positive definite goes to :func:`taskqp.laws.spd_solve` (its LU fallback). The
        answer may be the solver's scratch row, overwritten by the next cycle."""
        Bt, J = self._prod
        P = np.dot(Bt, J, out=self._P)
        if not laws.well_conditioned(self._G, lam2, self._G_diag):  # (a kept diagonal view)
            return None
        x: np.ndarray
        _, x, info = _dposv(self._G_F, self._g, 0, 1, 1)  # lower=0, overwrite a and b
        if info == 0:
            return x
        np.dot(Bt, J, out=P)  # the factorisation overwrote G
        return laws.spd_solve(self._G, self._g)

    def _variable_damping(self, J: np.ndarray) -> tuple[float, str | None]:
        """λ of the cycle from ``damping_law`` (class docstring); (λ, note or None)."""
        assert self.damping_law is not None
        try:
            lam = float(self.damping_law(J))
        except (TypeError, ValueError, InputError) as exc:
            return self.damping, f"damping_law failed ({exc}); fixed damping used"
        if not (math.isfinite(lam) and lam >= 0.0):
            return self.damping, f"damping_law gave {lam!r}; fixed damping used"
        return lam, None


def _secondary_sum(
    groups: list[Group], lam2: float, n: int,
    kept: list[_Kept | None] | None = None,
) -> np.ndarray | None:
    """z = Σ_i J̃_i ẋ_i (Eq. 3.18's secondary sum over every block of ``groups``, J̃ of
    Eq. 3.6), blocks of equal size (≤ 8 rows) batched; None when there are none.

    ``kept`` (the solver's, one entry per group): J̃ of a one-block group with a constant J
    (read only and owning its data, as the posture task's identity), kept between cycles
    while J and λ² stay the same (:func:`_kept_pinv`), so such a term costs one product a
    cycle: J̃ ẋ, or d ∘ ẋ when J̃ is diagonal (a posture's J = I: J̃ = I/(1 + λ²) as its
    Cholesky solve rounds it, d its diagonal; the off-diagonal terms of J̃ ẋ are exact zeros,
    so the same z for a finite ẋ, a non-finite one giving the safe stop either way)."""
    if not groups:
        return None
    z: np.ndarray | None = None
    if kept is not None:
        if len(kept) != len(groups):
            kept[:] = [None] * len(groups)
        rest = []
        for i, group in enumerate(groups):
            Jo = group[0]
            if group[2] != Jo.shape[0] or not is_constant(Jo):  # not one constant block
                rest.append(group)
                continue
            entry = kept[i]
            if entry is None or entry[0] is not Jo or entry[1] != lam2:
                entry = kept[i] = _kept_pinv(Jo, lam2)
            d = entry[3]
            z = _accumulate(z, np.dot(entry[2], group[1]) if d is None else d * group[1])
        if not rest:
            return z
        groups = rest
    by_size: dict[int, list[Group]] = {}
    for group in groups:
        by_size.setdefault(group[2], []).append(group)
    for b, same in by_size.items():
        if b > 8 or (len(same) == 1 and same[0][0].shape[0] == b):  # one by one
            for Jo, xo in _pairs(same):
                Ao = np.dot(Jo, Jo.T)
                Ao.reshape(-1)[:: b + 1] += lam2
                z = _accumulate(z, np.dot(Jo.T, laws.spd_solve(Ao, xo)))
            continue
        if len(same) == 1:
            J, x = same[0][0], same[0][1]
        else:
            J = np.concatenate([g[0] for g in same])
            x = np.concatenate([g[1] for g in same])
        k = J.shape[0] // b
        Js = J.reshape(k, b, n)
        As = np.matmul(Js, Js.transpose(0, 2, 1))
        As += _scaled_eye(b, lam2)
        xs = x.reshape(k, b, 1)
        # Every block is SPD with eigenvalues in [λ², tr]; when Σ tr = ‖J‖²_F ≤ MAX_CONDITION λ²
        # no pivot of the LU solve can vanish, so np.linalg.solve's singular-matrix error cannot
        # arise and its gufunc is called straight (the wrapper costs more than the k solves;
        # same gufunc, same answer). Otherwise (tiny λ, NaN, inf) np.linalg.solve, as before.
        if _solve_stacked is not None and np.vdot(J, J) <= laws.MAX_CONDITION * lam2:
            y = _solve_stacked(As, xs, signature="dd->d")
        else:
            y = np.linalg.solve(As, xs)
        z = _accumulate(z, np.dot(y.reshape(-1), J))  # Σ_k J_kᵀ y_k
    return z


def _info(count: int) -> dict[str, float | int | str]:
    """A cycle's info: the number of secondary blocks."""
    return {"secondary": count}


def _info_scaled(count: int, scale: float) -> dict[str, float | int | str]:
    """A cycle's info with joint bounds: the blocks and the scale of :func:`saturate`."""
    return {"secondary": count, "scale": scale}


def _accumulate(z: np.ndarray | None, v: np.ndarray) -> np.ndarray:
    """z + v in z's place (z None: v itself, as float64)."""
    if z is None:
        return v if v.dtype is _F64 else v.astype(_F64)
    out: np.ndarray = np.add(z, v, out=z)
    return out


#: λ²I of the batched block sizes (≤ 8), the last λ² of each size (read-only)
_EYES: dict[int, tuple[float, np.ndarray]] = {}


def _scaled_eye(b: int, lam2: float) -> np.ndarray:
    """λ² I of size b, kept while λ² stays the same."""
    entry = _EYES.get(b)
    if entry is None or entry[0] != lam2:
        E = lam2 * np.eye(b)
        E.flags.writeable = False
        _EYES[b] = entry = (lam2, E)
    return entry[1]


#: a kept J̃ (:func:`_secondary_sum`): (J, λ², J̃, J̃'s diagonal when J̃ is diagonal, else None)
_Kept = tuple[np.ndarray, float, np.ndarray, np.ndarray | None]


def _kept_pinv(J: np.ndarray, lam2: float) -> _Kept:
    """J̃ of a constant J (Eq. 3.6) to keep, with its diagonal when every other entry is
    exactly 0 (then J̃ ẋ = d ∘ ẋ for a finite ẋ)."""
    P = _damped_pinv(J, lam2)
    d = np.diagonal(P).copy() if P.shape[0] == P.shape[1] else None
    if d is not None and np.count_nonzero(P) != np.count_nonzero(d):
        d = None
    return J, lam2, P, d


def _damped_pinv(J: np.ndarray, lam2: float) -> np.ndarray:
    """J̃ = Jᵀ (J Jᵀ + λ² I)⁻¹ (Eq. 3.6) for λ² > 0, C-contiguous (n, b)."""
    A = np.dot(J, J.T)
    A.reshape(-1)[:: J.shape[0] + 1] += lam2
    return np.ascontiguousarray(laws.spd_solve(A, J).T)


_GOAL, _GOAL_EQ, _SKIP, _AVOID, _LOWER, _LOWER_EQ, _BOUNDS = range(7)


class _EqualitySlot:
    """A hard equality (``Constraint``, ``C q̇ = lower``) taken as a goal of weight 1: its
    rows ``[start, stop)`` of the buffer."""

    __slots__ = ("C_shape", "J", "priority", "start", "x", "x_shape")

    def __init__(self, t: Constraint, start: int, buf: np.ndarray) -> None:
        assert t.C is not None
        m, n = t.C.shape
        self.priority, self.start = t.priority, start
        self.C_shape, self.x_shape = (m, n), (m,)
        self.J, self.x = buf[start : start + m, :n], buf[start : start + m, n]

    def fill(self, t: Term) -> bool:
        if (t.__class__ is not Constraint or t.use is _QP or t.sense is not _EQUALITY
                or t.priority != self.priority or t.C is None or t.C.shape != self.C_shape
                or t.lower.shape != self.x_shape):
            return False
        self.J[...] = t.C
        self.x[...] = t.lower
        return True

    def accept(self, t: Term) -> tuple[np.ndarray, np.ndarray, float, int, int] | None:
        """:meth:`fill`'s checks without its copies (ObjectiveSlot.accept): ``(C, lower, 1.0,
        start, 1)``, or None when ``t`` does not fit."""
        if (t.__class__ is not Constraint or t.use is _QP or t.sense is not _EQUALITY
                or t.priority != self.priority or t.C is None or t.C.shape != self.C_shape
                or t.lower.shape != self.x_shape):
            return None
        return t.C, t.lower, 1.0, self.start, 1


class _Layout:
    """Where each term of a cycle went (:meth:`ReferenceSolver._split`): a goal's rows of
    the buffer, skipped (``Use.QP``), avoidance blocks, a lower-level objective, or joint
    bounds. :meth:`fill` checks that a new cycle's terms have the same structure and fills
    the buffer through it, or answers None (the caller builds a new layout).

    The goal objectives' slots offer their rows to the terms' producers
    (:class:`~taskqp.terms.Feed`, as the QP plan's slots do): when every goal objective's
    producer wrote its rows into its slot's offer, one comparison of the offers
    (:attr:`expect`) stands for the goal slots' checks and copies."""

    __slots__ = ("_terms", "avoid", "bounds_offer", "common", "expect", "lower_order", "m",
                 "n_terms", "rest", "roles", "slots", "tail")

    def __init__(self, roles: list[tuple[int, Any]], m: int, lower_order: list[int] | None,
                 terms: Sequence[Term] | None = None) -> None:
        self.roles = roles
        self.n_terms = len(roles)
        self.m = m
        self.lower_order = lower_order  # sorting of the lower-level objectives, None: as is
        self._terms = terms  # until bind() makes the goal slots
        #: at most one JointBounds (ReferenceSolver._solve_fast)
        self.common = sum(code == _BOUNDS for code, _ in roles) <= 1
        #: an avoidance objective among the terms (only then can RedundancyWatch warn)
        self.avoid = any(code == _AVOID for code, _ in roles)
        #: the goal slots (bind), when a compiled kernel can write their rows itself: at
        #: most MAX_SLOTS of them, each nv wide (ReferenceSolver._solve_compiled)
        self.slots: list[ObjectiveSlot | _EqualitySlot] | None = None
        #: per term, its goal slot's offer (None for the other terms), when every goal is an
        #: objective (bind; the slots keep it up to date): fill's first test
        self.expect: list[Offer | None] | None = None
        #: after that test, the one term left to check: the index of the JointBounds, -1
        #: none (every term a goal objective); None: other terms are left (:attr:`rest`)
        self.tail: int | None = None
        #: after that test, the indices of the terms that are not goal objectives (fill
        #: checks and gathers only those: the goal slots' rows stand written)
        self.rest: list[int] = []
        #: the offer of the solver arena's rows [lower; upper] to the layout's one
        #: JointBounds' producer (bind), in :attr:`expect` too
        self.bounds_offer: Offer | None = None

    @classmethod
    def build(cls, terms: Sequence[Term], nv: int) -> _Layout:
        """The layout of ``terms`` (module docstring: the goal is every ordinary objective
        and hard equality at the highest level, rows scaled by √weight, Eq. 3.14; the
        avoidance blocks and lower-level objectives are the secondary terms, the lower
        levels after the blocks by priority); raises SolverError for a term this
        closed-form law cannot honour. :meth:`bind` then gives it the buffer."""
        kinds: list[int] = []
        goal_priorities: list[int] = []
        for t in terms:
            if t.__class__ is JointBounds:
                assert isinstance(t, JointBounds)
                _check_bounds(t, nv)
                kinds.append(_BOUNDS)
            elif t.__class__ is Objective or t.__class__ is Constraint:
                assert isinstance(t, Objective | Constraint)
                if t.use is Use.QP:
                    kinds.append(_SKIP)
                elif isinstance(t, Objective):
                    kinds.append(_GOAL if t.role is Role.TASK else _AVOID)
                    if t.role is Role.TASK:
                        goal_priorities.append(t.priority)
                elif t.sense is Sense.EQUALITY and t.C is not None:
                    kinds.append(_GOAL_EQ)
                    goal_priorities.append(t.priority)
                else:
                    raise SolverError(
                        f"{t.name}: the reference solver (closed form, Eq. 3.18) cannot "
                        f"honour an inequality constraint; use solver='qp', or mark the term "
                        f"use=Use.QP with an objective standing in for it"
                    )
            else:
                raise SolverError(f"the reference solver does not know the term "
                                  f"{type(t).__name__} ({getattr(t, 'name', '?')})")
        top = min(goal_priorities, default=0)
        roles: list[tuple[int, Any]] = []
        lower_priorities: list[int] = []
        m = 0
        for t, kind in zip(terms, kinds, strict=True):
            if kind == _SKIP:
                roles.append((_SKIP, t.__class__))
            elif kind in (_GOAL, _GOAL_EQ):
                assert isinstance(t, Objective | Constraint)
                J = t.J if isinstance(t, Objective) else t.C
                assert J is not None
                if t.priority == top:
                    roles.append((kind, m))  # the slot's first row (bind makes the slot)
                    m += J.shape[0]
                    continue
                # a lower level: a secondary term (an empty one is none)
                roles.append((_LOWER if kind == _GOAL else _LOWER_EQ, (t.priority, J.shape)))
                if J.shape[0]:
                    lower_priorities.append(t.priority)
            elif kind == _BOUNDS:
                roles.append((kind, (nv,)))  # the shape of lower, upper, velocity
            else:
                roles.append((kind, None))
        order = sorted(range(len(lower_priorities)), key=lower_priorities.__getitem__)
        return cls(roles, m, None if order == list(range(len(order))) else order, terms)

    def bind(self, buf: np.ndarray, LU: np.ndarray) -> None:
        """The goal slots over rows [0, m) of ``buf`` ([J_G | ẋ_G], damping rows below);
        ``LU`` (2, nv): the solver's rows for the joint bounds (:attr:`bounds_offer`)."""
        terms, self._terms = self._terms, None
        assert terms is not None, "bind() once, after build()"
        for i, (code, start) in enumerate(self.roles):
            t = terms[i]
            if code == _GOAL:
                assert isinstance(t, Objective)
                self.roles[i] = (code, ObjectiveSlot(t, start, buf, ignored=Use.QP,
                                                     negative_weight="nan", feed=True))
            elif code == _GOAL_EQ:
                assert isinstance(t, Constraint)
                self.roles[i] = (code, _EqualitySlot(t, start, buf))
        slots = [a for code, a in self.roles if code in (_GOAL, _GOAL_EQ)]
        if len(slots) <= MAX_SLOTS and all(a.J.shape[1] == buf.shape[1] - 1 for a in slots):
            self.slots = slots
        codes = [code for code, _ in self.roles]
        if slots and _GOAL_EQ not in codes:
            expect: list[Offer | None] = [None] * self.n_terms
            for i, (code, a) in enumerate(self.roles):
                if code == _GOAL:
                    expect[i] = a.offer
                    a.expect, a.index = expect, i
            self.expect = expect
            others = self.rest = [i for i, code in enumerate(codes) if code != _GOAL]
            bounds = [i for i in others if codes[i] == _BOUNDS]
            if len(bounds) == 1:
                i = bounds[0]
                self.bounds_offer = expect[i] = Offer(get_ident(), terms[i].priority,
                                                      (LU, LU[0], LU[1]))
            if not others:
                self.tail = -1
            elif others == bounds:
                self.tail = others[0]

    def fill(self, terms: Sequence[Term], sources: list[Any] | None = None
             ) -> tuple[list[Group], JointBounds | None] | None:
        """(secondary groups, joint bounds) with the goal rows written, or None when the
        terms do not fit (the buffer may then be partly written: the caller lays it out
        again). ``sources`` (a list, :attr:`slots` set): the goal rows of a term without a
        feed are not written but the slot's ``accept`` answer is appended to it, in slot
        order (the compiled kernel writes them); a fed term's slot fills (and offers).

        First test (:attr:`expect`): every goal objective's producer wrote its rows into
        its slot's offer (and the joint bounds theirs, and no other term says it wrote
        anywhere): nothing to copy or check but the other terms (:attr:`rest`; with only
        the joint bounds, :attr:`tail`). A term written into the offer of another term's
        slot (the terms moved) answers None: its arrays are views of rows this fill would
        write over before they are read (the caller's new layout has a new buffer)."""
        if len(terms) != self.n_terms:
            return None
        expect = self.expect
        indices: Sequence[int] = range(self.n_terms)
        if expect is not None:
            if list(map(getattr, map(getattr, terms, _FEED, _NONE), _WRITTEN, _NONE)) \
                    == expect:  # identities
                tail = self.tail
                if tail is not None:
                    if tail < 0:
                        return [], None
                    t = terms[tail]
                    if t.__class__ is JointBounds and _fits_bounds(t, self.roles[tail][1]):
                        return [], t
                    return None
                indices = self.rest  # the goal slots' rows stand written: the other terms
            elif not _unaliased(terms, expect):
                return None
        secondary: list[Group] = []
        lower: list[Group] = []
        limits: JointBounds | None = None
        roles = self.roles  # (as many as terms; indexed: zip's strict= keyword costs a call)
        for i in indices:
            t = terms[i]
            code, a = roles[i]
            if code in (_GOAL, _GOAL_EQ):  # a goal slot (_EqualitySlot: a hard equality)
                if code == _GOAL and (t.__class__ is not Objective or t.role is not _TASK):
                    return None
                if sources is None or (code == _GOAL and t.feed is not None):
                    if not a.fill(t):
                        return None
                else:
                    got = a.accept(t)
                    if got is None:
                        return None
                    sources.append(got)
            elif code == _BOUNDS:
                if t.__class__ is not JointBounds or not _fits_bounds(t, a):
                    return None
                limits = t if limits is None else _intersect(limits, t)
                feed = t.feed
                offer = self.bounds_offer
                if offer is not None and feed is not None and feed.written is not offer:
                    self._offer_bounds(t, i)  # (written into it: offered, thread and priority)
            elif code == _SKIP:
                # (a JointBounds has no use: the class test comes first)
                if t.__class__ is not a or t.use is not _QP:  # type: ignore[union-attr]
                    return None
            elif code == _AVOID:
                if t.__class__ is not Objective or t.use is _QP or t.role is _TASK:
                    return None
                secondary += _groups(t)
            elif code == _LOWER:
                priority, shape = a
                if (t.__class__ is not Objective or t.use is _QP or t.role is not _TASK
                        or t.priority != priority or t.J.shape != shape
                        or t.xdot.shape[0] != shape[0]):
                    return None
                if shape[0]:
                    lower.append((t.J, t.xdot, shape[0]))
            elif code == _LOWER_EQ:  # a hard equality below the goal: J = C, ẋ = lower
                priority, shape = a
                if (t.__class__ is not Constraint or t.use is _QP
                        or t.sense is not _EQUALITY or t.priority != priority
                        or t.C is None or t.C.shape != shape or t.lower.shape[0] != shape[0]):
                    return None
                if shape[0]:
                    lower.append((t.C, t.lower, shape[0]))
        if lower:
            order = self.lower_order
            secondary += lower if order is None else [lower[i] for i in order]
        return secondary, limits

    def _offer_bounds(self, t: JointBounds, i: int) -> None:
        """Offer the arena's rows [lower; upper] to the feed of ``t`` (term ``i``), made
        again for another thread or priority (the producer writes only into an offer of
        its own thread and priority, :class:`~taskqp.terms.Feed`)."""
        offer = self.bounds_offer
        assert offer is not None and t.feed is not None and self.expect is not None
        if offer.thread != get_ident() or offer.priority != t.priority:
            offer = self.bounds_offer = self.expect[i] = Offer(get_ident(), t.priority,
                                                               offer.rows)
        t.feed.offer = offer


def _unaliased(terms: Sequence[Term], expect: list[Offer | None]) -> bool:
    """False when a term's rows were written into the offer of another term's goal slot of
    the layout whose offers ``expect`` holds (:meth:`_Layout.fill`)."""
    n = len(expect)
    for i, t in enumerate(terms):
        feed = getattr(t, "feed", None)
        if feed is not None:
            w = feed.written
            if w is not None and (i >= n or w is not expect[i]) and w in expect:
                return False
    return True


def _check_bounds(t: JointBounds, nv: int) -> None:
    """InputError naming the field of a :class:`~taskqp.terms.JointBounds` that is not a
    real (nv,) array (``velocity`` may be None)."""
    for field in ("lower", "upper", "velocity"):
        value = getattr(t, field)
        if value is None and field == "velocity":
            continue
        if (not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf"
                or value.shape != (nv,)):
            got = value.shape if isinstance(value, np.ndarray) else type(value).__name__
            raise InputError(f"{t.name}: {field}: expected a real array of shape ({nv},), "
                             f"got {got}")


def _fits_bounds(t: JointBounds, shape: tuple[int]) -> bool:
    """Whether a cycle's joint bounds have the shape the layout was built with (else the
    layout is built again, which checks them: :func:`_check_bounds`)."""
    v = t.velocity
    try:  # (a try costs nothing until it catches)
        return (t.lower.shape == shape and t.upper.shape == shape
                and (v is None or v.shape == shape))
    except AttributeError:  # not arrays
        return False


def _intersect(a: JointBounds, b: JointBounds) -> JointBounds:
    if a.velocity is None or b.velocity is None:
        velocity = a.velocity if b.velocity is None else b.velocity
    else:
        velocity = np.minimum(a.velocity, b.velocity)
    return JointBounds(a.name, np.maximum(a.lower, b.lower), np.minimum(a.upper, b.upper),
                       velocity, a.priority)
