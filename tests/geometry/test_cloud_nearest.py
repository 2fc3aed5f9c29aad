"""The dense nearest-point evaluation (``nearest_on_segments``: one matrix product per
block of points, rows scaled by 1/L²) against brute force: segments, spheres, a segment
of 1e-9 m, points given column-major, several product blocks, and the squared-distance
matrix a shell is taken from."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_support import seg_dist

from taskqp.geometry import cloud_grid
from taskqp.geometry.cloud_grid import bit_pairs as cg_bit_pairs
from taskqp.geometry.cloud_grid import nearest_on_segments


@pytest.mark.parametrize("n", [1, 7, cloud_grid.GEMM_BLOCK + 123])
@pytest.mark.parametrize("layout", ["C", "F"])
def test_nearest_on_segments_match_brute_force(rng, n: int, layout: str) -> None:
    X = np.asarray(rng.uniform(-2, 2, (n, 3)) + np.array([5.0, -3.0, 1.0]), order=layout)
    K = 6
    A = rng.uniform(-1, 1, (K, 3)) + np.array([5.0, -3.0, 1.0])
    B = A + rng.normal(size=(K, 3))
    B[1] = A[1]  # a sphere
    B[2] = A[2] + 1e-9  # a segment of 1e-9 m
    B[3] = A[3] + np.array([0.0, 0.0, 3.0])  # long, vertical
    j, d, foot, d2 = nearest_on_segments(X, A, B)
    assert d2.shape == (K, n)
    for k in range(K):
        dk, fk = seg_dist(X, A[k], B[k])
        assert d[k] == pytest.approx(dk.min(), abs=1e-12)
        assert dk[j[k]] == pytest.approx(dk.min(), abs=1e-12)
        np.testing.assert_allclose(foot[k], fk[j[k]], atol=1e-12)
        np.testing.assert_allclose(d2[k], dk * dk, rtol=1e-9, atol=1e-12)
    j2, d_2, foot2, e = nearest_on_segments(X, A, B, squared=False)
    assert e.shape == (K, 0)
    np.testing.assert_array_equal(j2, j)
    np.testing.assert_array_equal(d_2, d)
    np.testing.assert_array_equal(foot2, foot)


@pytest.mark.parametrize(("dtype", "K"), [(np.uint8, 5), (np.uint8, 8), (np.uint16, 16),
                                          (np.uint16, 11), (np.uint8, 12)])
def test_bit_pairs_refuse_exactly_when_over_budget_or_dense(rng, dtype, K: int) -> None:
    """bit_pairs gives None exactly when the pairs (set bits of the K segments, counted by
    brute force; bits beyond K are ignored) exceed the budget or ``dense`` times the points
    per named segment (or the mask listing them would exceed 8 budgets), and else every
    pair."""
    n = 200
    width = 8 * np.dtype(dtype).itemsize
    for density in (0.05, 0.5, 0.95):
        raw = rng.uniform(size=(n, width)) < density
        bits = (raw * (1 << np.arange(width))).sum(axis=1).astype(dtype)
        expected = [(k, i) for k in range(K) for i in range(n)
                    if (int(bits[i]) >> (k % width)) & 1]
        total = len(expected)
        named = len({k for k, _ in expected})
        for dense in (0.1, 0.4, 1.0):
            for budget in (total - 1, total, 1 << 20):
                out = cg_bit_pairs(bits, n, K, budget, dense)
                refuse = total > budget or total > dense * n * named or \
                    K * n > 8 * budget
                assert (out is None) == refuse, (density, dense, budget)
                if out is not None:
                    got = list(zip(out[0].tolist(), out[1].tolist(), strict=True))
                    assert got == expected
