"""Row keys (Constraint.keys): the QP's active-set guess follows rows that move.

A padded constraint whose rows are obstacle points or link pairs changes its row
order when a pair enters the damper's reach: the rows behind it shift by one while
the padded size stays. With keys, last cycle's binding rows are carried to where
their keys went (qp_shortcut.carried, qp_plan.RowKeys), and the active-set shortcut
answers as if no row had moved; the answers are checked against an exact active-set
back-end (quadprog, no shortcut), and keys that lie never change an answer.
"""

from __future__ import annotations

import numpy as np
import pytest

from taskqp.errors import InputError
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.qp_plan import RowKeys
from taskqp.solvers.qp_shortcut import ActiveSet, carried
from taskqp.terms import Constraint, JointBounds, Objective, Term


def _set(rows: list[int], upper: list[bool], m: int) -> ActiveSet:
    return ActiveSet(np.array(rows), np.array(upper), np.zeros(len(rows), dtype=bool), m)


def test_carried_moves_each_row_to_where_its_key_went() -> None:
    # rows 0..1 are joint limits (no keys); a keyed block of 4 rows starts at row 2
    old = np.array([10, 11, 12, 13])
    new = np.array([9, 10, 12, 13])  # 9 entered in front, 11 left: 10 → row 3, 12 → row 4
    guess = _set([1, 2, 3, 4], [True, False, False, True], 8)
    got = carried(guess, [(2, 4, old, new)])
    assert got is not None
    assert got.rows.tolist() == [1, 3, 4]  # row 1 stays (no move), 11's row left W
    assert got.upper.tolist() == [True, False, True]  # each row keeps its side
    assert got.m == 8
    # a key among the block's keys but past the rows filled now leaves W too
    got = carried(_set([5], [False], 8), [(2, 2, old, new)])
    assert got is None
    # repeated keys (a producer's fault) hold a row once, sorted
    got = carried(_set([2, 3], [False, False], 8), [(2, 4, old, np.array([7, 7, 7, 7]))])
    assert got is None
    got = carried(_set([2, 3], [False, True], 8), [(2, 4, old, np.array([11, 10, 10, 11]))])
    # (a key that repeats: its first row)
    assert got is not None and got.rows.tolist() == [2, 3] and got.upper.tolist() == [True, False]
    # a W the compiled kernels read (kept as its codes) moves the same, codes and all
    coded = ActiveSet.of_codes(np.array([1 * 4 + 2, 2 * 4, 3 * 4 + 1, 4 * 4 + 2]), 8)
    got = carried(coded, [(2, 4, old, new)])
    assert got is not None and got.codes is not None
    assert got.codes.tolist() == [1 * 4 + 2, 3 * 4, 4 * 4 + 2]
    assert got.rows.tolist() == [1, 3, 4] and got.free_sign.tolist() == [False, False, False]


def test_row_keys_token_is_new_only_when_some_slot_keys_change() -> None:
    ids = RowKeys()

    class Slot:  # the two fields RowKeys reads of a RowsSlot
        def __init__(self, start: int) -> None:
            self.start, self.last = start, 0
            self.keys: np.ndarray | None = None

    a, b = Slot(0), Slot(5)
    ids.slots += [a, b]  # type: ignore[list-item]
    ids.changed()
    first = ids.token
    assert first == (None, None)
    ka = np.array([1, 2])
    a.keys, a.last = ka, 2
    ids.changed()
    assert ids.token is not first and ids.token[0] is ka
    assert ids.moves(first) == []  # no keys then: nothing to move
    kb = np.array([2, 1])
    a.keys = kb
    moves = ids.moves((ka, None))
    assert len(moves) == 1 and moves[0][:2] == (0, 2)
    assert moves[0][2] is ka and moves[0][3] is kb


def _shifting_stack(k: int, keys: str, rng: np.random.Generator, n: int = 7, cap: int = 14
                    ) -> list[Term]:
    """Cycle ``k`` of a loop whose padded constraint holds ``k`` far rows in front of five
    rows that bind (each cycle one more far row enters in front: the binding rows shift
    by one; five, so that the refinement's three steps from no guess do not find them);
    ``keys``: "right" (each row's own key), "none", or "lying" (random keys)."""
    J = np.linspace(-1.0, 1.0, 6 * n).reshape(6, n) + np.eye(6, n)
    xdot = np.array([0.3, -0.2, 0.1, 0.4, 0.0, -0.3]) + 0.01 * np.sin(0.3 * k)
    x_free = np.linalg.lstsq(J, xdot, rcond=None)[0]
    bind = np.eye(n)[:5] + np.eye(n, k=2)[:5]
    far = np.tile(np.eye(n)[5], (k, 1))
    C = np.vstack([far, bind])
    lower = np.r_[np.full(k, -10.0), bind @ x_free + 0.05]  # the five rows cut x_free off
    upper = np.full(k + 5, np.inf)
    row_keys = {"right": np.r_[np.arange(100 + k, 100, -1), np.arange(5)],
                "none": None,
                "lying": rng.permutation(50)[: k + 5]}[keys]
    return [Objective("pose", J, xdot, 1.0, 0),
            JointBounds("limits", -np.ones(n), np.ones(n), np.ones(n)),
            Constraint("rows", C, lower, upper, capacity=cap, keys=row_keys)]


