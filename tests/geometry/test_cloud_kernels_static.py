"""The compiled kernels a cloud that stays put uses when its marks and shell are renewed
(:meth:`~taskqp.geometry.cloud_kernels.Kernels.cells_near`,
:meth:`~taskqp.geometry.cloud_kernels.Kernels.mark`,
:meth:`~taskqp.geometry.cloud_kernels.Kernels.nearest_shell`,
:meth:`~taskqp.geometry.cloud_kernels.Kernels.gather`) against their numpy twins,
bit for bit, and a static cloud on both paths against each other and brute force. Without
numba the kernel tests skip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cloud_paths import compiled, numpy_path
from geometry_support import tunnel_cloud
from test_cloud_blocks import moving_boom
from test_cloud_grid import check

from taskqp.geometry import cloud_grid
from taskqp.geometry.cloud_grid import (
    CellIndex,
    Lattice,
    Marks,
    Shell,
    bit_pairs,
    nearest_pairs,
)
from taskqp.geometry.cloud_kernels import nearest_bits_numpy
from taskqp.geometry.distance import AvoidancePoints, DistanceQuery
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry


def _segments(rng: np.random.Generator, K: int, trial: int) -> tuple[np.ndarray, np.ndarray]:
    A = rng.uniform(-1.0, 2.0, (K, 3))
    B = A + rng.normal(0.0, 0.5, (K, 3))
    if trial % 4 == 1:  # along an axis by underflowing amounts across it
        ax = trial % 3
        B = A.copy()
        B[:, ax] += rng.uniform(0.2, 1.0, K)
        B[:, (ax + 1) % 3] += rng.normal(0.0, 1e-160, K)
    if trial % 4 == 2:
        B[0] = A[0]  # a sphere
    if trial % 4 == 3:
        B[:, 2] = A[:, 2]  # level segments: columns along z see them end-on
    return A, B


def test_cells_near_equals_the_numpy_path(rng) -> None:
    """The compiled boxes and column runs (every segment's keys, in order, and its box of
    cells) equal Lattice.cells_near's numpy path: random segments, spheres, segments along
    an axis off it by underflowing amounts, level ones, several cell sizes and reaches
    (zero included), columns along each axis, few cells (left to the one-shot test), too
    many (None), segments partly outside the lattice."""
    k = compiled()
    axes = set()
    for trial in range(120):
        lat = Lattice(-2.0, 3.0, float(rng.uniform(0.03, 0.3)))
        K = int(rng.integers(1, 12))
        A, B = _segments(rng, K, trial)
        reach = rng.uniform(0.0, 0.7, K)
        if trial % 5 == 0:
            reach[0] = 0.0
        if trial % 11 == 0:
            A[0] += 4.0  # partly outside: clamped boxes
        for max_cells in (1 << 22, 2000):
            bw: list = []  # type: ignore[type-arg]
            bg: list = []  # type: ignore[type-arg]
            want = lat.cells_near(A, B, reach, max_cells, bw)
            got = lat.cells_near(A, B, reach, max_cells, bg, kern=k)
            assert (got is None) == (want is None)
            if want is None:
                continue
            assert bg == bw and len(got) == len(want) == K
            for g, w in zip(got, want, strict=True):
                assert g.dtype == np.intp
                np.testing.assert_array_equal(g, w)
        n, inv, f0 = lat.side, lat.inv, lat.f0
        st, _, _, bx = k.cells_near(A, B, reach, inv, f0, n, lat.cell, cloud_grid._SLACK,
                                    1 << 22, cloud_grid.FLAT_CELLS)
        if st == 0:
            f = [(bx[:, 4] - bx[:, 1] + 1) * (bx[:, 5] - bx[:, 2] + 1),
                 (bx[:, 3] - bx[:, 0] + 1) * (bx[:, 5] - bx[:, 2] + 1),
                 (bx[:, 3] - bx[:, 0] + 1) * (bx[:, 4] - bx[:, 1] + 1)]
            faces = [int(x.sum()) for x in f]
            axes.add(faces.index(min(faces)) if faces[2] > min(faces) else 2)
    assert axes == {0, 1, 2}


@pytest.mark.parametrize("K", [1, 5, 12, 20, 40])
def test_mark_equals_the_numpy_commit(rng, K: int) -> None:
    """Marks renewed along a motion (the table, the marked cells, distinct and increasing,
    and their bits) are the same on both paths, for every table width (K up to 8, 16,
    32, 64), for few cells (one-shot) and many (columns), with the marked cells in one
    short stretch of the table (read in order) or spread (sorted), and after a jump."""
    k = compiled()
    lat = Lattice(-2.0, 3.0, 0.05)
    ref, fast = Marks(lat, K), Marks(lat, K, k)
    A, B = _segments(rng, K, 0)
    B = A + 0.3 * (B - A)
    R = rng.uniform(0.0, 0.3, K)
    for step in range(12):
        if step == 6:  # a jump: the old cells cleared, new ones far away
            A, B = A + 0.8, B + 0.8
        if step == 9:  # two clusters far apart: the cells span most of the table
            A[: K // 2 + 1] -= 1.5
            B[: K // 2 + 1] -= 1.5
        A = A + rng.normal(0.0, 0.02, A.shape)
        B = B + rng.normal(0.0, 0.02, B.shape)
        reach = R if step % 3 else R * 0.2  # few cells now and then
        ref.mark(A, B, reach, 0.3 * lat.cell, 1 << 22)
        fast.mark(A, B, reach, 0.3 * lat.cell, 1 << 22)
        assert not ref.everything and not fast.everything
        np.testing.assert_array_equal(fast.ukeys, ref.ukeys)
        np.testing.assert_array_equal(fast.ubits, ref.ubits)
        np.testing.assert_array_equal(fast.table, ref.table)
        assert np.all(np.diff(fast.ukeys) > 0) and fast.ukeys.dtype == np.intp
    ref.mark(A, B, R, 0.3 * lat.cell, 10)  # too many cells: everything, old cells cleared
    fast.mark(A, B, R, 0.3 * lat.cell, 10)
    assert ref.everything and fast.everything
    np.testing.assert_array_equal(fast.table, ref.table)
    assert not fast.table.any()


def test_mark_sorts_or_reads_the_table_the_same() -> None:
    """The kernel's two ways to list the marked cells — the table read between the least
    and the greatest, or the cells sorted — give the same, increasing list: cells in one
    corner only (read), and in two far corners (sorted)."""
    k = compiled()
    cases = [(Lattice(0.0, 1.0, 0.1), [(0.3, 0.3, 0.3)], 0.3, False),  # a small lattice
             (Lattice(0.0, 6.0, 0.05), [(0.2, 0.2, 0.2), (5.8, 5.8, 5.8)], 0.2, True)]
    for lat, ends, r, spread in cases:
        A = np.array(ends)
        B = A + 0.2
        ref, fast = Marks(lat, A.shape[0]), Marks(lat, A.shape[0], k)
        reach = np.full(A.shape[0], r)
        ref.mark(A, B, reach, 0.0, 1 << 22)
        fast.mark(A, B, reach, 0.0, 1 << 22)
        span = int(fast.ukeys[-1] - fast.ukeys[0]) + 1
        assert (span > 8 * fast.ukeys.size) == spread
        np.testing.assert_array_equal(fast.ukeys, ref.ukeys)
        np.testing.assert_array_equal(fast.ubits, ref.ubits)


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "uint64"])
@pytest.mark.parametrize("K", [1, 6, 11])
def test_nearest_shell_equals_its_twins(rng, dtype: str, K: int) -> None:
    """The nearest points and the shell's rows from the one compiled pass equal
    nearest_bits' (the numpy twin) and the rows Shell takes from the pairs of bit_pairs
    with the squared distances of nearest_pairs, bit for bit: the same segments own rows,
    the same points in the same order, the same padding; a segment whose nearest point
    lies beyond its reach plus the margin owns none."""
    k = compiled()
    width = 8 * np.dtype(dtype).itemsize
    A = rng.uniform(-1, 1, (K, 3))
    B = A + rng.uniform(-0.5, 0.5, (K, 3))
    B[::3] = A[::3]  # spheres
    for n in (0, 1, 7, 300, 2500):
        X = rng.uniform(-2, 2, (n, 3))
        if n > 10:
            X[n // 2:n // 2 + 5] = X[3]  # copies: the first in order wins
        bits = rng.integers(0, 1 << min(width, 62), n, dtype=np.uint64).astype(dtype)
        bits[::5] = 0
        reach = rng.uniform(0.0, 1.0, K)
        reach[0] = 0.0  # its nearest point lies beyond: no row
        margin = 0.02
        want_near = nearest_bits_numpy(X, bits, A, B)
        pairs = bit_pairs(bits, n, K, max(K * n, 1)) if n else None
        if pairs is None:
            pairs = (np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp))
        segs, _, d_pairs, _, d2 = nearest_pairs(X, A, B, *pairs)
        want = Shell(A, B, reach, margin, X, segs, d2, d_pairs, pairs)
        got_all = k.nearest_shell(X, bits, A, B, reach, margin)
        for g, w in zip(got_all[:4], want_near, strict=True):
            np.testing.assert_array_equal(g, w)
        got = Shell.of_rows(A, B, reach, margin, *got_all[4:])
        np.testing.assert_array_equal(got.owners, want.owners)
        assert got.X.shape == want.X.shape
        np.testing.assert_array_equal(got.X, want.X)
        if n > 10 and K > 1:
            assert 0 < got.owners.size < K
        for Ah in (A, A + 0.01):  # and they answer alike
            for g, w in zip(got.nearest(Ah, B), want.nearest(Ah, B), strict=True):
                np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("K", [1, 5, 11])
def test_shell_answer_equals_valid_and_nearest(rng, K: int) -> None:
    """A shell's compiled answer (the motion test and the nearest points in one call)
    equals the numpy path's valid() then nearest() and the rows within reach, bit for
    bit: segments moved within the margin, beyond it, exactly at it, by NaN, with
    another reach or another count of segments (None), and segments of zero length; the
    numpy answer is also each row's nearest point by brute force, kept when within its
    segment's reach."""
    k = compiled()
    X = rng.uniform(-2, 2, (600, 3))
    bits = np.full(600, 0xFF, dtype=np.uint8)
    margin = 0.05
    dropped = 0
    for trial in range(40):
        A = rng.uniform(-1, 1, (K, 3))
        B = A + rng.uniform(-0.5, 0.5, (K, 3))
        if trial % 3 == 0:
            B[0] = A[0]  # a sphere
        reach = rng.uniform(0.05, 1.0, K)
        owners, rows = k.nearest_shell(X, bits, A, B, reach, margin)[4:]
        fast = Shell.of_rows(A, B, reach, margin, owners, rows, k)
        slow = Shell.of_rows(A, B, reach, margin, owners, rows)
        step = rng.normal(0.0, 1.0, (K, 3))
        step /= np.linalg.norm(step, axis=1)[:, None]
        for move, r in ((0.3 * margin, reach), (0.999 * margin, reach), (1.2 * margin, reach),
                        (0.0, reach), (0.1 * margin, reach + 0.1), (0.1 * margin, reach[:-1])):
            Ah, Bh = A + move * step, B - move * step
            if trial % 5 == 1:
                Ah[-1, 1] = np.nan
            if r.shape[0] != K:
                Ah, Bh = Ah[:-1], Bh[:-1]
            ends = np.concatenate((Ah, Bh))
            got, want = fast.answer(Ah, Bh, r, ends), slow.answer(Ah, Bh, r, ends)
            if move > margin or trial % 5 == 1 or r is not reach:
                assert got is None and want is None
                continue
            assert got is not None and want is not None
            for g, w in zip(got, want, strict=True):
                np.testing.assert_array_equal(g, w)
            segs, P, d, foot = want
            row_of = {int(kk): q for q, kk in enumerate(owners)}
            for kk in owners:  # brute force over each row's points: kept when within reach
                q = row_of[int(kk)]
                e = Bh[kk] - Ah[kk]
                t = np.clip((rows[q] - Ah[kk]) @ e / max(e @ e, 1e-300), 0.0, 1.0)
                dd = np.linalg.norm(rows[q] - (Ah[kk] + t[:, None] * e), axis=1).min()
                kept = np.flatnonzero(segs == kk)
                assert kept.size == (1 if dd <= r[kk] - 1e-12 else kept.size)
                assert kept.size == (0 if dd > r[kk] + 1e-12 else kept.size)
                if kept.size:
                    i = int(kept[0])
                    assert d[i] == pytest.approx(dd, abs=1e-12)
                    assert np.linalg.norm(P[i] - foot[i]) == pytest.approx(d[i], abs=1e-12)
            dropped += owners.size - segs.size
    # the margin exactly: moved by the margin along an axis (a squared move of margin²)
    A = np.zeros((1, 3))
    B = np.array([[1.0, 0.0, 0.0]])
    owners, rows = k.nearest_shell(X, bits, A, B, np.ones(1), 0.5)[4:]
    fast = Shell.of_rows(A, B, np.ones(1), 0.5, owners, rows, k)
    slow = Shell.of_rows(A, B, np.ones(1), 0.5, owners, rows)
    for dz in (0.5, np.nextafter(0.5, 1.0)):
        lift = np.array([0.0, 0.0, dz])
        Ah, Bh = A + lift, B + lift
        ends = np.concatenate((Ah, Bh))
        got, want = fast.answer(Ah, Bh, np.ones(1), ends), slow.answer(Ah, Bh, np.ones(1), ends)
        assert (got is None) == (want is None) == (dz > 0.5)
    assert dropped > 0  # some rows lay beyond their reach (a shell keeps reach + margin)


