"""The rows of AvoidancePointsTask.point_terms (taskqp/tasks/avoidance_points.py) against
an independent vectorised derivation: Eq. 3.17 through laws.repulsive_speed, the damper
of Eq. (3) written out in numpy, the margin of Eq. (4) from the previous cycle's rows
kept by pair key by hand. Random cycles over a changing set of pairs: rows that stay in
order (the same read-only key array), come back in an order seen before, are new, drop
at the capacity, with and without closing speeds, both forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from bare_rows import MU, NV, RHO0, RHO_S, XI, bare_task

from taskqp import laws
from taskqp.model.loading import load_robot
from taskqp.tasks.avoidance_points import (
    MARGIN_CAP,
    ByArray,
    FloorMargin,
    floor_lower,
    floor_lower_list,
)
from taskqp.terms import Constraint, Objective


def _reference(form: str, J3: np.ndarray, d: np.ndarray, n: np.ndarray, groups: np.ndarray,
               closing: np.ndarray | None, margin: np.ndarray | None, dt: float, kc: int,
               keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(J, ẋ, C, lower) written out: the first row of each group for the objective; the
    floor's rows (the closest ``kc``) in the order of their pair keys ``keys``."""
    _, first = np.unique(groups, return_index=True)
    first = np.sort(first)
    speed = laws.repulsive_speed(d[first], RHO0, MU, 1e-3)
    if form == "point":
        J = J3[first].reshape(-1, NV)
        xdot = (speed[:, None] * n[first]).reshape(-1)
    else:
        J = np.einsum("ki,kin->kn", n[first], J3[first])
        xdot = speed
    C = np.einsum("ki,kin->kn", n[:kc], J3[:kc])
    rate = min(XI / (RHO0 - RHO_S), 1.0 / dt)
    lower = -rate * (d[:kc] - RHO_S)
    if closing is not None:
        lower = lower + closing
    if margin is not None:
        lower = lower + margin / dt
    by_key = np.argsort(keys[:kc])  # the floor's rows go in the order of their pair keys
    return J, xdot, C[by_key], lower[by_key]


@pytest.mark.parametrize("form", ["point", "line"])
@pytest.mark.parametrize("capacity", [16, 5])
def test_point_terms_equal_the_written_out_rows(form: str, capacity: int) -> None:
    robot = load_robot("panda")
    rng = np.random.default_rng(11 + capacity)
    task = bare_task(form, capacity, overflow="drop" if capacity < 8 else "grow")
    dt = 0.01
    q = rng.normal(size=NV)
    kept: dict[int, tuple[float, np.ndarray]] = {}  # key -> (ρ, C row) of the last cycle
    q_prev: np.ndarray | None = None
    orders: list[np.ndarray] = []  # read-only key arrays handed on again, as the query does
    margins_seen = 0
    for cycle in range(60):
        t = cycle * dt
        k = 8
        if orders and rng.random() < 0.6:  # an order seen before: the very same arrays
            keys = orders[int(rng.integers(len(orders)))]
        else:
            keys = rng.choice(12, size=k, replace=False).astype(np.int64)
            keys.flags.writeable = False
            orders.append(keys)
        groups = keys // 2  # two shapes per link: some groups hold two rows
        groups.flags.writeable = False
        d = np.sort(rng.uniform(0.06, 0.17, k))  # closest first, inside the band's inner half
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1)[:, None]
        J3 = rng.normal(size=(k, 3, NV))
        closing = rng.normal(scale=0.05, size=k) if rng.random() < 0.4 else None
        q = q + rng.normal(scale=0.01, size=NV)
        kc = min(k, capacity)
        # the margin by hand (Eq. (4)): the previous cycle's rows of the same pair
        margin = None
        if q_prev is not None:
            m = np.zeros(kc)
            for i in range(kc):
                row = kept.get(int(keys[i]))
                if row is not None:
                    r = row[0] + row[1] @ (q - q_prev) - d[i]
                    if closing is not None:
                        r -= dt * closing[i]
                    m[i] = min(max(r, 0.0), MARGIN_CAP * (RHO0 - RHO_S))
            margin = m if m.max() > 0.0 else None
            margins_seen += margin is not None
        def ap_closing(kk: int, c: np.ndarray | None = closing) -> np.ndarray | None:
            return None if c is None else c[:kk]

        out = task.point_terms(J3, d, n, ap_closing, groups=groups, keys=keys, robot=robot,
                               q=q, t=t, dt=dt)
        obj, con = out
        assert isinstance(obj, Objective) and isinstance(con, Constraint)
        J, xdot, C, lower = _reference(form, J3, d, n, groups, None if closing is None
                                       else closing[:kc], margin, dt, kc, keys)
        np.testing.assert_allclose(obj.J, J, rtol=0, atol=1e-13)
        np.testing.assert_allclose(obj.xdot, xdot, rtol=1e-13, atol=0)
        assert con.C is not None
        np.testing.assert_allclose(con.C, C, rtol=0, atol=1e-13)
        np.testing.assert_allclose(con.lower, lower, rtol=0, atol=1e-11)
        assert np.all(np.isinf(con.upper)) and con.upper.shape == (kc,)
        assert task._cycle[1] == k - kc  # dropped rows
        kept = {int(key): (float(rho), row.copy()) for key, rho, row in
                zip(np.sort(keys[:kc]), d[:kc][np.argsort(keys[:kc])], C, strict=True)}
        q_prev = q.copy()
    assert margins_seen > 20  # the margin path was exercised, not skipped


