"""The one-pass obstacle query (DistanceQuery._one_pass) where rows tie and change
order: its stable sort by distance orders tied rows as the general path's sort by
(distance, key) does, and the index data of an order seen before is handed on again
(PinocchioPairs.pair_rows) with the same contents as freshly built."""

from __future__ import annotations

import numpy as np
from conftest import random_configuration

from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.narrow_phase import ROWS_KEPT, PairRows
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.shapes import Box, Sphere

FIELDS = ("joint_ids", "robot_points", "obstacle_points", "distances", "normals",
          "geometry_indices", "obstacle_indices")


def _twins(c: np.ndarray) -> list:
    """Obstacles in identical pairs: every robot shape is exactly as far from both."""
    s, b = c + np.array([0.1, 0.0, 0.0]), c + np.array([0.0, 0.2, 0.0])
    return [Sphere(s, 0.05), Sphere(s, 0.05), Box(b, [0.1, 0.1, 0.1]), Box(b, [0.1, 0.1, 0.1])]


def test_tied_rows_come_in_the_general_paths_order(panda, rng, monkeypatch) -> None:
    geom = RobotGeometry(panda)
    panda.update(random_configuration(panda, rng))
    geom.update(panda)
    c = geom.centers[len(geom) // 2].copy()
    taken = {"one": 0}
    one_pass = DistanceQuery._one_pass

    def counted(self, *a):
        out = one_pass(self, *a)
        taken["one"] += out is not None
        return out

    monkeypatch.setattr(DistanceQuery, "_one_pass", counted)
    for per in ("shape", "link"):
        fast = DistanceQuery(geom, _twins(c), 0.5, per=per)
        slow = DistanceQuery(geom, _twins(c), 0.5, per=per)
        slow._one_pass = lambda *a: None  # type: ignore[method-assign]
        ties = 0
        for _ in range(8):
            panda.update(random_configuration(panda, rng))
            a, b = fast.compute(panda), slow.compute(panda)
            assert len(a) == len(b) > 0
            for f in FIELDS:
                if f == "normals":
                    np.testing.assert_allclose(a.normals, b.normals, rtol=0, atol=1e-13)
                else:
                    assert np.array_equal(getattr(a, f), getattr(b, f)), f
            assert a.geometry_names == b.geometry_names and a.links == b.links
            ties += int(np.sum(np.diff(a.distances) == 0.0))
            if per == "shape":  # twins side by side, the lower obstacle index first
                same = np.flatnonzero(np.diff(a.distances) == 0.0)
                assert np.all(a.obstacle_indices[same] < a.obstacle_indices[same + 1])
        assert ties > 0
    assert taken["one"] >= 16


def test_pair_rows_of_an_order_seen_before_are_reused(panda, rng) -> None:
    geom = RobotGeometry(panda)
    qry = DistanceQuery(geom, _twins(np.zeros(3)), 0.5, per="shape")
    panda.update(random_configuration(panda, rng))
    qry.compute(panda)
    pp = qry._pairs
    assert pp is not None
    n = len(pp.pair_key)
    orders = [rng.permutation(n)[:6].tolist() for _ in range(ROWS_KEPT + 5)]
    first = pp.pair_rows(orders[0])
    assert pp.pair_rows(list(orders[1])) is not first
    assert pp.pair_rows(list(orders[0])) is first  # came back: the same object
    for order in orders:  # more orders than kept: each still the right index data
        rows = pp.pair_rows(list(order))
        fresh = PairRows(order, pp.sides)
        assert rows.pairs == order and np.array_equal(rows.idx, fresh.idx)
        assert all(np.array_equal(x, y) for x, y in zip(rows.cols, fresh.cols, strict=True))
        assert rows.a_list == fresh.a_list and rows.b_list == fresh.b_list
        assert not any(x.flags.writeable for x in rows.cols)
    assert len(pp._rows_kept) <= ROWS_KEPT
