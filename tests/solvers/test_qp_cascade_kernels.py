"""The compiled cascade (qp_kernels.cascade_shortcut) against its numpy twin (Cascade.run).

* closed loops over random two- and three-level stacks whose rows bind on and off (joint
  box, rows at level 0 and at level 1): a solver on the kernel and one forced onto the
  numpy path (``Cascade._kern = None``) agree to 1e-9 with the same statuses, info and
  shortcut counts, the kernel answering most cycles by every route (the lifted step, the
  unconstrained minimiser, held and refined rows) and leaving the rest to the numpy path;
* the kernel's answer equals an independent lexicographic solve (the one of
  ``test_qp_cascade_levels.py``), and the locks hold;
* a singular value at the rank threshold (one column left, and the SVD) is a tie the kernel
  leaves to the numpy path; just above it, the kernel locks it as numpy does;
* where the kernel answers, q̇ is the exact active-set back-end's with the shortcuts off
  (quadprog) to 1e-9, rows inactive, held or refined;
* NaN in a lower level, crossed bounds, an infeasible level (relaxed, then sticky): the
  kernel declines (or is not asked) and the statuses and info are the numpy path's;
* a level below the first that the shortcuts decline: the numpy pass resumes there, with
  the locks above it the full numpy pass's bit for bit.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import require_kernels

from taskqp.solvers import qp_cascade, qp_kernels
from taskqp.solvers.qp import QPSolver
from taskqp.terms import Constraint, JointBounds, Objective, Term

require_kernels()


@pytest.fixture(scope="module", autouse=True)
def kern() -> qp_kernels.QPKernels:
    made = qp_kernels.kernels()  # (require_kernels: numba is here and switched on)
    assert made is not None  # numba is here: the kernel must build
    return made


class _Counting:
    """The compiled kernels, with the cascade kernel's answers and routes recorded."""

    def __init__(self, kern: qp_kernels.QPKernels, solver: QPSolver) -> None:
        self.kern, self.solver = kern, solver
        self.single_shortcut = kern.single_shortcut
        self.status: list[int] = []
        self.routes: set[tuple[int, int]] = set()  # (level, route) of the cycles it answered

    def cascade_shortcut(self, f: Any, g: Any, iw: Any) -> int:
        s = int(self.kern.cascade_shortcut(f, g, iw))
        self.status.append(s)
        if s == qp_kernels.CASCADE_DONE:
            for k, route in enumerate(qp_kernels.cascade_levels(iw)[:, 7].tolist()):
                self.routes.add((k, route))
        return s


def _pair(kern: qp_kernels.QPKernels, n: int, **kw: Any) -> tuple[QPSolver, QPSolver, _Counting]:
    fast, slow = QPSolver(n, **kw), QPSolver(n, **kw)
    assert fast._cascade._kern is not None
    counting = _Counting(kern, fast)
    fast._cascade._kern = counting  # type: ignore[assignment]
    slow._cascade._kern = None
    return fast, slow, counting


def _same(a: Any, b: Any, fast: QPSolver, slow: QPSolver, k: int, atol: float = 1e-9) -> None:
    """The same status, info (but the time, and the back-end's iterations: proxsuite's
    count depends on where its inputs lie in memory, which no route decides), shortcut
    counts, and q̇ to ``atol``."""
    assert a.status == b.status, k
    ia, ib = dict(a.info or {}), dict(b.info or {})
    for key in ("solve_us", "iterations"):
        ia.pop(key), ib.pop(key)
    assert ia == ib, (k, ia, ib)
    np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=atol)
    assert (fast.shortcuts, fast.active_set_shortcuts) == \
        (slow.shortcuts, slow.active_set_shortcuts), k


