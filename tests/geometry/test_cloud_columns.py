"""Column-wise cell marking (``Lattice.cells_near`` for many cells, one z-run of cells per
vertical column of a segment's box) against brute force over every cell of the box: the
cells whose centres lie within the limit are all marked, nothing beyond twice the limit
is (the runs' bound), and few beyond a hair more than the limit are, for vertical,
near-vertical, horizontal, zero-length and random segments."""

from __future__ import annotations

import numpy as np
import pytest

from taskqp.geometry import cloud_grid
from taskqp.geometry.cloud_grid import Lattice


def centre_dist(lat: Lattice, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Keys and segment distances of every cell centre in the box of cells lo..hi."""
    n, c = lat.side, lat.cell
    ix, iy, iz = np.meshgrid(*(np.arange(lo[i], hi[i] + 1) for i in range(3)), indexing="ij")
    idx = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1)
    X = (idx + lat.f0 + 0.5) * c
    d = b - a
    L2 = float(d @ d)
    t = np.clip((X - a) @ d / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(X))
    W = X - (a + t[:, None] * d)
    return (idx[:, 0] * n + idx[:, 1]) * n + idx[:, 2], np.sqrt(np.einsum("ij,ij->i", W, W))


def awkward_segments(rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
    A = rng.uniform(-1.0, 1.0, (m, 3))
    D = rng.normal(size=(m, 3)) * rng.uniform(0.0, 1.5, (m, 1))
    D[0] = (0.0, 0.0, 0.8)  # vertical
    D[1] = (1e-9, -2e-9, 0.7)  # vertical within 1e-8 rad
    D[2] = (1e-4, 3e-4, -0.9)  # near vertical, pointing down
    D[3] = (0.6, -0.3, 0.0)  # horizontal
    D[4] = 0.0  # a sphere
    D[5] = (2e-3, 0.0, 0.5)  # just beyond the near-vertical threshold
    A[6] = (0.125, 0.375, 0.0)  # on a cell's corner column (cells of 0.125 m below)
    D[6] = (0.0, 0.0, 0.5)
    return A, A + D


@pytest.mark.parametrize("axis", [2, 0, 1])
def test_columns_mark_exactly_the_cells_within_the_limit(rng, axis: int) -> None:
    """Columns along z (and along x or y: the awkward segments' axes permuted to match,
    so that the vertical and near-vertical cases lie along the column axis)."""
    A, B = awkward_segments(rng, 40)
    perm = {2: [0, 1, 2], 0: [2, 0, 1], 1: [0, 2, 1]}[axis]
    A, B = A[:, perm], B[:, perm]
    n_need = n_got = n_tight = 0
    for cell in (0.125, 0.05, 0.31):
        lat = Lattice(-3.0, 3.0, cell)
        for reach in (0.01, 0.2, 0.6):
            R = np.full(A.shape[0], reach)
            n = lat.side
            lo_p, hi_p = np.minimum(A, B) - R[:, None], np.maximum(A, B) + R[:, None]
            ilo = np.clip(np.floor(lo_p * lat.inv) - lat.f0, 0, n - 1).astype(np.int64)
            ihi = np.clip(np.floor(hi_p * lat.inv) - lat.f0, 0, n - 1).astype(np.int64)
            D = B - A
            L2 = np.einsum("ij,ij->i", D, D)
            lim = R + cloud_grid._SLACK * cell
            per = lat._cells_by_column(A, D, L2, lim, ilo, ihi, axis)
            for k in range(A.shape[0]):
                keys, d = centre_dist(lat, A[k], B[k], ilo[k], ihi[k])
                got = set(per[k].tolist())
                assert len(got) == per[k].size  # distinct
                need = set(keys[d <= lim[k]].tolist())
                tight = set(keys[d <= lim[k] * (1 + 1e-5) + 1e-8 * cell].tolist())
                allowed = set(keys[d <= 2.0 * lim[k] * (1 + 1e-5) + 1e-8 * cell].tolist())
                assert need <= got <= allowed, (k, cell, reach)
                n_need += len(need)
                n_got += len(got)
                n_tight += len(got & tight)
    # exact along and across the column axis; a few percent more cells otherwise (the
    # ends of oblique segments beyond the column's nearest approach)
    assert n_got <= 1.08 * n_need and n_tight >= n_need


def test_cells_near_goes_by_columns_for_many_cells(rng, monkeypatch) -> None:
    """cells_near above FLAT_CELLS equals the flat one-shot test below it."""
    A, B = awkward_segments(rng, 12)
    lat = Lattice(-3.0, 3.0, 0.05)
    R = rng.uniform(0.1, 0.4, A.shape[0])
    by_col = lat.cells_near(A, B, R, 1 << 22)
    monkeypatch.setattr(cloud_grid, "FLAT_CELLS", 1 << 30)
    flat = lat.cells_near(A, B, R, 1 << 22)
    assert by_col is not None and flat is not None
    for a, b in zip(by_col, flat, strict=True):
        assert set(a.tolist()) >= set(b.tolist())
        assert a.size <= 1.2 * b.size + 2  # a few cells more at the ends of oblique ones


def test_lazy_column_runs_list_the_same_cells(rng) -> None:
    """Cells found column by column with ``lazy`` (a marking lists their keys a cycle
    later) are the cells found at once."""
    from taskqp.geometry.cloud_grid import ColumnRuns
    A, B = awkward_segments(rng, 10)
    lat = Lattice(-3.0, 3.0, 0.05)
    R = rng.uniform(0.1, 0.4, A.shape[0])
    runs = lat.cells_near(A, B, R, 1 << 22, lazy=True)
    at_once = lat.cells_near(A, B, R, 1 << 22)
    assert isinstance(runs, ColumnRuns) and at_once is not None
    for a, b in zip(runs.keys(), at_once, strict=True):
        np.testing.assert_array_equal(a, b)


def test_columns_of_segments_off_axis_by_underflowing_amounts() -> None:
    """Segments whose offsets across the column axis underflow when squared or multiplied
    (1e-200 m, 1e-170 m, 1e-100 m) mark every cell within the limit, like exactly
    axis-parallel ones."""
    lat = Lattice(-3.0, 3.0, 0.05)
    A = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [-1.0, 0.5, -1.0], [0.3, -0.2, 0.1]])
    D = np.array([[1e-200, 0.0, 1e-200], [2.0, 1e-170, 0.0], [1e-200, 1e-200, 0.9],
                  [1e-100, 1e-100, 1e-100]])
    B = A + D
    lim = np.array([0.5, 0.4, 0.3, 0.35]) + cloud_grid._SLACK * lat.cell
    n = lat.side
    lo_p, hi_p = np.minimum(A, B) - lim[:, None], np.maximum(A, B) + lim[:, None]
    ilo = np.clip(np.floor(lo_p * lat.inv) - lat.f0, 0, n - 1).astype(np.int64)
    ihi = np.clip(np.floor(hi_p * lat.inv) - lat.f0, 0, n - 1).astype(np.int64)
    L2 = np.einsum("ij,ij->i", D, D)
    for axis in (0, 1, 2):
        per = lat._cells_by_column(A, D, L2, lim, ilo, ihi, axis)
        for k in range(A.shape[0]):
            keys, d = centre_dist(lat, A[k], B[k], ilo[k], ihi[k])
            assert set(keys[d <= lim[k]].tolist()) <= set(per[k].tolist())
