r"""The exact shortcut of the QP mode: an unconstrained minimiser that is feasible is the answer.

Every QP of the cascade (:mod:`taskqp.solvers.qp_cascade`) is strictly convex::

    min_x ½ xᵀ H x − rᵀ x    s.t.  lo ≤ C x ≤ up,      H = Hᵀ ≻ 0

Its unconstrained minimiser x* = H⁻¹ r is unique. When x* satisfies every
row, no constraint can lower the objective further and x* is the QP's
solution — exactly, not to a solver tolerance: the KKT conditions hold with
every multiplier zero. In a control loop that is the common case (no joint
near a limit, no obstacle within its damper's reach), so the cycle pays one
Cholesky solve of the n × n system (LAPACK ``dposv``, ~1.5 µs for n = 7)
and one product ``C x*`` instead of an iterative solve; only when a row would
be violated does the back-end run (and then from the warm start it kept).

For a level below the locks the same holds in the level's own variable z
(the null-space coordinates): the shortcut is then the least-squares step in
the null space of the levels above. :func:`lifted_minimiser` checks that step
in q̇ itself, ``q̇ = q̇* + Z z*`` against the rows as given: when every level
above met its rows exactly (their own unconstrained minimisers), this is the
same test without forming the level's rows ``C Z`` and ``l − C q̇*`` (a
stricter one: the cascade widens the rows of the levels above by 1e-10 to admit
``z = 0``, see :mod:`taskqp.solvers.qp_cascade`; a step it declines goes to
:func:`shortcut` over those rows, then to the back-end).

Accuracy: H = (…)ᵀ(…) + d I has every eigenvalue ≥ d and at most tr H, so its
condition number is at most tr H / d and the Cholesky solve loses at most
that factor of the machine precision. The shortcut is taken only when
tr H ≤ :data:`MAX_CONDITION` · d (x* then good to ~1e-8 relative); a QP
with less damping than that (``damping=0`` and a tiny ``regularization``) goes
to the back-end, which treats its flat directions from the warm start.

The comparison is exact (``lo ≤ C x* ≤ up`` with no tolerance): a minimiser on
or beyond a bound goes to the back-end, whose answer then differs from x* by
at most the violation. NaN anywhere fails the comparison and goes to the back-end
(which reports it).

The active-set shortcut
-----------------------
When rows bind, they are usually the rows that bound the last cycle too (a
link sliding along an obstacle keeps its damper row active for many cycles).
:func:`active_set_minimiser` takes that guess W (rows held at their lower or
upper bound) and solves the equality-constrained QP in closed form::

    x = x* − Y λ,   Y = H⁻¹ C_Wᵀ,   (C_W Y) λ = C_W x* − b_W

(stationarity ``H x − r + C_Wᵀ λ = 0`` with ``C_W x = b_W``, b the bound each
row is held at). x is the QP's solution exactly when the remaining KKT
conditions hold: every other row within its bounds (exact comparison), every
held row at its bound (to 1e-9, the rounding of the solve), and the multipliers
of the right sign — λᵢ ≥ 0 for a row held at its upper bound, λᵢ ≤ 0 at its
lower bound, either for an equality (lo = up). A strictly convex QP has one
solution, so any x passing these checks is it. A wrong guess (a row that lets
go, a new row that binds) fails a check and the back-end solves as before. A
guess with more rows than variables is linearly dependent (``C_W Y`` singular)
and goes to the back-end at once.

A row whose bounds lie within :data:`EQUALITY_BAND` of each other counts as an
equality too. A lower level sees the equalities of the levels above widened by
1e-10 on each side (``qp_cascade._rows``: they must admit the answer above as the
back-end computed it), and which edge of that band such a row binds at flips from
cycle to cycle, so a guess that held it by its side failed on a sign that means
nothing. Held at the edge it binds, with a multiplier of either sign, it gives the
solution of the QP with that row an equality there: a held row within the band
(2e-10 m/s or rad/s) of the widened QP's own solution, q̇ within ~1e-8.

When neither the guess nor the unconstrained minimiser passes, the guess is
refined a few times (:data:`REFINE_STEPS`) before the back-end runs: the most
violated row is added to W (on the side it crosses), or, when every row is met,
the held row whose multiplier has the wrong sign by most is let go — the steps
of a primal-dual active-set method, each one closed-form solve on the same
Cholesky factor. Starting from W = ∅ (no guess) the first step adds the row
the unconstrained minimiser violates most. A refined W is accepted only by the
same KKT checks, so an answer is the QP's solution or none; the caller keeps
the W that passed as the next cycle's guess.

When the rows move between cycles (obstacle points or link pairs enter the damper's
reach and the rows behind them shift, the row count padded to the same size),
:func:`carried` moves W with them, by the rows' keys
(:attr:`~taskqp.terms.Constraint.keys`): a row index of last cycle's W is then the same
pair this cycle, as it would be had no row moved. The keys steer the guess only; the
checks above decide.
"""

