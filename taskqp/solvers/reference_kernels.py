"""Compiled cycle of the reference solver's short path (numba, optional), and its numpy twin.

:meth:`~taskqp.solvers.reference.ReferenceSolver._solve_fast` (Eq. 3.18 with a fixed
λ > 0 and at most one JointBounds) makes about ten numpy and LAPACK calls on a handful of
joints, each costing more than its arithmetic: the product of the stacked buffer, the
conditioning test, the ``dposv`` call, the avoidance blocks' batched solves, the bound
scale and the clip. With numba installed (``pip install 'taskqp[fast]'``) one kernel,
:meth:`Kernels.eq318`, does all of it from the goal rows, the secondary blocks and the
bounds (:meth:`Kernels.arena` the same from one float arena, when there is no secondary
block, :meth:`Kernels.block` with one group of blocks given, :meth:`Kernels.summed` with
the secondary sum given: the fewer arguments, the cheaper the call):

* the goal rows [√w J | √w ẋ] of up to :data:`MAX_SLOTS` slots written into the solver's
  buffer (:attr:`Kernels.filled`, the products of
  :meth:`~taskqp.solvers.objective_slot.ObjectiveSlot.fill`, bit for bit; the slots'
  ``accept`` makes fill's checks);
* z = Σ_k S_kᵀ (S_k S_kᵀ + λ² I)⁻¹ ẋ_k over the blocks S_k of ``b`` rows (Eq. 3.18's
  secondary sum, J̃ of Eq. 3.6; :func:`taskqp.solvers.reference._secondary_sum`), plus a
  given part ``z0``;
* q̇ = G⁻¹ (J_Gᵀ ẋ_G + λ² z), G = J_Gᵀ J_G + λ² I (the n × n form of
  :meth:`~taskqp.solvers.reference.ReferenceSolver._eq318_damped`), by a Cholesky
  factorisation written out here;
* the bounds of :func:`taskqp.solvers.reference.saturate` with the velocity limits: the
  scale from |q̇|·(1/v) (NaN ratios skipped), then the clip with numpy's rules (a NaN
  anywhere propagates).

The kernel takes only the cases where the numpy path's decisions are clear and gives the
rest back (a code, :data:`NUMPY`): Σ‖S‖² beyond :data:`taskqp.laws.MAX_CONDITION` λ²
(numpy's gate of its batched solve), G not well conditioned
(:func:`taskqp.laws.well_conditioned`, NaN included), a pivot that is not positive. Then
the numpy path runs from the same buffer, so its status and info are the ones given.
The arithmetic differs from BLAS/LAPACK's order, so q̇ agrees to rounding (the tests
compare with the numpy path at rtol 1e-12), not bit for bit.

The kernels are made when a :class:`~taskqp.solvers.reference.ReferenceSolver` is built
(:func:`kernels`, :func:`taskqp.compiled.build`), never at ``import taskqp`` nor inside a
cycle; without numba (or ``TASKQP_NUMBA=0``) the numpy path serves alone.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from taskqp.compiled import OPTIONS, build, inline_helpers
from taskqp.laws import MAX_CONDITION
from taskqp.solvers.dense_kernels import cho_solve as _solve
from taskqp.solvers.dense_kernels import cholesky as _cholesky

__all__ = ["DONE", "HEAD", "LAW", "MAX_BLOCK", "MAX_SLOTS", "NUMPY", "SATURATED", "Kernels",
           "arena_size", "kernels"]

#: :meth:`Kernels.eq318`'s codes: q̇ finished (status "ok"), finished and saturated
#: ("ok:saturated"), only the law's q̇ written (the caller applies the bounds: a non-finite
#: q̇, or bounds without velocity limits), nothing (the numpy path decides)
DONE, SATURATED, LAW, NUMPY = 0, 1, 2, -1

#: the largest block size the kernel solves (b × b Cholesky on the stack of the kernel)
MAX_BLOCK = 16
#: the most goal slots whose rows a kernel of :attr:`Kernels.filled` writes itself
MAX_SLOTS = 3

#: the header of the reference solver's float arena (:meth:`Kernels.arena`): λ, m (the goal
#: rows), the flags (1: joint bounds, 2: their velocity limits too) and the secondary blocks'
#: rows b (:meth:`Kernels.block`); then
#: the bounds' lower and upper (n each), 1/v (n) and the buffer Bᵀ ((n + 1) × (m + n))
HEAD = 4


def arena_size(n: int, rows: int) -> int:
    """Floats of the arena of ``n`` joints and a buffer of ``rows`` rows (:data:`HEAD`)."""
    return HEAD + 3 * n + (n + 1) * rows


def _cholesky_solve(A: np.ndarray, y: np.ndarray, k: int) -> bool:
    """Solve A x = y in place for SPD A (k × k, only its lower triangle read and overwritten
    by L, A = L Lᵀ); y becomes x. False when a pivot is not positive (or NaN)."""
    if not _cholesky(A, A, k):
        return False
    _solve(A, k, y)
    return True


def _eq318(Bt: np.ndarray, m: int, lam: float, S: np.ndarray, sx: np.ndarray, b: int,
           z0: np.ndarray, lower: np.ndarray, upper: np.ndarray, inv: np.ndarray,
           out: np.ndarray) -> tuple[int, float]:
    """Eq. 3.18 for λ > 0 and the bounds (module docstring) into ``out`` (n,).

    ``Bt`` (n + 1, ≥ m): columns [0, m) are the goal rows [J_G | ẋ_G] transposed (the
    reference solver's buffer); ``S`` (R, n), ``sx`` (R,): R/b secondary blocks of ``b``
    rows (R = 0: none); ``z0`` (n,) or (0,): a secondary part summed outside; ``lower``,
    ``upper`` (n,) or (0,): the bounds (none), ``inv`` (n,) 1/v or (0,): no velocity
    limits. Returns (code, scale): :data:`DONE`, :data:`SATURATED` (scale < 1),
    :data:`LAW` or :data:`NUMPY` (scale 1)."""
    n = Bt.shape[0] - 1
    lam2 = lam * lam
    z = np.zeros(n)
    R = S.shape[0]
    if R:
        ss = 0.0
        for r in range(R):
            for j in range(n):
                ss += S[r, j] * S[r, j]
        if not ss <= MAX_CONDITION * lam2:  # numpy's gate (NaN, inf, tiny λ): its path
            return NUMPY, 1.0
        A = np.empty((b, b))
        y = np.empty(b)
        for r0 in range(0, R, b):
            for i in range(b):
                for k in range(i + 1):
                    t = 0.0
                    for j in range(n):
                        t += S[r0 + i, j] * S[r0 + k, j]
                    A[i, k] = t
                A[i, i] += lam2
                y[i] = sx[r0 + i]
            if not _cholesky_solve(A, y, b):
                return NUMPY, 1.0
            for i in range(b):
                yi = y[i]
                for j in range(n):
                    z[j] += S[r0 + i, j] * yi
    if z0.shape[0]:
        for j in range(n):
            z[j] += z0[j]
    G = np.empty((n, n))
    trace = 0.0
    for j in range(n):
        for k in range(j + 1):
            t = 0.0
            for i in range(m):
                t += Bt[j, i] * Bt[k, i]
            G[j, k] = t
        G[j, j] += lam2
        trace += G[j, j]
        t = 0.0
        for i in range(m):
            t += Bt[j, i] * Bt[n, i]
        out[j] = t + lam2 * z[j]
    if not trace <= MAX_CONDITION * lam2:  # laws.well_conditioned (False for NaN)
        return NUMPY, 1.0
    if not _cholesky_solve(G, out, n):
        return NUMPY, 1.0
    if lower.shape[0] == 0:
        s = 0.0
        for j in range(n):
            s += out[j]
        return (DONE if math.isfinite(s) else LAW), 1.0
    s = 0.0
    for j in range(n):
        s += out[j]
    if not math.isfinite(s) or inv.shape[0] == 0:
        return LAW, 1.0
    peak = 0.0  # saturate(): the largest |q̇|·(1/v), NaN (0·inf) skipped
    for j in range(n):
        a = out[j]
        r = (a if a >= 0.0 else -a) * inv[j]
        if r > peak:
            peak = r
    scale = 1.0 / peak if peak > 1.0 else 1.0
    for j in range(n):
        a = out[j] * scale if scale != 1.0 else out[j]
        lo, hi = lower[j], upper[j]
        a = a if (a != a or a > lo) else lo  # numpy's clip: max then min, NaN propagates
        a = a if (a != a or a < hi) else hi
        out[j] = a
    return (SATURATED if scale < 1.0 else DONE), scale


def _eq318_arena(W: np.ndarray, out: np.ndarray) -> tuple[int, float]:
    """:func:`_eq318` with no secondary block and every input but ``out`` (n,) read from
    the solver's float arena ``W`` (:data:`HEAD`): two arguments to pass instead of
    eleven. The goal rows are the buffer's (their producers or the fill wrote them)."""
    none = W[0:0]
    return _from_arena(W, none.reshape((0, out.shape[0])), none, none, out)


def _eq318_block(W: np.ndarray, S: np.ndarray, sx: np.ndarray, out: np.ndarray
                 ) -> tuple[int, float]:
    """:func:`_eq318_arena` with the secondary blocks ``S`` (R, n), ``sx`` (R,) of ``b`` =
    W[3] rows: four arguments instead of eleven (a goal and a lower-level objective, the
    joint bounds written into the arena by their producer)."""
    return _from_arena(W, S, sx, W[0:0], out)


def _eq318_summed(W: np.ndarray, z0: np.ndarray, out: np.ndarray) -> tuple[int, float]:
    """:func:`_eq318_arena` with the secondary sum ``z0`` (n,) made outside (blocks of more
    than :data:`MAX_BLOCK` rows, several groups): three arguments instead of eleven."""
    none = W[0:0]
    return _from_arena(W, none.reshape((0, out.shape[0])), none, z0, out)


def _from_arena(W: np.ndarray, S: np.ndarray, sx: np.ndarray, z0: np.ndarray,
                out: np.ndarray) -> tuple[int, float]:
    """:func:`_eq318` with λ, m, the flags, b (W[3]), the goal rows and the bounds read
    from the solver's float arena ``W`` (:data:`HEAD`); the rest given."""
    n = out.shape[0]
    lam = W[0]
    m = int(W[1])
    flags = int(W[2])
    b = max(int(W[3]), 1)
    rows = m + n
    start = HEAD + 3 * n
    Bt = W[start : start + (n + 1) * rows].reshape((n + 1, rows))
    none = W[0:0]
    lower = W[HEAD : HEAD + n] if flags & 1 else none
    upper = W[HEAD + n : HEAD + 2 * n] if flags & 1 else none
    inv = W[HEAD + 2 * n : HEAD + 3 * n] if flags & 2 else none
    return _eq318(Bt, m, lam, S, sx, b, z0, lower, upper, inv, out)


def _copy_rows(Bt: np.ndarray, J: np.ndarray, x: np.ndarray, sw: float, start: int,
               copy_J: int) -> None:
    """Columns [start, start + m) of ``Bt`` set to [√w J | √w ẋ]ᵀ (J only when ``copy_J``):
    the copy of :meth:`~taskqp.solvers.objective_slot.ObjectiveSlot.fill`, the same
    products (√w = 1.0 for w = 1: exact)."""
    n = Bt.shape[0] - 1
    m = x.shape[0]
    if copy_J:
        for i in range(m):
            for j in range(n):
                Bt[j, start + i] = J[i, j] * sw
    for i in range(m):
        Bt[n, start + i] = x[i] * sw


def _eq318_1(Bt: np.ndarray, m: int, lam: float,
             J0: np.ndarray, x0: np.ndarray, s0: float, a0: int, c0: int,
             S: np.ndarray, sx: np.ndarray, b: int, z0: np.ndarray, lower: np.ndarray,
             upper: np.ndarray, inv: np.ndarray, out: np.ndarray) -> tuple[int, float]:
    """:func:`_eq318` after writing the goal rows of one slot (:func:`_copy_rows`)."""
    _copy_rows(Bt, J0, x0, s0, a0, c0)
    return _eq318(Bt, m, lam, S, sx, b, z0, lower, upper, inv, out)


def _eq318_2(Bt: np.ndarray, m: int, lam: float,
             J0: np.ndarray, x0: np.ndarray, s0: float, a0: int, c0: int,
             J1: np.ndarray, x1: np.ndarray, s1: float, a1: int, c1: int,
             S: np.ndarray, sx: np.ndarray, b: int, z0: np.ndarray, lower: np.ndarray,
             upper: np.ndarray, inv: np.ndarray, out: np.ndarray) -> tuple[int, float]:
    """:func:`_eq318` after writing the goal rows of two slots (:func:`_copy_rows`)."""
    _copy_rows(Bt, J0, x0, s0, a0, c0)
    _copy_rows(Bt, J1, x1, s1, a1, c1)
    return _eq318(Bt, m, lam, S, sx, b, z0, lower, upper, inv, out)


def _eq318_3(Bt: np.ndarray, m: int, lam: float,
             J0: np.ndarray, x0: np.ndarray, s0: float, a0: int, c0: int,
             J1: np.ndarray, x1: np.ndarray, s1: float, a1: int, c1: int,
             J2: np.ndarray, x2: np.ndarray, s2: float, a2: int, c2: int,
             S: np.ndarray, sx: np.ndarray, b: int, z0: np.ndarray, lower: np.ndarray,
             upper: np.ndarray, inv: np.ndarray, out: np.ndarray) -> tuple[int, float]:
    """:func:`_eq318` after writing the goal rows of three slots (:func:`_copy_rows`)."""
    _copy_rows(Bt, J0, x0, s0, a0, c0)
    _copy_rows(Bt, J1, x1, s1, a1, c1)
    _copy_rows(Bt, J2, x2, s2, a2, c2)
    return _eq318(Bt, m, lam, S, sx, b, z0, lower, upper, inv, out)


class Kernels:
    """The compiled kernel (numba), compiled or loaded from numba's cache for a fixed
    signature when made."""

    def __init__(self, numba: Any) -> None:
        from numba.extending import is_jitted

        nt: Any = numba.types
        f8, i8 = nt.float64, nt.int64
        # a term's arrays: any layout, writable (a read-only one, rare, costs twice as much
        # to pass: the numpy path takes it; a constant J is copied by its slot, not here);
        # the solver's own: C-contiguous. Flags as int64 (a bool costs more to pass).
        a1, a2 = nt.Array(f8, 1, "A"), nt.Array(f8, 2, "A")
        c1, c2 = nt.Array(f8, 1, "C"), nt.Array(f8, 2, "C")
        # the helpers the kernels call, made jitted functions under their module names
        # before the kernels that name them are compiled
        inline_helpers(numba, globals(), ("_cholesky", "_solve"))  # (dense_kernels' loops)
        if not is_jitted(_cholesky_solve):
            globals()["_cholesky_solve"] = numba.njit(
                nt.boolean(c2, c1, i8), inline="always", **OPTIONS)(_cholesky_solve)
        if not is_jitted(_copy_rows):
            globals()["_copy_rows"] = numba.njit(
                nt.none(c2, a2, a1, f8, i8, i8), inline="always", **OPTIONS)(_copy_rows)
        tail = (a2, a1, i8, c1, a1, a1, c1, c1)  # S, sx, b, z0, lower, upper, inv, out
        if not is_jitted(_eq318):
            globals()["_eq318"] = numba.njit(
                [nt.Tuple((i8, f8))(c2, i8, f8, *tail)], **OPTIONS)(_eq318)
        slot = (a2, a1, f8, i8, i8)  # J, ẋ, √w, start, copy_J (_copy_rows)
        #: the kernel after 0, 1, 2 or 3 goal slots' copies (:meth:`eq318` for 0)
        self.filled: tuple[Any, ...] = (globals()["_eq318"], *(
            numba.njit([nt.Tuple((i8, f8))(c2, i8, f8, *(slot * k), *tail)], **OPTIONS)(fn)
            for k, fn in ((1, _eq318_1), (2, _eq318_2), (3, _eq318_3))))
        self.eq318: Any = self.filled[0]
        if not is_jitted(_from_arena):
            globals()["_from_arena"] = numba.njit(inline="always", **OPTIONS)(_from_arena)
        #: :func:`_eq318_arena`: the law and the bounds from the solver's arena
        self.arena: Any = numba.njit([nt.Tuple((i8, f8))(c1, c1)], **OPTIONS)(_eq318_arena)
        #: :func:`_eq318_block`: the same with the secondary blocks given
        self.block: Any = numba.njit([nt.Tuple((i8, f8))(c1, a2, a1, c1)],
                                     **OPTIONS)(_eq318_block)
        #: :func:`_eq318_summed`: the same with the secondary sum given
        self.summed: Any = numba.njit([nt.Tuple((i8, f8))(c1, c1, c1)],
                                      **OPTIONS)(_eq318_summed)


def kernels() -> Kernels | None:
    """The compiled kernels, or None for the numpy path (:func:`taskqp.compiled.build`)."""
    return build("reference solver", Kernels)