def test_floor_lower_list_is_floor_lower_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        k = int(rng.integers(1, 20))
        d = rng.uniform(-0.01, 0.4, k)
        c = rng.normal(size=k) if rng.random() < 0.5 else None
        m = rng.uniform(0.0, 1e-3, k) if rng.random() < 0.5 else None
        dt = float(rng.choice([1e-3, 0.01, 0.5]))
        got = floor_lower(d, RHO0, RHO_S, XI, dt, c, m)
        listed = floor_lower_list(d.tolist(), RHO0, RHO_S, XI, dt,
                                  None if c is None else c.tolist(),
                                  None if m is None else m.tolist())
        # the numpy statement of Eq. (3), operation for operation
        want = d - RHO_S
        want *= -min(XI / (RHO0 - RHO_S), 1.0 / dt)
        if c is not None:
            want += c
        if m is not None:
            want += m * (1.0 / dt)
        assert np.array_equal(got, want) and np.array_equal(np.array(listed), want)


def test_margin_list_nan_and_clip() -> None:
    """A NaN remainder leaves no margin (as a NaN maximum did); values clip to [0, cap]."""
    robot = load_robot("panda")
    fm = FloorMargin()
    keys = np.array([0, 1, 2])
    keys.flags.writeable = False
    q = np.zeros(NV)
    fm.keep_list(q, 0.0, 0.01, keys, [0.1, 0.1, 0.1], np.eye(3, NV))
    dq = np.zeros(NV)
    dq[:3] = [0.5, -0.2, 0.001]
    m = fm.margin_list(robot, q + dq, 0.01, keys, [0.1, 0.1, 0.1], None, 0.3)
    assert m == [0.3, 0.0, pytest.approx(0.001, abs=1e-15)] and fm.last_max == 0.3
    fm.keep_list(q, 0.02, 0.01, keys, [0.1, 0.1, 0.1], np.eye(3, NV))
    got = fm.margin_list(robot, q + dq, 0.03, keys, [0.1, math.nan, 0.1], None, 0.3)
    assert got is None and math.isnan(fm.last_max)


def test_by_array_keeps_by_identity() -> None:
    cache = ByArray(size=3)
    a = np.arange(4)
    cache.put(a, "writeable")  # a writeable array is never kept
    assert cache.get(a) is None
    a.flags.writeable = False
    cache.put(a, "a")
    assert cache.get(a) == "a" and cache.get(a.copy()) is None
    others = [np.arange(i) for i in range(5)]
    for o in others:
        o.flags.writeable = False
        cache.put(o, len(o))
    assert cache.get(others[-1]) == 4  # bounded: older entries dropped, the newest kept
    assert sum(cache.get(o) is not None for o in [a, *others]) <= 3
