"""Compiled passes over a point cloud replaced every cycle (numba, optional), and
their numpy twins.

A scanner's frame (N, 3) is read once per cycle anyway; numpy needs several
passes and calls for what one loop does (a transposed copy, two block reductions,
the validation, then the keys, the table lookup and the gathers of the scan).
With numba installed (``pip install 'taskqp[fast]'``) three kernels do it:

* :func:`store_columns`: one pass over the user's (N, 3) array that writes the
  column copy (3, N), the box of every run of ``size`` consecutive points and the
  count of invalid points (NaN, inf or beyond ``±ext`` m);
* :func:`scan_marked`: the points whose cell is marked, in increasing order, with
  their cells' bits — keys only for the runs whose box meets the marked cells' box
  and some segment's box (the cull of :meth:`~taskqp.geometry.point_cloud.
  PointCloud._cull`, exact: a run outside either box holds no point of a marked cell);
* :func:`nearest_bits`: the nearest point of each segment among the points its bits
  name (the pairs of :func:`~taskqp.geometry.cloud_grid.bit_pairs`), one distance
  per (point, segment) pair with the operations of
  :func:`~taskqp.geometry.cloud_grid.nearest_pairs` in the same order, so the
  distances, feet and chosen points are bit-equal to it.

A cloud that stays put renews its marks and its shell every few cycles (see
:mod:`taskqp.geometry.point_cloud`); numpy spends those cycles on call overheads over
small arrays, which made them the cycle time's spikes. Four more kernels do that work:

* :meth:`Kernels.cells_near`: the boxes of cells of the segments and, column by column,
  the runs of cells near them and their keys (the arithmetic of
  :meth:`~taskqp.geometry.cloud_grid.Lattice.cells_near` and
  :meth:`~taskqp.geometry.cloud_grid.Lattice._columns`, in their order: the same keys);
* :meth:`Kernels.mark`: the table work of :meth:`~taskqp.geometry.cloud_grid.Marks.commit`
  (old cells cleared, new bits set, the marked cells listed distinct and in order);
* :meth:`Kernels.nearest_shell`: :meth:`Kernels.nearest_bits` and the rows of a
  :class:`~taskqp.geometry.cloud_grid.Shell` from the same (point, segment) pairs (the
  shell taken from :func:`~taskqp.geometry.cloud_grid.nearest_pairs`' squared distances,
  bit for bit);
* :meth:`Kernels.gather`: the points of the marked cells from the cell index
  (:meth:`~taskqp.geometry.cloud_grid.CellIndex.gather`).

Most cycles of a cloud that stays put are answered by its shell alone; two kernels make
those cycles one call each:

* :attr:`Kernels.shell_nearest`: the shell's motion test and its nearest points
  (:meth:`~taskqp.geometry.cloud_grid.Shell.answer`; its twin is
  :meth:`~taskqp.geometry.cloud_grid.Shell.valid` then
  :meth:`~taskqp.geometry.cloud_grid.Shell.nearest`, bit for bit);
* :attr:`Kernels.max_move2`: the marks' motion test
  (:func:`~taskqp.geometry.cloud_grid.max_move2`, its twin).

The choice is made once per process, at the first :func:`kernels` call (the first
:class:`~taskqp.geometry.point_cloud.PointCloud`), never at ``import taskqp`` and
never inside a control cycle: numba importable and the environment variable
``TASKQP_NUMBA`` not ``"0"``. The kernels are compiled for fixed signatures when
chosen (``cache=True``: loaded from numba's cache after the first time), so a call
with other argument types raises instead of compiling. Without numba every caller
uses the numpy path, which is complete on its own; the ``*_numpy`` twins here
define what each kernel computes and the tests compare both on the same inputs.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from taskqp.compiled import OPTIONS, build, inline_helpers

__all__ = ["Kernels", "kernels", "nearest_bits_numpy", "scan_marked_numpy",
           "store_columns_numpy"]


#: Points per chunk of :func:`nearest_bits` (its scratch stays in the first-level cache).
CHUNK = 256
#: Bits per pass of :func:`_mark`'s radix sort of the marked cells.
RADIX = 11
#: Bits-per-cell widths of the marks' tables (:class:`~taskqp.geometry.cloud_grid.Marks`).
_WIDTHS = ("uint8", "uint16", "uint32", "uint64")


# ------------------------------------------------------------------ numpy twins
def store_columns_numpy(P: np.ndarray, size: int, ext: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, int]:
    """What :func:`store_columns` computes, in numpy: the points ``P`` (N ≥ 1, 3) as a
    C-contiguous copy (3, N), the lower and upper corners (3, ⌈N/size⌉) of every run of
    ``size`` consecutive points, the least and greatest coordinate, and how many points
    have a coordinate that is NaN, infinite or beyond ±``ext`` (m). (Corners and bounds
    are meaningful when that count is 0.)"""
    n = P.shape[0]
    C = np.empty((3, n))
    C.T[...] = P
    nb = -(-n // size)
    full = n // size
    lo, hi = np.empty((3, nb)), np.empty((3, nb))
    if full:
        V = C[:, :full * size].reshape(3, full, size)
        np.minimum.reduce(V, axis=2, out=lo[:, :full])
        np.maximum.reduce(V, axis=2, out=hi[:, :full])
    if nb > full:
        np.minimum.reduce(C[:, full * size:], axis=1, out=lo[:, full])
        np.maximum.reduce(C[:, full * size:], axis=1, out=hi[:, full])
    bad = int(n - np.count_nonzero((np.abs(C) <= ext).all(axis=0)))
    return C, lo, hi, float(lo.min()), float(hi.max()), bad


def scan_marked_numpy(C: np.ndarray, inv: float, f0: int, side: int, table: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`scan_marked` computes, in numpy, without any cull: the columns of
    ``C`` (3, N) whose lattice cell (``inv`` = 1/cell, 1/m; origin cell ``f0``;
    ``side`` cells a side) has nonzero bits in ``table``, in increasing order, and
    those bits."""
    f = np.floor(C * inv)
    keys = (f[0] * float(side * side) + f[1] * float(side) + f[2]
            - f0 * float(side * side + side + 1)).astype(np.intp)
    bits = table.take(keys)
    idx = np.flatnonzero(bits)
    return idx, bits.take(idx)