from __future__ import annotations

import math
from operator import le, mul
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.linalg import lapack

from taskqp.laws import MAX_CONDITION, well_conditioned

__all__ = ["ACTIVE_TOL", "EQUALITY_BAND", "MAX_CONDITION", "REFINE_STEPS", "ActiveSet",
           "active_set_minimiser", "carried", "factored_shortcut", "feasible_minimiser",
           "guess_active_set", "kept_minimiser", "lifted_minimiser", "shortcut"]

_posv = lapack.dposv  # Cholesky factor and solve in one LAPACK call
_potrs = lapack.dpotrs  # solve with a Cholesky factor
_max = np.maximum.reduce

#: A row within this of a bound (m/s, rad/s) counts as binding in the next cycle's guess.
ACTIVE_TOL = 1e-6
#: How far a held row may end from its bound (rounding of the closed-form solve).
_HELD_TOL = 1e-9
_FEW_ROWS = 48  # guess_active_set: up to this many rows, a loop over floats
#: Refinements of a failed guess before the back-end runs (module docstring).
REFINE_STEPS = 3
#: Bounds closer than this (m/s, rad/s) make a row an equality (a multiplier of either
#: sign; module docstring): twice the width of an equality of a level above seen below.
EQUALITY_BAND = 4e-10


class ActiveSet:
    """A guess W of the binding rows of ``m`` rows: ``rows`` (k,) int, ``upper`` (k,) bool
    (held at the upper bound, else the lower), ``free_sign`` (k,) bool (an equality:
    up − lo <= :data:`EQUALITY_BAND`). Kept with it, for the checks: ``sign`` (k,) (+1
    upper, −1 lower, 0 free: ``sign · λ ≥ 0``), ``flat`` (k,) the index of each held bound
    in ``[lo; up]``, and ``slack`` (m,) the rounding a row may show past its bounds (only
    held rows have any).

    Those (and their float lists) are made at the first read of any of them
    (:meth:`__getattr__`): the compiled kernels read a W only as its ``codes``, so a W
    they found, or one a back-end's answer gave, costs them nothing more; a W made of its
    codes (:meth:`of_codes`) makes even ``rows``, ``upper`` and ``free_sign`` so."""

    __slots__ = ("codes", "eye_t", "flat", "free_sign", "m", "row_list", "rows", "sign",
                 "sign_list", "slack", "upper", "zeros")

    # the fields made on first read (_derive; rows, upper and free_sign too, of a W made
    # of its codes)
    rows: np.ndarray
    upper: np.ndarray
    free_sign: np.ndarray
    sign: np.ndarray
    flat: np.ndarray
    slack: np.ndarray
    row_list: list[int]
    sign_list: list[float]
    zeros: list[float]

    @classmethod
    def of_codes(cls, codes: np.ndarray, m: int) -> ActiveSet:
        """The W whose codes (k,) int64 are ``4·row + 2·upper + free``, rising (the compiled
        kernels' form: :func:`taskqp.solvers.qp_kernels.codes_of`), kept as its codes."""
        w = cls.__new__(cls)
        w.m, w.eye_t, w.codes = m, None, codes
        return w

    def __init__(self, rows: np.ndarray, upper: np.ndarray, free_sign: np.ndarray,
                 m: int) -> None:
        self.rows, self.upper, self.free_sign = rows, upper, free_sign
        self.m = m
        self.eye_t: np.ndarray | None = None  # C_Wᵀ of identity rows (C None), made once
        #: the compiled kernel's form of W (qp_kernels.codes_of), made by its first reader
        self.codes: np.ndarray | None = None

    if not TYPE_CHECKING:  # (hidden from the checker, which so still checks every name)
        def __getattr__(self, name: str) -> Any:
            """A field of :data:`_DERIVED` not made yet (a slot not set): all of them, now
            (``rows``, ``upper``, ``free_sign`` of a W made of its codes: those three)."""
            if name in _OF_CODES:
                w = self.codes
                self.rows, self.upper, self.free_sign = w >> 2, (w & 2) != 0, (w & 1) != 0
            elif name in _DERIVED:
                self._derive()
            else:
                raise AttributeError(name)
            return object.__getattribute__(self, name)

    def _derive(self) -> None:
        """``sign``, ``flat``, ``slack`` and the float lists of the checks over a few rows
        (:func:`_meets_kkt_floats`)."""
        rows, upper, m = self.rows, self.upper, self.m
        self.sign = np.where(upper, 1.0, -1.0)
        self.sign[self.free_sign] = 0.0
        self.flat = rows + m * upper
        self.slack = np.zeros(m)
        self.slack[rows] = _HELD_TOL
        self.row_list = rows.tolist()
        self.sign_list = self.sign.tolist()
        self.zeros = [0.0] * len(self.row_list)


