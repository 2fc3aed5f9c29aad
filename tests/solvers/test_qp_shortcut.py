"""The QP mode's exact shortcut (taskqp/solvers/qp_shortcut.py) against full solves.

A strictly convex QP whose unconstrained minimiser meets every row has it as
its solution. Checked three ways: the helper against the KKT conditions, and
whole random stacks (one to three levels, joint boxes, general rows, active
and inactive) solved with the shortcut against the same stacks solved by an
exact active-set back-end (quadprog) with the shortcut off.
"""

from __future__ import annotations

import numpy as np
import pytest

from taskqp.solvers.qp import QPSolver
from taskqp.solvers.qp_shortcut import (
    MAX_CONDITION,
    ActiveSet,
    active_set_minimiser,
    feasible_minimiser,
    guess_active_set,
    shortcut,
)
from taskqp.terms import Constraint, JointBounds, Objective, Term


def _spd(rng: np.random.Generator, n: int, d: float) -> np.ndarray:
    A = rng.standard_normal((n + 2, n))
    return A.T @ A + d * np.eye(n)


def test_feasible_minimiser_solves_the_unconstrained_kkt_system() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        n = int(rng.integers(1, 10))
        H, r = _spd(rng, n, 1e-3), rng.standard_normal(n)
        C = rng.standard_normal((4, n))
        x = np.linalg.solve(H, r)
        cx = C @ x
        got = feasible_minimiser(H, r, C, cx - 0.1, cx + 0.1, 1e-3)
        assert got is not None
        np.testing.assert_allclose(H @ got, r, rtol=0, atol=1e-10)  # stationarity, no multiplier


def test_feasible_minimiser_declines_violated_rows_nan_and_ill_conditioning() -> None:
    rng = np.random.default_rng(2)
    H, r = _spd(rng, 5, 1e-3), rng.standard_normal(5)
    x = np.linalg.solve(H, r)
    C = np.eye(5)
    # one row violated by a hair (lower side, then upper side): not taken
    lo, up = x - 1.0, x + 1.0
    lo[2] = x[2] + 1e-12
    assert feasible_minimiser(H, r, C, lo, up, 1e-3) is None
    lo[2], up[4] = x[2] - 1.0, x[4] - 1e-12
    assert feasible_minimiser(H, r, C, lo, up, 1e-3) is None
    # a bound exactly at the minimiser still holds (<=)
    up[4] = np.inf
    assert feasible_minimiser(H, r, C, lo, up, 1e-3) is not None
    # NaN in the data: never taken
    rn = r.copy()
    rn[0] = np.nan
    assert feasible_minimiser(H, rn, C, lo, up, 1e-3) is None
    Hn = H.copy()
    Hn[1, 1] = np.nan
    assert feasible_minimiser(Hn, r, C, lo, up, 1e-3) is None
    # tr H beyond MAX_CONDITION * d: left to the back-end
    assert feasible_minimiser(H, r, C, lo, up, float(np.trace(H)) / MAX_CONDITION / 2) is None
    # not positive definite: factorisation fails, left to the back-end
    assert feasible_minimiser(-H, r, C, lo, up, 1e-3) is None
    # no rows at all
    assert feasible_minimiser(H, r, np.zeros((0, 5)), np.zeros(0), np.zeros(0), 1e-3) is not None


def _random_stack(rng: np.random.Generator, n: int, tight: bool) -> list[Term]:
    """1-3 levels of objectives, a joint box, general rows: loose (inactive) or tight."""
    levels = int(rng.integers(1, 4))
    terms: list[Term] = []
    for k in range(levels):
        m = int(rng.integers(1, 5))
        terms.append(Objective(f"task{k}", rng.standard_normal((m, n)), rng.standard_normal(m),
                               float(rng.uniform(0.5, 2.0)), k))
    v = 0.3 if tight else 1e3
    terms.append(JointBounds("limits", -v * np.ones(n), v * np.ones(n), v * np.ones(n)))
    rows = int(rng.integers(0, 4))
    if rows:
        lim = 0.2 if tight else 1e3
        terms.append(Constraint("rows", rng.standard_normal((rows, n)), -lim * np.ones(rows),
                                np.full(rows, np.inf), priority=int(rng.integers(0, levels))))
    return terms


