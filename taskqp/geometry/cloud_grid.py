"""Voxel-grid index of a point cloud for exact capsule/sphere distances: cube
cells over the cloud, the cells near robot segments, the points in them
(one scan of a freshly replaced cloud, or a sorted index of a cloud that
stays put), and the exact nearest point of each segment among those points.

Why a grid: a cloud replaced every cycle must be read once per cycle anyway;
a KD-tree (or coal octree) build on top of that is O(N log N) and cost ~10–20
ms for 10⁵ points here. The grid needs one vectorised pass: a point's cell
key is ``⌊p/c⌋ · (n², n, 1)`` (one floor and one matrix–vector product over
the (N, 3) array), and a lookup in a table of the cells marked near the robot
keeps the points that can matter. Only the points that can lie in a marked cell
get a key: a replaced frame's runs of :data:`BOUND_BLOCK` consecutive points are
bounded by boxes once (:func:`block_bounds`, which also validates them), and a run
whose box misses the box of the marked cells holds no point in a marked cell. A
cloud queried again with the same points gets its points sorted by cell once
(:class:`CellIndex`), after which a query touches only the marked cells' points.

Exactness: a cell is marked for a segment when its centre lies within
``R + c·√3/2`` of the segment (``R``: that segment's reach, the shape radius
plus the query horizon), so every point within ``R`` of the segment lies in a
marked cell. The nearest point among the candidates is then exact for every
segment whose nearest candidate is within ``R``; the others have no point
within ``R``. Each candidate carries its cell's bits (the segments it was marked
for), so a segment is compared only with the points of its own cells
(:func:`bit_pairs`, :func:`nearest_pairs`): one distance per (point, segment)
pair rather than one per point and segment; the exactness argument is unchanged,
since a segment's own cells hold every point within its reach.

Duplicates and zero-range points (the rules of :class:`~taskqp.geometry.
point_cloud.PointCloud`): identical points are one obstacle point, so
:class:`CellIndex` keeps one copy of each (exact comparison of the three
coordinates); a scan deduplicates its candidates the same way when they are
more than :data:`DEDUP_MIN`. Points exactly at the cloud frame's origin are
dropped when the cloud asks for it (``drop_origin``).
"""

from __future__ import annotations

import math
from typing import Any, Literal, overload

import numpy as np

__all__ = [
    "BLOCK",
    "BOUND_BLOCK",
    "DEDUP_MIN",
    "MAX_SIDE",
    "PAD",
    "REFINE_MIN",
    "CellIndex",
    "ColumnRuns",
    "Lattice",
    "MarkPlan",
    "Marks",
    "Shell",
    "bit_pairs",
    "block_bounds",
    "block_runs",
    "max_move2",
    "nearest_on_segments",
    "nearest_pairs",
    "refine",
    "same_reach",
    "unique_rows",
    "within_reach",
]

#: Most cells per side of the cube lattice (the cells grow for wider clouds).
MAX_SIDE = 128
#: A scan deduplicates its candidates when there are more than this many.
DEDUP_MIN = 1 << 17
#: More candidates than this are first thinned by :func:`refine`.
REFINE_MIN = 1 << 15
#: Rows per matrix–vector product: OpenBLAS runs larger ones on several threads, which on
#: a loaded machine waited milliseconds for a core (10⁵-row products here: 0.1 ms or 12 ms).
BLOCK = 1 << 15
#: Points per matrix–matrix product of :func:`nearest_on_segments`, for the same reason
#: ((22, 3) × (3, 8192) took 30 ms here against 57 µs for 4096 columns).
GEMM_BLOCK = 1 << 12
#: More cells than this in the segments' boxes are tested box by box (fewer, larger
#: array operations) instead of all at once.
FLAT_CELLS = 1 << 12
#: Points per bounding box of :func:`block_bounds` (consecutive points of a scan: a
#: sensor's frame lists its points in scan order, so a block's points lie close together).
BOUND_BLOCK = 1 << 10
#: Spare cells on each side of a lattice, so that the next frame of a scanner usually fits.
PAD = 2
_SLACK = math.sqrt(3.0) / 2.0 * (1.0 + 1e-9)  # half a cell diagonal, in cells, plus rounding