def test_max_move2_equals_the_numpy_twin(rng) -> None:
    """The compiled largest squared move equals the numpy twin, bit for bit (and NaN
    for a NaN end), for (K, 3) segments of any layout."""
    k = compiled()
    for K in (1, 4, 13):
        A, B = rng.normal(size=(K, 3)), rng.normal(size=(K, 3))
        ends0 = np.concatenate((A, B)) + rng.normal(0, 1e-3, (2 * K, 3))
        assert k.max_move2(A, B, ends0) == cloud_grid.max_move2(A, B, ends0)
        wide = np.asfortranarray(np.hstack((A, B)))
        assert k.max_move2(wide[:, :3], wide[:, 3:], ends0) == \
            cloud_grid.max_move2(wide[:, :3], wide[:, 3:], ends0)
        B[-1, 2] = np.nan
        assert math.isnan(k.max_move2(A, B, ends0))
        assert math.isnan(cloud_grid.max_move2(A, B, ends0))


@pytest.mark.parametrize("K", [3, 12, 40])
def test_gather_equals_the_numpy_gather(rng, K: int) -> None:
    """The points of the marked cells and their bits, gathered from a cell index: the
    same on both paths, in the same order (cells without points, none marked, all)."""
    k = compiled()
    P = tunnel_cloud(rng, 5000)
    lat = Lattice(float(P.min()), float(P.max()), 0.1)
    idx = CellIndex(P, lat)
    m = Marks(lat, K)
    A = rng.uniform(-1.0, 5.0, (K, 3))
    m.mark(A, A + rng.normal(0, 0.5, (K, 3)), np.full(K, 0.5), 0.03, 1 << 22)
    every = np.arange(lat.cells)
    for ukeys, ubits in ((m.ukeys, m.ubits), (m.ukeys[:0], m.ubits[:0]),
                         (every, rng.integers(1, 255, every.size).astype(m.ubits.dtype))):
        got, want = idx.gather(ukeys, ubits, k), idx.gather(ukeys, ubits)
        assert got[0].shape == want[0].shape and got[1].dtype == want[1].dtype
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    assert m.ukeys.size and idx.gather(m.ukeys, m.ubits, k)[0].shape[0] > 0


