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

from taskqp.compiled import OPTIONS, build
from taskqp.laws import MAX_CONDITION
from taskqp.solvers.dense_kernels import cho_solve as _solve
from taskqp.solvers.dense_kernels import cholesky as _cholesky

__all__ = ["ROUTE_DECLINED", "ROUTE_FREE", "ROUTE_GUESS", "ROUTE_NONE", "ROUTE_REFINED",
           "ROUTE_SKIP", "QPKernels", "arena_size", "arena_views", "codes_of", "held_codes",
           "int_arena", "kernels", "load_guess"]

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
                (1 if up[worst] - lo[worst] <= 0.0 else 0)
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
    if check_c:
        total = 0.0
        for i in range(m):
            for t in range(n):
                total += C[i, t]
        if not math.isfinite(total):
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
    if m == 0:
        for i in range(n):
            x[i] = x0[i]
        return 0, 0
    kg = guess.shape[0]
    usable = 0 < kg <= n
    stepped = False
    if usable:  # last cycle's rows held (qp_shortcut.factored_shortcut's order)
        stepped = _held_step(L, S, Yt, x0, C, lo, up, guess, kg, lam, b, xs, cx)
        if stepped and _meets_kkt(guess, kg, lam, cx, b, lo, up, scratch):
            _clip_held(xs, guess, kg, boxes, lo, up, x)
            return 1, kg
    _product(C, x0, cx0)
    feasible = True
    for t in range(m):
        if not (lo[t] <= cx0[t] and cx0[t] <= up[t]):
            feasible = False
            break
    if feasible:
        for i in range(n):
            x[i] = x0[i]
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
    _clip_held(xs, iwork, k, boxes, lo, up, x)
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


_HELPERS = ("_cholesky", "_solve", "_product", "_held_step", "_meets_kkt", "_refine",
            "_clip_held", "_single")


class QPKernels:
    """The compiled kernel (numba), compiled or loaded from numba's cache for its fixed
    signature when made; ``single_shortcut`` is :func:`single_shortcut`."""

    def __init__(self, numba: Any) -> None:
        from numba.extending import is_jitted

        nt: Any = numba.types
        # the helpers, made jitted functions (inlined into the kernel) under their module
        # names before the kernel that names them is compiled
        for name in _HELPERS:
            fn = globals()[name]
            if not is_jitted(fn):
                globals()[name] = numba.njit(inline="always", **OPTIONS)(fn)
        c1, i1 = nt.Array(nt.float64, 1, "C"), nt.Array(nt.int64, 1, "C")
        sig = nt.Tuple((nt.int64, nt.int64))(c1, i1)
        self.single_shortcut = numba.njit([sig], **OPTIONS)(single_shortcut)


def kernels() -> QPKernels | None:
    """The compiled kernel, or None for the numpy path (:func:`taskqp.compiled.build`:
    decided once per process; compiled or loaded from numba's cache at the first call)."""
    return build("qp shortcuts", QPKernels)