_DERIVED = frozenset(("sign", "flat", "slack", "row_list", "sign_list", "zeros"))
_OF_CODES = frozenset(("rows", "upper", "free_sign"))


def carried(guess: ActiveSet, moves: list[tuple[int, int, np.ndarray, np.ndarray]]
            ) -> ActiveSet | None:
    """W after its rows moved (module docstring): each move ``(start, k, old, new)`` is a
    block of rows from ``start`` whose keys were ``old`` when W was found and are ``new``
    now, ``k`` of them filled; a row of W in such a block goes where its key is now, and
    leaves W when its key is gone (or is not among the ``k`` filled rows). Rows of no
    move stay. None when no row is left. (Made with its codes: the compiled kernels read
    it at once.)"""
    # each block's old keys and new keys (a few held rows: a C-level search of the new
    # keys for each beats building a map of them; a key that repeats: its first row)
    blocks = [(start, old.tolist(), new[:k].tolist()) for start, k, old, new in moves]
    # the held rows as codes 4·row + 2·upper + free (ActiveSet.of_codes)
    src = guess.codes
    held = src.tolist() if src is not None else [
        4 * r + 2 * u + f for r, u, f in zip(guess.rows.tolist(), guess.upper.tolist(),
                                             guess.free_sign.tolist(), strict=True)]
    codes: set[int] = set()  # (a row held once: keys that repeat)
    for c in held:
        r = c >> 2
        for start, old_keys, new_keys in blocks:
            i = r - start
            if 0 <= i < len(old_keys):
                key = old_keys[i]
                r = start + new_keys.index(key) if key in new_keys else -1
                break
        if r >= 0:
            codes.add(4 * r + (c & 3))
    if not codes:
        return None
    return ActiveSet.of_codes(np.array(sorted(codes), dtype=np.int64), guess.m)


def guess_active_set(C: np.ndarray | None, x: np.ndarray, lo: np.ndarray, up: np.ndarray
                     ) -> ActiveSet | None:
    """The rows of ``lo ≤ C x ≤ up`` (``C`` None: the identity) that bind at ``x``, to
    :data:`ACTIVE_TOL`; None when none does."""
    m = lo.shape[0]
    if not m:
        return None
    cx = x if C is None else C @ x
    if m <= _FEW_ROWS:  # a few rows: one pass over floats beats a dozen numpy calls
        rows, upper, free = [], [], []
        tol = ACTIVE_TOL
        for i, (c, lw, u) in enumerate(zip(cx.tolist(), lo.tolist(), up.tolist(), strict=True)):
            high = u - c <= tol
            if high or c - lw <= tol:
                rows.append(i)
                upper.append(high)
                free.append(u - lw <= EQUALITY_BAND)
        if not rows:
            return None
        return ActiveSet(np.array(rows), np.array(upper), np.array(free), m)
    low = cx - lo <= ACTIVE_TOL
    high_ = up - cx <= ACTIVE_TOL
    hit = low | high_
    if not hit.any():
        return None
    idx = np.flatnonzero(hit)
    return ActiveSet(idx, high_[idx], (up[idx] - lo[idx]) <= EQUALITY_BAND, m)