def _levels_terms(k: int, mats: list[np.ndarray], n: int, three: bool) -> list[Term]:
    """A stack whose rows bind on and off: a task at level 0 (3 rows when ``three``, else
    6), a 2-row task at level 1 (``three``), a posture at the last level, the joint box,
    two general rows at level 0 and one at level 1."""
    J0, J1, R0, R1 = mats
    calm = k < 60  # nothing binds at first: the lower levels' lifted steps
    amp = 0.05 if calm else 0.45 + 0.35 * np.sin(0.02 * k)
    box = 3.0 if calm else 0.9 + 0.6 * np.cos(0.013 * k)
    r0 = J0.shape[0] if three else 6
    terms: list[Term] = [
        Objective("task0", J0[:r0], amp * np.sin(0.21 * k + np.arange(r0)), 1.0, 0),
        Objective("posture", np.eye(n), 8 * amp * np.cos(0.05 * k + np.arange(n)), 0.1,
                  2 if three else 1),
        JointBounds("limits", -box * np.ones(n), box * np.ones(n), box * np.ones(n)),
        Constraint("rows0", R0, -0.3 * np.ones(2), 0.3 * np.ones(2), priority=0),
    ]
    if three:  # (below a 6-row task, one direction is too little for rows of their own)
        terms.append(Objective("task1", J1, 2 * amp * np.cos(0.17 * k + np.arange(2)), 1.0, 1))
        terms.append(Constraint("rows1", R1, np.array([-0.5]), np.array([0.5]), priority=1))
    return terms


@pytest.mark.parametrize("three", [False, True])
def test_closed_loop_cascade_kernel_equals_numpy_path(kern: qp_kernels.QPKernels,
                                                      three: bool) -> None:
    rng = np.random.default_rng(91 + three)
    n = 7
    mats = [rng.standard_normal((3 if three else 6, n)), rng.standard_normal((2, n)),
            rng.standard_normal((2, n)), rng.standard_normal((1, n))]
    fast, slow, counting = _pair(kern, n, damping=0.05)
    for k in range(400):
        terms = _levels_terms(k, mats, n, three)
        before = len(counting.status)
        a, b = fast.solve(terms), slow.solve(terms)
        answered = counting.status[before:] == [qp_kernels.CASCADE_DONE]
        # (else both ran the numpy path, whose back-end solves to eps_abs = 1e-7 with last
        # bits that depend on where its inputs lie in memory)
        _same(a, b, fast, slow, k, 1e-9 if answered else 1e-6)
    done = counting.status.count(qp_kernels.CASCADE_DONE)
    assert done >= 180, counting.status  # the kernel answers most cycles ...
    assert done < len(counting.status)  # ... and leaves some to the numpy path
    assert fast.shortcuts < 2 * 400 + 400 * three  # (the back-end ran)
    routes = {route for _, route in counting.routes}
    assert {qp_kernels.ROUTE_FREE, qp_kernels.ROUTE_GUESS, qp_kernels.ROUTE_REFINED,
            qp_kernels.ROUTE_LIFTED} <= routes, counting.routes


