"""Compiled rows of the obstacle damper (numba, optional), and their numpy twins.

A hard :class:`~taskqp.tasks.avoidance.ObstacleAvoidance` served by the QP alone turns,
each cycle, pinocchio's distance results of its k shape–obstacle pairs (the (k, 10)
rows of :class:`~taskqp.geometry.result_table.ResultTable`: ρ, coal's normal, the
robot point, the obstacle point) into the damper's rows and bounds. numpy spends that
on call overheads over (k, ·) arrays of a dozen rows; kernels do it in one or two calls:

* :func:`gather_rows`: the rows of the chosen pairs copied out of the result table and
  the unit normals ``(p_r − p_o)/ρ`` — what
  :meth:`~taskqp.geometry.distance.DistanceQuery._chosen_rows` does with ``take`` and
  two array operations (the same operations: bit-equal), with the sum of the squared
  normal components for its finiteness test;
* :func:`steady_rows`: the same gather of every computed pair with, first, the tests on
  their distances that decide whether every pair is a row this cycle (the sum of the ρ
  finite, min ρ within the horizon, max ρ within ρ₀, no touching contact) —
  :meth:`~taskqp.geometry.distance.DistanceQuery._steady_cycle`'s one call, with
  :func:`steady_rows_numpy` (Python's ``sum``/``min``/``max`` and
  :func:`gather_rows_numpy`) as its twin;
* :func:`damper_rows`: the rows nᵢᵀ J_Oi = [nᵢᵀ, (pᵢ × nᵢ)ᵀ] J over the columns that
  move the body (:meth:`~taskqp.tasks.avoidance_points.AvoidancePointsTask.line_rows`;
  the normals formed again from the rows, as the gather forms them; the rows written
  to the task's array and, when the QP plan offers them, to the plan's rows too:
  :class:`~taskqp.terms.Feed`) and the bounds of the discrete-time damper, Eq. (3) of
  :mod:`taskqp.tasks.avoidance_points`, ``−(γ/dt)(ρᵢ − ρ_s) + cᵢ + mᵢ/dt``, with, when
  asked, the measured margin of its Eq. (4) from the last cycle's rows of the same
  pairs (:meth:`~taskqp.tasks.avoidance_points.FloorMargin.margin_list` and
  :func:`~taskqp.tasks.avoidance_points.floor_lower_list`). The sums of the products
  run in another order than numpy's (BLAS): equal to rtol 1e-12, not bit for bit;
* :func:`steady_floor`: :func:`steady_rows` and :func:`damper_rows` in one call, for the
  held cycle of a floor whose pairs, rows and offer stay the same
  (:meth:`~taskqp.tasks.avoidance.ObstacleAvoidance._held_cycle`): the same floats as the
  two calls;
* :func:`pair_damper_rows`: the same for a pair of the robot's own shapes (the
  self-collision floor of :class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance`):
  the rows nᵢᵀ (J_a(p_a) − J_b(p_b)), each side masked by the columns that move its body,
  and Eq. (3)/(4)'s bounds, with the margin's memory — each pair's last row, distance and
  the call that kept them — indexed by the pair's key (:func:`pair_state_size`), so rows
  that come and go, or move, find their pair's last row with no lookup outside the kernel;
  a row whose pair is beyond ρ₀ is padding (the fixed rows of a floor with a row reserved
  per pair);
* :func:`steady_pair_floor`: the held cycle of a self-collision floor with fixed rows
  (:meth:`~taskqp.tasks.self_collision.SelfCollisionAvoidance._held_cycle`): the tests
  on the pairs' distances and witness points that the query's pair-order cycle makes,
  the rows' copy out of the result table and :func:`pair_damper_rows` in one call — the
  same floats as :func:`pair_damper_rows` on the query's rows. The unit normals the
  query reports are formed only when read (:class:`~taskqp.geometry.self_distance.\
  SelfPairOrder`).

:func:`kernels` makes them once per process (:func:`taskqp.compiled.build`), or gives
None: then the numpy code named above is the path, and the definition.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from taskqp.compiled import OPTIONS, build, inline_helpers

__all__ = [
    "HEAD",
    "DamperKernels",
    "gather_rows_numpy",
    "kernels",
    "pair_state_size",
    "pair_state_views",
    "state_size",
    "steady_rows_numpy",
]


# ------------------------------------------------------------------ numpy twins
def gather_rows_numpy(view: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(w, n, s)``: the rows ``idx`` (k,) of the result table ``view`` (P, 10) as a
    (k, 10) copy, the normals ``n = (p_r − p_o)/ρ`` (k, 3) and ``s = Σ n²`` (inf or NaN
    when a normal is not finite or huge) — :meth:`DistanceQuery._chosen_rows`' numpy."""
    w = view.take(idx, axis=0)
    n = w[:, 4:7] - w[:, 7:10]
    n /= w[:, :1]
    flat = n.reshape(-1)
    return w, n, float(flat.dot(flat))


