"""Equalities of a level above, seen from a level below (qp_shortcut.EQUALITY_BAND).

A lower level sees the hard equalities of the levels above widened by 1e-10 on each side
(``qp_cascade._rows``); which edge of that band such a row binds at flips from cycle to
cycle. Held as an equality (a multiplier of either sign), last cycle's binding rows still
answer the level: a floating-base-like stack (equalities at level 0, a task and a posture
below, a joint box) is answered by the shortcuts at (nearly) every level of every cycle, on
the numpy path and with the kernels, and its q̇ is the exact active-set back-end's (quadprog, no
shortcut) to 1e-7 — the back-end's own tolerance: the band's 2e-10 in a held row moves q̇
by up to ~1e-8 through the damped step (and the kernels equal the numpy path)."""

from __future__ import annotations

import numpy as np
import pytest

from taskqp.solvers import qp_kernels
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.qp_shortcut import EQUALITY_BAND, guess_active_set
from taskqp.terms import Constraint, JointBounds, Objective, Term

N = 14  # velocities (a small floating base: 6 + 8)


def _terms(k: int, mats: list[np.ndarray]) -> list[Term]:
    E, J0, J1 = mats
    drift = 0.05 * np.sin(0.03 * k + np.arange(E.shape[0]))  # the held feet's correction
    reach = 0.6 * np.cos(0.02 * k + np.arange(J1.shape[0]))  # a hand that asks a lot
    box = 0.8 * np.ones(N)
    return [
        Constraint("feet", E, drift, drift.copy(), priority=0),
        Objective("com", J0, 0.1 * np.sin(0.05 * k + np.arange(J0.shape[0])), 1.0, 0),
        Objective("hand", J1, reach, 1.0, 1),
        Objective("posture", np.eye(N), np.zeros(N), 1e-2, 2),
        JointBounds("limits", -box, box, box),
    ]


@pytest.mark.parametrize("kernels", [False, True])
def test_lower_levels_hold_the_equalities_above_as_equalities(kernels: bool) -> None:
    rng = np.random.default_rng(17)
    mats = [rng.standard_normal((6, N)), rng.standard_normal((2, N)),
            rng.standard_normal((6, N))]
    fast = QPSolver(N, 0.01)
    if kernels:
        if fast._cascade._kern is None:
            pytest.skip("no numba kernels")
    else:
        fast._cascade._kern = None
    exact = QPSolver(N, 0.01, backend="quadprog", shortcut=False)
    cycles, levels = 300, 3
    bound = 0
    for k in range(cycles):
        terms = _terms(k, mats)
        a, b = fast.solve(terms), exact.solve(terms)
        assert a.status == b.status == "ok", (k, a.info, b.info)
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-7)
        lo, up = b.qdot >= 0.8 - 1e-9, b.qdot <= -0.8 + 1e-9
        bound += bool(lo.any() or up.any())
    assert bound > 50  # (the joint box binds: rows held below the equalities)
    # (nearly) every level of every cycle by a shortcut: the equalities' band does not send
    # the lower levels to the back-end (888 of 900; 299, level 0 alone, when the band's
    # rows were held by their side)
    assert fast._cascade.shortcuts >= 0.95 * levels * cycles, fast._cascade.shortcuts


def test_guess_marks_rows_within_the_band_as_equalities() -> None:
    lo = np.array([-1e-10, -1.0, 0.3, -2e-10])
    up = np.array([1e-10, 1.0, 0.3, 2e-10])
    x = np.array([1e-10, -1.0, 0.3, 0.0])
    got = guess_active_set(None, x, lo, up)
    assert got is not None
    assert got.rows.tolist() == [0, 1, 2, 3]
    assert got.free_sign.tolist() == [True, False, True, True]
    assert EQUALITY_BAND >= 4e-10  # (twice the inherited band, 2 × 1e-10 each side)
    # the compiled refinement marks the same rows (its one rule: the constant)
    assert qp_kernels.EQUALITY_BAND == EQUALITY_BAND
