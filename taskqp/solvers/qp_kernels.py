r"""Compiled kernel of the QP mode's one-level shortcuts (numba; optional).

:func:`single_shortcut` does in one call what :meth:`Cascade.single
<taskqp.solvers.qp_cascade.Cascade.single>` does with numpy and LAPACK before the
back-end: the Gram product ``M = [A b; √d I 0]ᵀ[A b; √d I 0]`` (``H = AᵀA + dI`` and
``r = Aᵀb``, :mod:`taskqp.solvers.qp_plan`), the condition test ``tr H ≤ MAX_CONDITION · d``
(:func:`taskqp.laws.well_conditioned`), the Cholesky solve ``x* = H⁻¹ r``
(``qp_shortcut.kept_minimiser``) and ``qp_shortcut.factored_shortcut`` on that factor:
last cycle's rows W held at their bounds (the closed-form KKT step
``x = x* − Y λ``, ``Y = H⁻¹ C_Wᵀ``, ``(C_W Y) λ = C_W x* − b_W``), the unconstrained
minimiser checked against every row, then up to ``refine`` refinements of W — each
answer accepted only by the KKT checks of :mod:`taskqp.solvers.qp_shortcut`
(``_meets_kkt`` over floats for at most 48 rows, its numpy form above), in the same
order, so the kernel takes the route the numpy code takes. The numpy code is the
definition; ``tests/solvers/test_qp_kernels.py`` compares the two.

The Cholesky factorisations are written out (lower, ``H = L Lᵀ``; a pivot that is not
> 0, or NaN, fails as LAPACK's ``dpotrf`` does): for the n ≤ ~64 of a robot they cost
less than a LAPACK call's argument checks. The float sums run in another order than
BLAS's, so results agree with the numpy path to rounding (not bit for bit).

Arena
-----
A numba call pays for each argument it types (~0.3 µs each on the bench machine), so
the kernel takes two arrays: the plan's float arena ``f`` — ``d``, then ``Jxd``, ``M``,
``C``, ``lu``, the answer ``x`` and the kernel's work space, the plan's buffers being
views of it (:class:`~taskqp.solvers.qp_plan.Plan`, :func:`arena_views`) — and an int
arena ``iw`` (:func:`int_arena`: the sizes n, mo, m, whether C may hold NaN/inf, the
refinements, the held guess's size, the joint-limit boxes' first rows, the guess's
codes and room for a refined W's), kept by the cascade beside the plan.

A held row set W is passed as codes ``4·row + 2·upper + free`` (``upper``: held at the
upper bound, else the lower; ``free``: an equality, lo = up, whose multiplier may have
either sign), the form of :class:`~taskqp.solvers.qp_shortcut.ActiveSet` the kernel reads.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from taskqp.compiled import OPTIONS, build, inline_helpers
from taskqp.laws import MAX_CONDITION
from taskqp.solvers.dense_kernels import cho_solve as _solve
from taskqp.solvers.dense_kernels import cholesky as _cholesky
from taskqp.solvers.qp_shortcut import EQUALITY_BAND

__all__ = ["ROUTE_DECLINED", "ROUTE_FREE", "ROUTE_GUESS", "ROUTE_NONE", "ROUTE_REFINED",
           "ROUTE_SKIP", "QPKernels", "arena_size", "arena_views", "carry_codes", "codes_of",
           "held_codes", "int_arena", "kernels", "load_guess"]

#: C holds NaN/inf: the shortcuts are not tried (``Cascade.single``'s finiteness test)
ROUTE_SKIP = -2
#: no minimiser: H ill-conditioned, its Cholesky factorisation failed, or x* not finite
ROUTE_DECLINED = -1
#: the unconstrained minimiser meets every row
ROUTE_FREE = 0
#: the guess W held at its bounds meets the KKT conditions
ROUTE_GUESS = 1
#: a refinement of W (written to ``iwork[:k]``) meets them
ROUTE_REFINED = 2
#: factorised, no shortcut passed: the back-end decides
ROUTE_NONE = 3

_HELD_TOL = 1e-9  # qp_shortcut._HELD_TOL
_FEW_ROWS = 48  # qp_shortcut._FEW_ROWS: up to this many rows, _meets_kkt_floats' semantics


def codes_of(rows: np.ndarray, upper: np.ndarray, free: np.ndarray) -> np.ndarray:
    """The codes ``4·row + 2·upper + free`` (int64) of a held row set (module docstring)."""
    return np.asarray(rows, dtype=np.int64) * 4 + np.asarray(upper, dtype=np.int64) * 2 + \
        np.asarray(free, dtype=np.int64)


def _work_size(n: int, m: int) -> int:
    """Floats of the kernel's work space (n variables, m rows)."""
    return 3 * n * n + 4 * n + 4 * m


def arena_size(n: int, mo: int, m: int) -> int:
    """Floats of the arena :func:`single_shortcut` reads (module docstring, "Arena")."""
    return 1 + mo * (n + 1) + (n + 1) * (n + 1) + m * n + 2 * m + n + _work_size(n, m)


