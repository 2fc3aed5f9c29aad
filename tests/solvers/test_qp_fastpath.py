"""The one-level path's kept buffers and lazy info (qp_shortcut.kept_minimiser, qp_cascade.single,
terms.SolveResult) against the general code they stand in for, bit for bit.

* ``kept_minimiser`` (the trace from a kept diagonal view) against ``_minimiser``, on Gram
  buffers laid out as the plan's;
* the held step (``potrs``/``posv`` told to overwrite arrays of their own) against the same
  formulas with the wrappers' default copies;
* ``Cascade.single`` (box clip only when a box row is held, the info dict made when read)
  against ``Cascade.run`` on the same one-level stacks: unconstrained cycles, rows held
  at general rows only, rows held at the joint box, and back-end cycles all occur;
* ``SolveResult``'s lazy ``info``: made on first read from the values of the cycle.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
from scipy.linalg import lapack

from taskqp.solvers import qp_shortcut
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.qp_shortcut import (
    MAX_CONDITION,
    ActiveSet,
    factored_shortcut,
    guess_active_set,
    kept_minimiser,
    shortcut,
)
from taskqp.terms import Constraint, JointBounds, Objective, SolveResult, Term


def _gram(rng: np.random.Generator, n: int, m: int, d: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``M = [A b; √d I 0]ᵀ[A b; √d I 0]`` in an (n + 1)² buffer, as the plan holds it, and
    its views ``H = M[:n, :n]`` (= AᵀA + dI), ``r = M[:n, n]`` (= Aᵀb): both strided."""
    Jxd = np.zeros((m + n, n + 1))
    Jxd[:m] = rng.standard_normal((m, n + 1))
    Jxd[m:, :n] = np.sqrt(d) * np.eye(n)
    M = np.empty((n + 1, n + 1))
    Jxd.T.dot(Jxd, M)
    return M, M[:n, :n], M[:n, n]


def test_kept_minimiser_is_bit_identical_to_the_minimiser() -> None:
    rng = np.random.default_rng(41)
    for _ in range(200):
        n, m, d = int(rng.integers(1, 10)), int(rng.integers(1, 12)), 10.0 ** rng.uniform(-6, 0)
        M, H, r = _gram(rng, n, m, d)
        before = M.copy()
        ref = qp_shortcut._minimiser(H, r, d)
        got = kept_minimiser(H, H.diagonal(), r, d)
        assert ref is not None and got is not None
        assert np.array_equal(got[1], ref[1]) and got[2] == ref[2]
        up = np.triu_indices(n)  # the factor dposv writes (its lower part is left as given)
        assert np.array_equal(got[0][up], ref[0][up])
        assert np.array_equal(M, before)  # H and r untouched
        assert not np.shares_memory(got[1], M)  # x is its own


def test_kept_minimiser_declines_what_the_minimiser_declines() -> None:
    rng = np.random.default_rng(42)
    n, d = 6, 1e-3
    M, H, r = _gram(rng, n, 4, d)
    assert kept_minimiser(H, H.diagonal(), r, d) is not None
    # tr H beyond MAX_CONDITION · d
    small = float(np.trace(H)) / MAX_CONDITION / 2
    assert qp_shortcut._minimiser(H, r, small) is None
    assert kept_minimiser(H, H.diagonal(), r, small) is None
    # NaN in H (the trace), NaN in r (x), not positive definite (dposv's info)
    for bad in ("H", "r", "indefinite"):
        M2 = M.copy()
        H2, r2 = M2[:n, :n], M2[:n, n]
        if bad == "H":
            H2[2, 2] = np.nan
        elif bad == "r":
            r2[1] = np.nan
        else:
            H2[3, 3] = -5.0 - float(np.trace(H))  # the trace stays small, H is not PD
        assert qp_shortcut._minimiser(H2, r2, d) is None, bad
        assert kept_minimiser(H2, H2.diagonal(), r2, d) is None, bad