def _lexicographic() -> Any:
    path = Path(__file__).with_name("test_qp_cascade_levels.py")
    spec = importlib.util.spec_from_file_location("_levels_reference", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.lexicographic


def test_cascade_kernel_equals_an_independent_lexicographic_solve(
        kern: qp_kernels.QPKernels) -> None:
    lexicographic = _lexicographic()
    rng = np.random.default_rng(93)
    n, lam = 7, 0.1
    fast, _, counting = _pair(kern, n, damping=lam)
    J0, J1 = rng.standard_normal((3, n)), rng.standard_normal((2, n))
    checked = 0
    for _ in range(80):
        v = 0.3 + 0.5 * rng.random()
        terms: list[Term] = [
            Objective("task0", J0, 0.3 * rng.standard_normal(3), 1.0, 0),
            Objective("task1", J1, 0.3 * rng.standard_normal(2), 1.0, 1),
            Objective("posture", np.eye(n), 0.3 * rng.standard_normal(n), 0.1, 2),
            JointBounds("limits", -v * np.ones(n), v * np.ones(n)),
        ]
        res = fast.solve(terms)
        assert res.status == "ok"
        if counting.status[-1] != qp_kernels.CASCADE_DONE:
            continue
        want = lexicographic(terms, n, lam**2)
        np.testing.assert_allclose(res.qdot, want, rtol=0, atol=1e-8)
        # the locks: level 0's task velocity is level 0's own answer's
        alone = lexicographic(terms[:1] + terms[3:], n, lam**2)
        np.testing.assert_allclose(J0 @ res.qdot, J0 @ alone, rtol=0, atol=1e-8)
        checked += 1
    assert checked >= 30, counting.status


@pytest.mark.parametrize("one_left", [True, False])
def test_singular_value_at_the_rank_threshold_is_left_to_numpy(kern: qp_kernels.QPKernels,
                                                               one_left: bool) -> None:
    """Level 0 takes e_1..e_6 (one direction left) or e_1..e_5 (two); level 1's row
    ``e_1 + s e_7`` moves what is left by σ = s against the threshold rank_tol · ‖row‖
    = 1e-9 (rank_tol 1e-9): s = 1e-9 is the tie, s = 1e-6 clearly a rank (with one
    direction left it takes the last: level 2 is only checked, by the numpy path), s =
    1e-12 clearly none."""
    n = 7
    r0 = 6 if one_left else 5
    taken = qp_kernels.CASCADE_NO_FREEDOM if one_left else qp_kernels.CASCADE_DONE
    for s, want in ((1e-9, qp_kernels.CASCADE_TIE), (1e-6, taken),
                    (1e-12, qp_kernels.CASCADE_DONE)):
        fast, slow, counting = _pair(kern, n, damping=0.01)
        row = np.zeros((1, n))
        row[0, 0], row[0, 6] = 1.0, s
        for k in range(3):
            terms: list[Term] = [
                Objective("task0", np.eye(n)[:r0], 0.1 * np.ones(r0), 1.0, 0),
                Objective("task1", row, np.array([0.2]), 1.0, 1),
                Objective("posture", np.eye(n), 0.05 * np.arange(n), 0.1, 2),
            ]
            a, b = fast.solve(terms), slow.solve(terms)
            _same(a, b, fast, slow, k)
            if want == qp_kernels.CASCADE_TIE:
                assert np.array_equal(a.qdot, b.qdot)  # the numpy path's own answer
        assert counting.status[-1] == want, counting.status


def test_fallbacks_are_the_numpy_paths(kern: qp_kernels.QPKernels) -> None:
    rng = np.random.default_rng(94)
    n = 7
    J0, J1 = rng.standard_normal((3, n)), rng.standard_normal((2, n))
    R1 = rng.standard_normal((1, n))
    fast, slow, counting = _pair(kern, n, damping=0.05)

    def stack(k: int) -> list[Term]:
        x1 = 0.3 * np.ones(2)
        lo1, up1 = np.array([-0.2]), np.array([0.2])
        if k == 3:
            x1 = np.array([np.nan, 0.1])  # NaN in a lower level: safe stop
        if k == 5:
            lo1, up1 = np.array([0.3]), np.array([0.1])  # crossed rows of level 1
        if 7 <= k < 10:
            lo1 = up1 = np.array([50.0])  # beyond the joint box: relaxed, then sticky
        return [
            Objective("task0", J0, 0.2 * np.ones(3), 1.0, 0),
            Objective("task1", J1, x1, 1.0, 1),
            Objective("posture", np.eye(n), np.zeros(n), 0.1, 2),
            JointBounds("limits", -np.ones(n), np.ones(n)),
            Constraint("rows1", R1, lo1, up1, priority=1),
        ]

    statuses = []
    for k in range(13):
        before = len(counting.status)
        a, b = fast.solve(stack(k)), slow.solve(stack(k))
        _same(a, b, fast, slow, k)
        statuses.append(a.status)
        asked = counting.status[before:]
        if k in (3, 5):
            assert asked and asked[-1] != qp_kernels.CASCADE_DONE, (k, asked)
        if k in (8, 9):  # the level relaxed last cycle goes straight to the slack step
            assert not asked, (k, asked)
    assert statuses[3] == "fallback:safe_stop"
    assert statuses[7].startswith("fallback:") and "relaxed" in statuses[7]
    assert statuses[12] == "ok" and counting.status[-1] == qp_kernels.CASCADE_DONE


@pytest.mark.parametrize(("m", "nz"), [(1, 2), (3, 4), (3, 7), (6, 7), (4, 4)])
def test_householder_complement_is_the_svds_null_space(kern: qp_kernels.QPKernels, m: int,
                                                       nz: int) -> None:
    """``_full_rank`` certifies a well-conditioned A Z and ``_complement`` gives an
    orthonormal basis of its null space (the span of dgesdd's last right singular
    vectors); a rank-deficient A Z, or one whose smallest singular value is near the
    threshold, is not certified (the SVD decides)."""
    rng = np.random.default_rng(95 + 7 * m + nz)
    AZ = rng.standard_normal((m, nz))
    W = AZ.T.copy()  # (overwritten by the Householder vectors)
    G = np.empty((m, m))
    assert qp_kernels._full_rank(W, 1e-9, 0.0, G)
    Q, beta = np.full((nz, nz - m), np.nan), np.empty(m)
    assert qp_kernels._complement(W, beta, Q)
    np.testing.assert_allclose(Q.T @ Q, np.eye(nz - m), rtol=0, atol=1e-14)
    np.testing.assert_allclose(AZ @ Q, 0.0, rtol=0, atol=1e-14)
    _, _, Vt = np.linalg.svd(AZ, full_matrices=True)
    N = Vt[m:].T  # the same space: the projectors agree
    np.testing.assert_allclose(Q @ Q.T, N @ N.T, rtol=0, atol=1e-13)
    if m >= 2:  # a dependent row, or one 1e-7 of the scale from dependence
        for eps in (0.0, 1e-7):
            low = AZ.copy()
            low[-1] = low[0] + eps * rng.standard_normal(nz)
            assert not qp_kernels._full_rank(np.ascontiguousarray(low.T), 1e-9, 0.0, G)
    # the floor ‖A‖_F/√m: a row of A Z far below A's scale is not certified either
    assert not qp_kernels._full_rank(np.ascontiguousarray(AZ.T), 1e-9, 1e6, G)


@pytest.mark.parametrize("three", [False, True])
def test_cascade_kernel_equals_the_full_exact_solve(kern: qp_kernels.QPKernels,
                                                    three: bool) -> None:
    """Where the kernel answers (rows inactive, held or refined), its q̇ is the exact
    active-set back-end's with the shortcuts off (quadprog, every level solved) to 1e-9."""
    rng = np.random.default_rng(96 + three)
    n = 7
    mats = [rng.standard_normal((3 if three else 6, n)), rng.standard_normal((2, n)),
            rng.standard_normal((2, n)), rng.standard_normal((1, n))]
    fast, _, counting = _pair(kern, n, damping=0.05)
    exact = QPSolver(n, 0.05, backend="quadprog", shortcut=False)
    held = compared = 0
    for k in range(300):
        terms = _levels_terms(k, mats, n, three)
        before = (len(counting.status), fast.active_set_shortcuts)
        a, b = fast.solve(terms), exact.solve(terms)
        assert a.status == b.status == "ok", (k, a.info, b.info)
        if counting.status[before[0]:] == [qp_kernels.CASCADE_DONE]:
            np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9)
            compared += 1
            held += fast.active_set_shortcuts > before[1]
    assert exact.shortcuts == 0
    assert compared >= 150 and held >= 20, (compared, held)


