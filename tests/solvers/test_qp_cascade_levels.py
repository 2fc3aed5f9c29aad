"""The multi-level cascade (taskqp/solvers/qp_cascade.py) against an independent solve.

The reference here shares no code with the cascade: each level is solved in q̇
itself (no null-space basis), its locks ``A_j q̇ = A_j q̇*`` given as equality
rows (an orthonormal basis of their row space), every hard row of the levels
so far as inequalities, by brute force over active sets: for each choice of
rows held at a bound, the KKT system is solved and the candidate kept when it
is primal feasible with multipliers of the right sign (a strictly convex QP has
one KKT point). Stacks are random, with active and inactive rows, levels whose
rows depend on the levels above (rank-deficient locks), duplicate rows, and
levels left with no freedom.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from taskqp.solvers.qp import QPSolver
from taskqp.solvers.qp_shortcut import active_set_minimiser, guess_active_set, lifted_minimiser
from taskqp.terms import Constraint, JointBounds, Objective, Term

TIGHT = {"eps_abs": 1e-12, "max_iter": 1000}


# ------------------------------------------------------------------ reference
def _kkt_qp(H: np.ndarray, f: np.ndarray, E: np.ndarray, e: np.ndarray, G: np.ndarray,
            lo: np.ndarray, up: np.ndarray) -> np.ndarray:
    """argmin ½xᵀHx + fᵀx s.t. E x = e, lo <= G x <= up, by enumerating active sets."""
    n = H.shape[0]
    rows = [i for i in range(G.shape[0]) if np.isfinite(lo[i]) or np.isfinite(up[i])]
    sides = []  # per row: inactive (0), held at lower (-1), at upper (+1)
    for i in rows:
        s = [0]
        if np.isfinite(lo[i]):
            s.append(-1)
        if np.isfinite(up[i]) and up[i] != lo[i]:
            s.append(1)
        sides.append(s)
    for choice in itertools.product(*sides):
        held = [(i, c) for i, c in zip(rows, choice, strict=True) if c]
        if E.shape[0] + len(held) > n:
            continue
        W = np.array([G[i] for i, _ in held]).reshape(len(held), n)
        b = np.array([lo[i] if c < 0 else up[i] for i, c in held])
        Eq = np.vstack([E, W])
        k = Eq.shape[0]
        K = np.block([[H, Eq.T], [Eq, np.zeros((k, k))]])
        if k and np.linalg.matrix_rank(Eq, tol=1e-9) < k:  # dependent rows: another choice
            continue
        sol = np.linalg.solve(K, np.concatenate([-f, e, b]))
        x, lam = sol[:n], sol[n + E.shape[0]:]
        gx = G @ x
        if np.any(gx < lo - 1e-9) or np.any(gx > up + 1e-9):
            continue
        # H x + f + Eqᵀ ν = 0: a row held at its upper bound has ν >= 0, at its lower ν <= 0
        sign = np.array([c for _, c in held], dtype=float)
        if np.any(lam * sign < -1e-9):
            continue
        return x
    raise AssertionError("no KKT point found (the level is infeasible)")


def lexicographic(terms: list[Term], n: int, d: float) -> np.ndarray:
    """Strict priorities solved level by level in q̇ (module docstring)."""
    objs = [t for t in terms if isinstance(t, Objective)]
    cons = [t for t in terms if isinstance(t, Constraint)]
    boxes = [t for t in terms if isinstance(t, JointBounds)]
    prios = sorted({t.priority for t in objs})
    if cons and max(t.priority for t in cons) > prios[-1]:
        prios.append(max(t.priority for t in cons))  # trailing constraints: damping only
    q = np.zeros(n)
    locks = np.zeros((0, n))
    for p in prios:
        level = [t for t in objs if t.priority == p]
        A = np.vstack([np.sqrt(t.weight) * t.J for t in level]) if level else np.zeros((0, n))
        b = np.concatenate([np.sqrt(t.weight) * t.xdot for t in level]) if level else np.zeros(0)
        H = A.T @ A + d * np.eye(n)
        f = -A.T @ b
        # the locks as an orthonormal basis of their row space (independent equalities)
        if locks.shape[0]:
            _, S, Vt = np.linalg.svd(locks, full_matrices=False)
            E = Vt[: int(np.count_nonzero(1e-9 * S[0] < S))]
        else:
            E = np.zeros((0, n))
        G = [np.eye(n) for _ in boxes] + [t.C for t in cons if t.priority <= p]
        lo = [t.lower for t in boxes] + [t.lower for t in cons if t.priority <= p]
        up = [t.upper for t in boxes] + [t.upper for t in cons if t.priority <= p]
        Gm = np.vstack(G) if G else np.zeros((0, n))
        lom = np.concatenate(lo) if lo else np.zeros(0)
        upm = np.concatenate(up) if up else np.zeros(0)
        q = _kkt_qp(H, f, E, E @ q, Gm, lom, upm)
        locks = np.vstack([locks, A])
    return q


def test_reference_against_closed_forms() -> None:
    """The brute force itself: one level without rows is Eq. 3.5; a box row it holds."""
    rng = np.random.default_rng(0)
    J, x = rng.standard_normal((2, 4)), rng.standard_normal(2)
    dls = J.T @ np.linalg.solve(J @ J.T + 0.01 * np.eye(2), x)
    np.testing.assert_allclose(lexicographic([Objective("t", J, x)], 4, 0.01), dls, atol=1e-12)
    v = 0.5 * float(np.abs(dls).max())
    got = lexicographic([Objective("t", J, x), JointBounds("b", -v * np.ones(4), v * np.ones(4))],
                        4, 0.01)
    assert np.all(np.abs(got) <= v + 1e-12) and np.isclose(np.abs(got).max(), v)


# ------------------------------------------------------------------ stacks
def _stack(rng: np.random.Generator, n: int, tight: bool) -> list[Term]:
    """2-4 levels; some levels reuse rows of the one above (rank-deficient locks) or repeat
    a row; a joint box (tight: often active) and 0-2 general rows at random levels."""
    levels = int(rng.integers(2, 5))
    terms: list[Term] = []
    prev: np.ndarray | None = None
    for k in range(levels):
        m = int(rng.integers(1, 4))
        J = rng.standard_normal((m, n))
        kind = int(rng.integers(0, 3))
        if kind == 0 and prev is not None:  # a combination of the level above's rows
            J[0] = rng.standard_normal(prev.shape[0]) @ prev
        elif kind == 1 and m > 1:
            J[-1] = J[0]
        terms.append(Objective(f"task{k}", J, rng.standard_normal(m),
                               float(rng.uniform(0.5, 2.0)), 2 * k))
        prev = J
    v = 0.4 if tight else 50.0
    terms.append(JointBounds("limits", -v * np.ones(n), v * np.ones(n)))
    for j in range(int(rng.integers(0, 3))):
        p = max(0, 2 * int(rng.integers(0, levels)) - int(rng.integers(0, 2)))  # odd: merged
        terms.append(Constraint(f"rows{j}", rng.standard_normal((1, n)), np.array([-0.3]),
                                np.array([np.inf if rng.random() < 0.6 else 0.4]), priority=p))
    return terms


@pytest.mark.parametrize(("backend", "shortcut", "tight"), [
    ("quadprog", True, False), ("quadprog", True, True), ("quadprog", False, True),
    ("proxsuite", True, True), ("proxsuite", False, True),
])
def test_cascade_equals_an_independent_lexicographic_solve(backend: str, shortcut: bool,
                                                           tight: bool) -> None:
    rng = np.random.default_rng({False: 21, True: 22}[tight] + 10 * shortcut)
    n, lam = 4, 0.2
    opts = TIGHT if backend == "proxsuite" else {}
    solver = QPSolver(n, lam, backend, shortcut=shortcut, **opts)  # one solver: warm starts
    checked = 0
    for _ in range(25):
        terms = _stack(rng, n, tight)
        try:
            want = lexicographic(terms, n, lam**2)
        except AssertionError:  # a level infeasible: relaxation, tested below
            continue
        res = solver.solve(terms)
        assert res.status == "ok", res.info
        # 1e-8: a held row may sit 1e-9 from its bound (qp_shortcut), inherited rows are
        # widened by 1e-10 (qp_cascade)
        np.testing.assert_allclose(res.qdot, want, rtol=0, atol=1e-8)
        checked += 1
    assert checked >= 15
    if shortcut and not tight:  # the box never binds: most levels are the least-squares step
        assert solver.shortcuts >= checked


def test_level_with_no_freedom_left_only_checks_its_rows() -> None:
    """Level 0 takes every direction: level 1 cannot move q̇; its violated row is reported."""
    rng = np.random.default_rng(4)
    J0 = rng.standard_normal((4, 4))
    x0 = rng.standard_normal(4)
    terms: list[Term] = [Objective("full", J0, x0),
                         Objective("later", np.eye(4), np.ones(4), 1.0, 1)]
    s = QPSolver(4, 0.1, "quadprog")
    res = s.solve(terms)
    np.testing.assert_allclose(res.qdot, lexicographic(terms, 4, 0.01), atol=1e-12)
    row = J0[0] @ res.qdot
    bad = [*terms, Constraint("c", J0[:1], np.array([row + 1.0]), np.array([np.inf]), priority=1)]
    res = s.solve(bad)
    assert res.status == "fallback:relaxed" and "no freedom left" in str(res.info["fallback"])
    np.testing.assert_allclose(res.qdot, lexicographic(terms, 4, 0.01), atol=1e-12)


def test_infeasible_lower_level_is_relaxed_to_its_least_violation() -> None:
    """A row of level 1 that the level-0 locks make unreachable: the level above keeps its
    task value exactly, and the row is violated by no more than the least violation any
    q̇ meeting the locks and the box has (computed here by brute force over a grid of the
    one free direction), up to the relaxation tolerance."""
    rng = np.random.default_rng(6)
    n = 3
    J0 = rng.standard_normal((2, n))
    x0 = rng.standard_normal(2)
    z = np.linalg.svd(J0)[2][-1]  # the one direction level 0 leaves free
    c = rng.standard_normal(n)
    box = JointBounds("limits", -0.6 * np.ones(n), 0.6 * np.ones(n))
    terms: list[Term] = [Objective("t0", J0, x0), box,
                         Constraint("far", c[None, :], np.array([50.0]), np.array([np.inf]),
                                    priority=1),
                         Objective("t1", rng.standard_normal((1, n)), np.ones(1), 1.0, 1)]
    for backend in ("quadprog", "proxsuite"):
        s = QPSolver(n, 0.1, backend, **(TIGHT if backend == "proxsuite" else {}))
        res = s.solve(terms)
        assert res.status == "fallback:relaxed", res.info
        q0 = s.solve([terms[0], box]).qdot  # level 0 alone
        np.testing.assert_allclose(J0 @ res.qdot, J0 @ q0, atol=1e-8)
        ts = np.linspace(-3.0, 3.0, 600001)  # q̇ = q0 + t z within the box
        pts = q0[None, :] + ts[:, None] * z[None, :]
        ok = np.all(np.abs(pts) <= 0.6 + 1e-12, axis=1)
        least = float((50.0 - pts[ok] @ c).min())
        got = 50.0 - float(c @ res.qdot)
        assert least - 1e-6 <= got <= least + 1e-5


# An infinite entry meets the zeros of P = [Z −q̇*; 0 1] (and the cancellations of the
# products) as 0·inf or inf − inf, which numpy reports as "invalid value" RuntimeWarnings:
# the NaN that results is the probe that stops the cycle (qp_cascade's module docstring,
# "One product per level"). Which products warn depends on the BLAS kernel; NaN warns none.
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("shortcut", [True, False])
@pytest.mark.parametrize(("where", "value"), [("A", np.nan), ("b", np.nan), ("b", np.inf),
                                              ("A", np.inf)])
def test_nonfinite_lower_level_objective_stops_safely(shortcut: bool, where: str,
                                                      value: float) -> None:
    rng = np.random.default_rng(8)
    J1, x1 = rng.standard_normal((2, 5)), rng.standard_normal(2)
    if where == "A":
        J1[1, 3] = value
    else:
        x1[0] = value
    terms: list[Term] = [Objective("t0", rng.standard_normal((2, 5)), rng.standard_normal(2)),
                         Objective("t1", J1, x1, 1.0, 1),
                         JointBounds("limits", -np.ones(5), np.ones(5))]
    res = QPSolver(5, 0.1, shortcut=shortcut).solve(terms)
    assert res.status == "fallback:safe_stop" and "t1" in str(res.info["fallback"])
    assert np.all(np.isfinite(res.qdot))


def test_lifted_minimiser_is_the_null_space_least_squares_step() -> None:
    """q̇ = q̇* + Z z*, z* = (ZᵀAᵀAZ + dI)⁻¹ Zᵀ(Aᵀ(b − Aq̇*) − d q̇*), taken only when it
    meets every row; compared with the unconstrained step in q̇ under equality locks."""
    rng = np.random.default_rng(9)
    n, d = 6, 0.01
    for _ in range(20):
        L = rng.standard_normal((3, n))
        Z = np.linalg.svd(L)[2][3:].T
        q0 = rng.standard_normal(n)
        A, b = rng.standard_normal((2, n)), rng.standard_normal(2)
        H = Z.T @ A.T @ A @ Z + d * np.eye(3)
        r = Z.T @ (A.T @ (b - A @ q0) - d * q0)
        # the same step from the KKT system of min ½‖Aq − b‖² + ½d‖q‖² s.t. L q = L q0
        K = np.block([[A.T @ A + d * np.eye(n), L.T], [L, np.zeros((3, 3))]])
        want = np.linalg.solve(K, np.concatenate([A.T @ b, L @ q0]))[:n]
        C = rng.standard_normal((4, n))
        cq = C @ want
        got = lifted_minimiser(H, r, d, q0, Z, C, cq - 0.1, cq + 0.1)
        assert got is not None
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
        assert lifted_minimiser(H, r, d, q0, Z, C, cq - 0.1, cq - 1e-3) is None  # a row cut
        assert lifted_minimiser(H, r, d, q0, Z, None, want - 1.0, want + 1.0) is not None


@pytest.mark.parametrize("m", [6, 200])  # the loop over floats and the numpy path
def test_guess_active_set_marks_the_rows_within_tolerance_of_a_bound(m: int) -> None:
    rng = np.random.default_rng(m)
    x = rng.standard_normal(3)
    C = rng.standard_normal((m, 3))
    cx = C @ x
    kind = rng.integers(0, 4, m)  # 0 free, 1 at lower, 2 at upper, 3 equality row at cx
    lo = np.where(kind == 1, cx - 1e-7, cx - 1.0)
    up = np.where(kind == 2, cx + 1e-7, cx + 1.0)
    lo[kind == 3] = up[kind == 3] = cx[kind == 3]
    got = guess_active_set(C, x, lo, up)
    assert got is not None
    np.testing.assert_array_equal(got.rows, np.flatnonzero(kind > 0))
    np.testing.assert_array_equal(got.upper, kind[kind > 0] >= 2)
    np.testing.assert_array_equal(got.free_sign, kind[kind > 0] == 3)
    assert guess_active_set(C, x, cx - 1.0, cx + 1.0) is None


def test_held_step_on_identity_rows_equals_the_matrix_form() -> None:
    """The held-row step with C None (identity rows, selected without a product) gives the
    same x as with C = I, and it is the KKT point (held rows at their bounds)."""
    rng = np.random.default_rng(10)
    taken = 0
    for _ in range(20):
        n = 6
        A = rng.standard_normal((n + 2, n))
        H, r = A.T @ A + 0.01 * np.eye(n), 3.0 * rng.standard_normal(n)
        x = np.linalg.solve(H, r)
        lo, up = -np.ones(n), np.ones(n)
        W = np.flatnonzero(np.abs(x) > 1.0)
        if not W.size:
            continue
        guess = guess_active_set(None, np.clip(x, -1.0, 1.0), lo, up)
        assert guess is not None
        a = active_set_minimiser(H, r, None, lo, up, 0.01, guess)
        b = active_set_minimiser(H, r, np.eye(n), lo, up, 0.01, guess)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            np.testing.assert_array_equal(a, b)
            np.testing.assert_allclose(np.abs(a[W]), 1.0, atol=1e-9)
            taken += 1
    assert taken >= 5


@pytest.mark.parametrize("dependent", [True, False])
def test_one_direction_left_is_locked_only_by_a_level_that_moves_it(dependent: bool) -> None:
    """3 joints, 2 rows at level 0: one direction left. A level-1 row in level 0's row space
    cannot use it and must leave it to level 2 (the exact rank of a rounding-size column is
    0); an independent row takes it."""
    rng = np.random.default_rng(12)
    J0 = rng.standard_normal((2, 3))
    J1 = (rng.standard_normal(2) @ J0)[None, :] if dependent else rng.standard_normal((1, 3))
    terms: list[Term] = [Objective("t0", J0, rng.standard_normal(2)),
                         Objective("t1", J1, rng.standard_normal(1), 1.0, 1),
                         Objective("t2", rng.standard_normal((1, 3)), np.ones(1), 1.0, 2)]
    want = lexicographic(terms, 3, 0.01)
    for shortcut in (True, False):
        got = QPSolver(3, 0.1, "quadprog", shortcut=shortcut).solve(terms)
        assert got.status == "ok"
        np.testing.assert_allclose(got.qdot, want, rtol=0, atol=1e-9)
    # level 2 moved q̇ only when level 1 left it the direction
    two = lexicographic(terms[:2], 3, 0.01)
    assert (float(np.abs(want - two).max()) > 1e-3) == dependent