@pytest.mark.parametrize(("backend", "tight"),
                         [("quadprog", False), ("quadprog", True), ("proxsuite", False)])
def test_shortcut_and_full_exact_solve_agree_on_random_stacks(backend: str, tight: bool) -> None:
    """Random stacks, constraints inactive (shortcut taken) and active (falls through), against
    the exact active-set back-end with the shortcut off. (With rows active, proxsuite's own
    answer differs from an exact solver's by its tolerance, shortcut or not: not compared.)"""
    rng = np.random.default_rng(11 if tight else 12)
    n = 7
    fast = QPSolver(n, 0.05, backend=backend)
    exact = QPSolver(n, 0.05, backend="quadprog", shortcut=False)
    for _ in range(60):
        terms = _random_stack(rng, n, tight)
        a, b = fast.solve(terms), exact.solve(terms)
        assert a.status == b.status, (a.info, b.info)
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9)
    assert exact.shortcuts == 0
    if tight:  # most cycles have an active row: the back-end runs
        assert 0 < fast.shortcuts < 60
    else:  # nothing binds: every QP of every level is the shortcut's
        assert fast.shortcuts >= 60


def test_shortcut_taken_with_inactive_rows_matches_to_1e_9() -> None:
    """Where the shortcut answers, it equals the exact active-set solution to 1e-9."""
    rng = np.random.default_rng(5)
    n = 7
    for _ in range(40):
        terms = _random_stack(rng, n, tight=True)
        fast = QPSolver(n, 0.05)
        exact = QPSolver(n, 0.05, backend="quadprog", shortcut=False)
        a, b = fast.solve(terms), exact.solve(terms)
        if fast.shortcuts and a.info is not None and a.info["levels"] == 1:
            np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9)


# ------------------------------------------------------------ the active-set shortcut
def _kkt_by_enumeration(H: np.ndarray, r: np.ndarray, C: np.ndarray, lo: np.ndarray,
                        up: np.ndarray) -> np.ndarray:
    """The QP's solution by brute force: every assignment of each row to free / lower /
    upper, the full KKT system [[H, C_Wᵀ], [C_W, 0]] solved directly, the one that meets
    every condition kept (an independent derivation of the closed form)."""
    import itertools

    n, m = H.shape[0], C.shape[0]
    for sides in itertools.product((0, -1, 1), repeat=m):
        rows = [i for i in range(m) if sides[i]]
        CW = C[rows]
        b = np.array([lo[i] if sides[i] < 0 else up[i] for i in rows])
        K = np.block([[H, CW.T], [CW, np.zeros((len(rows), len(rows)))]])
        try:
            sol = np.linalg.solve(K, np.concatenate([r, b]))
        except np.linalg.LinAlgError:
            continue
        x, lam = sol[:n], sol[n:]
        cx = C @ x
        if np.any(cx < lo - 1e-10) or np.any(cx > up + 1e-10):
            continue
        if any((lam[k] < -1e-10) if sides[i] > 0 else (lam[k] > 1e-10)
               for k, i in enumerate(rows)):
            continue
        return x
    raise AssertionError("no KKT point: the QP is infeasible")


def _slab_qp(rng: np.random.Generator, max_rows: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                        ActiveSet | None]:
    """A random QP with 1..max_rows − 1 slab rows around a point near the unconstrained
    minimiser (so never empty), some of them cutting the minimiser off: (H, r, C, lo, up,
    its brute-force solution x, the rows binding at x or None)."""
    n, m = int(rng.integers(2, 8)), int(rng.integers(1, max_rows))
    H, r = _spd(rng, n, 1e-2), rng.standard_normal(n)
    C = rng.standard_normal((m, n))
    free = np.linalg.solve(H, r)
    cx = C @ (free + rng.normal(scale=0.5, size=n))
    lo, up = cx - rng.uniform(0.0, 0.5, m), cx + rng.uniform(0.0, 0.5, m)
    x = _kkt_by_enumeration(H, r, C, lo, up)
    return H, r, C, lo, up, x, guess_active_set(C, x, lo, up)


