"""The floor margin of Eq. (4) (taskqp/tasks/avoidance_points.py, FloorMargin): its
same-rows path (the last cycle's rows used as they are, keys the very same array) gives
what its lookup path (each row's pair looked up among last cycle's by key) gives, and
both give the remainder computed by hand."""

from __future__ import annotations

import numpy as np

from taskqp.model.loading import load_robot
from taskqp.tasks.avoidance_points import FloorMargin

NV = 7


def _cycles(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray,
                                                           np.ndarray, np.ndarray | None]]:
    """(q, distances, C, closing) of n cycles over the same 4 pairs."""
    q = rng.normal(size=NV)
    out = []
    for _ in range(n):
        q = q + rng.normal(scale=0.01, size=NV)
        closing = rng.normal(scale=0.1, size=4) if rng.random() < 0.5 else None
        out.append((q.copy(), rng.uniform(0.02, 0.1, 4), rng.normal(size=(4, NV)), closing))
    return out


def test_same_rows_path_equals_lookup_path_and_the_hand_computed_remainder() -> None:
    robot = load_robot("panda")
    rng = np.random.default_rng(3)
    keys = np.array([3, 0, 7, 5])
    keys.flags.writeable = False  # the same read-only array every cycle: the same-rows path
    fast, table = FloorMargin(), FloorMargin()
    dt, cap = 0.01, 1.0
    prev = None
    for k, (q, d, C, closing) in enumerate(_cycles(rng, 40)):
        t = k * dt
        # the lookup path: a fresh copy of the keys every cycle (and now and then in
        # another order, as when the query selects the rows anew)
        order = rng.permutation(4) if k % 7 == 3 else np.arange(4)
        m_fast = fast.margins(robot, q, t, keys, d, closing, cap)
        m_table = table.margins(robot, q, t, keys[order].copy(), d[order],
                                None if closing is None else closing[order], cap)
        if prev is None:
            assert m_fast is None and m_table is None
        else:
            q0, d0, C0 = prev
            by_hand = d0 + C0 @ (q - q0) - d
            if closing is not None:
                by_hand -= dt * closing
            by_hand = np.clip(by_hand, 0.0, cap)
            want = by_hand if by_hand.max() > 0.0 else None
            for got, perm in ((m_fast, np.arange(4)), (m_table, order)):
                if want is None:
                    assert got is None
                else:
                    assert got is not None
                    np.testing.assert_allclose(got, want[perm], rtol=0, atol=1e-15)
        fast.keep(q, t, dt, keys, d, C)
        table.keep(q, t, dt, keys[order].copy(), d[order], C[order])
        prev = (q, d.copy(), C)


def test_a_row_new_this_cycle_gets_no_margin_and_a_gap_resets() -> None:
    robot = load_robot("panda")
    fm = FloorMargin()
    q = np.zeros(NV)
    C = np.ones((2, NV))
    fm.keep(q, 0.0, 0.01, np.array([1, 2]), np.array([0.05, 0.05]), C)
    # key 0 was never kept: no estimate for it; key 1 was
    m = fm.margins(robot, q + 0.01, 0.01, np.array([1, 0]), np.array([0.0, 0.0]), None, 1.0)
    assert m is not None and m[0] > 0.0 and m[1] == 0.0
    # a key beyond every key kept so far: no estimate for it, the others keep theirs
    m = fm.margins(robot, q + 0.01, 0.01, np.array([1, 9]), np.array([0.0, 0.0]), None, 1.0)
    assert m is not None and m[0] > 0.0 and m[1] == 0.0
    # no key of last cycle's: no estimate at all
    assert fm.margins(robot, q + 0.01, 0.01, np.array([5, 9]), np.array([0.0, 0.0]), None,
                      1.0) is None
    keys = np.array([1, 9])
    fm.keep(q + 0.01, 0.01, 0.01, keys, np.array([0.05, 0.05]), C)
    # a gap in the clock (three periods): no margin at all
    assert fm.margins(robot, q, 0.04, keys, np.array([0.0, 0.0]), None, 1.0) is None


def test_reordered_and_changing_rows_take_last_cycles_rows_by_key() -> None:
    """The last cycle's pairs in another order (rows swapping places as the robot moves):
    the margins are the hand-computed ones; a set that changes (a pair new this cycle
    added) gives the same margins to the other rows and none to the new one."""
    robot = load_robot("panda")
    rng = np.random.default_rng(8)
    base = np.array([3, 0, 7, 5])
    orders = [rng.permutation(4) for _ in range(6)]
    arrays = []
    for o in orders:  # read-only arrays handed on again, as the distance query does
        a = base[o]
        a.flags.writeable = False
        arrays.append(a)
    swapped, changing = FloorMargin(), FloorMargin()
    dt, cap = 0.01, 1.0
    prev: dict[int, tuple[float, np.ndarray]] | None = None
    q_prev = None
    for k, (q, d, C, closing) in enumerate(_cycles(rng, 40)):
        t = k * dt
        j = int(rng.integers(len(arrays)))
        keys = arrays[j]
        m_swapped = swapped.margins(robot, q, t, keys, d, closing, cap)
        # the same rows plus, every other cycle, a pair seen for the first time
        extra = k % 2 == 1
        keys_c = np.append(keys, 1) if extra else keys.copy()
        d_c = np.append(d, 0.05) if extra else d
        cl_c = None if closing is None else (np.append(closing, 0.0) if extra else closing)
        C_c = np.vstack([C, np.ones(NV)]) if extra else C
        m_changing = changing.margins(robot, q, t, keys_c, d_c, cl_c, cap)
        if prev is None:
            assert m_swapped is None and m_changing is None
        else:
            assert q_prev is not None
            by_hand = np.array([prev[int(x)][0] + prev[int(x)][1] @ (q - q_prev) - d[i]
                                for i, x in enumerate(keys)])
            if closing is not None:
                by_hand -= dt * closing
            by_hand = np.clip(by_hand, 0.0, cap)
            if by_hand.max() > 0.0:
                assert m_swapped is not None and m_changing is not None
                np.testing.assert_allclose(m_swapped, by_hand, rtol=0, atol=1e-15)
                np.testing.assert_array_equal(m_changing[:4], m_swapped)
                if extra:
                    assert m_changing[4] == 0.0  # a pair new this cycle: no estimate
            else:
                assert m_swapped is None
        swapped.keep(q, t, dt, keys, d, C)
        changing.keep(q, t, dt, keys_c, d_c, C_c)
        prev = {int(x): (float(d[i]), C[i].copy()) for i, x in enumerate(keys)}
        q_prev = q.copy()