def _static(boom, P: np.ndarray, kern: bool, monkeypatch, cycles: int
            ) -> tuple[list[AvoidancePoints], PointCloud]:
    with monkeypatch.context() as mp:
        if not kern:
            numpy_path(mp)
        geom = RobotGeometry(boom)
        cloud = PointCloud(P)
        assert (cloud._kern is not None) == kern
        qry = DistanceQuery(geom, [cloud], 0.4, per="shape")
        out = []
        q0 = boom.neutral()
        for i in range(cycles):
            # a slow motion (the shell answers most cycles, the marks are renewed ahead)
            # with a jump now and then (a stale shell and marks: taken anew at once)
            q = moving_boom(boom, np.random.default_rng(0), 0.02 * i)  # type: ignore[arg-type]
            boom.update(q if i % 45 != 44 else q0)
            geom.update(boom)
            ap = qry.compute(boom)
            check(ap, geom, P, 0.4, qry.horizon)
            out.append(ap)
        return out, cloud


def test_static_cloud_on_both_paths(boom, rng, monkeypatch) -> None:
    """A tunnel that stays put while the boom moves: every cycle exact against brute force
    on both paths, and the two alike (the same shapes; distances and points within
    rounding: the compiled shell is taken from pairs, the numpy one densely)."""
    compiled()
    P = tunnel_cloud(rng, 20000)
    a, ca = _static(boom, P, True, monkeypatch, 90)
    b, cb = _static(boom, P, False, monkeypatch, 90)
    assert ca.shell_hits > 30 and cb.shell_hits > 30
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.geometry_indices, y.geometry_indices)
        np.testing.assert_allclose(x.distances, y.distances, rtol=0, atol=1e-12)
        assert x.clearance == pytest.approx(y.clearance, abs=1e-12) or \
            (math.isinf(x.clearance) and math.isinf(y.clearance))