def _wrong_guesses(right: ActiveSet, m: int) -> dict[str, ActiveSet]:
    """Wrong guesses near the binding rows ``right``: every row held at its other side,
    one binding row let go (when there are two or more), one inactive row held too (when
    there is one: its multiplier comes out of the wrong sign, or zero on its bound)."""
    out = {"flipped": ActiveSet(right.rows, ~right.upper, right.free_sign, m)}
    if right.rows.shape[0] > 1:
        out["fewer"] = ActiveSet(right.rows[1:], right.upper[1:], right.free_sign[1:], m)
    others = np.setdiff1d(np.arange(m), right.rows)
    if others.shape[0]:
        extra = np.sort(np.r_[right.rows, others[:1]])
        out["more"] = ActiveSet(extra, np.isin(extra, right.rows[right.upper]),
                                np.zeros(extra.shape[0], dtype=bool), m)
    return out


def test_active_set_minimiser_equals_brute_force_and_declines_wrong_guesses() -> None:
    rng = np.random.default_rng(21)
    taken = declined = 0
    for _ in range(80):
        H, r, C, lo, up, x, right = _slab_qp(rng, 5)
        if right is None:  # nothing binds: the plain shortcut's case
            assert feasible_minimiser(H, r, C, lo, up, 1e-2) is not None
            continue
        got = active_set_minimiser(H, r, C, lo, up, 1e-2, right)
        assert got is not None
        np.testing.assert_allclose(got, x, rtol=0, atol=1e-9)
        taken += 1
        # a wrong guess never gives a wrong x
        for name, wrong in _wrong_guesses(right, C.shape[0]).items():
            bad = active_set_minimiser(H, r, C, lo, up, 1e-2, wrong)
            assert bad is None or np.allclose(bad, x, rtol=0, atol=1e-9)
            if name == "more":
                declined += bad is None
    assert taken > 30 and declined > 10  # the wrong guesses were really evaluated


def test_refined_guesses_equal_brute_force_and_repair_wrong_guesses() -> None:
    """shortcut(): from no guess, a guess missing a binding row, one holding a row that
    lets go, or every side flipped, each answer (guess, unconstrained or refined) is the
    brute-force KKT solution; the refinement turns most wrong guesses into answers; the
    W it hands back is the binding set."""
    rng = np.random.default_rng(31)
    answered = refined = 0
    for _ in range(120):
        H, r, C, lo, up, x, right = _slab_qp(rng, 6)
        guesses: list[ActiveSet | None] = [None]
        if right is not None:
            guesses += _wrong_guesses(right, C.shape[0]).values()
        for guess in guesses:
            got, held = shortcut(H, r, C, lo, up, 1e-2, guess)
            plain, _ = shortcut(H, r, C, lo, up, 1e-2, guess, refine=0)
            if got is None:
                continue
            answered += 1
            np.testing.assert_allclose(got, x, rtol=0, atol=1e-9)
            if plain is None:  # only the refinement answered
                refined += 1
                assert held is not None and held is not guess
                assert right is not None
                assert set(held.rows.tolist()) <= set(right.rows.tolist())
    assert answered > 200 and refined > 150  # the refinement really ran and answered


def test_active_set_minimiser_declines_nan_and_dependent_rows() -> None:
    rng = np.random.default_rng(22)
    H, r = _spd(rng, 4, 1e-2), rng.standard_normal(4)
    C = rng.standard_normal((2, 4))
    C[1] = C[0]  # the same row twice, both held: the Schur complement is singular
    x0 = np.linalg.solve(H, r)
    lo, up = C @ x0 + 0.5, np.full(2, np.inf)  # both rows cut the minimiser off
    guess = ActiveSet(np.array([0, 1]), np.array([False, False]), np.array([False, False]), 2)
    assert active_set_minimiser(H, r, C, lo, up, 1e-2, guess) is None
    rn = r.copy()
    rn[0] = np.nan
    one = ActiveSet(np.array([0]), np.array([False]), np.array([False]), 1)
    assert active_set_minimiser(H, rn, C[:1], lo[:1], up[:1], 1e-2, one) is None