def test_long_chains_take_the_numpy_pass(kern: qp_kernels.QPKernels,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Beyond ``CASCADE_MAX_NV`` joints the multi-level cycle is numpy's (its BLAS products
    beat the kernel's loops there): the kernel is never called and q̇ is the numpy path's bit
    for bit; at the gate itself the kernel answers."""
    rng = np.random.default_rng(5)
    n = 9
    mats = [rng.standard_normal((6, n)), rng.standard_normal((2, n)),
            rng.standard_normal((2, n)), rng.standard_normal((1, n))]
    for gate, called in ((n - 1, False), (n, True)):
        monkeypatch.setattr(qp_cascade, "CASCADE_MAX_NV", gate)
        fast, slow, counting = _pair(kern, n, damping=0.05)
        for k in range(30):
            terms = _levels_terms(k, mats, n, False)
            a, b = fast.solve(terms), slow.solve(terms)
            if not called:
                np.testing.assert_array_equal(a.qdot, b.qdot)
                assert a.status == b.status
        assert bool(counting.status) is called
        if called:
            assert counting.status.count(qp_kernels.CASCADE_DONE) > 20


def test_a_kernel_that_keeps_declining_is_tried_less_and_less(kern: qp_kernels.QPKernels
                                                              ) -> None:
    """A scene the kernel declines every cycle (level 0 of full rank: no freedom left for the
    level below) pays for the kernel's try on a few cycles only (waits of 1, 3, 7, ... up to
    63 cycles), and q̇ is the numpy pass's bit for bit; on a stack it answers it is tried
    every cycle again."""
    rng = np.random.default_rng(8)
    n = 7
    J0, J1 = rng.standard_normal((n, n)), rng.standard_normal((2, n))
    fast, slow, counting = _pair(kern, n, damping=0.05)
    for k in range(300):
        terms: list[Term] = [
            Objective("full", J0, np.sin(0.1 * k + np.arange(n)), 1.0, 0),
            Objective("below", J1, np.cos(0.1 * k + np.arange(2)), 1.0, 1),
            JointBounds("limits", -5.0 * np.ones(n), 5.0 * np.ones(n), 5.0 * np.ones(n)),
        ]
        a, b = fast.solve(terms), slow.solve(terms)
        np.testing.assert_array_equal(a.qdot, b.qdot)
        assert a.status == b.status
    assert set(counting.status) <= {qp_kernels.CASCADE_NO_FREEDOM, qp_kernels.CASCADE_KEY}
    assert 3 <= len(counting.status) <= 12, counting.status  # not 300 tries
    # the same solver on a stack the kernel answers: once the wait is over, every cycle
    mats = [rng.standard_normal((6, n)), J1, rng.standard_normal((2, n)),
            rng.standard_normal((1, n))]
    for k in range(130):
        if k == 70:  # (more than the longest wait, 63 cycles)
            tried = len(counting.status)
        fast.solve(_levels_terms(k, mats, n, False))
    assert len(counting.status) - tried == 60
    assert qp_kernels.CASCADE_DONE in counting.status[tried:]


def test_a_decline_below_level_0_resumes_the_numpy_pass_there(
        kern: qp_kernels.QPKernels, monkeypatch: pytest.MonkeyPatch) -> None:
    """Level 1's own row binds on and off, level 0 is answered by its shortcuts: when the
    kernel declines level 1 the numpy pass starts at level 1 (level 0 is not solved again),
    with the kernel's q̇*₀ and the numpy pass's own lock, Z bit for bit the full numpy
    pass's; the statuses, info and shortcut counts are the numpy path's, q̇ equal to the
    back-end's tolerance (both ran it on level 1), or to 1e-9 where the kernel answered."""
    rng = np.random.default_rng(97)
    n = 7
    J0, J1, R1 = (rng.standard_normal((3, n)), rng.standard_normal((2, n)),
                  rng.standard_normal((1, n)))
    fast, slow, counting = _pair(kern, n, damping=0.05)
    seen: dict[int, list[tuple[int, np.ndarray | None]]] = {id(fast._cascade): [],
                                                            id(slow._cascade): []}
    solve_level = qp_cascade.Cascade._solve_level

    def spy(self: qp_cascade.Cascade, k: int, lev: Any, plan: Any, r: Any, *args: Any) -> bool:
        seen[id(self)].append((k, None if r.Z is None else r.Z.copy()))
        return bool(solve_level(self, k, lev, plan, r, *args))

    monkeypatch.setattr(qp_cascade.Cascade, "_solve_level", spy)
    resumed = 0
    for k in range(120):
        terms: list[Term] = [
            Objective("task0", J0, 0.2 * np.sin(0.05 * k + np.arange(3)), 1.0, 0),
            Objective("task1", J1, 0.6 * np.cos(0.9 * k + np.arange(2)), 1.0, 1),
            Objective("posture", np.eye(n), np.zeros(n), 0.1, 2),
            JointBounds("limits", -2.0 * np.ones(n), 2.0 * np.ones(n)),
            Constraint("rows1", R1, np.array([-0.1]), np.array([0.1]), priority=1),
        ]
        for s in seen.values():
            s.clear()
        before = len(counting.status)
        a, b = fast.solve(terms), slow.solve(terms)
        asked = counting.status[before:]
        answered = asked == [qp_kernels.CASCADE_DONE]
        _same(a, b, fast, slow, k, 1e-9 if answered else 1e-6)
        mine, theirs = seen[id(fast._cascade)], seen[id(slow._cascade)]
        if asked == [qp_kernels.CASCADE_LEVEL] and mine and mine[0][0] == 1:
            resumed += 1
            assert [lv for lv, _ in mine] == [lv for lv, _ in theirs][1:], k
            for (_, z_mine), (_, z_theirs) in zip(mine, theirs[1:], strict=True):
                assert z_mine is not None and z_theirs is not None
                np.testing.assert_array_equal(z_mine, z_theirs)
        elif answered:
            assert not mine, k  # (the kernel's answer: no numpy level)
    assert resumed >= 10, (resumed, counting.status)
    assert counting.status.count(qp_kernels.CASCADE_DONE) >= 10, counting.status