@pytest.mark.parametrize("keys", ["right", "none", "lying"])
def test_binding_rows_that_shift_are_answered_by_their_carried_guess(keys: str) -> None:
    """Nine cycles, each shifting the binding rows by one: with their keys only the first
    cycle reaches the back-end (the guess, carried, answers every later one, exact to
    1e-9); without keys the shifted guess holds the wrong rows and the back-end solves
    again; lying keys steer the guess wrong but never the answer."""
    rng = np.random.default_rng(5)
    fast = QPSolver(7, 0.05)
    exact = QPSolver(7, 0.05, backend="quadprog", shortcut=False)
    cycles = 9
    for k in range(cycles):
        terms = _shifting_stack(k, keys, rng)
        before = fast.active_set_shortcuts
        a, b = fast.solve(terms), exact.solve(terms)
        assert a.status == b.status == "ok"
        guessed = fast.active_set_shortcuts > before
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9 if guessed else 1e-5)
    assert fast.replans == 1  # (the padded size never changed)
    if keys == "right":
        assert fast.active_set_shortcuts == cycles - 1
    else:  # the guess held the rows that moved away: more back-end solves
        assert fast.active_set_shortcuts < cycles - 1


@pytest.mark.parametrize(("keys", "what"), [
    (np.array([0.0, 1.0]), "integer"),
    (np.array([[0, 1]]), "integer"),
    (np.array([0, 1, 2]), "2 keys"),
    ([0, 1], "integer"),
])
def test_keys_of_the_wrong_kind_or_length_name_the_term(keys: object, what: str) -> None:
    solver = QPSolver(2, 0.05)
    term = Constraint("rows", np.eye(2), -np.ones(2), np.ones(2), capacity=4,
                      keys=keys)  # type: ignore[arg-type]
    with pytest.raises(InputError, match=f"rows: keys: .*{what}"):
        solver.solve([Objective("goal", np.eye(2), np.ones(2), 1.0, 0), term])


@pytest.mark.parametrize(("later", "what"), [
    ([0, 1], "integer"),
    (np.array([0.0, 1.0]), "integer"),
    (np.array([0, 1, 2]), "2 keys"),
])
def test_keys_that_turn_bad_after_good_cycles_name_the_term(later: object, what: str) -> None:
    """Keys are checked when the plan is built; keys that change later to a kind the check
    refuses make the plan build anew, and its check names the term."""
    solver = QPSolver(2, 0.05)
    goal = Objective("goal", np.eye(2), np.ones(2), 1.0, 0)
    good = Constraint("rows", np.eye(2), -np.ones(2), np.ones(2), capacity=4,
                      keys=np.array([3, 5]))
    for _ in range(2):
        assert solver.solve([goal, good]).status == "ok"
    bad = Constraint("rows", np.eye(2), -np.ones(2), np.ones(2), capacity=4,
                     keys=later)  # type: ignore[arg-type]
    with pytest.raises(InputError, match=f"rows: keys: .*{what}"):
        solver.solve([goal, bad])


def test_compiled_carry_is_carried_on_random_blocks() -> None:
    """qp_kernels.carry_codes (the cascade's carry of a guess kept as codes, one block of
    int64 keys) against qp_shortcut.carried: the same codes, sorted, each once, on random
    blocks — keys that repeat, vanish, or sit beyond the rows filled, held rows outside
    the block — with read-only and writable keys; Cascade._carried takes it and agrees."""
    from taskqp.solvers.qp_kernels import kernels

    kern = kernels()
    if kern is None:
        pytest.skip("no numba or TASKQP_NUMBA=0: the Python carry alone")
    cascade = QPSolver(7, 0.05)._cascade
    rng = np.random.default_rng(11)
    moved = vanished = 0
    for trial in range(2000):
        m, cap, start = 30, 12, int(rng.integers(0, 10))
        repeat = bool(trial % 3 == 0)
        old = rng.choice(40, size=int(rng.integers(1, cap + 1)), replace=repeat)
        new = rng.choice(40, size=cap, replace=repeat)
        k = int(rng.integers(0, cap + 1))
        rows = np.unique(rng.integers(0, m, size=int(rng.integers(1, 6))))
        codes = rows * 4 + rng.integers(0, 2, rows.size) * 2 + rng.integers(0, 2, rows.size)
        guess = ActiveSet.of_codes(codes.astype(np.int64), m)
        if trial % 2:
            old.flags.writeable = new.flags.writeable = False
        want = carried(guess, [(start, k, old, new)])
        out = np.empty(codes.size, dtype=np.int64)
        n = kern.carry_codes(guess.codes, start, old, new, k, out)
        got = cascade._carried(guess, [(start, k, old, new)])
        if want is None:
            assert n == 0 and got is None
            vanished += 1
            continue
        assert np.array_equal(out[:n], want.codes)
        assert got is not None and np.array_equal(got.codes, want.codes) and got.m == m
        moved += not np.array_equal(want.codes, guess.codes)
    assert moved > 500 and vanished > 50