def test_binding_rows_of_a_slowly_moving_problem_are_answered_by_the_guess() -> None:
    """A control loop whose rows keep binding (a target beyond a joint box and a general
    row), on the one-level path: after a back-end solve, the last cycle's binding rows
    answer most cycles, equal to the exact solver's solution to 1e-9 (the cycles proxsuite
    itself solves differ by its tolerance)."""
    rng = np.random.default_rng(23)
    n = 7
    J = rng.standard_normal((6, n))
    row = rng.standard_normal((1, n))
    fast = QPSolver(n, 0.05)
    exact = QPSolver(n, 0.05, backend="quadprog", shortcut=False)
    for k in range(60):
        xdot = 3.0 * np.sin(0.05 * k + np.arange(6))  # far beyond what the box allows
        terms: list[Term] = [
            Objective("pose", J, xdot, 1.0, 0),
            JointBounds("limits", -0.4 * np.ones(n), 0.4 * np.ones(n), 0.4 * np.ones(n)),
            Constraint("row", row, np.array([-0.1]), np.array([0.1])),
        ]
        before = fast.active_set_shortcuts
        a, b = fast.solve(terms), exact.solve(terms)
        assert a.status == b.status == "ok"
        guessed = fast.active_set_shortcuts > before
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9 if guessed else 1e-5)
    assert fast.active_set_shortcuts > 30


def test_binding_rows_of_each_cascade_level_are_answered_by_the_guess() -> None:
    """The same for a two-level cascade (a pose, then a posture below it; a joint box and
    a general row binding): every level tries its own last binding rows first."""
    rng = np.random.default_rng(24)
    n = 7
    J = rng.standard_normal((3, n))
    row = rng.standard_normal((1, n))
    fast = QPSolver(n, 0.05)
    exact = QPSolver(n, 0.05, backend="quadprog", shortcut=False)
    for k in range(60):
        terms: list[Term] = [
            Objective("pose", J, 2.0 * np.sin(0.05 * k + np.arange(3)), 1.0, 0),
            Objective("posture", np.eye(n), 3.0 * np.cos(0.03 * k + np.arange(n)), 1.0, 1),
            JointBounds("limits", -0.4 * np.ones(n), 0.4 * np.ones(n), 0.4 * np.ones(n)),
            Constraint("row", row, np.array([-0.1]), np.array([0.1])),
        ]
        before = fast.active_set_shortcuts
        a, b = fast.solve(terms), exact.solve(terms)
        assert a.status == b.status == "ok", (a.info, b.info)
        guessed = fast.active_set_shortcuts - before
        # both levels answered by their guesses: exact; otherwise proxsuite's tolerance
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9 if guessed == 2 else 1e-5)
    assert fast.active_set_shortcuts > 40


@pytest.mark.parametrize("made", ["arrays", "codes"])
@pytest.mark.parametrize("first", ["sign", "flat", "slack", "row_list", "sign_list", "zeros",
                                   "rows", "upper", "free_sign"])
def test_active_set_fields_made_on_first_read_are_their_definitions(first: str, made: str
                                                                    ) -> None:
    """Whichever derived field is read first, all are (class docstring): sign +1 upper, −1
    lower, 0 free; flat the index in [lo; up]; slack 1e-9 on held rows only; their lists;
    and a W made of its codes 4·row + 2·upper + free has the rows and sides they say."""
    rows, upper = np.array([0, 3, 4]), np.array([True, False, True])
    free = np.array([False, False, True])
    if made == "arrays":
        w = ActiveSet(rows, upper, free, 6)
        assert w.codes is None
    else:
        codes = np.array([0 * 4 + 2, 3 * 4, 4 * 4 + 2 + 1], dtype=np.int64)
        w = ActiveSet.of_codes(codes, 6)
        assert w.codes is codes
    assert w.m == 6 and w.eye_t is None
    getattr(w, first)
    np.testing.assert_array_equal(w.rows, rows)
    np.testing.assert_array_equal(w.upper, upper)
    np.testing.assert_array_equal(w.free_sign, free)
    np.testing.assert_array_equal(w.sign, [1.0, -1.0, 0.0])
    np.testing.assert_array_equal(w.flat, [6, 3, 10])
    np.testing.assert_array_equal(w.slack, [1e-9, 0.0, 0.0, 1e-9, 1e-9, 0.0])
    assert w.row_list == [0, 3, 4] and w.sign_list == [1.0, -1.0, 0.0]
    assert w.zeros == [0.0, 0.0, 0.0]
    assert not hasattr(w, "not_a_field")  # (AttributeError for any other name)