def _held_step_copies(c: np.ndarray, x0: np.ndarray, C: np.ndarray | None, lo: np.ndarray,
                      up: np.ndarray, guess: ActiveSet
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The held step with the LAPACK wrappers' default copies (qp_shortcut's formulas)."""
    rows = guess.rows
    if C is None:
        CWt = np.eye(x0.shape[0])[rows].T
        Y, info = lapack.dpotrs(c, CWt)
        S, cx0 = Y[rows], x0[rows]
    else:
        CW = C[rows]
        Y, info = lapack.dpotrs(c, CW.T)
        S, cx0 = CW @ Y, CW @ x0
    if info:
        return None
    b = np.concatenate((lo, up))[guess.flat]
    _, lam, info = lapack.dposv(S, cx0 - b)
    if info or not np.isfinite(lam).all():
        return None
    x = x0 - Y @ lam
    return x, lam, (x if C is None else C @ x), b


def test_held_step_is_bit_identical_to_the_copying_calls() -> None:
    rng = np.random.default_rng(43)
    steps = 0
    for _ in range(150):
        n, m = int(rng.integers(2, 8)), int(rng.integers(1, 6))
        _, H, r = _gram(rng, n, n + 2, 1e-2)
        found = qp_shortcut._minimiser(H, r, 1e-2)
        assert found is not None
        c, x0, _ = found
        identity = rng.uniform() < 0.3
        C = None if identity else rng.standard_normal((m, n))
        rows_all = n if identity else m
        cx = x0 if C is None else C @ x0
        lo, up = cx - rng.uniform(-0.3, 0.3, rows_all), cx + rng.uniform(-0.3, 0.3, rows_all)
        k = int(rng.integers(1, min(rows_all, n) + 1))
        rows = np.sort(rng.choice(rows_all, size=k, replace=False))
        guess = ActiveSet(rows, rng.uniform(size=k) < 0.5, np.zeros(k, dtype=bool), rows_all)
        got = qp_shortcut._held_step(c, x0, C, lo, up, guess)
        ref = _held_step_copies(c, x0, C, lo, up, guess)
        assert (got is None) == (ref is None)
        if got is None or ref is None:
            continue
        steps += 1
        for a, b in zip(got, ref, strict=True):
            assert np.array_equal(a, b)
    assert steps > 100


def test_factored_shortcut_is_the_shortcut() -> None:
    """shortcut() = _minimiser() then factored_shortcut(), on QPs with and without binding
    rows, with the right guess, no guess and a wrong one."""
    rng = np.random.default_rng(44)
    held_answers = 0
    for _ in range(120):
        n, m = int(rng.integers(2, 8)), int(rng.integers(1, 6))
        _, H, r = _gram(rng, n, n + 2, 1e-2)
        C = rng.standard_normal((m, n))
        free = np.linalg.solve(H, r)
        cx = C @ (free + rng.normal(scale=0.5, size=n))
        lo, up = cx - rng.uniform(0.0, 0.5, m), cx + rng.uniform(0.0, 0.5, m)
        z, _ = shortcut(H, r, C, lo, up, 1e-2)  # (refined from W = ∅ when rows bind)
        right = None if z is None else guess_active_set(C, z, lo, up)
        wrong = ActiveSet(np.array([0]), np.array([True]), np.array([False]), m)
        for guess in (None, right, wrong):
            ref = shortcut(H, r, C, lo, up, 1e-2, guess)
            found = qp_shortcut._minimiser(H, r, 1e-2)
            assert found is not None
            got = factored_shortcut(found[0], found[1], found[2], C, lo, up, guess)
            assert (got[0] is None) == (ref[0] is None)
            if got[0] is not None and ref[0] is not None:
                assert np.array_equal(got[0], ref[0])
                held_answers += got[1] is not None
            assert (got[1] is None) == (ref[1] is None)
            if got[1] is not None and ref[1] is not None:
                assert got[1].row_list == ref[1].row_list
    assert held_answers > 50


def _one_level_terms(k: int, J: np.ndarray, row: np.ndarray, n: int) -> list[Term]:
    """A slowly moving one-level stack whose rows bind on and off: a pose-like objective,
    a posture, a joint box and two general rows."""
    amp = 1.5 + 1.5 * np.sin(0.02 * k)  # from loose (nothing binds) to far beyond the box
    box = 1.0 + 0.8 * np.cos(0.013 * k)  # the box tightens and loosens
    return [
        Objective("pose", J, amp * np.sin(0.05 * k + np.arange(6)), 1.0, 0),
        Objective("posture", np.eye(n), 0.1 * np.cos(0.03 * k + np.arange(n)), 0.01, 0),
        JointBounds("limits", -box * np.ones(n), box * np.ones(n), box * np.ones(n)),
        Constraint("rows", row, np.array([-0.15, -0.3]), np.array([0.15, 0.3])),
    ]


def test_single_equals_run_bit_for_bit() -> None:
    """The one-level path against the cascade's general pass on the same stacks: q̇, status
    and info (but solve_us) equal bit for bit on every cycle a shortcut answers. (Each cycle starts
    from the same guesses: after an unconstrained answer the one-level path forgets its
    guess and the general pass keeps it, so their next routes could differ.)"""
    rng = np.random.default_rng(45)
    n = 7
    J, row = rng.standard_normal((6, n)), rng.standard_normal((2, n))
    fast, general = QPSolver(n, 0.05), QPSolver(n, 0.05)
    fast._cascade._kern = None  # the numpy path (the compiled kernel: test_qp_kernels.py)
    general._cascade._kern = None  # (and the general pass's: test_qp_cascade_kernels.py)
    kinds = {"free": 0, "held_rows": 0, "held_box": 0, "backend": 0}
    for k in range(400):
        terms = _one_level_terms(k, J, row, n)
        before = (fast.shortcuts, fast.active_set_shortcuts)
        if general.plan is None or not general.plan.fill(terms):
            general._replan(terms)
        plan = general.plan
        assert plan is not None and plan.single
        general.cycles += 1
        general._cascade.guesses.clear()
        general._cascade.guesses.update(fast._cascade.guesses)
        a = fast.solve(terms)
        b = general._cascade.run(plan, general._cascade.clock(), general._qp)
        plan.vacated.clear()
        assert a.status == b.status == "ok"
        ia, ib = dict(a.info or {}), dict(b.info or {})
        ia.pop("solve_us"), ib.pop("solve_us")
        assert ia == ib
        if fast.shortcuts == before[0]:
            # the same back-end call on the same data; proxsuite's last bits depend on where
            # its inputs lie in memory (vectorised loops), which no route decides
            np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-12)
            kinds["backend"] += 1
            continue
        assert np.array_equal(a.qdot, b.qdot), k
        if fast.active_set_shortcuts == before[1]:
            kinds["free"] += 1
        else:
            kept = fast._cascade.guesses[fast.plan.key0][1]  # type: ignore[union-attr]
            kinds["held_box" if min(kept.row_list) < n else "held_rows"] += 1
    assert min(kinds.values()) >= 3, kinds  # every route was taken


def test_lazy_info_is_made_on_first_read_from_the_cycle_values() -> None:
    calls: list[tuple[int, ...]] = []

    def make(*args: int) -> dict[str, float | int | str]:
        calls.append(args)
        return {"a": args[0], "b": args[1]}

    res = SolveResult(np.zeros(2), "ok", None, (make, 1, 2))
    assert not calls
    info = res.info
    assert info == {"a": 1, "b": 2} and calls == [(1, 2)]
    assert res.info is info and len(calls) == 1  # made once, then kept
    info["guard"] = 0.5  # (the controller's velocity guard writes into it)
    assert res.info == {"a": 1, "b": 2, "guard": 0.5}
    lazy = SolveResult(np.zeros(2), "ok", None, (make, 3, 4))
    lazy.info = {"x": 1}  # assigning replaces what it would have made
    assert lazy.info == {"x": 1} and len(calls) == 1
    assert SolveResult(np.zeros(2)).info is None
    q = np.ones(2)  # (equality as a dataclass's: a tuple of the fields, arrays by identity)
    same = SolveResult(q, "ok", {"a": 1, "b": 2})
    assert same == SolveResult(q, "ok", None, (make, 1, 2))
    assert same != SolveResult(q, "fallback:safe_stop", {"a": 1, "b": 2})
    assert "status='ok'" in repr(res) and "'guard': 0.5" in repr(res)
    # copies and pickles carry the dict, not its source (which holds the solver's back-end)
    unread = SolveResult(q, "ok", None, (make, 5, 6))
    for copied in (copy.deepcopy(unread), pickle.loads(pickle.dumps(unread)), copy.copy(unread)):
        assert copied._info_src is None and copied.info == {"a": 5, "b": 6}
        assert np.array_equal(copied.qdot, q) and copied.status == "ok"


def test_one_level_info_keeps_the_values_of_its_cycle() -> None:
    """The info of an earlier cycle, read later, still reports that cycle's back-end
    rebuilds and iterations (the lazy dict holds the cycle's values, not the solver's)."""
    n = 3
    s = QPSolver(n, 0.05, shortcut=False)  # every cycle to the back-end
    box = [Objective("t", np.eye(n), np.ones(n), 1.0, 0),
           JointBounds("limits", -np.ones(n), np.ones(n), np.ones(n))]
    first = s.solve(box)
    rows = [Objective("t", np.eye(n), 5.0 * np.ones(n), 1.0, 0),
            Constraint("row", np.ones((1, n)), np.array([-0.5]), np.array([0.5]))]
    second = s.solve(rows)  # a new plan: a second proxsuite object
    assert s.rebuilds == 2
    assert first.info is not None and second.info is not None
    assert first.info["rebuilds"] == 1 and second.info["rebuilds"] == 2
    assert int(first.info["iterations"]) > 0 and int(second.info["iterations"]) > 0
    assert first.info["backend"] == "proxsuite" and first.info["levels"] == 1
    assert float(first.info["solve_us"]) >= 0.0