def arena_views(f: np.ndarray, n: int, mo: int, m: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arena's blocks ``Jxd`` (mo, n + 1), ``M`` (n + 1, n + 1), ``C`` (m, n), ``lu``
    (2, m) and ``x`` (n,) (views; ``f[0]`` holds d)."""
    o = 1
    Jxd = f[o:o + mo * (n + 1)].reshape(mo, n + 1)
    o += mo * (n + 1)
    M = f[o:o + (n + 1) * (n + 1)].reshape(n + 1, n + 1)
    o += (n + 1) * (n + 1)
    C = f[o:o + m * n].reshape(m, n)
    o += m * n
    lu = f[o:o + 2 * m].reshape(2, m)
    o += 2 * m
    return Jxd, M, C, lu, f[o:o + n]


_HEAD = 7  # the int arena's header: n, mo, m, check_c, refine, k of the guess, boxes


def int_arena(n: int, mo: int, m: int, check_c: bool, refine: int, boxes: list[int]
              ) -> np.ndarray:
    """The int arena of :func:`single_shortcut`: its header, the boxes' first rows, the
    guess's codes (n) and the refined W's (n) (module docstring, "Arena")."""
    iw = np.zeros(_HEAD + len(boxes) + 2 * n, dtype=np.int64)
    iw[:_HEAD] = (n, mo, m, int(check_c), refine, 0, len(boxes))
    iw[_HEAD:_HEAD + len(boxes)] = boxes
    return iw


def load_guess(iw: np.ndarray, codes: np.ndarray | None) -> None:
    """Put a guess's codes (None or empty: no guess) into the int arena."""
    k = 0 if codes is None else codes.shape[0]
    n, nb = int(iw[0]), int(iw[6])
    if k > n:  # more held rows than variables: no closed-form step (not usable)
        k = 0
    if k:
        assert codes is not None
        iw[_HEAD + nb:_HEAD + nb + k] = codes
    iw[5] = k


def carry_codes(codes: Any, start: int, old: Any, new: Any, k: int, out: Any
                ) -> int:  # pragma: no cover - compiled
    """:func:`~taskqp.solvers.qp_shortcut.carried` for one block of moved rows, on the
    codes: each held code ``4·row + 2·upper + free`` whose row ``start + i`` had key
    ``old[i]`` goes to ``start + j``, j the first of the ``k`` filled rows whose key
    ``new[j]`` is that key, and leaves when there is none; a code outside the block stays.
    The codes kept go to ``out`` (at least as long as ``codes``) sorted, each once (the
    set ``carried`` builds); returns how many."""
    n = 0
    m_old = old.shape[0]
    for t in range(codes.shape[0]):
        c = codes[t]
        r = c >> 2
        i = r - start
        if 0 <= i < m_old:
            key = old[i]
            r = -1
            for j in range(k):
                if new[j] == key:
                    r = start + j
                    break
        if r >= 0:
            x = 4 * r + (c & 3)
            p = n  # insertion into the sorted codes so far, a repeat dropped
            while p > 0 and out[p - 1] > x:
                p -= 1
            if p > 0 and out[p - 1] == x:
                continue
            for s in range(n, p, -1):
                out[s] = out[s - 1]
            out[p] = x
            n += 1
    return n


# ------------------------------------------------------------- helpers
def _product(C: Any, x: Any, out: Any) -> None:
    """``out = C x``."""
    m, n = C.shape
    for i in range(m):
        s = 0.0
        for t in range(n):
            s += C[i, t] * x[t]
        out[i] = s


def _held_step(L: Any, S: Any, Yt: Any, x0: Any, C: Any, lo: Any, up: Any, codes: Any,
               k: int, lam: Any, b: Any, x: Any, cx: Any) -> bool:
    """``qp_shortcut._held_step``: with the rows ``codes[:k]`` held, ``x`` (n,), ``λ`` (k,),
    ``C x`` (m,) and the bounds ``b_W`` (k,) they are held at; False when it cannot be
    solved (``C_W Y`` not positive definite, λ not finite). ``Yt`` (≥ k, n) holds Yᵀ."""
    n = x0.shape[0]
    for j in range(k):
        row = codes[j] >> 2
        for t in range(n):
            Yt[j, t] = C[row, t]
        _solve(L, n, Yt[j])  # a column of Y = H⁻¹ C_Wᵀ
        b[j] = up[row] if codes[j] & 2 else lo[row]
    for i in range(k):
        ri = codes[i] >> 2
        for j in range(k):  # S = C_W Y (k × k)
            s = 0.0
            for t in range(n):
                s += C[ri, t] * Yt[j, t]
            S[i, j] = s
        s = 0.0
        for t in range(n):
            s += C[ri, t] * x0[t]
        lam[i] = s - b[i]  # C_W x* − b_W
    if not _cholesky(S, S, k):
        return False
    _solve(S, k, lam)
    total = 0.0
    for i in range(k):
        total += lam[i]
    if not math.isfinite(total):  # (an infinite bound held: no step)
        return False
    for t in range(n):
        s = x0[t]
        for j in range(k):
            s -= Yt[j, t] * lam[j]
        x[t] = s
    _product(C, x, cx)
    return True


def _meets_kkt(codes: Any, k: int, lam: Any, cx: Any, b: Any, lo: Any, up: Any,
               scratch: Any) -> bool:
    """``qp_shortcut._meets_kkt``: multipliers of the right sign, every held row at its
    bound to rounding, every row within its bounds — compared as ``_meets_kkt_floats``
    does for at most 48 rows (held rows at their bound), else as the numpy form (held rows
    within rounding of their bounds). Every comparison fails for NaN."""
    m = cx.shape[0]
    for i in range(k):
        code = codes[i]
        sign = 0.0 if code & 1 else (1.0 if code & 2 else -1.0)
        if not lam[i] * sign >= 0.0:
            return False
    if m <= _FEW_ROWS:
        for t in range(m):
            scratch[t] = cx[t]
        for i in range(k):
            row = codes[i] >> 2
            if not abs(scratch[row] - b[i]) <= _HELD_TOL:
                return False
            scratch[row] = b[i]
        for t in range(m):  # noqa: SIM110 - a kernel loop (numba takes no generators)
            if not (lo[t] <= scratch[t] and scratch[t] <= up[t]):
                return False
        return True
    for t in range(m):
        scratch[t] = 0.0
    for i in range(k):
        scratch[codes[i] >> 2] = _HELD_TOL
    for t in range(m):
        slack = scratch[t]
        if not (lo[t] - cx[t] - slack <= 0.0 and cx[t] - up[t] - slack <= 0.0):
            return False
    for i in range(k):  # noqa: SIM110 - a kernel loop (numba takes no generators)
        if not abs(cx[codes[i] >> 2] - b[i]) <= _HELD_TOL:
            return False
    return True


def _refine(L: Any, S: Any, Yt: Any, x0: Any, C: Any, lo: Any, up: Any, w: Any, k: int,
            has_lam: bool, lam: Any, b: Any, x: Any, cx: Any, slack: Any, scratch: Any,
            steps: int) -> int:
    """``qp_shortcut._refined`` from W = ``w[:k]`` (sorted codes) whose step gave ``λ`` (when
    ``has_lam``; k = 0: none) and ``cx`` (for W = ∅: C x*): the most violated row added,
    else the most wrong-signed multiplier's row dropped; the size of the W in ``w`` whose
    step meets the KKT conditions (its ``x`` in ``x``), or −1."""
    m, n = lo.shape[0], x0.shape[0]
    for t in range(m):
        slack[t] = 0.0
    for i in range(k):
        slack[w[i] >> 2] = _HELD_TOL
    for _ in range(steps):
        worst = -1
        top = 0.0
        for t in range(m):  # np.argmax(np.maximum(lo − cx, cx − up) − slack)
            a = lo[t] - cx[t]
            c = cx[t] - up[t]
            if a != a or c != c:
                return -1  # NaN: np.argmax finds it, and it is not finite
            v = (a if a >= c else c) - slack[t]
            if worst < 0 or v > top:
                worst, top = t, v
        if not math.isfinite(top):
            return -1
        if top > 0.0:  # a row crossed: hold it on the side it crosses
            if k >= n:
                return -1
            pos = k  # its place in the sorted codes
            for i in range(k):
                row = w[i] >> 2
                if row == worst:
                    return -1
                if row > worst:
                    pos = i
                    break
            code = 4 * worst + (2 if cx[worst] > up[worst] else 0) + \
                (1 if up[worst] - lo[worst] <= EQUALITY_BAND else 0)
            for i in range(k, pos, -1):
                w[i] = w[i - 1]
            w[pos] = code
            k += 1
        else:
            if not has_lam:
                return -1
            drop = -1
            low = 0.0
            for i in range(k):  # np.argmin(λ · sign), taken when < 0
                code = w[i]
                v = lam[i] * (0.0 if code & 1 else (1.0 if code & 2 else -1.0))
                if drop < 0 or v < low:
                    drop, low = i, v
            if not low < 0.0:
                return -1  # every row met, every sign right, yet not accepted: rounding
            for i in range(drop, k - 1):
                w[i] = w[i + 1]
            k -= 1
            if k == 0:
                return -1  # W = ∅: the unconstrained minimiser, already refused
        if not _held_step(L, S, Yt, x0, C, lo, up, w, k, lam, b, x, cx):
            return -1
        if _meets_kkt(w, k, lam, cx, b, lo, up, scratch):
            return k
        has_lam = True
        for t in range(m):
            slack[t] = 0.0
        for i in range(k):
            slack[w[i] >> 2] = _HELD_TOL
    return -1


# -------------------------------------------------------------- kernel
def _finite_rows(C: Any, m: int, n: int) -> bool:
    """Whether the rows ``C[:m, :n]`` hold no NaN/inf: their sum, in row order, is finite
    (huge finite entries whose sum overflows fail it too)."""
    total = 0.0
    for i in range(m):
        for t in range(n):
            total += C[i, t]
    return math.isfinite(total)


def _single(Abd: Any, M: Any, C: Any, lu: Any, d: float, check_c: bool, guess: Any,
            refine: int, boxes: Any, work: Any, iwork: Any, x: Any) -> tuple[int, int]:
    """The one-level path's shortcuts (module docstring): ``M = Abdᵀ Abd`` (always written:
    the back-end reads it), then the route (``ROUTE_*``) and the size k of the held set.

    ``C`` (m, n) the rows (the identity for identity rows: the same products), ``lu`` (2, m)
    their bounds; ``check_c``: C may hold NaN/inf (then :data:`ROUTE_SKIP`); ``guess`` the
    codes of last cycle's W (empty: none; ignored when it has more rows than variables);
    ``boxes`` the first rows of the joint-limit boxes (n rows each), which ``x`` is clipped
    into when a held row is one of theirs; ``work`` the work space, ``iwork`` (n,) room
    for a refined W; the answer in ``x`` (n,), a refined W's codes in ``iwork[:k]``."""
    n = x.shape[0]
    rows_b, cols = Abd.shape
    for i in range(cols):  # the Gram product, both triangles
        for j in range(i, cols):
            s = 0.0
            for t in range(rows_b):
                s += Abd[t, i] * Abd[t, j]
            M[i, j] = s
            M[j, i] = s
    lo, up = lu[0], lu[1]
    m = lo.shape[0]
    if check_c and not _finite_rows(C, m, n):
        return -2, 0
    trace = 0.0
    for i in range(n):
        trace += M[i, i]
    if not trace <= MAX_CONDITION * d:  # taskqp.laws.well_conditioned (False for NaN)
        return -1, 0
    nn = n * n
    L = work[:nn].reshape((n, n))
    S = work[nn:2 * nn].reshape((n, n))
    Yt = work[2 * nn:3 * nn].reshape((n, n))
    o = 3 * nn
    x0, lam, b, xs = work[o:o + n], work[o + n:o + 2 * n], work[o + 2 * n:o + 3 * n], \
        work[o + 3 * n:o + 4 * n]
    o += 4 * n
    cx, cx0, slack, scratch = work[o:o + m], work[o + m:o + 2 * m], work[o + 2 * m:o + 3 * m], \
        work[o + 3 * m:o + 4 * m]
    if not _cholesky(M, L, n):
        return -1, 0
    total = 0.0
    for i in range(n):
        x0[i] = M[i, n]
    _solve(L, n, x0)
    for i in range(n):
        total += x0[i]
    if not math.isfinite(total):
        return -1, 0
    route, k = _factored(L, S, Yt, x0, C, lo, up, guess, refine, lam, b, xs, cx, cx0, slack,
                         scratch, iwork)
    if route == 0:
        for i in range(n):
            x[i] = x0[i]
    elif route == 1:
        _clip_held(xs, guess, k, boxes, lo, up, x)
    elif route == 2:
        _clip_held(xs, iwork, k, boxes, lo, up, x)
    return route, k


def _factored(L: Any, S: Any, Yt: Any, x0: Any, C: Any, lo: Any, up: Any, guess: Any,
              refine: int, lam: Any, b: Any, xs: Any, cx: Any, cx0: Any, slack: Any,
              scratch: Any, iwork: Any) -> tuple[int, int]:
    """``qp_shortcut.factored_shortcut`` on the factor ``L`` of H and ``x0`` = x* (n,) over
    the rows ``lo ≤ C x ≤ up`` (m): the route and the size k of the held set — the guess
    ``guess`` (its codes; usable when 0 < k ≤ n) held, its answer in ``xs``
    (:data:`ROUTE_GUESS`); x* meeting every row (:data:`ROUTE_FREE`: the answer is ``x0``);
    a refinement, its codes in ``iwork[:k]`` and its answer in ``xs``
    (:data:`ROUTE_REFINED`); else :data:`ROUTE_NONE`."""
    n, m = x0.shape[0], lo.shape[0]
    if m == 0:
        return 0, 0
    kg = guess.shape[0]
    usable = 0 < kg <= n
    stepped = False
    if usable:  # last cycle's rows held (qp_shortcut.factored_shortcut's order)
        stepped = _held_step(L, S, Yt, x0, C, lo, up, guess, kg, lam, b, xs, cx)
        if stepped and _meets_kkt(guess, kg, lam, cx, b, lo, up, scratch):
            return 1, kg
    _product(C, x0, cx0)
    feasible = True
    for t in range(m):
        if not (lo[t] <= cx0[t] and cx0[t] <= up[t]):
            feasible = False
            break
    if feasible:
        return 0, 0
    if refine <= 0 or (usable and not stepped):
        return 3, 0
    k = 0
    if usable:
        for i in range(kg):
            iwork[i] = guess[i]
        k = kg
    else:
        for t in range(m):
            cx[t] = cx0[t]
    k = _refine(L, S, Yt, x0, C, lo, up, iwork, k, usable, lam, b, xs, cx, slack, scratch,
                refine)
    if k < 0:
        return 3, 0
    return 2, k


def _clip_held(xs: Any, codes: Any, k: int, boxes: Any, lo: Any, up: Any, x: Any) -> None:
    """``x = xs``, clipped into every joint-limit box when a held row is a box row
    (``Cascade.single``: every other row met its bounds exactly)."""
    n = x.shape[0]
    for i in range(n):
        x[i] = xs[i]
    held_box = False
    for i in range(k):
        row = codes[i] >> 2
        for s in boxes:
            if s <= row < s + n:
                held_box = True
    if held_box:  # (the held step's bounds are not NaN: the KKT checks compared them)
        for s in boxes:
            for i in range(n):
                x[i] = min(max(x[i], lo[s + i]), up[s + i])


def held_codes(iw: np.ndarray, k: int) -> np.ndarray:
    """A copy of the k codes of the guess in the int arena (a refined W after
    :data:`ROUTE_REFINED`)."""
    g = _HEAD + int(iw[6])
    return iw[g:g + k].copy()


def single_shortcut(f: Any, iw: Any) -> tuple[int, int]:
    """The one-level path's shortcuts on the arenas (module docstring, "Arena"): the route
    (``ROUTE_*``) and the size k of the held set; ``M`` and ``x`` written into ``f``. A
    refined W replaces the guess in ``iw`` (it is the next cycle's); after the unconstrained
    minimiser the guess is cleared (the caller forgets it too)."""
    n, mo, m = iw[0], iw[1], iw[2]
    kg, nb = iw[5], iw[6]
    o = 1
    Abd = f[o:o + mo * (n + 1)].reshape((mo, n + 1))
    o += mo * (n + 1)
    M = f[o:o + (n + 1) * (n + 1)].reshape((n + 1, n + 1))
    o += (n + 1) * (n + 1)
    C = f[o:o + m * n].reshape((m, n))
    o += m * n
    lu = f[o:o + 2 * m].reshape((2, m))
    o += 2 * m
    x = f[o:o + n]
    work = f[o + n:]
    g = _HEAD + nb
    boxes, guess, w = iw[_HEAD:g], iw[g:g + kg], iw[g + n:g + 2 * n]
    route, k = _single(Abd, M, C, lu, f[0], iw[3] != 0, guess, iw[4], boxes, work, w, x)
    if route == 2:
        for i in range(k):
            iw[g + i] = w[i]
        iw[5] = k
    elif route == 0:
        iw[5] = 0
    return route, k


# ------------------------------------------------------ the cascade's kernel
#: the cascade's kernel answered every level (:func:`cascade_shortcut`)
CASCADE_DONE = 0
#: NaN bounds, crossed bounds or NaN/inf in C (``Cascade._screen`` decides)
CASCADE_SCREEN = 1
#: a level had no shortcut answer (ill-conditioned, NaN/inf, no route passed)
CASCADE_LEVEL = 2
#: a level's freedom n_z differs from the one its guess was loaded for (the key)
CASCADE_KEY = 3
#: a singular value within :data:`RANK_TIE` of the rank threshold
CASCADE_TIE = 4
#: the locks used up every direction with levels left (``Cascade._check_only``)
CASCADE_NO_FREEDOM = 5
#: q̇ not finite (``Cascade._finish``)
CASCADE_NONFINITE = 6
#: a level below the locks answered by its least-squares step checked in q̇
#: (``qp_shortcut.lifted_minimiser``)
ROUTE_LIFTED = 4

#: A singular value this close to the rank threshold, relative to ``max(σ_max, ‖A‖_F/√m)``,
#: is a tie the kernel leaves to the numpy path: its sums run in another order, so its
#: ``A Z`` and singular values differ from numpy's by rounding (≲ 1e-14 of that scale for
#: the row counts of a robot's levels), far below this and far below the threshold itself
#: (rank_tol of the scale, 1e-9 by default; with rank_tol = 0 every rounding-size value
#: is a tie: the numpy path decides).
RANK_TIE = 1e-12
#: Rows of the levels above, seen from a lower level, admit its answer with this margin
#: (``qp_cascade._INHERIT_MARGIN``, the same value).
INHERIT_MARGIN = 1e-10

_CHEAD = 7  # the cascade's int arena header: n, mo, m, check_c, refine, levels, boxes
_LEVEL = 10  # ints per level (cascade_int_arena)


def cascade_int_arena(n: int, mo: int, m: int, check_c: bool, refine: int, boxes: list[int],
                      levels: list[tuple[int, int, int, int, bool]]) -> np.ndarray:
    """The int arena of :func:`cascade_shortcut`: the header, the boxes' first rows, per
    level ``(o0, o1, n0, m1, lock, n_z of its key, k of its guess, route, k, n_z)`` and
    per level room for a guess's codes (n) and a refined W's (n)."""
    nl, nb = len(levels), len(boxes)
    iw = np.zeros(_CHEAD + nb + nl * (_LEVEL + 2 * n), dtype=np.int64)
    iw[:_CHEAD] = (n, mo, m, int(check_c), refine, nl, nb)
    iw[_CHEAD:_CHEAD + nb] = boxes
    lev = iw[_CHEAD + nb:_CHEAD + nb + nl * _LEVEL].reshape(nl, _LEVEL)
    for k, (o0, o1, n0, m1, lock) in enumerate(levels):
        lev[k, :6] = (o0, o1, n0, m1, int(lock), n)
    lev[1:, 5] = -1  # (below level 0 the freedom is not known before the first cycle)
    lev[:, 9] = -1
    return iw


def cascade_levels(iw: np.ndarray) -> np.ndarray:
    """The per-level block ``(levels, 10)`` of the int arena (a view)."""
    nl, nb = int(iw[5]), int(iw[6])
    return iw[_CHEAD + nb:_CHEAD + nb + nl * _LEVEL].reshape(nl, _LEVEL)


def cascade_codes(iw: np.ndarray, k: int) -> np.ndarray:
    """Level k's guess codes region (n,) of the int arena (a view)."""
    n, nl, nb = int(iw[0]), int(iw[5]), int(iw[6])
    g = _CHEAD + nb + nl * _LEVEL + k * 2 * n
    return iw[g:g + n]


def cascade_refined(iw: np.ndarray, k: int) -> np.ndarray:
    """Level k's refined W region (n,) of the int arena (a view): the W the kernel found
    in this call (``lev[k, 7] = ROUTE_REFINED``, ``lev[k, 8]`` codes), which it copies over
    the guess only when every level passed."""
    n, nl, nb = int(iw[0]), int(iw[5]), int(iw[6])
    g = _CHEAD + nb + nl * _LEVEL + k * 2 * n + n
    return iw[g:g + n]


def cascade_reached(iw: np.ndarray) -> int:
    """The last level the kernel's call reached (``lev[k, 9] ≥ 0``): after
    ``CASCADE_LEVEL``, the one the shortcuts declined."""
    reached = cascade_levels(iw)[:, 9].tolist()
    return max(k for k, nz in enumerate(reached) if nz >= 0)


def cascade_views(g: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's float arena's answer ``q`` (n,) and its q̇* ``qd`` (n,) (views; after a
    ``CASCADE_LEVEL`` decline at level k, ``qd`` is q̇*_{k−1}, the last level answered)."""
    o = 1 + n + 2 * n * n  # rank_tol, q, then the work space's Z and next Z (_cascade)
    return g[1:1 + n], g[o:o + n]


def load_level_guess(iw: np.ndarray, k: int, codes: np.ndarray | None) -> None:
    """Put level k's guess codes into the int arena: None is no guess (k = 0); more rows
    than variables a guess that cannot be held (k = −1: the rows route, not the lifted
    step, as ``Cascade._solve_level`` with a guess)."""
    lev = cascade_levels(iw)
    if codes is None:
        lev[k, 6] = 0
    elif codes.shape[0] > int(iw[0]) or codes.shape[0] == 0:
        lev[k, 6] = -1
    else:
        cascade_codes(iw, k)[:codes.shape[0]] = codes
        lev[k, 6] = codes.shape[0]


def cascade_float_size(n: int, mo: int, m: int) -> int:
    """Floats of the cascade kernel's own arena: rank_tol, q̇ (n), then its work space."""
    return 1 + n + 2 * n * n + 2 * n + mo * (n + 1) + (n + 1) * (n + 1) + 3 * n * n + \
        4 * n + m * n + 6 * m


def _full_rank(W: Any, rank_tol: float, scale: float, G: Any) -> bool:
    """Whether every singular value of ``A Z`` (m × n_z, m ≤ n_z; ``W`` (n_z, m) holds its
    transpose) is certainly above the rank threshold of ``Cascade._lock``, ``rank_tol ·
    max(σ_max, scale)``, and far from it, for this ``A Z`` and for numpy's, which differs by
    rounding: then dgesdd's rank is m and the null space is the orthogonal complement of
    the rows (:func:`_complement`), without the SVD.

    With T = max(‖A Z‖_F, scale) ≥ max(σ_max, scale) and c = max((2 rank_tol T)², 1e-10 T²),
    the Cholesky factorisation of ``G = (A Z)(A Z)ᵀ − c I`` (in ``G``, m × m) succeeds only
    when λ_min((A Z)(A Z)ᵀ) > c − ε, the rounding ε of the product and the factorisation
    being ≲ 1e-14 T² ≪ c: so σ_min > 1.99 rank_tol T (at least 1e-5 T), clear of the
    threshold by far more than :data:`RANK_TIE` and than the rounding of either ``A Z``."""
    nz, m = W.shape
    s = 0.0
    for i in range(nz):
        for j in range(m):
            s += W[i, j] * W[i, j]
    top = max(math.sqrt(s), scale)
    if not (top > 0.0 and math.isfinite(top)):
        return False
    c = max(4.0 * rank_tol * rank_tol, 1e-10) * top * top
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for t in range(nz):
                s += W[t, i] * W[t, j]
            G[i, j] = s - c if i == j else s
    return _cholesky(G, G, m)


def _complement(W: Any, beta: Any, Q: Any) -> bool:
    """``Q`` (n_z, n_z − m): an orthonormal basis of the orthogonal complement of the
    columns of ``W`` (n_z, m, rank m; overwritten by its Householder vectors, ``beta``
    (≥ m) their factors): the last n_z − m columns of Q in W = QR, ``H_0 ⋯ H_{m−1}`` applied
    to ``[0; I]``. False when a column is zero (rank < m)."""
    nz, m = W.shape
    for j in range(m):
        s = 0.0
        for i in range(j, nz):
            s += W[i, j] * W[i, j]
        norm = math.sqrt(s)
        alpha = -norm if W[j, j] >= 0.0 else norm  # (the sign that does not cancel)
        W[j, j] -= alpha  # v = x − α e_j
        vv = 0.0
        for i in range(j, nz):
            vv += W[i, j] * W[i, j]
        if not vv > 0.0:
            return False
        beta[j] = 2.0 / vv
        for c in range(j + 1, m):  # H_j = I − β v vᵀ on the columns to its right
            s = 0.0
            for i in range(j, nz):
                s += W[i, j] * W[i, c]
            f = beta[j] * s
            for i in range(j, nz):
                W[i, c] -= f * W[i, j]
    nq = nz - m
    for i in range(nz):
        for c in range(nq):
            Q[i, c] = 1.0 if i == m + c else 0.0
    for j in range(m - 1, -1, -1):
        for c in range(nq):
            s = 0.0
            for i in range(j, nz):
                s += W[i, j] * Q[i, c]
            f = beta[j] * s
            for i in range(j, nz):
                Q[i, c] -= f * W[i, j]
    return True


def _cascade(Jxd: Any, C: Any, lu: Any, d: float, rank_tol: float, check_c: bool,
             refine: int, boxes: Any, lev: Any, codes: Any, work: Any, q: Any) -> int:
    """``Cascade.run`` when every level is answered by a shortcut (module docstring of
    :mod:`taskqp.solvers.qp_cascade`): ``CASCADE_DONE`` and q̇ in ``q``, else the first
    reason (``CASCADE_*``) to leave the cycle to the numpy path.

    Per level k (``lev[k]``: objective rows ``[o0, o1)`` of ``Jxd`` with the damping rows
    below, hard rows ``[0, m1)``, new from n0): ``B = [A b; √d I 0] P``, ``P = [Z −q̇*;
    0 1]`` and ``N = BᵀB`` (H, −g and the NaN probe, "One product per level"), the
    condition test and the Cholesky solve z* = H⁻¹(−g) (``qp_shortcut.kept_minimiser``),
    then — below a lock, with no guess, every level above exact — ``q̇* + Z z*`` checked in
    q̇ (``lifted_minimiser``), else :func:`_factored` over ``C Z``, ``l − C q̇*``, ``u − C
    q̇*`` (the rows of the levels above widened by :data:`INHERIT_MARGIN`, ``_rows``);
    then the lock ``Z ← Z · null(A Z)`` with the rank threshold ``rank_tol · max(σ_max,
    ‖A‖_F/√m)`` (``Cascade._lock``): the column's norm for one direction left; for a full
    row rank :func:`_full_rank` certifies, the Householder complement (:func:`_complement`:
    the same null space, another orthonormal basis of it, which the levels below do not
    depend on beyond rounding); else ``dgesdd`` (``np.linalg.svd``) as numpy's path.
    Finally q̇ is clipped into the joint-limit boxes unless every level was exact
    (``Cascade._finish``). ``codes[k]`` holds level k's guess (``lev[k, 6]`` of them) and,
    on return, a refined W
    (``lev[k, 7] = ROUTE_REFINED``) — copied over the guess only when every level passed."""
    n = q.shape[0]
    lo_all, up_all = lu[0], lu[1]
    m = lo_all.shape[0]
    nl = lev.shape[0]
    for k in range(nl):
        lev[k, 9] = -1  # (the freedom of the levels reached, written as they are)
    for i in range(m):  # Cascade._screen: no NaN bound, none crossed
        if not lo_all[i] <= up_all[i]:
            return 1
    if check_c and not _finite_rows(C, m, n):
        return 1
    nn = n * n
    Zb, Nb = work[:nn], work[nn:2 * nn]  # Z (n, n_z) and the next Z
    o = 2 * nn
    qd, qn = work[o:o + n], work[o + n:o + 2 * n]
    o += 2 * n
    mo = Jxd.shape[0]
    Bb = work[o:o + mo * (n + 1)]
    o += mo * (n + 1)
    Gb = work[o:o + (n + 1) * (n + 1)]
    o += (n + 1) * (n + 1)
    Lb, Sb, Yb = work[o:o + nn], work[o + nn:o + 2 * nn], work[o + 2 * nn:o + 3 * nn]
    o += 3 * nn
    x0b, lam, b, xsb = work[o:o + n], work[o + n:o + 2 * n], work[o + 2 * n:o + 3 * n], \
        work[o + 3 * n:o + 4 * n]
    o += 4 * n
    Czb = work[o:o + m * n]
    o += m * n
    lzb, uzb, cxb, cx0b, slackb, scratchb = work[o:o + m], work[o + m:o + 2 * m], \
        work[o + 2 * m:o + 3 * m], work[o + 3 * m:o + 4 * m], work[o + 4 * m:o + 5 * m], \
        work[o + 5 * m:o + 6 * m]
    for i in range(n):
        qd[i] = 0.0
    has_z = False  # Z = I until the first lock
    nz = n
    exact = True
    for k in range(nl):
        o0, o1, n0, m1 = lev[k, 0], lev[k, 1], lev[k, 2], lev[k, 3]
        lev[k, 9] = nz
        if nz != lev[k, 5]:
            return 3
        if nz == 0:
            return 5
        kg = lev[k, 6]
        mk = o1 - o0
        rows = mk + n
        Abd = Jxd[o0:o1 + n]
        B = Bb[:rows * (nz + 1)].reshape((rows, nz + 1))
        Z = Zb[:n * nz].reshape((n, nz))
        if has_z:  # B = Abd P = [[A Z, b − A q̇*], [√d Z, −√d q̇*]]
            for t in range(rows):
                for j in range(nz):
                    s = 0.0
                    for u in range(n):
                        s += Abd[t, u] * Z[u, j]
                    B[t, j] = s
                s = Abd[t, n]
                for u in range(n):
                    s -= Abd[t, u] * qd[u]
                B[t, nz] = s
        else:
            for t in range(rows):
                for j in range(n + 1):
                    B[t, j] = Abd[t, j]
        N = Gb[:(nz + 1) * (nz + 1)].reshape((nz + 1, nz + 1))
        for i in range(nz + 1):  # N = BᵀB, both triangles
            for j in range(i, nz + 1):
                s = 0.0
                for t in range(rows):
                    s += B[t, i] * B[t, j]
                N[i, j] = s
                N[j, i] = s
        probe = 0.0
        trace = 0.0
        for i in range(nz + 1):
            probe += N[nz, i]
        for i in range(nz):
            trace += N[i, i]
        if not math.isfinite(probe) or not trace <= MAX_CONDITION * d:
            return 2
        L = Lb[:nz * nz].reshape((nz, nz))
        if not _cholesky(N, L, nz):
            return 2
        x0 = x0b[:nz]
        for i in range(nz):
            x0[i] = N[i, nz]
        _solve(L, nz, x0)
        total = 0.0
        for i in range(nz):
            total += x0[i]
        if not math.isfinite(total):
            return 2
        route = -1
        held = 0
        if kg == 0 and exact and has_z:  # the step in q̇, checked against the rows as given
            for i in range(n):
                s = qd[i]
                for j in range(nz):
                    s += Z[i, j] * x0[j]
                qn[i] = s
            meets = True
            for t in range(m1):
                s = 0.0
                for u in range(n):
                    s += C[t, u] * qn[u]
                if not (lo_all[t] <= s and s <= up_all[t]):
                    meets = False
                    break
            if meets:
                route = 4
        if route < 0:
            lo, up = lzb[:m1], uzb[:m1]
            Cz = Czb[:m1 * nz].reshape((m1, nz))
            if has_z:  # Cascade._rows: C Z, l − C q̇*, u − C q̇*, the rows above widened
                for t in range(m1):
                    s = 0.0
                    for u in range(n):
                        s += C[t, u] * qd[u]
                    lo[t] = lo_all[t] - s
                    up[t] = up_all[t] - s
                    for j in range(nz):
                        s = 0.0
                        for u in range(n):
                            s += C[t, u] * Z[u, j]
                        Cz[t, j] = s
                for t in range(n0):
                    lo[t] = min(lo[t], -INHERIT_MARGIN)
                    up[t] = max(up[t], INHERIT_MARGIN)
            else:
                for t in range(m1):
                    lo[t] = lo_all[t]
                    up[t] = up_all[t]
                    for j in range(n):
                        Cz[t, j] = C[t, j]
            guess = codes[k, :kg] if kg > 0 else codes[k, :0]
            S = Sb[:nz * nz].reshape((nz, nz))
            Yt = Yb[:nz * nz].reshape((nz, nz))
            xs = xsb[:nz]
            route, held = _factored(L, S, Yt, x0, Cz, lo, up, guess, refine, lam, b, xs,
                                    cxb[:m1], cx0b[:m1], slackb[:m1], scratchb[:m1],
                                    codes[k, n:])
            if route != 0 and route != 1 and route != 2:
                return 2
            z = x0 if route == 0 else xs
            if has_z:
                for i in range(n):
                    s = qd[i]
                    for j in range(nz):
                        s += Z[i, j] * z[j]
                    qn[i] = s
            else:
                for i in range(n):
                    qn[i] = z[i]
            exact = exact and not has_z and route == 0
        lev[k, 7] = route
        lev[k, 8] = held
        for i in range(n):
            qd[i] = qn[i]
        if lev[k, 4] != 0 and mk > 0:  # lock this level for the ones below (Cascade._lock)
            scale = 0.0
            if has_z:
                s = 0.0
                for t in range(mk):
                    for u in range(n):
                        s += Abd[t, u] * Abd[t, u]
                scale = math.sqrt(s / mk)
            if nz == 1:  # one direction left: its singular value is the column's norm
                s = 0.0
                for t in range(mk):
                    s += B[t, 0] * B[t, 0]
                sigma = math.sqrt(s)
                if sigma > 0.0:
                    tol = rank_tol * max(sigma, scale)
                    if abs(sigma - tol) <= RANK_TIE * max(sigma, scale):
                        return 4
                    if tol < sigma:
                        nz = 0
                continue
            if mk <= nz:  # full row rank, certified: null(A Z) by Householder, no SVD
                W = Yb[:nz * mk].reshape((nz, mk))
                for t in range(mk):
                    for j in range(nz):
                        W[j, t] = B[t, j]
                G = Sb[:mk * mk].reshape((mk, mk))
                if _full_rank(W, rank_tol, scale, G):
                    nz1 = nz - mk
                    Q = Bb[:nz * nz1].reshape((nz, nz1))  # (B is read no more)
                    if _complement(W, x0b, Q):
                        Zn = Nb[:n * nz1].reshape((n, nz1))
                        for i in range(n):  # Z · Q (Z = I before the first lock)
                            for j in range(nz1):
                                if has_z:
                                    s = 0.0
                                    for u in range(nz):
                                        s += Z[i, u] * Q[u, j]
                                    Zn[i, j] = s
                                else:
                                    Zn[i, j] = Q[i, j]
                        for i in range(n * nz1):
                            Zb[i] = Nb[i]
                        nz = nz1
                        has_z = True
                        continue
                    return 4  # (not reached: a certified full rank has no zero column)
            AZ = np.empty((mk, nz))
            for t in range(mk):
                for j in range(nz):
                    AZ[t, j] = B[t, j]
            _, sv, vt = np.linalg.svd(AZ, full_matrices=True)
            rank = 0
            if sv.shape[0] and sv[0] > 0.0:
                top = max(sv[0], scale)
                tol = rank_tol * top
                for v in sv:
                    if abs(v - tol) <= RANK_TIE * top:
                        return 4
                    if tol < v:
                        rank += 1
            nz1 = nz - rank
            Zn = Nb[:n * nz1].reshape((n, nz1))
            for i in range(n):  # Z · Vt[rank:]ᵀ (Z = I before the first lock)
                for j in range(nz1):
                    if has_z:
                        s = 0.0
                        for u in range(nz):
                            s += Z[i, u] * vt[rank + j, u]
                        Zn[i, j] = s
                    else:
                        Zn[i, j] = vt[rank + j, i]
            for i in range(n * nz1):
                Zb[i] = Nb[i]
            nz = nz1
            has_z = True
    total = 0.0
    for i in range(n):
        total += qd[i]
    if not math.isfinite(total):
        return 6
    for i in range(n):
        q[i] = qd[i]
    if not exact:  # Cascade._finish: into every joint-limit box
        for s0 in boxes:
            for i in range(n):
                q[i] = min(max(q[i], lo_all[s0 + i]), up_all[s0 + i])
    for k in range(nl):  # a refined W is the level's next guess
        if lev[k, 7] == 2:
            for i in range(lev[k, 8]):
                codes[k, i] = codes[k, n + i]
            lev[k, 6] = lev[k, 8]
    return 0


def cascade_shortcut(f: Any, g: Any, iw: Any) -> int:
    """:func:`_cascade` on the plan's float arena ``f`` (``d``, ``Jxd``, ``M``, ``C``,
    ``lu``: :func:`arena_views`), the kernel's own float arena ``g`` (rank_tol, q̇, work:
    :func:`cascade_float_size`) and its int arena ``iw`` (:func:`cascade_int_arena`)."""
    n, mo, m = iw[0], iw[1], iw[2]
    nl, nb = iw[5], iw[6]
    o = 1
    Jxd = f[o:o + mo * (n + 1)].reshape((mo, n + 1))
    o += mo * (n + 1) + (n + 1) * (n + 1)
    C = f[o:o + m * n].reshape((m, n))
    o += m * n
    lu = f[o:o + 2 * m].reshape((2, m))
    b = _CHEAD + nb
    lev = iw[b:b + nl * _LEVEL].reshape((nl, _LEVEL))
    b += nl * _LEVEL
    codes = iw[b:b + nl * 2 * n].reshape((nl, 2 * n))
    return _cascade(Jxd, C, lu, f[0], g[0], iw[3] != 0, iw[4], iw[_CHEAD:_CHEAD + nb], lev,
                    codes, g[1 + n:], g[1:1 + n])


_HELPERS = ("_cholesky", "_solve", "_product", "_finite_rows", "_held_step", "_meets_kkt",
            "_refine", "_clip_held", "_factored", "_single", "_full_rank", "_complement",
            "_cascade")


class QPKernels:
    """The compiled kernels (numba), compiled or loaded from numba's cache for their fixed
    signatures when made: :func:`single_shortcut`, :func:`cascade_shortcut` and
    :func:`carry_codes`."""

    def __init__(self, numba: Any) -> None:
        nt: Any = numba.types
        inline_helpers(numba, globals(), _HELPERS)  # (before the kernel that names them)
        c1, i1 = nt.Array(nt.float64, 1, "C"), nt.Array(nt.int64, 1, "C")
        sig = nt.Tuple((nt.int64, nt.int64))(c1, i1)
        self.single_shortcut = numba.njit([sig], **OPTIONS)(single_shortcut)
        self.cascade_shortcut = numba.njit([nt.int64(c1, c1, i1)], **OPTIONS)(cascade_shortcut)
        # a guess's codes (int64, any layout) and the pair keys of a damper's rows
        # (Constraint.keys: int64, read-only; a writable array converts to that type)
        keys = nt.Array(nt.int64, 1, "A", readonly=True)
        self.carry_codes = numba.njit(
            [nt.intp(nt.Array(nt.int64, 1, "A"), nt.intp, keys, keys, nt.intp, i1)],
            **OPTIONS)(carry_codes)


def kernels() -> QPKernels | None:
    """The compiled kernel, or None for the numpy path (:func:`taskqp.compiled.build`:
    decided once per process; compiled or loaded from numba's cache at the first call)."""
    return build("qp shortcuts", QPKernels)
