"""The KKT check of a held step over floats (few rows) against the numpy one (many rows).

Both are :mod:`taskqp.solvers.qp_shortcut`'s acceptance test of an active-set step; the
float pass must accept and decline exactly the same steps, NaN included, except that it
also declines a held row whose bounds cross (documented in ``_meets_kkt_floats``).
"""

from __future__ import annotations

import numpy as np
import pytest

from taskqp.solvers import qp_shortcut as sc


def _case(rng: np.random.Generator, m: int) -> tuple[np.ndarray, ...]:
    lo = rng.uniform(-1.0, 0.0, m)
    up = lo + rng.uniform(0.0, 2.0, m)
    k = int(rng.integers(1, min(m, 5) + 1))
    rows = np.sort(rng.choice(m, k, replace=False))
    upper = rng.random(k) < 0.5
    free = rng.random(k) < 0.1
    up[rows[free]] = lo[rows[free]]  # equality rows
    guess = sc.ActiveSet(rows, upper, free, m)
    b = np.concatenate((lo, up))[guess.flat]
    cx = rng.uniform(lo - 0.3, up + 0.3)
    cx[rows] = b + rng.choice([0.0, 1e-10, -1e-10, 1e-6, -1e-6], k)  # at, near, off the bound
    if rng.random() < 0.5:  # feasible elsewhere
        inside = np.setdiff1d(np.arange(m), rows)
        cx[inside] = rng.uniform(lo[inside], up[inside])
    lam = rng.normal(size=k) * (rng.random() < 0.7) + np.where(upper, 1.0, -1.0) * 0.5
    kind = rng.integers(6)
    if kind == 0:
        lam[rng.integers(k)] = np.nan
    elif kind == 1:
        cx[rng.integers(m)] = np.nan
    elif kind == 2:
        lo[rng.integers(m)] = np.nan
    return lam, cx, b, lo, up, guess


@pytest.mark.parametrize("seed", range(4))
def test_floats_agree_with_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    accepted = declined = 0
    for _ in range(600):
        m = int(rng.integers(1, 20))
        lam, cx, b, lo, up, guess = _case(rng, m)
        crossed = bool(np.any(lo > up))
        # the numpy pass, forced: the same data beyond the float pass's row limit
        pad = sc._FEW_ROWS + 1 - m
        big = sc.ActiveSet(guess.rows, guess.upper, guess.free_sign, m + pad)
        lo2, up2 = np.concatenate((lo, -np.ones(pad))), np.concatenate((up, np.ones(pad)))
        cx2 = np.concatenate((cx, np.zeros(pad)))
        slow = sc._meets_kkt(lam, cx2, b, lo2, up2, big)
        fast = sc._meets_kkt(lam, cx, b, lo, up, guess)
        assert m <= sc._FEW_ROWS
        if crossed:
            assert not fast or slow
        else:
            assert fast == slow, (lam, cx, b, lo, up, guess.rows)
        accepted += fast
        declined += not fast
    assert accepted > 20 and declined > 20  # both outcomes exercised


def test_floats_decline_nan_multiplier_first_or_last() -> None:
    """A NaN multiplier fails however the products are ordered (min() would skip one)."""
    m = 4
    lo, up = -np.ones(m), np.ones(m)
    guess = sc.ActiveSet(np.array([0, 2]), np.array([True, True]), np.array([False, False]), m)
    cx = np.array([1.0, 0.0, 1.0, 0.0])
    b = np.array([1.0, 1.0])
    assert sc._meets_kkt(np.array([1.0, 2.0]), cx, b, lo, up, guess)
    for lam in ([np.nan, 1.0], [1.0, np.nan]):
        assert not sc._meets_kkt(np.array(lam), cx, b, lo, up, guess)
    assert not sc._meets_kkt(np.array([1.0, -1e-3]), cx, b, lo, up, guess)  # wrong sign