def nearest_bits_numpy(X: np.ndarray, bits: np.ndarray, A: np.ndarray, B: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`nearest_bits` computes, in numpy: for each segment A–B ((K, 3) each)
    named by some point's ``bits`` (segment k for bit ``k mod W``, W the bits' width),
    its nearest point among those points (``X`` (n, 3)), the first in order at a tie:
    the segments (m,) in increasing order, the points' rows of ``X`` (m,), their exact
    distances (m,), m, and the closest points on the segments (m, 3) — the pairs of
    :func:`~taskqp.geometry.cloud_grid.bit_pairs` (no size limit) through
    :func:`~taskqp.geometry.cloud_grid.nearest_pairs`."""
    from taskqp.geometry.cloud_grid import bit_pairs, nearest_pairs

    K = A.shape[0]
    n = X.shape[0]
    pairs = bit_pairs(bits, n, K, max(K * n, 1)) if n else None
    if pairs is None:
        e = np.zeros(0, dtype=np.intp)
        return e, e.copy(), np.zeros(0), np.zeros((0, 3))
    segs, j, d, foot, _ = nearest_pairs(X, A, B, *pairs)
    return segs, j, d, foot


# ------------------------------------------------------------------ kernels (plain Python)
# Compiled by numba in Kernels.__init__; as plain Python they are far too slow to use.
def _inv_length2(e0: float, e1: float, e2: float) -> float:
    # 1/|e|² of a segment's direction e (0 for a segment of zero length), summed in the
    # order of cloud_grid.nearest_pairs
    L2 = e0 * e0 + e1 * e1
    L2 += e2 * e2
    return 1.0 / L2 if L2 > 0 else 0.0


def _to_segment(w0: float, w1: float, w2: float, e0: float, e1: float, e2: float,
                il: float) -> tuple[float, float]:
    # (squared distance, t) from a point at w = x − a to the segment a + t e, t in [0, 1]
    # (il = 1/|e|²): cloud_grid.nearest_pairs' operations in its order, so the kernels'
    # distances and feet are bit-equal to it. Inlined into the kernels (Kernels.__init__).
    t = w0 * e0
    t += w1 * e1
    t += w2 * e2
    t *= il
    t = min(max(t, 0.0), 1.0)
    w0 -= e0 * t
    w1 -= e1 * t
    w2 -= e2 * t
    d2 = w0 * w0 + w1 * w1
    d2 += w2 * w2
    return d2, t


def _store(P: Any, C: Any, lo: Any, hi: Any, size: int) -> Any:
    n = P.shape[0]
    nb = lo.shape[1]
    nan = False
    glo = math.inf
    ghi = -math.inf
    for b in range(nb):
        a = b * size
        e = min(a + size, n)
        l0 = l1 = l2 = math.inf
        h0 = h1 = h2 = -math.inf
        for i in range(a, e):
            x = P[i, 0]
            y = P[i, 1]
            z = P[i, 2]
            C[0, i] = x
            C[1, i] = y
            C[2, i] = z
            l0 = min(l0, x)  # a NaN x is skipped here (caught below)
            h0 = max(h0, x)
            l1 = min(l1, y)
            h1 = max(h1, y)
            l2 = min(l2, z)
            h2 = max(h2, z)
            s = x + y + z  # NaN when a coordinate is NaN (or +inf and -inf meet)
            nan |= s != s
        lo[0, b] = l0
        lo[1, b] = l1
        lo[2, b] = l2
        hi[0, b] = h0
        hi[1, b] = h1
        hi[2, b] = h2
        glo = min(glo, l0, l1, l2)
        ghi = max(ghi, h0, h1, h2)
    return glo, ghi, nan


def _scan(C: Any, blo: Any, bhi: Any, box_lo: Any, box_hi: Any, slo: Any, shi: Any,
          size: int, inv: float, off: float, side: int, table: Any, idx: Any, out: Any) -> int:
    n = C.shape[1]
    kb = np.empty(size)  # a run's keys (scratch of this call: callers may run in threads)
    cells = table.shape[0]
    n2 = float(side * side)
    n1 = float(side)
    culled = blo.shape[1] > 0
    nb = blo.shape[1] if culled else (n + size - 1) // size
    ns = slo.shape[1]
    h = 0
    for b in range(nb):
        if culled:
            meets = True
            for ax in range(3):
                if not (blo[ax, b] <= box_hi[ax] and bhi[ax, b] >= box_lo[ax]):
                    meets = False
            if meets and ns > 0:
                some = False
                for s in range(ns):
                    inside = True
                    for ax in range(3):
                        if not (blo[ax, b] <= shi[ax, s] and bhi[ax, b] >= slo[ax, s]):
                            inside = False
                    if inside:
                        some = True
                        break
                meets = some
            if not meets:
                continue
        a = b * size
        e = min(a + size, n)
        # the run's keys first (a loop without branches), then their bits
        for i in range(a, e):
            kb[i - a] = np.floor(C[0, i] * inv) * n2 + np.floor(C[1, i] * inv) * n1 + \
                np.floor(C[2, i] * inv) - off
        for j in range(e - a):
            kf = kb[j]
            if not (kf >= 0.0 and kf < cells):  # outside the lattice (or NaN)
                return -1
            v = table[int(kf)]
            if v != 0:
                idx[h] = a + j
                out[h] = v
                h += 1
    return h


def _nearest(X: Any, bits: Any, A: Any, B: Any, bit: Any, segs: Any, win: Any, dist: Any,
             foot: Any) -> int:
    # X (3, n) by columns; d2b, tb scratch of CHUNK: points are taken a chunk at a time,
    # each segment in turn: every pair of the chunk (masked by the bits: inf) into d2b in
    # one branch-free loop, then the first least of them. The arithmetic is
    # cloud_grid.nearest_pairs', in its order.
    K = A.shape[0]
    n = X.shape[1]
    ch = CHUNK
    d2b = np.empty(ch)  # scratch of this call (callers may run in threads: nogil)
    tb = np.empty(ch)
    best = np.full(K, math.inf)
    at_k = np.full(K, -1)
    t_k = np.zeros(K)
    D = np.empty((K, 3))
    inv_l2 = np.empty(K)
    for k in range(K):
        for ax in range(3):
            D[k, ax] = B[k, ax] - A[k, ax]
        inv_l2[k] = _inv_length2(D[k, 0], D[k, 1], D[k, 2])
    for c0 in range(0, n, ch):
        c1 = min(c0 + ch, n)
        any_bits = bits[c0] & 0
        for i in range(c0, c1):
            any_bits |= bits[i]
        for k in range(K):
            bk = bit[k]
            if any_bits & bk == 0:
                continue
            a0 = A[k, 0]
            a1 = A[k, 1]
            a2 = A[k, 2]
            e0 = D[k, 0]
            e1 = D[k, 1]
            e2 = D[k, 2]
            il = inv_l2[k]
            for i in range(c0, c1):
                d2, t = _to_segment(X[0, i] - a0, X[1, i] - a1, X[2, i] - a2, e0, e1, e2, il)
                d2b[i - c0] = d2 if bits[i] & bk != 0 else math.inf
                tb[i - c0] = t
            cur = best[k]
            at = -1
            for i in range(c1 - c0):
                if d2b[i] < cur:  # strict: the first least (finite: X is validated)
                    cur = d2b[i]
                    at = i
            if at >= 0:
                best[k] = cur
                at_k[k] = c0 + at
                t_k[k] = tb[at]
    m = 0
    for k in range(K):
        if at_k[k] >= 0:
            segs[m] = k
            win[m] = at_k[k]
            dist[m] = math.sqrt(best[k])
            t = t_k[k]
            for ax in range(3):
                foot[m, ax] = A[k, ax] + t * D[k, ax]
            m += 1
    return m


def _cells_cols(A: Any, B: Any, R: Any, inv_c: float, f0: int, n: int, c: float,
                slack: float, max_cells: int, flat: int, boxes: Any) -> Any:
    # cloud_grid.Lattice.cells_near's boxes (into boxes (K, 6): lowest then highest cell
    # coordinates) and, for more than `flat` cells, Lattice._columns: the runs of cells
    # of every column along the axis needing the fewest and their keys, per segment in
    # order (the arithmetic of both, in their order). Returns (status, keys, ends): status
    # -1 for more than max_cells cells, -2 for at most `flat` (the caller's one-shot
    # path), else 0 with segment k's keys keys[ends[k]:ends[k + 1]].
    K = A.shape[0]
    total = 0
    f_0 = 0
    f_1 = 0
    f_2 = 0
    for k in range(K):
        r = R[k]
        for i in range(6):  # cloud_grid._cell_of of the box's lowest, then highest ends
            a, b = A[k, i % 3], B[k, i % 3]
            x = (a if a < b else b) - r if i < 3 else (a if a > b else b) + r
            v = x * inv_c
            if v != v:
                boxes[k, i] = 0 if i < 3 else n - 1
            elif v == math.inf:
                boxes[k, i] = n - 1
            elif v == -math.inf:
                boxes[k, i] = 0
            else:
                fl = np.floor(v) - f0
                boxes[k, i] = 0 if fl < 0 else n - 1 if fl > n - 1 else int(fl)
        ex = boxes[k, 3] - boxes[k, 0] + 1
        ey = boxes[k, 4] - boxes[k, 1] + 1
        ez = boxes[k, 5] - boxes[k, 2] + 1
        total += ex * ey * ez
        f_0 += ey * ez
        f_1 += ex * ez
        f_2 += ex * ey
    empty = np.zeros(0, dtype=np.intp)
    ends = np.zeros(K + 1, dtype=np.int64)
    if total > max_cells:
        return -1, empty, ends
    if total <= flat:
        return -2, empty, ends
    fmin = min(f_0, f_1, f_2)
    axis = 2
    if f_2 > fmin:
        axis = 0 if f_0 == fmin else 1
    pu = 1 if axis == 0 else 0
    pv = 1 if axis == 2 else 2
    pw = axis
    strides = (n * n, n, 1)
    step = strides[pw]
    su = strides[pu]
    sv = strides[pv]
    fsu, fsv, fstep = float(su), float(sv), float(step)
    half = (f0 + 0.5) * c
    cols = 0
    for k in range(K):
        cols += (boxes[k, 3 + pu] - boxes[k, pu] + 1) * (boxes[k, 3 + pv] - boxes[k, pv] + 1)
    cnt = np.empty(cols, dtype=np.int64)
    start = np.empty(cols, dtype=np.int64)
    col = 0
    for k in range(K):
        # the per-segment numbers of Lattice._columns (its rows), in plain floats
        du = B[k, pu] - A[k, pu]
        dv = B[k, pv] - A[k, pv]
        dw = B[k, pw] - A[k, pw]
        dd = du * du + dv * dv
        den = math.sqrt(dd * (dd + dw * dw))
        if dd > 0:
            inv_dd = 1.0 / dd
            isd = 1.0 / math.sqrt(dd)
        else:
            inv_dd = 0.0
            isd = math.inf
        kk = dw / den if den > 0 else math.copysign(1e300, dw)
        lim = R[k] + slack * c
        r = lim * (1.0 + 1e-6) + 1e-9 * c
        lo_u, lo_v, lo_w = boxes[k, pu], boxes[k, pv], boxes[k, pw]
        eyi = boxes[k, 3 + pv] - lo_v + 1
        s0 = float(lo_u) * c + (half - A[k, pu])
        s1 = float(lo_v) * c + (half - A[k, pv])
        s2, s3, s4, s5, s6 = du, dv, inv_dd, isd, r * r
        s7 = dw
        s8 = A[k, pw] * inv_c - (f0 + 0.5)
        s9 = float(lo_w)
        s10 = float(boxes[k, 3 + pw])
        s11 = float(lo_u * su + lo_v * sv)
        s13, s14 = dd, kk
        m = (boxes[k, 3 + pu] - lo_u + 1) * eyi
        tot = 0
        for li in range(m):
            j0i = li // eyi
            j0 = float(j0i)
            j1 = float(li - j0i * eyi)
            e0 = j0 * c
            e0 += s0
            e1 = j1 * c
            e1 += s1
            t = e0 * s2
            t += e1 * s3
            t *= s4
            if t < 0.0:  # np.maximum / np.minimum (a NaN stays)
                t = 0.0
            if t > 1.0:
                t = 1.0
            e0 -= t * s2
            e1 -= t * s3
            h = e0 * e0
            h += e1 * e1
            q = s6 - h
            miss = q < 0.0
            if q < 0.0:
                q = 0.0
            rho = math.sqrt(q)
            dl = rho * s5
            # np.fmax / np.fmin (a NaN ignored): only dl can be NaN (0·inf) here
            xa = -t
            xb = 1.0 - t
            if dl == dl:
                if -dl > xa:
                    xa = -dl
                if dl < xb:
                    xb = dl
            x0 = rho * s14
            x1 = -x0
            if xa > x0:
                x0 = xa
            if xb < x0:
                x0 = xb
            if xa > x1:
                x1 = xa
            if xb < x1:
                x1 = xb
            z0 = x0 * s7
            z0 += t * s7
            z1 = x1 * s7
            z1 += t * s7
            x0 *= x0
            x0 *= s13
            x0 = q - x0
            if x0 < 0.0:
                x0 = 0.0
            x1 *= x1
            x1 *= s13
            x1 = q - x1
            if x1 < 0.0:
                x1 = 0.0
            z0 += math.sqrt(x0)
            z1 -= math.sqrt(x1)
            if miss:
                z1 = math.inf
            z0 *= inv_c
            z1 *= inv_c
            z0 += s8
            z1 += s8
            zhi = np.floor(z0)
            if zhi > s10:
                zhi = s10
            zlo = np.ceil(z1)
            if zlo < s9:
                zlo = s9
            d = zhi - zlo
            d += 1.0
            m = int(d) if d > 0.0 else 0
            cnt[col] = m
            if m > 0:
                kf = j0 * fsu
                kf += j1 * fsv
                kf += s11
                kf += zlo * fstep
                start[col] = int(kf)
            else:
                start[col] = 0
            tot += m
            col += 1
        ends[k + 1] = ends[k] + tot
    keys = np.empty(ends[K], dtype=np.intp)
    h = 0
    for q in range(cols):  # every run's keys: start, start + step, ... (cnt of them)
        a0 = start[q]
        for j in range(cnt[q]):
            keys[h] = a0 + j * step
            h += 1
    return 0, keys, ends


def _near_shell(X: Any, bits: Any, A: Any, B: Any, bit: Any, reach: Any, margin: float
                ) -> Any:
    # _nearest's results and a cloud_grid.Shell's rows at once, for the points X (3, n)
    # of a cloud that stays put: each segment k named by some point's bits in turn, every
    # pair's squared distance (the arithmetic of cloud_grid.nearest_pairs, in its order)
    # into a row of d2 (inf for a point it does not name), its first least (the nearest
    # point), then the points within the shell's limit (Shell.limits' arithmetic), in
    # order, padded with the first. Returns the segments with a nearest point, its index,
    # distance and foot, the segments owning rows and the rows (g, w, 3).
    K = A.shape[0]
    n = X.shape[1]
    any_bits = bits[0] & 0 if n else bit[0] & 0
    for i in range(n):
        any_bits |= bits[i]
    named = np.empty(K, dtype=np.int64)
    g = 0
    for k in range(K):
        if any_bits & bit[k] != 0:
            named[g] = k
            g += 1
    d2 = np.empty((g, n))
    segs = np.empty(g, dtype=np.intp)
    win = np.empty(g, dtype=np.intp)
    dist = np.empty(g)
    foot = np.empty((g, 3))
    cnt = np.zeros(g, dtype=np.int64)
    lim2 = np.empty(g)
    m = 0
    for r in range(g):
        k = named[r]
        bk = bit[k]
        a0, a1, a2 = A[k, 0], A[k, 1], A[k, 2]
        e0, e1, e2 = B[k, 0] - a0, B[k, 1] - a1, B[k, 2] - a2
        il = _inv_length2(e0, e1, e2)
        row = d2[r]
        for i in range(n):  # without branches
            v, _ = _to_segment(X[0, i] - a0, X[1, i] - a1, X[2, i] - a2, e0, e1, e2, il)
            row[i] = v if bits[i] & bk != 0 else math.inf
        best = math.inf
        at = -1
        for i in range(n):
            if row[i] < best:  # strict: the first least (finite: X is validated)
                best = row[i]
                at = i
        if at < 0:
            continue
        _, t = _to_segment(X[0, at] - a0, X[1, at] - a1, X[2, at] - a2, e0, e1, e2, il)
        segs[m] = k
        win[m] = at
        dk = math.sqrt(best)
        dist[m] = dk
        foot[m, 0] = a0 + t * e0
        foot[m, 1] = a1 + t * e1
        foot[m, 2] = a2 + t * e2
        lim = min(dk + 2.0 * margin, reach[k] + margin)
        cap = lim * lim * (1.0 + 1e-9) + 1e-18
        lim2[m] = cap
        h = 0
        for i in range(n):
            if row[i] <= cap:
                h += 1
        cnt[m] = h
        if m != r:  # rows kept in step with the found segments
            d2[m, :] = row
        m += 1
    w = 0
    g2 = 0
    for r in range(m):
        if cnt[r] > w:
            w = cnt[r]
        if cnt[r] > 0:
            g2 += 1
    out = np.empty((g2, w, 3))
    own = np.empty(g2, dtype=np.intp)
    q = 0
    for r in range(m):
        if cnt[r] == 0:
            continue
        row = d2[r]
        cap = lim2[r]
        h = 0
        for i in range(n):
            if row[i] <= cap:
                out[q, h, 0] = X[0, i]
                out[q, h, 1] = X[1, i]
                out[q, h, 2] = X[2, i]
                h += 1
        for j in range(h, w):
            for ax in range(3):
                out[q, j, ax] = out[q, 0, ax]
        own[q] = segs[r]
        q += 1
    return segs[:m], win[:m], dist[:m], foot[:m], own, out


def _move2(A: Any, B: Any, ends0: Any) -> float:
    # cloud_grid.max_move2: the largest squared displacement of the ends of segments A-B
    # from ends0 (2K, 3), its arithmetic in its order; NaN when some displacement is NaN
    K = A.shape[0]
    mv = 0.0
    for s in range(2 * K):
        E = A if s < K else B
        k = s if s < K else s - K
        d0 = E[k, 0] - ends0[s, 0]
        d1 = E[k, 1] - ends0[s, 1]
        d2 = E[k, 2] - ends0[s, 2]
        m2: float = d0 * d0 + d1 * d1
        m2 += d2 * d2
        if m2 != m2:
            return m2
        if m2 > mv:
            mv = m2
    return mv


def _shell_nearest(X: Any, owners: Any, A: Any, B: Any, ends0: Any, margin2: float,
                   reach: Any) -> Any:
    # cloud_grid.Shell.answer: its motion test (-1 and empty arrays when an end of A-B
    # moved more than sqrt(margin2) from ends0, or a move is NaN), else, for row q
    # (segment owners[q]), its first nearest point among X[q] (g, w, 3), the exact
    # distance and the foot (_to_segment's arithmetic, the numpy twin's, in its order),
    # kept when the distance is within the segment's reach: their count m, segments,
    # points, distances and feet
    g = owners.shape[0]
    w = X.shape[1]
    segs = np.empty(g, dtype=np.intp)
    pts = np.empty((g, 3))
    dist = np.empty(g)
    foot = np.empty((g, 3))
    mv = _move2(A, B, ends0)
    if not mv <= margin2:
        return -1, segs[:0], pts[:0], dist[:0], foot[:0]
    m = 0
    for q in range(g):
        k = owners[q]
        a0, a1, a2 = A[k, 0], A[k, 1], A[k, 2]
        e0, e1, e2 = B[k, 0] - a0, B[k, 1] - a1, B[k, 2] - a2
        il = _inv_length2(e0, e1, e2)
        best = math.inf
        at = 0
        t_at = 0.0
        for i in range(w):
            d2, t = _to_segment(X[q, i, 0] - a0, X[q, i, 1] - a1, X[q, i, 2] - a2,
                                e0, e1, e2, il)
            if d2 < best:  # strict: the first least (finite: the points are validated)
                best = d2
                at = i
                t_at = t
        dk = math.sqrt(best)
        if not dk <= reach[k]:
            continue
        segs[m] = k
        pts[m, 0] = X[q, at, 0]
        pts[m, 1] = X[q, at, 1]
        pts[m, 2] = X[q, at, 2]
        dist[m] = dk
        foot[m, 0] = t_at * e0 + a0
        foot[m, 1] = t_at * e1 + a1
        foot[m, 2] = t_at * e2 + a2
        m += 1
    return m, segs[:m], pts[:m], dist[:m], foot[:m]


def _gather(P: Any, starts: Any, ukeys: Any, ubits: Any) -> Any:
    # cloud_grid.CellIndex.gather: the points (rows of P) of the cells ukeys, cell by cell
    # in that order, and each point's bits (its cell's entry of ubits)
    total = 0
    for c in range(ukeys.shape[0]):
        total += starts[ukeys[c] + 1] - starts[ukeys[c]]
    X = np.empty((total, 3))
    out = np.empty(total, dtype=ubits.dtype)
    h = 0
    for c in range(ukeys.shape[0]):
        b = ubits[c]
        for i in range(starts[ukeys[c]], starts[ukeys[c] + 1]):
            X[h, 0] = P[i, 0]
            X[h, 1] = P[i, 1]
            X[h, 2] = P[i, 2]
            out[h] = b
            h += 1
    return X, out


def _mark(table: Any, old: Any, keys: Any, ends: Any, bit: Any, fresh: Any, ukeys: Any,
          ubits: Any) -> int:
    # cloud_grid.Marks.commit's table work: clear the old marked cells, set segment k's
    # bit in its cells keys[ends[k]:ends[k + 1]], and list the marked cells distinct and
    # in increasing order (a pass over the table between the least and the greatest of
    # them when that is short, else a sort of the cells first marked) with their bits
    for i in range(old.shape[0]):
        table[old[i]] = 0
    nd = 0
    lo = table.shape[0]
    hi = -1
    for k in range(ends.shape[0] - 1):
        b = bit[k]
        for i in range(ends[k], ends[k + 1]):
            key = keys[i]
            if table[key] == 0:
                fresh[nd] = key
                nd += 1
                if key < lo:
                    lo = key
                if key > hi:
                    hi = key
            table[key] |= b
    if nd == 0:
        return 0
    if hi - lo + 1 <= 8 * nd:  # a short stretch of the table: read it in order
        h = 0
        for key in range(lo, hi + 1):
            if table[key] != 0:
                ukeys[h] = key
                ubits[h] = table[key]
                h += 1
        return nd
    # else sort the cells first marked: least significant digits first, RADIX bits a
    # pass (a counting sort per digit, stable), from fresh into ukeys and back
    span = hi - lo
    src, dst = fresh, ukeys
    count = np.empty(1 << RADIX, dtype=np.int64)
    shift = 0
    while (span >> shift) > 0 or shift == 0:
        count[:] = 0
        for i in range(nd):
            count[((src[i] - lo) >> shift) & ((1 << RADIX) - 1)] += 1
        acc = 0
        for d in range(1 << RADIX):
            c = count[d]
            count[d] = acc
            acc += c
        for i in range(nd):
            d = ((src[i] - lo) >> shift) & ((1 << RADIX) - 1)
            dst[count[d]] = src[i]
            count[d] += 1
        src, dst = dst, src
        shift += RADIX
    for h in range(nd):
        key = src[h]
        ukeys[h] = key  # (src may be ukeys itself: the same value)
        ubits[h] = table[key]
    return nd


class Kernels:
    """The compiled kernels (numba), compiled or loaded from numba's cache for fixed
    signatures when made; ``setup_s`` the seconds that took."""

    def __init__(self) -> None:
        import numba

        nt: Any = numba.types

        t0 = time.perf_counter()
        f8, i8 = nt.float64, nt.int64
        opts = OPTIONS
        # the helpers the kernels call, inlined (before the kernels that name them)
        inline_helpers(numba, globals(), ("_inv_length2", "_to_segment", "_move2"))
        a2 = nt.Array(f8, 2, "A")
        c2, c1 = nt.Array(f8, 2, "C"), nt.Array(f8, 1, "C")
        store_sig = nt.Tuple((f8, f8, nt.boolean))(a2, c2, c2, c2, i8)
        self._store = numba.njit([store_sig], **opts)(_store)
        scan_sigs, near_sigs, mark_sigs, shell_sigs, gather_sigs = [], [], [], [], []
        for w in _WIDTHS:
            u = getattr(nt, w)
            u1 = nt.Array(u, 1, "C")
            scan_sigs.append(i8(c2, c2, c2, c1, c1, c2, c2, i8, f8, f8, i8, u1,
                                nt.Array(nt.intp, 1, "C"), u1))
            ic = nt.Array(nt.intp, 1, "C")
            near_sigs.append(i8(c2, u1, c2, c2, u1, ic, ic, c1, c2))
            mark_sigs.append(i8(u1, ic, ic, nt.Array(i8, 1, "C"), u1, ic, ic, u1))
            shell_sigs.append(nt.Tuple((ic, ic, c1, c2, ic, nt.Array(f8, 3, "C")))(
                c2, u1, c2, c2, u1, c1, f8))
            gather_sigs.append(nt.Tuple((c2, u1))(c2, nt.Array(i8, 1, "C"), ic, u1))
        self._scan = numba.njit(scan_sigs, **opts)(_scan)
        self._nearest = numba.njit(near_sigs, **opts)(_nearest)
        self._mark = numba.njit(mark_sigs, **opts)(_mark)
        self._near_shell = numba.njit(shell_sigs, **opts)(_near_shell)
        self._gather = numba.njit(gather_sigs, **opts)(_gather)
        ic1 = nt.Array(nt.intp, 1, "C")
        #: cloud_grid.max_move2(A, B, ends0) (any layouts of the (K, 3) and (2K, 3) arrays)
        self.max_move2 = numba.njit([f8(a2, a2, a2)], **opts)(
            getattr(_move2, "py_func", _move2))  # (the helper's own function: inlined above)
        #: cloud_grid.Shell.answer: (m or -1, segments, points, distances, feet)
        self.shell_nearest = numba.njit(
            [nt.Tuple((i8, ic1, c2, c1, c2))(nt.Array(f8, 3, "C"), ic1, a2, a2, a2, f8,
                                             nt.Array(f8, 1, "A"))],
            **opts)(_shell_nearest)
        i1 = nt.Array(i8, 1, "C")
        self._cells_cols = numba.njit(
            [nt.Tuple((i8, nt.Array(nt.intp, 1, "C"), i1))(
                c2, c2, c1, f8, i8, i8, f8, f8, i8, i8, nt.Array(i8, 2, "C"))], **opts)(_cells_cols)
        self.setup_s = time.perf_counter() - t0
        self._no_boxes = np.zeros((3, 0))
        self._bits: dict[tuple[str, int], np.ndarray] = {}  # nearest_bits' bit per segment

    def store_columns(self, P: np.ndarray, size: int, ext: float, C: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, int]:
        """:func:`store_columns_numpy` in one pass over ``P`` (float64 (N ≥ 1, 3), any
        strides; the copy is written into ``C`` (3, N) when given), and a second one
        (numpy) to count the invalid points only when the first found some: a NaN
        coordinate, or a box beyond ±``ext``."""
        n = P.shape[0]
        if C is None:
            C = np.empty((3, n))
        nb = -(-n // size)
        lo, hi = np.empty((3, nb)), np.empty((3, nb))
        glo, ghi, nan = self._store(P, C, lo, hi, size)
        bad = 0
        if nan or not (glo >= -ext and ghi <= ext):  # some point is invalid: count them
            bad = int(n - np.count_nonzero((np.abs(C) <= ext).all(axis=0)))
        return C, lo, hi, glo, ghi, bad

    def scan_marked(self, C: np.ndarray, blocks: tuple[np.ndarray, np.ndarray] | None,
                    box: tuple[np.ndarray, np.ndarray] | None,
                    seg_boxes: tuple[np.ndarray, np.ndarray] | None, size: int, inv: float,
                    f0: int, side: int, table: np.ndarray, idx: np.ndarray, out: np.ndarray
                    ) -> int:
        """:func:`scan_marked_numpy` into ``idx`` (intp) and ``out`` (the table's dtype),
        N each: the count h of points found (``idx[:h]``, ``out[:h]``), or -1 when a key
        falls outside the lattice (the caller then takes the numpy path, which raises).
        With ``blocks`` (the runs' corners of :func:`store_columns`, runs of ``size``)
        only the runs meeting ``box`` (the marked cells' box; None: no cell is marked)
        and one of ``seg_boxes`` (None: not known) get keys."""
        if box is None:
            return 0
        nob = self._no_boxes
        blo, bhi = blocks if blocks is not None else (nob, nob)
        slo, shi = seg_boxes if seg_boxes is not None else (nob, nob)
        off = f0 * float(side * side + side + 1)
        h: int = self._scan(C, blo, bhi, box[0], box[1], np.ascontiguousarray(slo),
                            np.ascontiguousarray(shi), size, inv, off, side, table, idx, out)
        return h

    def nearest_bits(self, X: np.ndarray, bits: np.ndarray, A: np.ndarray, B: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:func:`nearest_bits_numpy` in one pass over the points (bit-equal to it)."""
        K = A.shape[0]
        bit = self._bit(bits.dtype, K)
        segs, win = np.empty(K, dtype=np.intp), np.empty(K, dtype=np.intp)
        dist, foot = np.empty(K), np.empty((K, 3))
        m = self._nearest(np.ascontiguousarray(X.T), np.ascontiguousarray(bits),
                          np.ascontiguousarray(A), np.ascontiguousarray(B), bit, segs, win,
                          dist, foot)
        return segs[:m], win[:m], dist[:m], foot[:m]

    def cells_near(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, inv: float,
                   f0: int, side: int, cell: float, slack: float, max_cells: int, flat: int
                   ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`~taskqp.geometry.cloud_grid.Lattice.cells_near` for segments A–B ((K, 3)
        each) and ``reach`` (K,), m, on the lattice of cells ``cell`` (m; ``inv`` its
        inverse, origin cell ``f0``, ``side`` cells a side), ``slack`` the cells' half
        diagonal in cells: its numpy path is the twin (the same boxes and keys, per segment
        in the same order). Returns a status (-1: more than ``max_cells`` cells; -2: at
        most ``flat``, left to the numpy path's one-shot test; else 0), the keys of every
        segment's cells one after the other, where each segment's start (K + 1,), and the
        boxes of cells (K, 6): lowest, then highest cell coordinates."""
        K = A.shape[0]
        boxes = np.empty((K, 6), dtype=np.int64)
        st, keys, ends = self._cells_cols(np.ascontiguousarray(A), np.ascontiguousarray(B),
                                          np.ascontiguousarray(reach, dtype=np.float64),
                                          inv, f0, side, cell, slack, max_cells, flat, boxes)
        return int(st), keys, ends, boxes

    def nearest_shell(self, X: np.ndarray, bits: np.ndarray, A: np.ndarray, B: np.ndarray,
                      reach: np.ndarray, margin: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                 np.ndarray]:
        """:meth:`nearest_bits` (bit-equal) and the rows of the
        :class:`~taskqp.geometry.cloud_grid.Shell` taken from the same pairs, for segments
        A–B ((K, 3) each), ``reach`` (K,) and ``margin`` (m): the segments with a point,
        the points' rows of ``X`` (n, 3), their distances, m, and feet, then the segments
        owning the shell's rows (g,) (those of the first with a point within
        ``Shell.limits``) and the rows (g, w, 3) — for each segment in increasing order,
        its points within that limit of it, in order, padded with its first. Its twin: the shell
        :class:`~taskqp.geometry.cloud_grid.Shell` takes from the pairs of
        :func:`~taskqp.geometry.cloud_grid.bit_pairs` and the squared distances of
        :func:`~taskqp.geometry.cloud_grid.nearest_pairs`, bit for bit."""
        bit = self._bit(bits.dtype, A.shape[0])
        got: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] = \
            self._near_shell(np.ascontiguousarray(X.T), np.ascontiguousarray(bits),
                             np.ascontiguousarray(A), np.ascontiguousarray(B), bit,
                             np.ascontiguousarray(reach, dtype=np.float64), float(margin))
        return got

    def gather(self, P: np.ndarray, starts: np.ndarray, ukeys: np.ndarray, ubits: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`~taskqp.geometry.cloud_grid.CellIndex.gather` (its numpy path is the
        twin: the same points and bits in the same order), from the index's points ``P``
        (N, 3) and cell starts ``starts``, for the cells ``ukeys`` with bits ``ubits``."""
        got: tuple[np.ndarray, np.ndarray] = self._gather(P, starts, ukeys, ubits)
        return got

    def _bit(self, dtype: np.dtype[Any], K: int) -> np.ndarray:
        """Segment k's bit in points' bits of ``dtype``: bit k mod their width."""
        key = (dtype.str, K)
        bit = self._bits.get(key)
        if bit is None:
            width = 8 * dtype.itemsize
            bit = self._bits[key] = np.ones(1, dtype=dtype) << \
                (np.arange(K) % width).astype(dtype)
        return bit

    def mark(self, table: np.ndarray, old: np.ndarray, per: list[np.ndarray], bit: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`~taskqp.geometry.cloud_grid.Marks.commit`'s table work (its numpy path is
        the twin): clear the cells ``old`` of ``table``, set bit ``bit[k]`` in the cells
        ``per[k]`` (distinct within a segment), and return the marked cells, distinct and
        in increasing order, with their bits."""
        sizes = [k.size for k in per]
        total = sum(sizes)
        keys = np.concatenate(per) if per else np.zeros(0, dtype=np.intp)
        ends = np.zeros(len(per) + 1, dtype=np.int64)
        np.cumsum(sizes, out=ends[1:])
        fresh = np.empty(total, dtype=np.intp)
        ukeys = np.empty(total, dtype=np.intp)
        ubits = np.empty(total, dtype=table.dtype)
        h = self._mark(table, old, keys.astype(np.intp, copy=False), ends, bit, fresh, ukeys,
                       ubits)
        return ukeys[:h], ubits[:h]


def kernels() -> Kernels | None:
    """The compiled kernels, or None for the numpy path: decided at the first call of
    the process (:func:`taskqp.compiled.numba_module`), when they are also compiled or
    loaded from numba's cache."""
    return build("point clouds", lambda _numba: Kernels())