def _minimiser(H: np.ndarray, r: np.ndarray, d: float
               ) -> tuple[np.ndarray, np.ndarray, list[float]] | None:
    """(upper Cholesky factor of H, x* = H⁻¹ r, x* as floats) from one ``dposv``, or None
    when H is too ill-conditioned (module docstring), not positive definite, or x* is
    not finite."""
    return kept_minimiser(H, H.diagonal(), r, d)


def shortcut(
    H: np.ndarray, r: np.ndarray, C: np.ndarray | None, lo: np.ndarray, up: np.ndarray,
    d: float, guess: ActiveSet | None = None, refine: int = REFINE_STEPS
) -> tuple[np.ndarray | None, ActiveSet | None]:
    """Both exact shortcuts on one Cholesky factorisation of H: ``(x, W)`` when the rows
    W held at their bounds give the solution — ``guess`` itself (tried first) or, after
    both shortcuts failed, one of up to ``refine`` refinements of it (module docstring)
    — ``(x, None)`` when the unconstrained minimiser meets every row, else
    ``(None, None)``: the back-end decides. Arguments as :func:`feasible_minimiser`."""
    found = _minimiser(H, r, d)
    if found is None:
        return None, None
    return factored_shortcut(found[0], found[1], found[2], C, lo, up, guess, refine)


def kept_minimiser(
    H: np.ndarray, diag: np.ndarray, r: np.ndarray, d: float
) -> tuple[np.ndarray, np.ndarray, list[float]] | None:
    """:func:`_minimiser` with ``diag`` a kept view of H's diagonal (no ``H.diagonal()``
    per call). (``dposv`` copies the strided views H and r into Fortran order itself;
    copying them into kept Fortran buffers first, for it to overwrite, costs as much as
    its own copies.)"""
    if not well_conditioned(H, d, diag):  # also False for NaN
        return None
    c, x, info = _posv(H, r)  # the factor comes back for the held step
    xs = x.tolist()
    if info or not math.isfinite(sum(xs)):
        return None
    return c, x, xs


def factored_shortcut(
    c: np.ndarray, x: np.ndarray, xs: list[float], C: np.ndarray | None, lo: np.ndarray,
    up: np.ndarray, guess: ActiveSet | None = None, refine: int = REFINE_STEPS
) -> tuple[np.ndarray | None, ActiveSet | None]:
    """:func:`shortcut` from the minimiser's ``(c, x, xs)`` (:func:`_minimiser`)."""
    m = lo.shape[0]
    if not m:
        return x, None
    # rows that bound last cycle usually bind now: their step first (the solution is
    # unique, so whichever check passes gives it), the unconstrained minimiser next
    # (more held rows than variables are linearly dependent: no closed-form step)
    usable = (guess is not None and guess.m == m
              and guess.rows.shape[0] <= x.shape[0])
    if usable:
        assert guess is not None
        held = _held(c, x, C, lo, up, guess)
        if held is not None:
            return held, guess
    cx = xs if C is None else (C @ x).tolist()
    if all(map(le, lo.tolist(), cx)) and all(map(le, cx, up.tolist())):
        return x, None
    if refine > 0:
        refined = _refined(c, x, C, lo, up, guess if usable else None, refine)
        if refined is not None:
            return refined
    return None, None


def lifted_minimiser(
    H: np.ndarray, r: np.ndarray, d: float, q0: np.ndarray, Z: np.ndarray,
    C: np.ndarray | None, lo: np.ndarray, up: np.ndarray
) -> np.ndarray | None:
    """``q = q0 + Z z*``, z* = H⁻¹ r (the QP in z of a level below the locks), when
    ``lo ≤ C q ≤ up`` holds (exact comparison; ``C`` None: the identity), else None
    (also for the cases of :func:`feasible_minimiser`: ill-conditioned H, NaN/inf)."""
    found = _minimiser(H, r, d)
    if found is None:
        return None
    q: np.ndarray = q0 + Z @ found[1]
    if not lo.shape[0]:
        return q
    cq = q.tolist() if C is None else (C @ q).tolist()
    if all(map(le, lo.tolist(), cq)) and all(map(le, cq, up.tolist())):
        return q
    return None