def steady_rows_numpy(view: np.ndarray, idx: np.ndarray, dist: list[float], rho0: float,
                      horizon: float, eps: float
                      ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The steady cycle of :meth:`DistanceQuery._pair_order` (every computed pair alone in
    its group, ``idx`` (k,) all of them, ``dist`` their distances ρ (m) in that order):
    ``(w, n, closest)`` — :func:`gather_rows_numpy`'s rows and unit normals, and min ρ —
    when every pair is a row: the sum of the ρ finite, min ρ <= ``horizon``, max ρ <=
    ``rho0``, no touching contact (min ρ <= ``eps`` and min |ρ| <= ``eps``, m) and
    finite normals; else None (the query's general pair-order code decides)."""
    total = sum(dist)
    if total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
        return None
    dmin = min(dist)
    if dmin > horizon or max(dist) > rho0:
        return None
    if dmin <= eps and min(map(abs, dist)) <= eps:
        return None
    w, n, s = gather_rows_numpy(view, idx)
    if not math.isfinite(s):
        return None
    return w, n, dmin


# ------------------------------------------------------------------ kernels
def _gather_rows(view: Any, idx: Any, w: Any, n: Any) -> float:
    """:func:`gather_rows_numpy` into ``w`` (k, 10) and ``n`` (k, 3): the copy, then
    ``n = p_r − p_o`` and ``n /= ρ`` (the same two float operations per entry); returns
    Σ n² summed in row order."""
    s = 0.0
    for r in range(idx.shape[0]):
        p = idx[r]
        for c in range(10):
            w[r, c] = view[p, c]
        rho = w[r, 0]
        for c in range(3):
            x = (w[r, 4 + c] - w[r, 7 + c]) / rho
            n[r, c] = x
            s += x * x
    return s


def _extremes(view: Any, idx: Any) -> tuple[float, float, float, float]:
    """Of the distances ``view[idx, 0]`` (m): their sum in row order (as Python's
    ``sum``), min, max and min |ρ|."""
    total = 0.0
    dmin = math.inf
    dmax = -math.inf
    amin = math.inf
    for r in range(idx.shape[0]):
        x = view[idx[r], 0]
        total += x
        if x < dmin:
            dmin = x
        if x > dmax:
            dmax = x
        a = abs(x)
        if a < amin:
            amin = a
    return total, dmin, dmax, amin


def _steady_rows(view: Any, idx: Any, w: Any, n: Any, rho0: float, horizon: float,
                 eps: float) -> float:
    """:func:`steady_rows_numpy` into ``w`` (k, 10) and ``n`` (k, 3) (k >= 1): the same
    tests on the same floats (the sum of the ρ in row order, as Python's ``sum``; min ρ,
    max ρ, min |ρ|) and :func:`_gather_rows`' copy and normals. Returns min ρ (m), or NaN
    where :func:`steady_rows_numpy` gives None (``w`` and ``n`` then undefined)."""
    total, dmin, dmax, amin = _extremes(view, idx)
    if total != total or total == math.inf or total == -math.inf:
        return math.nan
    if dmin > horizon or dmax > rho0:
        return math.nan
    if dmin <= eps and amin <= eps:
        return math.nan
    s = _gather_rows(view, idx, w, n)
    if not math.isfinite(s):
        return math.nan
    return dmin


#: floats before the per-row parts of a floor state (:func:`state_size`): −γ/dt (1/s),
#: ρ_s (m), 1/dt (1/s), the margin cap m_max (m), the rows reserved (capacity)
HEAD = 5


def _clipped(x: float, cap: float, top: float) -> tuple[float, float]:
    """Eq. (4)'s remainder ``x`` (m) clipped to [0, ``cap``], and the running largest
    margin ``top`` with it (NaN once a remainder is NaN): the clip of
    :meth:`~taskqp.tasks.avoidance_points.FloorMargin.margin_list`."""
    if x > 0.0:
        if x > cap:
            x = cap
        if x > top:
            top = x
    elif x <= 0.0:
        x = 0.0
    else:
        top = math.nan
    return x, top


def pair_state_size(nv: int, n_keys: int) -> int:
    """Length of :func:`_pair_damper_rows`' state: the :data:`HEAD` constants (the last of
    them ``n_keys``, the pair keys it can hold), q of its last call (nv), then per key: the
    call that kept its row (a tick), its ρ (m) and its row (nv)."""
    return HEAD + nv + n_keys * (2 + nv)


def pair_state_views(st: np.ndarray, nv: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The parts of a pair state ``st`` (:func:`pair_state_size`; its key count in
    ``st[4]``) as views: q of its last call (nv,), and per key the call that kept its row
    (n_keys,), its ρ (n_keys,) m and its row (n_keys, nv)."""
    n_keys = int(st[4])
    o = HEAD + nv
    rows = st[o + 2 * n_keys:o + 2 * n_keys + n_keys * nv].reshape(n_keys, nv)
    return st[HEAD:o], st[o:o + n_keys], st[o + n_keys:o + 2 * n_keys], rows


def _pair_damper_rows(w: Any, J: Any, mask_a: Any, mask_b: Any, keys: Any, q: Any, st: Any,
                      Cp: Any, lower: Any, tick: float, use_m: bool, rho0: float, live: Any
                      ) -> tuple[float, bool]:
    """The self-collision damper's rows (k, nv) into ``Cp`` and bounds ``lower`` (k,) m/s,
    from the pairs' table rows ``w`` (k, 10: ρ, coal's normal, p_a, p_b; m) — the unit
    normals ``nᵢ = (p_a − p_b)/ρ`` formed from them as :func:`_gather_rows` does —, the
    joints' spatial Jacobian ``J`` (6, nv) and each side's support rows ``mask_a``,
    ``mask_b`` (k, nv) at the configuration ``q``: row i is ``[nᵀ, (p_a × n)ᵀ] J ∘ mask_a
    − [nᵀ, (p_b × n)ᵀ] J ∘ mask_b`` (the relative Jacobian of :func:`~taskqp.geometry.\
    results.relative_jacobians` along n).

    ``st`` is the state (:func:`pair_state_size`; −γ/dt, ρ_s, 1/dt, m_max, the keys it
    holds), ``keys`` (k,) the rows' pair keys (distinct, below that bound: a key outside
    it is kept nowhere and gets no margin), ``tick`` this call's number. With the margin
    (``use_m``, Eq. (4)), row i whose key was kept by the call before (tick − 1) gets
    ``rᵢ = (C_prev Δq)ᵢ + ρᵢ(k−1) − ρᵢ`` clipped to [0, m_max] (Δq = ``q − q_prev``), the
    others none; a NaN remainder leaves every row without one. Each row, its ρ and
    ``tick`` are then kept under its key, and q.

    A row whose pair is not within ``rho0`` (m; ρᵢ > ρ₀: a fixed row of a pair out of
    reach) is padding: a zero row, ``lower = −inf``, nothing kept. ``live`` (>= k,) says
    which rows are pairs within ρ₀; rewritten, and reported when it changed. Returns the
    largest margin (m; NaN after a NaN remainder, 0 without the margin) and whether
    ``live`` changed."""
    k = w.shape[0]
    nv = J.shape[1]
    rate, rho_s, inv_dt, cap = st[0], st[1], st[2], st[3]
    n_keys = int(st[4])
    o_q = HEAD
    o_tick = o_q + nv
    o_rho = o_tick + n_keys
    o_rows = o_rho + n_keys
    before = tick - 1.0
    top = 0.0
    changed = False
    for r in range(k):
        rho = w[r, 0]
        inside = rho <= rho0
        if live[r] != inside:
            live[r] = inside
            changed = True
        if not inside:  # padding: a pair out of reach
            for j in range(nv):
                Cp[r, j] = 0.0
            lower[r] = -math.inf
            continue
        n0 = (w[r, 4] - w[r, 7]) / rho
        n1 = (w[r, 5] - w[r, 8]) / rho
        n2 = (w[r, 6] - w[r, 9]) / rho
        p0, p1, p2 = w[r, 4], w[r, 5], w[r, 6]  # p_a × n
        a0 = p1 * n2 - p2 * n1
        a1 = p2 * n0 - p0 * n2
        a2 = p0 * n1 - p1 * n0
        p0, p1, p2 = w[r, 7], w[r, 8], w[r, 9]  # p_b × n
        b0 = p1 * n2 - p2 * n1
        b1 = p2 * n0 - p0 * n2
        b2 = p0 * n1 - p1 * n0
        key = keys[r]
        kept = 0 <= key < n_keys  # (always, for the task's keys: a guard, not a branch taken)
        row = o_rows + key * nv
        had = use_m and kept and st[o_tick + key] == before
        s = 0.0
        for j in range(nv):
            lin = n0 * J[0, j] + n1 * J[1, j] + n2 * J[2, j]
            x = 0.0
            if mask_a[r, j] != 0.0:
                x = (lin + a0 * J[3, j] + a1 * J[4, j] + a2 * J[5, j]) * mask_a[r, j]
            if mask_b[r, j] != 0.0:
                x -= (lin + b0 * J[3, j] + b1 * J[4, j] + b2 * J[5, j]) * mask_b[r, j]
            if had:
                s += st[row + j] * (q[j] - st[o_q + j])
            if kept:
                st[row + j] = x
            Cp[r, j] = x
        x = 0.0
        if had:  # Eq. (4): the remainder of the pair over the last step
            x, top = _clipped(s + st[o_rho + key] - rho, cap, top)
        lower[r] = x
        if kept:
            st[o_rho + key] = rho
            st[o_tick + key] = tick
    use = use_m and top > 0.0
    for r in range(k):  # Eq. (3)
        if live[r]:
            b = (w[r, 0] - rho_s) * rate
            if use:
                b += lower[r] * inv_dt
            lower[r] = b
    for j in range(nv):  # kept for the next call's margin
        st[o_q + j] = q[j]
    return top, changed


def _steady_pair_floor(view: Any, idx: Any, w: Any, eps: float, J: Any, mask_a: Any,
                       mask_b: Any, keys: Any, q: Any, st: Any, Cp: Any, lower: Any,
                       tick: float, clock: bool, inner_below: float, rho0: float, live: Any
                       ) -> tuple[float, float, float, bool]:
    """A held self-collision floor's cycle (fixed rows: every pair a row,
    :meth:`~taskqp.tasks.self_collision.SelfCollisionAvoidance._held_cycle`) in one call:
    the tests of :meth:`~taskqp.geometry.self_distance.SelfDistanceQuery._pair_order` on
    the pairs' distances ``view[idx, 0]`` (m) — the sum of the ρ finite (in row order, as
    Python's ``sum``), no touching contact (min ρ <= ``eps`` and min |ρ| <= ``eps``) —,
    the rows copied into ``w`` (k, 10) with the test of
    :meth:`~taskqp.geometry.self_distance.SelfDistanceQuery._gather` that the unit normals
    will be finite (the witness points' differences finite, their squared length > 0),
    then :func:`_pair_damper_rows` into ``Cp`` and ``lower``, with Eq. (4)'s margin when
    the closest pair is within the inner band (min ρ < ``inner_below``, m) and the clock
    allows it (``clock``: the last cycle kept its rows one step ago) — as
    :meth:`~taskqp.tasks.avoidance_points.AvoidancePointsTask.pair_floor_compiled`
    decides from the same ρ. Returns (min ρ, max ρ (m), the largest margin (m), whether
    ``live`` changed); min ρ is NaN when a test fails, ``st``, ``Cp``, ``lower`` and
    ``live`` then untouched (``w`` undefined)."""
    total, dmin, dmax, amin = _extremes(view, idx)
    if total != total or total == math.inf or total == -math.inf:
        return math.nan, math.nan, 0.0, False
    if dmin <= eps and amin <= eps:  # touching: coal's normal or a fallback
        return math.nan, math.nan, 0.0, False
    for r in range(idx.shape[0]):
        p = idx[r]
        for c in range(10):
            w[r, c] = view[p, c]
        s = 0.0
        for c in range(3):
            d = w[r, 4 + c] - w[r, 7 + c]
            if not math.isfinite(d):
                return math.nan, math.nan, 0.0, False
            s += d * d
        if not s > 0.0:  # coinciding witness points: no unit normal
            return math.nan, math.nan, 0.0, False
    top, changed = _pair_damper_rows(w, J, mask_a, mask_b, keys, q, st, Cp, lower, tick,
                                     clock and dmin < inner_below, rho0, live)
    return dmin, dmax, top, changed


def state_size(nv: int, capacity: int) -> int:
    """Length of the one float array :func:`_damper_rows` keeps its state in: the
    :data:`HEAD` constants, then q of its last call (nv), ρᵢ of its last rows
    (capacity, m), the closing speeds cᵢ of this call (capacity, m/s) and two row buffers
    (capacity × nv each) that calls fill in turn — the last call's rows are the margin's
    C_prev while this call writes the other buffer."""
    return HEAD + nv + 2 * capacity + 2 * capacity * nv


def _damper_rows(w: Any, J: Any, mask: Any, q: Any, st: Any, Cp: Any, lower: Any, h: float,
                 side: int, use_c: bool, use_m: bool) -> float:
    """The damper's rows (k, nv) and bounds ``lower`` (k,) m/s (see the module
    docstring), from the table rows ``w`` (k, 10) — the unit normals
    ``nᵢ = (p_r − p_o)/ρ`` formed from them as :func:`_gather_rows` does (the same two
    float operations: the same values) —, the joints' spatial Jacobian ``J`` (6, nv)
    (pinocchio's ``data.J``) and the support rows ``mask`` (k, nv) (1.0 where the
    velocity moves the row's body), at the configuration ``q`` (nv,).

    ``st`` is the floor's state (:func:`state_size`, for nv and the capacity it was made
    for, k <= capacity): the constants (−γ/dt, ρ_s, 1/dt, m_max), the closing speeds cᵢ
    (m/s, read when ``use_c``) and row buffer ``side`` (0 or 1), which receives the rows
    (and ``Cp`` (k, nv) too: the solver's rows, :class:`~taskqp.terms.Feed`, or that
    buffer itself). ``h`` is the last call's dt (s).

    With the margin (``use_m``, Eq. (4)): Δq = ``q − q_prev`` with q_prev the q of the last
    call, the last call's rows (buffer 1 − ``side``) and distances ρᵢ(k−1) of the same
    pairs in the same order: ``rᵢ = (C_prev Δq)ᵢ + ρᵢ(k−1) − h cᵢ − ρᵢ`` clipped to
    [0, m_max]; a NaN remainder leaves every row without a margin (as
    :meth:`FloorMargin.margin_list`). Then q and the ρᵢ are kept in ``st`` for the next
    call. Returns the largest margin (m; NaN after a NaN remainder, 0 without the
    margin)."""
    k = w.shape[0]
    nv = J.shape[1]
    rate, rho_s, inv_dt, cap = st[0], st[1], st[2], st[3]
    cap_rows = int(st[4])
    o_q = HEAD
    o_rho = o_q + nv
    o_c = o_rho + cap_rows
    o_rows = o_c + cap_rows
    o_new = o_rows + side * cap_rows * nv
    o_old = o_rows + (1 - side) * cap_rows * nv
    for r in range(k):  # nᵀ[I | −S(p)] = [nᵀ, (p × n)ᵀ], then times J, masked
        rho = w[r, 0]
        n0 = (w[r, 4] - w[r, 7]) / rho
        n1 = (w[r, 5] - w[r, 8]) / rho
        n2 = (w[r, 6] - w[r, 9]) / rho
        p0, p1, p2 = w[r, 4], w[r, 5], w[r, 6]
        a0 = p1 * n2 - p2 * n1
        a1 = p2 * n0 - p0 * n2
        a2 = p0 * n1 - p1 * n0
        row = o_new + r * nv
        for j in range(nv):
            if mask[r, j] != 0.0:
                x = (n0 * J[0, j] + n1 * J[1, j] + n2 * J[2, j]
                     + a0 * J[3, j] + a1 * J[4, j] + a2 * J[5, j]) * mask[r, j]
            else:
                x = 0.0
            st[row + j] = x
            Cp[r, j] = x
    top = 0.0
    if use_m:  # Eq. (4): the remainders first (a NaN anywhere: no margin at all)
        for r in range(k):
            s = 0.0
            row = o_old + r * nv
            for j in range(nv):
                s += st[row + j] * (q[j] - st[o_q + j])
            x = s + st[o_rho + r]
            if use_c:
                x -= h * st[o_c + r]
            lower[r], top = _clipped(x - w[r, 0], cap, top)
        if not top > 0.0:
            use_m = False
    for r in range(k):  # Eq. (3)
        b = (w[r, 0] - rho_s) * rate
        if use_c:
            b += st[o_c + r]
        if use_m:
            b += lower[r] * inv_dt
        lower[r] = b
    for j in range(nv):  # kept for the next call's margin
        st[o_q + j] = q[j]
    for r in range(k):
        st[o_rho + r] = w[r, 0]
    return top


def _steady_floor(view: Any, idx: Any, w: Any, n: Any, rho0: float, horizon: float,
                  eps: float, J: Any, mask: Any, q: Any, st: Any, Cp: Any, lower: Any,
                  h: float, side: int, inner_below: float, use_m: bool) -> tuple[float, float]:
    """A held floor's cycle (:meth:`~taskqp.tasks.avoidance.ObstacleAvoidance._held_cycle`)
    in one call: :func:`_steady_rows`' tests, copy and normals into ``w`` and ``n``, then
    :func:`_damper_rows`' rows and bounds into ``Cp`` and ``lower`` (no closing speed),
    with Eq. (4)'s margin when the closest pair is within the floor's inner band
    (ρ < ``inner_below``, m) — as the floor decides from the same ρ. Returns (min ρ (m),
    the largest margin (m)); (NaN, 0) when :func:`_steady_rows` finds a pair that is not a
    row this cycle, (NaN, 1) when the margin is due but ``use_m`` is False (the last
    rows cannot serve it: the floor's own decision is needed). Either NaN leaves ``st``,
    ``Cp`` and ``lower`` untouched (``w`` and ``n`` undefined)."""
    closest = _steady_rows(view, idx, w, n, rho0, horizon, eps)
    if closest != closest:
        return math.nan, 0.0
    inner = closest < inner_below
    if inner and not use_m:
        return math.nan, 1.0
    top = _damper_rows(w, J, mask, q, st, Cp, lower, h, side, False, inner)
    return closest, top


class DamperKernels:
    """The compiled kernels (numba), compiled or loaded from numba's cache for fixed
    signatures when made."""

    def __init__(self, numba: Any) -> None:
        nt: Any = numba.types
        f8 = nt.float64
        a2 = nt.Array(f8, 2, "A")
        c2, c1 = nt.Array(f8, 2, "C"), nt.Array(f8, 1, "C")
        i1 = nt.Array(nt.intp, 1, "C")
        ro_i1 = nt.Array(nt.intp, 1, "C", readonly=True)
        ro_a2 = nt.Array(f8, 2, "A", readonly=True)
        # IEEE division as numpy's (ρ = 0 gives inf/NaN normals, refused by the caller)
        opts = {**OPTIONS, "error_model": "numpy"}
        # (a writeable table converts to the read-only type: one signature per index kind)
        self.gather_rows = numba.njit([f8(ro_a2, ro_i1, c2, c2), f8(ro_a2, i1, c2, c2)],
                                      **opts)(_py_func(_gather_rows))
        # the gather and the margin's clip, inlined into the kernels that name them (before
        # they are compiled)
        inline_helpers(numba, globals(), ("_gather_rows", "_clipped", "_extremes"),
                       error_model="numpy")
        self.steady_rows = numba.njit([f8(ro_a2, ro_i1, c2, c2, f8, f8, f8),
                                       f8(ro_a2, i1, c2, c2, f8, f8, f8)],
                                      **opts)(_py_func(_steady_rows))
        f_j = nt.Array(f8, 2, "F")
        b1 = nt.boolean
        sigs = [f8(c2, jt, c2, c1, c1, c2, c1, f8, nt.intp, b1, b1) for jt in (f_j, c2, a2)]
        self.damper_rows = numba.njit(sigs, **opts)(_py_func(_damper_rows))
        # the two, inlined into the held floor's one call (PairRows.idx: writeable)
        inline_helpers(numba, globals(), ("_steady_rows", "_damper_rows"), error_model="numpy")
        sigs = [nt.UniTuple(f8, 2)(ro_a2, i1, c2, c2, f8, f8, f8, jt, c2, c1, c1, c2, c1, f8,
                                   nt.intp, f8, b1) for jt in (f_j, c2, a2)]
        self.steady_floor = numba.njit(sigs, **opts)(_steady_floor)
        ro_k = nt.Array(nt.int64, 1, "C", readonly=True)
        live = nt.Array(b1, 1, "C")
        sigs = [nt.Tuple((f8, b1))(c2, jt, c2, c2, ro_k, c1, c1, c2, c1, f8, b1, f8, live)
                for jt in (f_j, c2, a2)]
        self.pair_damper_rows = numba.njit(sigs, **opts)(_py_func(_pair_damper_rows))
        # the same rows inlined into the held self-collision floor's one call
        inline_helpers(numba, globals(), ("_pair_damper_rows",), error_model="numpy")
        sigs = [nt.Tuple((f8, f8, f8, b1))(ro_a2, i1, c2, f8, jt, c2, c2, ro_k, c1, c1, c2, c1,
                                           f8, b1, f8, f8, live) for jt in (f_j, c2, a2)]
        self.steady_pair_floor = numba.njit(sigs, **opts)(_steady_pair_floor)


def _py_func(fn: Any) -> Any:
    """``fn``'s Python function (a helper an earlier build made an inlined jitted one)."""
    from numba.extending import is_jitted

    return fn.py_func if is_jitted(fn) else fn


def kernels() -> DamperKernels | None:
    """The damper kernels, or None for the numpy path (decided once per process by
    :func:`taskqp.compiled.build`; called when a distance query or an avoidance task is
    built, never inside a cycle)."""
    return build("obstacle damper rows", DamperKernels)