class Lattice:
    """Cube cells of edge ``cell`` (m) covering ``[lo, hi]`` on every axis (cloud
    frame), with :data:`PAD` spare cells on each side.

    A point p lies in the cell of integer coordinates ``⌊p/c⌋ − f0`` (each in
    0..side−1), key ``ix·side² + iy·side + iz``.
    """

    __slots__ = ("cell", "f0", "inv", "requested", "side", "strides")

    def __init__(self, lo: float, hi: float, cell: float) -> None:
        self.requested = cell
        span = max(hi - lo, 0.0)
        c = max(float(cell), span / (MAX_SIDE - 2.0 * PAD - 2.0),
                1e-9 * max(abs(lo), abs(hi), 1.0))
        self.inv = 1.0 / c
        self.cell = c
        self.f0 = math.floor(lo * self.inv) - PAD
        self.side = math.floor(hi * self.inv) - self.f0 + 1 + PAD
        n = self.side
        self.strides = np.array([float(n * n), float(n), 1.0])

    @property
    def cells(self) -> int:
        return self.side ** 3

    def fits(self, lo: float, hi: float, cell: float) -> bool:
        """True when points within ``[lo, hi]`` lie in this lattice, made for
        ``cell``, and it is not much wider than they need."""
        if cell != self.requested:
            return False
        a = math.floor(lo * self.inv)
        b = math.floor(hi * self.inv)
        return a >= self.f0 and b <= self.f0 + self.side - 1 and \
            self.side <= b - a + 1 + 4 * PAD

    def keys(self, P: np.ndarray, buf: np.ndarray, kbuf: np.ndarray, out: np.ndarray
             ) -> np.ndarray:
        """Cell keys ``out`` (N,) of points (N, 3) inside the lattice (one pass: scale,
        floor, one matrix–vector product; ``buf`` (N, 3) and ``kbuf`` (N,) scratch), in
        blocks of :data:`BLOCK` rows."""
        off = self.f0 * float(self.side * self.side + self.side + 1)
        for a in range(0, P.shape[0], BLOCK):
            b = min(a + BLOCK, P.shape[0])
            f = np.multiply(P[a:b], self.inv, out=buf[a:b])
            np.floor(f, out=f)
            np.matmul(f, self.strides, out=kbuf[a:b])
        np.subtract(kbuf, off, out=out, casting="unsafe")  # exact integers, cast in place
        return out

    def col_keys(self, C: np.ndarray, buf: np.ndarray, kbuf: np.ndarray, out: np.ndarray
                 ) -> np.ndarray:
        """:meth:`keys` of points given column by column, ``C`` (3, N) (``buf`` (3, N)
        and ``kbuf`` (N,) scratch): the same integers, from contiguous rows."""
        off = self.f0 * float(self.side * self.side + self.side + 1)
        f = np.multiply(C, self.inv, out=buf)
        np.floor(f, out=f)
        for a in range(0, C.shape[1], BLOCK):
            b = min(a + BLOCK, C.shape[1])
            np.matmul(self.strides, f[:, a:b], out=kbuf[a:b])
        np.subtract(kbuf, off, out=out, casting="unsafe")
        return out

    def near_segments(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray,
                      max_cells: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Keys of the cells whose centre lies within ``reach + c·√3/2`` of segment
        A–B ((K, 3) each, ``reach`` (K,), m), and the segment of each (a cell near
        several segments appears once per segment): every point within ``reach`` of
        a segment lies in one of its cells. None when the segments' boxes hold more
        than ``max_cells`` cells (then every point is a candidate)."""
        per = self.cells_near(A, B, reach, max_cells)
        if per is None:
            return None
        keys = np.concatenate(per) if per else np.zeros(0, dtype=np.intp)
        owner = np.repeat(np.arange(len(per)), [k.size for k in per])
        return keys, owner

    @overload
    def cells_near(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, max_cells: int,
                   boxes: list[tuple[list[int], list[int]]] | None = None,
                   lazy: Literal[False] = False, kern: Any = None
                   ) -> list[np.ndarray] | None: ...

    @overload
    def cells_near(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, max_cells: int,
                   boxes: list[tuple[list[int], list[int]]] | None = None, *,
                   lazy: bool, kern: Any = None) -> list[np.ndarray] | ColumnRuns | None: ...

    def cells_near(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, max_cells: int,
                   boxes: list[tuple[list[int], list[int]]] | None = None, lazy: bool = False,
                   kern: Any = None) -> list[np.ndarray] | ColumnRuns | None:
        """:meth:`near_segments` as one array of distinct keys per segment; ``boxes``: a
        list to receive each segment's box of cells (lowest and highest cell coordinates,
        holding every cell of the segment); ``lazy``: cells found column by column come as
        :class:`ColumnRuns`, their keys not yet listed; ``kern``: the compiled kernels
        (:class:`~taskqp.geometry.cloud_kernels.Kernels`, or None), which find the boxes
        and, for cells found column by column, list them at once (the same keys)."""
        n, inv, f0 = self.side, self.inv, self.f0
        if kern is not None:
            st, keys, ends, bx = kern.cells_near(A, B, reach, inv, f0, n, self.cell, _SLACK,
                                                 max_cells, FLAT_CELLS)
            if st == -1:
                return None
            if st == 0:  # found column by column
                if boxes is not None:
                    boxes.extend((row[:3], row[3:]) for row in bx.tolist())
                e = ends.tolist()
                return [keys[e[k]:e[k + 1]] for k in range(A.shape[0])]
            # few cells: the one-shot test below
        a_l, b_l, r_l = A.tolist(), B.tolist(), reach.tolist()
        # each segment's box of cells, in plain numbers (a handful per segment)
        ilo_l, ihi_l = [], []
        total = 0
        faces = [0, 0, 0]  # columns along x, y, z
        for a, b, r in zip(a_l, b_l, r_l, strict=True):
            lo = [_cell_of((a[i] if a[i] < b[i] else b[i]) - r, inv, f0, n, 0) for i in range(3)]
            hi = [_cell_of((a[i] if a[i] > b[i] else b[i]) + r, inv, f0, n, n - 1)
                  for i in range(3)]
            ex, ey, ez = hi[0] - lo[0] + 1, hi[1] - lo[1] + 1, hi[2] - lo[2] + 1
            total += ex * ey * ez
            faces[0] += ey * ez
            faces[1] += ex * ez
            faces[2] += ex * ey
            ilo_l.append(lo)
            ihi_l.append(hi)
        if total > max_cells:
            return None
        if boxes is not None:
            boxes.extend(zip(ilo_l, ihi_l, strict=True))
        lim_l = [r + _SLACK * self.cell for r in r_l]
        if total > FLAT_CELLS:
            # columns along the axis that needs the fewest of them (the boom's links lie
            # along the tunnel: few columns along x, many vertical ones)
            ax = faces.index(min(faces)) if faces[2] > min(faces) else 2
            return self._columns(a_l, b_l, lim_l, ilo_l, ihi_l, ax, lazy)
        # few cells: every segment's box at once, one cell per row
        ilo, ihi = np.array(ilo_l, dtype=np.int64), np.array(ihi_l, dtype=np.int64)
        ext = ihi - ilo + 1  # (K, 3) cells per axis of each segment's box
        cnt = ext[:, 0] * ext[:, 1] * ext[:, 2]
        D = B - A
        L2 = np.einsum("ij,ij->i", D, D)
        inv_l2 = np.where(L2 > 0, 1.0 / np.where(L2 > 0, L2, 1.0), 0.0)
        lim = np.array(lim_l)
        rep = np.repeat(np.arange(A.shape[0]), cnt)
        local = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ez, eyz = ext[rep, 2], ext[rep, 1] * ext[rep, 2]
        ix = local // eyz + ilo[rep, 0]
        rem = local % eyz
        iy = rem // ez + ilo[rep, 1]
        iz = rem % ez + ilo[rep, 2]
        c = self.cell
        W = np.stack((ix, iy, iz), axis=1) * c + ((f0 + 0.5) * c) - A[rep]  # centre - a, m
        Dr = D[rep]
        t = np.einsum("ij,ij->i", W, Dr) * inv_l2[rep]
        np.clip(t, 0.0, 1.0, out=t)
        W -= t[:, None] * Dr
        keep = np.einsum("ij,ij->i", W, W) <= (lim * lim)[rep]
        keys = ((ix * n + iy) * n + iz)[keep].astype(np.intp)
        cuts = np.searchsorted(rep[keep], np.arange(1, A.shape[0]))
        return np.split(keys, cuts)

    def _cells_by_column(self, A: np.ndarray, D: np.ndarray, L2: np.ndarray, lim: np.ndarray,
                         ilo: np.ndarray, ihi: np.ndarray, axis: int = 2
                         ) -> list[np.ndarray]:
        """:meth:`_columns` of segments A–(A + D) ((K, 3) arrays; ``L2`` unused, the squared
        lengths), with ``lim`` (K,) and the boxes of cells ``ilo``..``ihi`` ((K, 3))."""
        got = self._columns(A.tolist(), (A + D).tolist(), lim.tolist(), ilo.tolist(),
                            ihi.tolist(), axis)
        assert isinstance(got, list)
        return got

    def _columns(self, a_l: list[list[float]], b_l: list[list[float]], lim_l: list[float],
                 ilo_l: list[list[int]], ihi_l: list[list[int]], axis: int = 2,
                 lazy: bool = False) -> list[np.ndarray] | ColumnRuns:
        """Many cells: for every column of cells along ``axis`` in each segment's box
        (``ilo_l``..``ihi_l``, cell coordinates), a run of cells holding every cell whose
        centre lies within ``lim`` of the segment a–b (all segments' columns in one
        vectorised pass; a superset, never fewer).

        With the column axis written last (coordinates (u, v, w)), a column's centre line
        is p(s) = (u, v, a_w + s) and |p(s) − (a + t d)|² = h(t) + (s − t d_w)², h(t) the
        squared offset across the axis, a quadratic in t with least value h* over [0, 1]
        at t* and h(t) ≥ h* + δ (t − t*)² there (δ = d_u² + d_v²; the unconstrained
        minimiser beyond an end only adds to it). A point within ``lim`` = r therefore
        needs h(t) ≤ r², so x = t − t* lies in X = [−Δ, Δ] ∩ [−t*, 1 − t*] with
        Δ = √((r² − h*)/δ), and s − t* d_w lies between the least and the greatest of
        x d_w ∓ √(ρ² − δ x²) over X (ρ² = r² − h*; empty when h* > r²): at x = ∓ρ k,
        k = d_w / √(δ (δ + d_w²)), or at an end of X. This is exact when t* is interior
        (the cylinder) or at an end whose sphere alone matters, and otherwise a little
        wider; every centre of the run lies within 2 r of the segment. ``lim`` is widened
        by a relative 1e-6 first, which outweighs the rounding. The per-segment numbers
        are formed in plain floats, then every column's at once. ``lazy``: the runs as
        :class:`ColumnRuns`, their keys listed later. (The twin of
        :meth:`~taskqp.geometry.cloud_kernels.Kernels.cells_near`, which repeats this
        arithmetic in this order.)"""
        perm = [a for a in range(3) if a != axis] + [axis]  # the column axis last
        pu, pv, pw = perm
        step = int(self.strides[axis])  # key step along a column
        su, sv = int(self.strides[pu]), int(self.strides[pv])
        f0, c, inv_c = self.f0, self.cell, self.inv
        half = (f0 + 0.5) * c
        K = len(a_l)
        rows, ncol, first = [], [], []
        cols = 0
        for a, b, lim, lo, hi in zip(a_l, b_l, lim_l, ilo_l, ihi_l, strict=True):
            du, dv, dw = b[pu] - a[pu], b[pv] - a[pv], b[pw] - a[pw]
            dd = du * du + dv * dv
            den = math.sqrt(dd * (dd + dw * dw))  # 0 also when it underflows
            if dd > 0:
                inv_dd, isd = 1.0 / dd, 1.0 / math.sqrt(dd)
            else:
                inv_dd, isd = 0.0, math.inf
            k = dw / den if den > 0 else math.copysign(1e300, dw)
            r = lim * (1.0 + 1e-6) + 1e-9 * c
            ey = hi[pv] - lo[pv] + 1
            rows.append((lo[pu] * c + (half - a[pu]), lo[pv] * c + (half - a[pv]), du, dv,
                         inv_dd, isd, r * r, dw, a[pw] * inv_c - (f0 + 0.5), lo[pw], hi[pw],
                         lo[pu] * su + lo[pv] * sv, ey, dd, k))
            m = (hi[pu] - lo[pu] + 1) * ey
            ncol.append(m)
            first.append(cols)
            cols += m
        rep = np.repeat(np.arange(K), ncol)
        local = np.arange(cols, dtype=float) - np.repeat(np.array(first, dtype=float), ncol)
        S = np.array(rows).T.take(rep, axis=1)  # (15, columns)
        J = np.empty((2, cols))
        np.floor_divide(local, S[12], out=J[0])  # exact integers
        np.multiply(J[0], S[12], out=J[1])
        np.subtract(local, J[1], out=J[1])
        E = J * c
        E += S[0:2]  # the column's offset from a, across the axis, m
        # products and sums one by one, in the order cloud_kernels' twin repeats
        t = E[0] * S[2]
        t += E[1] * S[3]
        t *= S[4]
        np.maximum(t, 0.0, out=t)
        np.minimum(t, 1.0, out=t)  # t*
        E -= t * S[2:4]
        h = E[0] * E[0]
        h += E[1] * E[1]
        q = S[6] - h  # ρ² = r² − h*
        miss = q < 0.0
        np.maximum(q, 0.0, out=q)
        rho = np.sqrt(q)
        with np.errstate(invalid="ignore"):
            dl = rho * S[5]  # Δ (inf along the axis; NaN for 0·inf: the whole range)
        xa = np.fmax(-t, -dl)  # X = [xa, xb]
        xb = np.fmin(1.0 - t, dl)
        XH = np.empty((2, cols))
        np.multiply(rho, S[14], out=XH[0])
        np.negative(XH[0], out=XH[1])
        np.fmax(XH, xa, out=XH)
        np.fmin(XH, xb, out=XH)  # the greatest's x, the least's x
        Z = XH * S[7]
        Z += t * S[7]
        XH *= XH
        XH *= S[13]
        np.subtract(q, XH, out=XH)
        np.maximum(XH, 0.0, out=XH)
        np.sqrt(XH, out=XH)
        Z[0] += XH[0]  # s − (a_w offset): greatest
        Z[1] -= XH[1]  # least
        Z[1][miss] = np.inf
        # cells whose centre w = (f0 + iw + 1/2) c lies in [a_w + lo, a_w + hi], in the box
        Z *= inv_c
        Z += S[8]
        zhi, zlo = Z
        np.floor(zhi, out=zhi)
        np.minimum(zhi, S[10], out=zhi)
        np.ceil(zlo, out=zlo)
        np.maximum(zlo, S[9], out=zlo)
        zhi -= zlo
        zhi += 1.0
        np.maximum(zhi, 0.0, out=zhi)  # -inf (empty) -> 0
        runs = ColumnRuns(zhi.astype(np.int64), J, zlo, S[11], rep, (su, sv, step), K)
        return runs if lazy else runs.keys()


class ColumnRuns:
    """The runs of cells found column by column (:meth:`Lattice.cells_near` with
    ``lazy``), before their keys are listed: each column's count of cells ``cnt``, its
    position across the axis ``J`` (2, columns), its first cell along the axis ``zlo``, its
    base key ``base``, its segment ``rep``; :meth:`keys` lists the cells (the part a
    marking defers to the cycle that marks them)."""

    __slots__ = ("J", "K", "base", "cnt", "rep", "strides", "zlo")

    def __init__(self, cnt: np.ndarray, J: np.ndarray, zlo: np.ndarray, base: np.ndarray,
                 rep: np.ndarray, strides: tuple[int, int, int], K: int) -> None:
        self.cnt, self.J, self.zlo, self.base, self.rep = cnt, J, zlo, base, rep
        self.strides, self.K = strides, K

    def keys(self) -> list[np.ndarray]:
        """One array of distinct keys per segment."""
        su, sv, step = self.strides
        K, J = self.K, self.J
        run = np.flatnonzero(self.cnt)
        cnt = self.cnt.take(run)
        kf = J[0] * su
        kf += J[1] * sv
        kf += self.base
        kf += self.zlo * step
        starts = kf.take(run).astype(np.int64)  # exact integers (< 2⁵³)
        off = np.cumsum(cnt)
        tot = int(off[-1]) if off.size else 0
        starts -= (off - cnt) * step
        keys = np.repeat(starts, cnt)
        keys += np.arange(0, tot * step, step, dtype=np.int64)
        keys = keys.astype(np.intp, copy=False)
        e = [0, *np.bincount(self.rep.take(run), weights=cnt, minlength=K).cumsum().tolist()]
        return [keys[int(e[k]):int(e[k + 1])] for k in range(K)]


def _cell_of(x: float, inv: float, f0: int, n: int, nan: int) -> int:
    """The lattice cell coordinate of ``x`` (m) along one axis, clamped to 0..n−1
    (``nan`` for NaN)."""
    v = x * inv
    if v != v:
        return nan
    if math.isinf(v):
        return 0 if v < 0 else n - 1
    i = math.floor(v) - f0
    return 0 if i < 0 else n - 1 if i > n - 1 else i


def same_reach(reach: np.ndarray, kept: np.ndarray, key: bytes) -> bool:
    """Whether ``reach`` holds the values of ``kept`` (whose bytes are ``key``): compared
    by bytes (a few times cheaper than ``np.array_equal`` on a handful of values; -0.0
    and 0.0, or two NaNs of different bits, merely count as different)."""
    return reach.shape == kept.shape and reach.dtype == kept.dtype and reach.tobytes() == key


def max_move2(A: np.ndarray, B: np.ndarray, ends0: np.ndarray,
              ends: np.ndarray | None = None, kern: Any = None) -> float:
    """The largest squared displacement (m²) of the ends of segments A–B ((K, 3) each)
    from ``ends0`` (2K, 3: the A then the B of earlier segments); NaN when some end's is.
    ``ends``: A and B stacked, if at hand; ``kern``: the compiled kernels
    (:class:`~taskqp.geometry.cloud_kernels.Kernels`), which take the same sums in one
    pass (this is their twin), or None."""
    if kern is not None:
        got: float = kern.max_move2(A, B, ends0)
        return got
    d = (np.concatenate((A, B)) if ends is None else ends) - ends0
    d *= d
    m2 = d[:, 0] + d[:, 1]  # this order (cloud_kernels repeats it)
    m2 += d[:, 2]
    return float(m2.max(initial=0.0))


class MarkPlan:
    """The cells near segments A–B within ``reach + margin`` (``per``: one array of keys per
    segment, or the :class:`ColumnRuns` they come from; None: too many to mark), found for
    ``marks`` and not yet marked."""

    __slots__ = ("A", "B", "boxes", "ends", "margin", "marks", "per", "reach", "reach_key")

    def __init__(self, marks: Marks, A: np.ndarray, B: np.ndarray, reach: np.ndarray,
                 margin: float, per: list[np.ndarray] | ColumnRuns | None,
                 boxes: list[tuple[list[int], list[int]]] | None = None) -> None:
        """``boxes``: each segment's box of cells, as :meth:`Lattice.cells_near` gives
        them (None: not known)."""
        self.marks = marks
        self.boxes = boxes
        self.A, self.B, self.reach, self.margin = A.copy(), B.copy(), reach.copy(), margin
        self.reach_key = self.reach.tobytes()
        self.ends = np.concatenate((A, B))
        self.per = per

    def valid(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, extra: float = 0.0,
              ends: np.ndarray | None = None) -> bool:
        """True when marks committed from this plan would hold for segments A–B and
        ``reach`` (``extra``: and cover ``extra`` m beyond it)."""
        if A.shape != self.A.shape or not same_reach(reach, self.reach, self.reach_key):
            return False
        return math.sqrt(max_move2(A, B, self.ends, ends, self.marks.kern)) + extra <= \
            self.margin


class Marks:
    """The cells near a set of segments, as a table of bits over a lattice: bit
    ``k mod W`` of a cell (W the table's bits per cell) is set when the cell is
    near segment k, so a point's bits name a superset of the segments it can be
    within reach of.

    Kept while the segments stay within ``margin`` (m) of where they were
    marked: the cells were marked for ``reach + margin``, and a point within
    ``reach`` of a segment moved by at most ``margin`` lies within ``reach +
    margin`` of the segment as marked.
    """

    def __init__(self, lattice: Lattice, K: int, kern: Any = None) -> None:
        """``kern``: the compiled kernels (:class:`~taskqp.geometry.cloud_kernels.Kernels`)
        that find and mark the cells (the same marks), or None for the numpy path."""
        self.lattice = lattice
        self.K = K
        self.kern = kern
        self.width = 8 if K <= 8 else 16 if K <= 16 else 32 if K <= 32 else 64
        self.table = np.zeros(lattice.cells, dtype=f"uint{self.width}")
        self.bit = (np.ones(1, dtype=self.table.dtype)
                    << (np.arange(K) % self.width).astype(self.table.dtype))
        self.keys = np.zeros(0, dtype=np.intp)
        self.ukeys = np.zeros(0, dtype=np.intp)
        self.ubits = np.zeros(0, dtype=self.table.dtype)
        self.A = np.zeros((0, 3))
        self.B = np.zeros((0, 3))
        self.ends = np.zeros((0, 3))  # A and B stacked (2K, 3)
        self.reach = np.zeros(0)
        self.reach_key = self.reach.tobytes()
        self.margin = 0.0
        self.everything = False  # the boxes were too large to mark: every point counts
        # the boxes of the marked cells (slab, box, seg_boxes), found when first asked for
        self._boxes: tuple[Any, Any, Any] | None = (None, None, None)
        self._plan: MarkPlan | None = None
        self.stamp = 0  # counts markings (callers cache what they derive from one)

    def valid(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, extra: float = 0.0,
              ends: np.ndarray | None = None) -> bool:
        """True when the marks still hold for segments A–B and ``reach`` (``extra``: and
        cover ``extra`` m beyond it); ``ends``: A and B stacked, if at hand."""
        if A.shape != self.A.shape or not same_reach(reach, self.reach, self.reach_key):
            return False
        return math.sqrt(max_move2(A, B, self.ends, ends, self.kern)) + extra <= self.margin

    def mark(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, margin: float,
             max_cells: int) -> None:
        """Mark the cells within ``reach + margin`` of segments A–B (clearing the old marks)."""
        self.commit(self.plan(A, B, reach, margin, max_cells))

    def plan(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, margin: float,
             max_cells: int) -> MarkPlan:
        """The cells :meth:`mark` would mark, found now and marked by :meth:`commit` (the
        costlier half: the cells near the segments)."""
        boxes: list[tuple[list[int], list[int]]] = []
        per = self.lattice.cells_near(A, B, reach + margin, max_cells, boxes, lazy=True,
                                      kern=self.kern)
        return MarkPlan(self, A, B, reach, margin, per, boxes)

    def commit(self, plan: MarkPlan) -> None:
        """Mark the cells of ``plan`` (clearing the old marks): the marks then hold for
        the segments the plan was made for, within its margin."""
        table = self.table
        if self.kern is None or plan.per is None or isinstance(plan.per, ColumnRuns):
            if self.keys.size:
                table[self.keys] = 0
            self.keys = self.keys[:0]
        self.A, self.B, self.reach, self.margin = plan.A, plan.B, plan.reach, plan.margin
        self.reach_key = plan.reach_key
        self.ends = plan.ends
        self.stamp += 1
        if isinstance(plan.per, ColumnRuns):  # the keys of runs found column by column
            plan.per = plan.per.keys()
        per = plan.per
        if per is None:
            self.everything = True
            self.keys = self.ukeys = np.zeros(0, dtype=np.intp)
            self.ubits = np.zeros(0, dtype=table.dtype)
            self._boxes = (None, None, None)
            return
        self.everything = False
        if self.kern is not None:  # the same table work, compiled (Kernels.mark)
            self.ukeys, self.ubits = self.kern.mark(table, self.keys, per, self.bit)
        else:
            for k, keys in enumerate(per):  # a segment's cells are distinct
                table[keys] |= self.bit[k]
            total = sum(k.size for k in per)
            # the marked cells, distinct and sorted: a pass over a small table beats a sort
            self.ukeys = np.flatnonzero(table != 0) if table.size <= 64 * total + 4096 else \
                np.unique(np.concatenate(per))
            self.ubits = table[self.ukeys]
        self.keys = self.ukeys
        self._boxes = None  # found from the plan's cells when asked for (a scan's cull)
        self._plan = plan

    def _slab(self) -> tuple[tuple[int, float, float] | None,
                             tuple[np.ndarray, np.ndarray] | None]:
        """The box (m, cloud frame; (3,) lower and upper corners) holding the marked cells,
        one cell wider on each side — a point outside it lies in no marked cell (its key
        rounds to a cell at most a rounding away) — and the slab of its narrowest axis
        (axis, lower, upper). None for both without marked cells."""
        if self.ukeys.size == 0:
            return None, None
        lat = self.lattice
        n = lat.side
        idx = (self.ukeys // (n * n), (self.ukeys // n) % n, self.ukeys % n)
        lo = np.array([int(i.min()) for i in idx], dtype=float)
        hi = np.array([int(i.max()) for i in idx], dtype=float)
        ax = int(np.argmin(hi - lo))
        c = lat.cell
        blo, bhi = (lat.f0 + lo - 1.0) * c, (lat.f0 + hi + 2.0) * c
        return (ax, float(blo[ax]), float(bhi[ax])), (blo, bhi)

    def _found_boxes(self) -> tuple[Any, Any, Any]:
        if self._boxes is None:
            plan = self._plan
            assert plan is not None and isinstance(plan.per, list)  # listed by commit
            self._boxes = (*self._slab(), self._seg_boxes(plan.per, plan.boxes))
            self._plan = None
        return self._boxes

    @property
    def slab(self) -> tuple[int, float, float] | None:
        """The slab of the marked cells' box along its narrowest axis (axis, lower, upper),
        m (see :meth:`_slab`); None without marked cells."""
        got: tuple[int, float, float] | None = self._found_boxes()[0]
        return got

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The box (m; (3,) lower and upper corners) holding the marked cells, one cell
        wider on each side (see :meth:`_slab`); None without marked cells."""
        got: tuple[np.ndarray, np.ndarray] | None = self._found_boxes()[1]
        return got

    @property
    def seg_boxes(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The boxes (m; lower and upper corners (3, k)) of the segments with marked
        cells, each holding its segment's cells one cell wider on each side; None when not
        known or no cell is marked."""
        got: tuple[np.ndarray, np.ndarray] | None = self._found_boxes()[2]
        return got

    def _seg_boxes(self, per: list[np.ndarray], boxes: list[tuple[list[int], list[int]]] | None
                   ) -> tuple[np.ndarray, np.ndarray] | None:
        """The boxes (m) of the cell boxes ``boxes`` of the segments with marked cells in
        ``per``, one cell wider on each side (as :meth:`_slab`'s box); None when the boxes
        are not known or no cell is marked."""
        if boxes is None or len(boxes) != len(per):
            return None
        got = [(lo, hi) for (lo, hi), k in zip(boxes, per, strict=True) if k.size]
        if not got:
            return None
        lat = self.lattice
        lo = (np.array([g[0] for g in got], dtype=float).T + (lat.f0 - 1.0)) * lat.cell
        hi = (np.array([g[1] for g in got], dtype=float).T + (lat.f0 + 2.0)) * lat.cell
        return lo, hi

    def active(self, bits: np.ndarray) -> np.ndarray:
        """Mask (K,) of the segments a set of point bits can name."""
        if bits.size == 0:
            return np.zeros(self.K, dtype=bool)
        any_bits = int(np.bitwise_or.reduce(bits))
        return ((any_bits >> (np.arange(self.K) % self.width)) & 1).astype(bool)


def block_bounds(C: np.ndarray, size: int = BOUND_BLOCK,
                 out: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box of every run of ``size`` consecutive points of ``C`` (3, N), N ≥ 1
    (the last run may be shorter): lower and upper corners (3, ⌈N/size⌉), m (written
    into ``out`` when given). NaN coordinates propagate into their block's corners."""
    n = C.shape[1]
    full = n // size
    nb = -(-n // size)
    lo, hi = out if out is not None else (np.empty((3, nb)), np.empty((3, nb)))
    if full:
        V = C[:, :full * size].reshape(3, full, size)
        np.minimum.reduce(V, axis=2, out=lo[:, :full])
        np.maximum.reduce(V, axis=2, out=hi[:, :full])
    if nb > full:
        T = C[:, full * size:]
        np.minimum.reduce(T, axis=1, out=lo[:, full])
        np.maximum.reduce(T, axis=1, out=hi[:, full])
    return lo, hi


def block_runs(blocks: np.ndarray, size: int, n: int, gap: int = 0) -> list[tuple[int, int]]:
    """The column ranges (start, stop) of the runs ``blocks`` (increasing) of ``size``
    consecutive points among ``n`` (the runs of :func:`block_bounds`), one per stretch of
    consecutive blocks, in order; stretches at most ``gap`` blocks apart are one range
    (the blocks between them included: fewer, longer ranges)."""
    runs: list[tuple[int, int]] = []
    span = gap * size
    for b in blocks.tolist():
        if runs and runs[-1][1] >= b * size - span:
            runs[-1] = (runs[-1][0], min((b + 1) * size, n))
        else:
            runs.append((b * size, min((b + 1) * size, n)))
    return runs


def unique_rows(X: np.ndarray) -> np.ndarray:
    """Indices of one copy of each distinct row of ``X`` (n, 3) (exact coordinates;
    -0.0 equals 0.0), in increasing order."""
    if X.shape[0] < 2:
        return np.arange(X.shape[0])
    Xc = X + 0.0  # -0.0 -> 0.0: equal points get equal bits
    order = np.lexsort((Xc[:, 2], Xc[:, 1], Xc[:, 0]))
    S = Xc[order]
    same = np.all(S[1:] == S[:-1], axis=1)
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = ~same
    return np.sort(order[keep])


class CellIndex:
    """The points of a cloud sorted by lattice cell (duplicates removed), for a cloud
    queried again with the same points."""

    __slots__ = ("lattice", "points", "removed", "sorted_keys", "starts")

    def __init__(self, P: np.ndarray, lattice: Lattice) -> None:
        self.lattice = lattice
        keys = lattice.keys(P, np.empty_like(P), np.empty(P.shape[0]),
                            np.empty(P.shape[0], dtype=np.intp))
        # sorted by cell, then by coordinates: equal points become neighbours
        Pc = P + 0.0  # -0.0 -> 0.0
        order = np.lexsort((Pc[:, 2], Pc[:, 1], Pc[:, 0], keys))
        sk = keys[order]
        S = Pc[order]
        keep = np.ones(order.size, dtype=bool)
        if order.size > 1:
            np.logical_not(np.all(S[1:] == S[:-1], axis=1), out=keep[1:])
        self.removed = int(order.size - np.count_nonzero(keep))
        self.points = np.ascontiguousarray(S[keep]) if self.removed else S
        self.sorted_keys = sk[keep] if self.removed else sk
        # where each cell's points start (cell k: rows starts[k]:starts[k + 1])
        counts = np.bincount(self.sorted_keys, minlength=lattice.cells)
        self.starts = np.zeros(lattice.cells + 1, dtype=np.int64)
        np.cumsum(counts, out=self.starts[1:])

    def count(self, ukeys: np.ndarray) -> int:
        """How many points lie in the cells ``ukeys`` (distinct)."""
        return int((self.starts.take(ukeys + 1) - self.starts.take(ukeys)).sum())

    def gather(self, ukeys: np.ndarray, ubits: np.ndarray, kern: Any = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """The points (n, 3) in the cells ``ukeys`` (distinct) and each point's bits
        (its cell's entry of ``ubits``); ``kern``: the compiled kernels, which gather the
        same in one pass (:meth:`~taskqp.geometry.cloud_kernels.Kernels.gather`), or None."""
        if kern is not None:
            got: tuple[np.ndarray, np.ndarray] = kern.gather(self.points, self.starts, ukeys,
                                                             ubits)
            return got
        a = self.starts.take(ukeys)
        cnt = self.starts.take(ukeys + 1) - a
        nz = np.flatnonzero(cnt)
        if nz.size == 0:
            return np.zeros((0, 3)), ubits[:0]
        a, cnt = a[nz], cnt[nz]
        total = int(cnt.sum())
        idx = np.arange(total) + np.repeat(a - (np.cumsum(cnt) - cnt), cnt)
        return self.points.take(idx, axis=0), np.repeat(ubits[nz], cnt)


def nearest_on_segments(X: np.ndarray, A: np.ndarray, B: np.ndarray, squared: bool = True
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each segment A–B ((K, 3) each) the nearest of the points ``X`` (n ≥ 1, 3):
    its index (K,), its exact distance to the segment (K,), m, the closest point
    on the segment (K, 3), and every squared distance (K, n), m² (rounded: use it to
    select, not to report; an empty (K, 0) array unless ``squared``).

    All K×n squared distances, divided by L² (1 for a zero-length segment, a sphere),
    come from one matrix product per block of :data:`GEMM_BLOCK` points, in a frame
    centred on the segments: with u = (x − a)·d / L² (the unclamped projection) and
    t = clip(u, 0, 1), |x − foot|²/L² = |x − a|²/L² − t (2u − t); the product gives u and
    |x − a|²/L² at once (x extended by a 1 and |x|²). Dividing row k by L_k² keeps each
    row's order, so its least entry names the nearest point; the winner's distance is then
    recomputed directly. The product's rows and the winners' distances are a few numbers
    per segment, formed in plain floats (a numpy call costs more than they do).
    """
    K = A.shape[0]
    a_l, b_l = A.tolist(), B.tolist()
    sx = sy = sz = 0.0
    for x0, x1, x2 in a_l + b_l:
        sx += x0
        sy += x1
        sz += x2
    o = (sx * (0.5 / K), sy * (0.5 / K), sz * (0.5 / K))
    rows_u, rows_q, segs = [], [], []
    for (ax, ay, az), (bx, by, bz) in zip(a_l, b_l, strict=True):
        dx, dy, dz = bx - ax, by - ay, bz - az
        L2 = dx * dx + dy * dy + dz * dz
        px, py, pz = ax - o[0], ay - o[1], az - o[2]
        inv = 1.0 / L2 if L2 > 0 else 0.0
        sc = inv if L2 > 0 else 1.0  # of row k's squared distances
        rows_u.append((dx * inv, dy * inv, dz * inv, -(px * dx + py * dy + pz * dz) * inv, 0.0))
        rows_q.append((-2.0 * sc * px, -2.0 * sc * py, -2.0 * sc * pz,
                       (px * px + py * py + pz * pz) * sc, sc))
        segs.append((ax, ay, az, dx, dy, dz, inv, L2 if L2 > 0 else 1.0))
    M = np.array(rows_u + rows_q)
    n = X.shape[0]
    e = np.empty((K, n))
    Xt = np.empty((5, min(n, GEMM_BLOCK)))
    Xt[3] = 1.0
    oc = np.array(o)[:, None]
    for a in range(0, n, GEMM_BLOCK):
        b = min(a + GEMM_BLOCK, n)
        x = Xt[:, :b - a]
        np.subtract(X[a:b].T, oc, out=x[:3])
        np.einsum("ij,ij->j", x[:3], x[:3], out=x[4])
        G = M @ x  # (2K, m): u, then |x - a|^2 / L^2
        u = G[:K]
        t = np.maximum(u, 0.0)
        np.minimum(t, 1.0, out=t)
        u *= 2.0
        u -= t
        u *= t  # t (2u - t); 0 for a sphere (u = t = 0)
        np.subtract(G[K:], u, out=e[:, a:b])
    j = np.argmin(e, axis=1)
    dist, feet = [], []
    for (x0, x1, x2), (ax, ay, az, dx, dy, dz, inv, _) in zip(X.take(j, axis=0).tolist(), segs,
                                                              strict=True):
        t = ((x0 - ax) * dx + (x1 - ay) * dy + (x2 - az) * dz) * inv
        t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
        fx, fy, fz = ax + t * dx, ay + t * dy, az + t * dz
        dist.append(math.sqrt((x0 - fx) ** 2 + (x1 - fy) ** 2 + (x2 - fz) ** 2))
        feet.append((fx, fy, fz))
    if squared:
        e *= np.array([sg[7] for sg in segs])[:, None]
    d2 = e if squared else e[:, :0]
    return j, np.array(dist), np.array(feet).reshape(K, 3), d2


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)


def bit_pairs(bits: np.ndarray | None, n: int, K: int, max_pairs: int,
              dense: float = 1.0) -> tuple[np.ndarray, np.ndarray] | None:
    """The (segment, point) pairs named by the points' bits ``bits`` (n,) — segment k
    for point i when bit ``k mod W`` of ``bits[i]`` is set (W the bits' width; None:
    every pair) — grouped by segment, points in increasing order; None when there are
    more than ``max_pairs``, or more than ``dense`` times n per segment with a pair
    (then matrix products over every point and those segments cost less), or when K·n
    exceeds 8·``max_pairs`` (the (K, n) mask listing them would be large). With K no more
    than the bits' width the pairs are counted first from the set bits (a popcount),
    without the mask."""
    if bits is None:
        if K * n > max_pairs or dense < 1.0:
            return None
        return np.repeat(np.arange(K), n), np.tile(np.arange(n), K)
    if K * n > 8 * max_pairs:  # the (K, n) mask below would be large
        return None
    width = 8 * bits.dtype.itemsize
    if width >= K and n:  # count the pairs first (set bits), without the (K, n) mask
        low = bits if width == K else bits & bits.dtype.type((1 << K) - 1)
        total = int(_POPCOUNT.take(low.view(np.uint8)).sum())
        named = int(np.bitwise_or.reduce(low)).bit_count()
        if total > max_pairs or total > dense * n * named:
            return None
    one = np.ones(1, dtype=bits.dtype)
    M = (bits[None, :] & (one << (np.arange(K) % width).astype(bits.dtype))[:, None]) != 0
    per = np.count_nonzero(M, axis=1)
    total = int(per.sum())
    if total > max_pairs or total > dense * n * np.count_nonzero(per):
        return None
    flat = np.flatnonzero(M)  # (K, n) row-major: grouped by segment
    seg = flat // n
    return seg, flat - seg * n


def nearest_pairs(X: np.ndarray, A: np.ndarray, B: np.ndarray, seg: np.ndarray,
                  pt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                           np.ndarray]:
    """For each segment A–B ((K, 3) each) named in the pairs (``seg``, ``pt``) — grouped
    by segment — the nearest of its points ``X[pt]``: the segments (m,), the points'
    indices into ``X`` (m,), their exact distances (m,), m, the closest points on the
    segments (m, 3), and every pair's squared distance, m².

    The work is one point–segment distance per pair (the cells near a segment hold its
    pairs), not one per point and segment as in :func:`nearest_on_segments`; the
    coordinates are taken axis by axis (contiguous rows of (3, pairs) arrays).
    """
    if seg.size == 0:
        return seg, pt, np.zeros(0), np.zeros((0, 3)), np.zeros(0)
    D = B - A
    L2 = D[:, 0] * D[:, 0] + D[:, 1] * D[:, 1]  # this order (cloud_kernels repeats it)
    L2 += D[:, 2] * D[:, 2]
    inv_l2 = np.where(L2 > 0, 1.0 / np.where(L2 > 0, L2, 1.0), 0.0)
    W = np.ascontiguousarray(X.T).take(pt, axis=1)  # (3, m)
    W -= np.ascontiguousarray(A.T).take(seg, axis=1)
    Dp = np.ascontiguousarray(D.T).take(seg, axis=1)
    t = W[0] * Dp[0]
    t += W[1] * Dp[1]
    t += W[2] * Dp[2]
    t *= inv_l2.take(seg)
    np.clip(t, 0.0, 1.0, out=t)
    Dp *= t
    W -= Dp
    W *= W
    d2 = W[0] + W[1]
    d2 += W[2]
    first = np.empty(seg.size, dtype=bool)
    first[0] = True
    np.not_equal(seg[1:], seg[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    mins = np.minimum.reduceat(d2, starts)
    counts = np.diff(np.append(starts, seg.size))
    hit = np.flatnonzero(d2 == np.repeat(mins, counts))
    win = hit[np.searchsorted(hit, starts)]  # the first minimum of each segment
    segs = seg[starts]
    foot = A[segs] + t[win, None] * D[segs]
    return segs, pt[win], np.sqrt(mins), foot, d2


def refine(X: np.ndarray, A: np.ndarray, B: np.ndarray, cap: np.ndarray, add: float,
           cell: float, max_cells: int) -> np.ndarray:
    """The points of ``X`` (n, 3) that can matter for segments A–B ((K, 3) each): every
    point within ``min(cap_k, U_k + add)`` of segment k, where U_k is the distance of
    the nearest of a subsample of ``X`` (a real point, so the nearest of all points is
    within U_k), found again on a lattice of quarter cells over ``X``.

    A dense wall near the robot puts 10⁵ points within reach; the nearest point of
    each segment is then among a thin layer of them. ``X`` itself when some segment
    would keep more than 0.7 of its ``cap`` (marking the fine cells would cost more
    than it saves).
    """
    stride = max(1, X.shape[0] // 4096)
    _, U, _, _ = nearest_on_segments(X[::stride], A, B, squared=False)
    lim = np.minimum(cap, U + add) * (1.0 + 1e-12) + 1e-12
    if np.any(lim > 0.7 * cap):  # some segment needs most of its reach: little to gain
        return X
    lat = Lattice(float(X.min()), float(X.max()), 0.25 * cell)
    marks = Marks(lat, A.shape[0])
    marks.mark(A, B, lim, 0.0, max_cells)
    if marks.everything:
        return X
    n = X.shape[0]
    keys = lat.keys(X, np.empty_like(X), np.empty(n), np.empty(n, dtype=np.intp))
    return X.take(np.flatnonzero(marks.table.take(keys)), axis=0)


def within_reach(segs: np.ndarray, X: np.ndarray, d: np.ndarray, foot: np.ndarray,
                 reach: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows (segments ``segs``, points ``X``, distances ``d``, m, feet ``foot``) whose
    distance is within their segment's ``reach`` (m; a few rows: plain numbers)."""
    reach_l = reach.tolist()
    ok = [i for i, (k, dk) in enumerate(zip(segs.tolist(), d.tolist(), strict=True))
          if dk <= reach_l[k]]
    if len(ok) == segs.size:
        return segs, X, d, foot
    return segs[ok], X[ok], d[ok], foot[ok]


class Shell:
    """The points that can be nearest to each segment while the segments stay
    within ``margin`` (m) of where the shell was taken (a cloud that stays put).

    Taken from every point within ``reach + margin`` of the segments: for
    segment k with nearest axis distance d_k, the points within
    ``min(d_k + 2·margin, reach_k + margin)`` of it. After the segment moves by at most
    ``margin`` its nearest point is within ``d_k + margin`` of it, hence was
    within ``d_k + 2·margin`` before; a point within ``reach_k`` now was within
    ``reach_k + margin``. So the nearest point among the shell is exact.

    The points are kept as one row per segment with shell points (``X`` (g, w, 3), w the
    most points of a segment), a shorter row padded with copies of its own first point:
    a copy is the same point, so neither the nearest distance nor the first nearest
    point of a row changes, and a query is a few whole-array operations — or, with the
    compiled kernels, one call that also makes the motion test (:meth:`answer`).
    """

    __slots__ = ("A", "B", "X", "ends", "kern", "margin", "margin2", "owners", "reach",
                 "reach_key")

    def __init__(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, margin: float,
                 X: np.ndarray, seg: np.ndarray, d2: np.ndarray, dist: np.ndarray,
                 pairs: tuple[np.ndarray, np.ndarray] | None = None, kern: Any = None) -> None:
        """``X`` the candidate points, ``seg`` (k,) the segments with candidates, ``dist``
        (k,) their nearest axis distances, ``d2`` the squared distances: a (k, n) matrix
        (row i: segment ``seg[i]``), or with ``pairs`` = (segments, points), grouped by
        segment, one per pair; ``kern``: the compiled kernels
        (:class:`~taskqp.geometry.cloud_kernels.Kernels`) that answer, or None (numpy)."""
        self._keep(A, B, reach, margin, kern)
        lim2 = self.limits(reach, margin, seg, dist)
        if pairs is None:
            n = d2.shape[1]
            flat = np.flatnonzero(d2 <= lim2[:, None])  # row-major: grouped by segment
            rows = flat // n
            cols = flat - rows * n
            owner = seg.take(rows)
        else:
            cap = np.full(A.shape[0], -1.0)  # no pair of another segment
            cap[seg] = lim2
            ps, pp = pairs
            keep = np.flatnonzero(d2 <= cap[ps])
            owner, cols = ps[keep], pp[keep]
        # owner is grouped by segment, in increasing order: a few groups, in plain numbers
        first = np.empty(owner.size, dtype=bool)
        first[:1] = True
        np.not_equal(owner[1:], owner[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        self.owners = owner.take(starts)
        g = self.owners.size
        st = starts.tolist()
        counts = [b - a for a, b in zip(st, [*st[1:], owner.size][: len(st)], strict=True)]
        w = max(counts, default=0)
        # row i: the points of segment owners[i], padded with its first point
        pos = np.minimum(np.arange(w), np.array(counts)[:, None] - 1)
        pos += starts[:, None]
        self.X = X.take(cols.take(pos), axis=0) if g else np.zeros((0, 0, 3))

    def _keep(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, margin: float,
              kern: Any) -> None:
        self.A, self.B, self.reach, self.margin = A.copy(), B.copy(), reach.copy(), margin
        self.margin2 = margin * margin
        self.reach_key = self.reach.tobytes()
        self.ends = np.concatenate((A, B))
        self.kern = kern

    @staticmethod
    def limits(reach: np.ndarray, margin: float, seg: np.ndarray, dist: np.ndarray
               ) -> np.ndarray:
        """The squared distances (m²) within which the shell keeps the points of segments
        ``seg`` (nearest axis distances ``dist``): ``min(d_k + 2·margin, reach_k + margin)``,
        squared and widened by a relative 1e-9 (and 1e-18 m²) for the rounding of the
        squared distances compared with them."""
        lim = np.minimum(dist + 2.0 * margin, reach[seg] + margin)
        out: np.ndarray = lim * lim * (1.0 + 1e-9) + 1e-18
        return out

    @classmethod
    def of_rows(cls, A: np.ndarray, B: np.ndarray, reach: np.ndarray, margin: float,
                owners: np.ndarray, X: np.ndarray, kern: Any = None) -> Shell:
        """The shell whose rows ``X`` (g, w, 3) — segment ``owners[i]``'s points in row i,
        padded with its first point — were found already (the compiled kernels'
        :meth:`~taskqp.geometry.cloud_kernels.Kernels.nearest_shell`, for segments A–B,
        ``reach``, ``margin``, m); ``kern`` as for the constructor."""
        sh = cls.__new__(cls)
        sh._keep(A, B, reach, margin, kern)
        sh.owners, sh.X = owners, X
        return sh

    def valid(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray,
              ends: np.ndarray | None = None) -> bool:
        """True while segments A–B (``ends``: A and B stacked, if at hand) lie within the
        margin of where the shell was taken, with the same ``reach``."""
        if A.shape != self.A.shape or not same_reach(reach, self.reach, self.reach_key):
            return False
        return max_move2(A, B, self.ends, ends) <= self.margin2

    def answer(self, A: np.ndarray, B: np.ndarray, reach: np.ndarray, ends: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """While the shell is :meth:`valid` for segments A–B (``ends``: A and B stacked)
        and ``reach``, the rows of :meth:`nearest` whose distance is within their
        segment's reach (what a cloud's query answers); else None. With the compiled
        kernels one call (:meth:`~taskqp.geometry.cloud_kernels.Kernels.shell_nearest`,
        bit-equal to this numpy path)."""
        kern = self.kern
        if kern is None or self.owners.size == 0:
            if not self.valid(A, B, reach, ends):
                return None
            return within_reach(*self.nearest(A, B), reach)
        if A.shape != self.A.shape or not same_reach(reach, self.reach, self.reach_key):
            return None
        m, segs, X, d, foot = kern.shell_nearest(self.X, self.owners, A, B, self.ends,
                                                 self.margin2, reach)
        if m < 0:
            return None
        return segs, X, d, foot

    def nearest(self, A: np.ndarray, B: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(segments with shell points, their nearest points, exact axis distances, feet):
        the twin of the compiled :meth:`answer` — the arithmetic of
        :func:`nearest_pairs`, axis by axis in its order."""
        g = self.owners.size
        if g == 0:
            e = np.zeros((0, 3))
            return self.owners.copy(), e, np.zeros(0), e
        X = self.X  # (g, w, 3)
        Ao = A.take(self.owners, axis=0)
        Do = B.take(self.owners, axis=0)
        Do -= Ao
        L2 = Do[:, 0] * Do[:, 0] + Do[:, 1] * Do[:, 1]
        L2 += Do[:, 2] * Do[:, 2]
        inv = np.divide(1.0, L2, out=np.zeros(g), where=L2 > 0)
        W = X - Ao[:, None, :]
        t = W[:, :, 0] * Do[:, None, 0]
        t += W[:, :, 1] * Do[:, None, 1]
        t += W[:, :, 2] * Do[:, None, 2]
        t *= inv[:, None]
        np.maximum(t, 0.0, out=t)
        np.minimum(t, 1.0, out=t)
        F = t[:, :, None] * Do[:, None, :]
        W -= F  # the point minus its foot
        W *= W
        d2 = W[:, :, 0] + W[:, :, 1]
        d2 += W[:, :, 2]
        j = d2.argmin(axis=1)  # the first nearest point of each row
        j += np.arange(0, g * X.shape[1], X.shape[1])
        F = F.reshape(-1, 3).take(j, axis=0)
        F += Ao
        return (self.owners.copy(), X.reshape(-1, 3).take(j, axis=0),
                np.sqrt(d2.take(j)), F)