def feasible_minimiser(
    H: np.ndarray, r: np.ndarray, C: np.ndarray | None, lo: np.ndarray, up: np.ndarray, d: float
) -> np.ndarray | None:
    """x* = H⁻¹ r when ``lo ≤ C x* ≤ up`` holds and x* is finite, else None.

    ``H`` is symmetric with every eigenvalue ≥ ``d`` > 0 (the damping of the
    cascade); ``C`` None is the identity (a box on x). None also when H is
    too ill-conditioned for an accurate solve (module docstring), its
    Cholesky factorisation fails, or anything is NaN/inf: the back-end (and
    the caller's checks) decide then.
    """
    return shortcut(H, r, C, lo, up, d, refine=0)[0]


def active_set_minimiser(
    H: np.ndarray, r: np.ndarray, C: np.ndarray | None, lo: np.ndarray, up: np.ndarray,
    d: float, guess: ActiveSet
) -> np.ndarray | None:
    """The QP's solution with the rows of ``guess`` held at their bounds, when it meets
    every KKT condition (module docstring, the active-set shortcut), else None.

    Arguments as :func:`feasible_minimiser`; None also when H is too ill-conditioned,
    the held rows are linearly dependent (more rows than variables, or their Schur
    complement is not positive definite) or anything is NaN/inf."""
    fits = guess.m == lo.shape[0] and guess.rows.shape[0] <= H.shape[0]
    found = _minimiser(H, r, d) if fits else None
    return None if found is None else _held(found[0], found[1], C, lo, up, guess)


def _held(c: np.ndarray, x0: np.ndarray, C: np.ndarray | None, lo: np.ndarray,
          up: np.ndarray, guess: ActiveSet) -> np.ndarray | None:
    """The active-set step from the Cholesky factor ``c`` of H and x* = H⁻¹ r, when it
    meets every KKT condition (module docstring), else None."""
    step = _held_step(c, x0, C, lo, up, guess)
    if step is None:
        return None
    x, lam, cx, b = step
    return x if _meets_kkt(lam, cx, b, lo, up, guess) else None


def _meets_kkt(lam: np.ndarray, cx: np.ndarray, b: np.ndarray, lo: np.ndarray,
               up: np.ndarray, guess: ActiveSet) -> bool:
    """The KKT conditions of a held step (module docstring): multipliers of the right
    sign, every row within its bounds (held rows to rounding), every held row at its
    bound. False for NaN anywhere."""
    if cx.shape[0] <= _FEW_ROWS:  # a few rows: one pass over floats beats a dozen numpy calls
        return _meets_kkt_floats(lam, cx, b, lo, up, guess)
    # multipliers of the right sign: >= 0 held at the upper bound, <= 0 at the lower
    if not float(np.minimum.reduce(lam * guess.sign)) >= 0.0:
        return False
    viol = np.maximum(lo - cx, cx - up)  # > 0 outside the bounds ...
    viol -= guess.slack  # ... by more than rounding on a held row
    if not _max(viol) <= 0.0:
        return False
    # complementarity: every held row at its bound (C_W Y may be ill-conditioned)
    off = cx[guess.rows] - b
    return bool(_max(np.abs(off, out=off)) <= _HELD_TOL)


def _meets_kkt_floats(lam: np.ndarray, cx: np.ndarray, b: np.ndarray, lo: np.ndarray,
                      up: np.ndarray, guess: ActiveSet) -> bool:
    """:func:`_meets_kkt` over floats. Each held row must lie within rounding of its bound
    and is then compared at the bound itself, so the one exact pass over every row also
    asks its bounds not to cross (lo ≤ up: a held row within rounding of crossed bounds
    is declined here, and the back-end decides). Every comparison is written so that NaN
    fails it."""
    if not all(map(le, guess.zeros, map(mul, lam.tolist(), guess.sign_list))):
        return False
    c = cx.tolist()
    for i, bound in zip(guess.row_list, b.tolist(), strict=True):
        if not abs(c[i] - bound) <= _HELD_TOL:
            return False
        c[i] = bound
    return all(map(le, lo.tolist(), c)) and all(map(le, c, up.tolist()))


def _refined(c: np.ndarray, x0: np.ndarray, C: np.ndarray | None, lo: np.ndarray,
             up: np.ndarray, start: ActiveSet | None, steps: int
             ) -> tuple[np.ndarray, ActiveSet] | None:
    """Up to ``steps`` refinements of ``start`` (None: W = ∅, whose point is x* itself):
    the most violated row added, else the held row of the most wrong-signed multiplier
    dropped (module docstring); ``(x, W)`` for the first W whose step meets every KKT
    condition, None when none does within the steps (or a step cannot be solved)."""
    m, n = lo.shape[0], x0.shape[0]
    if start is None:
        rows: list[int] = []
        upper: list[bool] = []
        free: list[bool] = []
        cx = x0 if C is None else C @ x0
        lam = sign = None
        slack = None
    else:
        rows, upper, free = start.rows.tolist(), start.upper.tolist(), start.free_sign.tolist()
        step = _held_step(c, x0, C, lo, up, start)
        if step is None:
            return None
        _, lam, cx, _ = step
        sign, slack = start.sign, start.slack
    for _ in range(steps):
        viol = np.maximum(lo - cx, cx - up)
        if slack is not None:
            viol -= slack
        worst = int(np.argmax(viol))
        if not math.isfinite(float(viol[worst])):
            return None
        if viol[worst] > 0.0:  # a row crossed: hold it on the side it crosses
            if worst in rows or len(rows) >= n:
                return None
            rows.append(worst)
            upper.append(bool(cx[worst] > up[worst]))
            free.append(bool(up[worst] - lo[worst] <= EQUALITY_BAND))
        elif lam is not None and sign is not None and float(np.min(lam * sign)) < 0.0:
            i = int(np.argmin(lam * sign))  # the row that pulls the wrong way: let it go
            del rows[i], upper[i], free[i]
            if not rows:
                return None  # W = ∅: the unconstrained minimiser, already refused
        else:
            return None  # every row met, every sign right, yet not accepted: rounding
        order = np.argsort(rows)
        guess = ActiveSet(np.array(rows)[order], np.array(upper)[order],
                          np.array(free)[order], m)
        rows, upper, free = guess.rows.tolist(), guess.upper.tolist(), guess.free_sign.tolist()
        step = _held_step(c, x0, C, lo, up, guess)
        if step is None:
            return None
        x, lam, cx, b = step
        if _meets_kkt(lam, cx, b, lo, up, guess):
            return x, guess
        sign, slack = guess.sign, guess.slack
    return None


def _held_step(c: np.ndarray, x0: np.ndarray, C: np.ndarray | None, lo: np.ndarray,
               up: np.ndarray, guess: ActiveSet
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The closed-form step with the rows of ``guess`` held: ``(x, λ, C x, b_W)``, or None
    when it cannot be solved (a Cholesky factor fails: dependent rows, NaN; or λ is not
    finite, as for a row held at an infinite bound)."""
    rows = guess.rows
    if C is None:  # identity rows: C_W selects (C_W Y = Y[rows], exactly)
        CWt = guess.eye_t
        if CWt is None:
            CWt = guess.eye_t = np.eye(x0.shape[0])[rows].T
        Y, info = _potrs(c, CWt)  # H⁻¹ C_Wᵀ (n, k)
        if info:
            return None
        S, cx0 = Y[rows], x0[rows]
    else:
        CW = C[rows]
        # a second copy of C_W, whose transpose is in the Fortran order potrs takes: it is
        # overwritten by Y (f2py converts nothing; bit for bit potrs(c, CW.T))
        Y, info = _potrs(c, C[rows].T, 0, 1)
        if info:
            return None
        S, cx0 = CW @ Y, CW @ x0
    b = np.concatenate((lo, up))[guess.flat]  # the bound each row is held at
    # (C_W Y) λ = C_W x* − b_W; both arrays are this call's own (overwrite: no copies)
    _, lam, info = _posv(S, cx0 - b, 0, 1, 1)
    if info or not math.isfinite(sum(lam.tolist())):  # (an infinite bound held: no step)
        return None
    x: np.ndarray = x0 - Y @ lam
    cx = x if C is None else C @ x
    return x, lam, cx, b
