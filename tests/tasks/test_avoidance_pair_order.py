"""The floor-only cycle in pair order (DistanceQuery.compute_in_pair_order and
ObstacleAvoidance._floor_terms): the rows within ρ₀ as the pairs come (shape-major, so
their keys rise), no sort. Checked against the general path — the same query's
``compute`` and the base class's ``point_terms`` — on moving obstacles, changing pair
sets, ties, shapes on the fixed base, contacts and planes; and the lazily built
``last``/``points`` (closest first) against ``compute``'s."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    assert_same_floor,
    count_calls,
    floor_task,
    general_path,
    near_hand,
    random_configuration,
    require_kernels,
)

from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.obstacles import Box, Capsule, Plane, Sphere
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.terms import Use

FIELDS = ("joint_ids", "robot_points", "obstacle_points", "distances", "normals",
          "geometry_indices", "obstacle_indices")


def _same_points(a, b) -> None:
    assert len(a) == len(b)
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.geometry_names == b.geometry_names and a.links == b.links
    for f in ("clearance", "clearance_exact", "penetrating", "fallback_normals", "pairs_checked",
              "empty_obstacles"):
        assert getattr(a, f) == getattr(b, f), f


def _obstacles(c: np.ndarray, twins: bool) -> list:
    s = c + np.array([0.15, 0.0, 0.0])
    out = [Sphere(s, 0.05), Box(c + np.array([0.0, 0.2, 0.0]), [0.1, 0.1, 0.1]),
           Capsule(c + np.array([0.0, -0.2, 0.0]), c + np.array([0.0, -0.2, 0.2]), 0.03)]
    if twins:  # every robot shape exactly as far from both: tied rows
        out.insert(1, Sphere(s, 0.05))
    return out


@pytest.mark.parametrize("base_shape", [False, True])
@pytest.mark.parametrize("twins", [False, True])
def test_pair_order_rows_are_computes_rows_by_key_and_last_is_computes(
        panda, rng, twins: bool, base_shape: bool) -> None:
    geom = RobotGeometry(panda)
    if base_shape:  # a shape on the fixed base: clearance only (key < 0), never a row
        geom.add_sphere("panda_link0", [0.0, 0.0, 0.05], 0.08)
    panda.update(random_configuration(panda, rng))
    geom.update(panda)
    c = geom.centers[len(geom) // 2].copy()
    fast = DistanceQuery(geom, _obstacles(c, twins), 0.4, per="shape")
    slow = DistanceQuery(geom, _obstacles(c, twins), 0.4, per="shape")
    n_o = len(fast.obstacles)
    taken = partial = ties = 0
    for _ in range(40):
        panda.update(random_configuration(panda, rng))
        rows = fast.compute_in_pair_order(panda)
        want = slow.compute(panda)
        if rows is None:  # compute() ran instead: its result
            _same_points(fast.last, want)
            continue
        taken += 1
        keys = want.geometry_indices * n_o + want.obstacle_indices
        by_key = np.argsort(keys, kind="stable")
        assert np.array_equal(rows.keys, keys[by_key]) and np.all(np.diff(rows.keys) > 0)
        assert not rows.keys.flags.writeable
        assert np.array_equal(rows.w[:, 0], want.distances[by_key])
        assert rows.distances == want.distances[by_key].tolist()
        assert rows.closest == want.distances.min() and rows.clearance == want.clearance
        for got, f in ((rows.joint_ids, "joint_ids"), (rows.robot_points, "robot_points"),
                       (rows.obstacle_points, "obstacle_points"), (rows.normals, "normals"),
                       (rows.geometry_indices, "geometry_indices"),
                       (rows.obstacle_indices, "obstacle_indices")):
            assert np.array_equal(got, getattr(want, f)[by_key]), f
        partial += len(rows) < len(geom) * n_o
        ties += int(np.sum(np.diff(want.distances) == 0.0))
        _same_points(fast.last, want)  # built on first access
        assert fast.last is fast.last  # once
    assert taken >= 30 and partial >= 10
    if twins:
        assert ties > 0


def test_pair_order_hands_over_to_compute_at_planes_contacts_and_empty_cycles(link) -> None:
    geom = RobotGeometry(link)
    geom.update(link)
    c = geom.centers[0]
    r = geom.bound_radius[0]
    plane = DistanceQuery(geom, [Plane([0, 0, 1], float(c[2]) - r - 0.05)], 0.2, per="shape")
    assert plane.compute_in_pair_order(link) is None and len(plane.last) == 1
    far = DistanceQuery(geom, [Sphere(c + np.array([0.0, 0.0, 5.0]), 0.1)], 0.2, per="shape")
    assert far.compute_in_pair_order(link) is None and len(far.last) == 0
    assert far.last.clearance > 0.2
    # a sphere touching the link's shape: coal's normal or a fallback, the general path
    got = DistanceQuery(geom, [Sphere(c + np.array([0.0, 0.0, 0.3]), 0.1)], 0.5, per="shape")
    d = got.compute(link).distances[0]
    touch = DistanceQuery(geom, [Sphere(c + np.array([0.0, 0.0, 0.3 - d]), 0.1)], 0.5,
                          per="shape")
    assert touch.compute_in_pair_order(link) is None
    assert abs(touch.last.distances[0]) < 1e-9
    # per="link": never in pair order
    per_link = DistanceQuery(geom, [Sphere(c + np.array([0.0, 0.0, 0.3]), 0.1)], 0.5)
    assert per_link.compute_in_pair_order(link) is None and len(per_link.last) == 1


@pytest.mark.parametrize("path", ["numpy", "compiled"])
@pytest.mark.parametrize("per", ["link", "shape"])
def test_floor_terms_in_pair_order_are_point_terms_bit_for_bit(panda, per: str, path: str
                                                               ) -> None:
    """Two floor-only tasks on moving obstacles, one in pair order, one through compute and
    point_terms: the same damper (rows, bounds) and logged values, bit for bit on the numpy
    path (to rounding with the compiled damper rows: the sums run in another order), and
    the same points; while pairs enter and leave ρ₀, rows swap their closest-first order,
    margins run and the capacity is raised once."""
    if path == "compiled":
        require_kernels()
    rng = np.random.default_rng(11)
    q = panda.neutral()
    c = near_hand(panda)

    def make() -> ObstacleAvoidance:
        return floor_task(panda, [Sphere(c + np.array([0.12, 0.0, 0.0]), 0.05),
                                  Box(c + np.array([0.0, 0.2, 0.0]), [0.1, 0.1, 0.1])],
                          capacity=4, per=per)

    fast, slow = make(), make()
    if path == "numpy":
        fast._kernels = None  # the numpy twin (the query's gather is bit-equal either way)
    else:
        assert fast._kernels is not None
    general_path(slow)
    taken = count_calls(fast, "_floor_terms")
    sizes, margins, swaps = set(), 0, 0
    dq = rng.normal(scale=0.01, size=panda.nv)
    for k in range(300):
        t = 0.01 * k
        for task in (fast, slow):  # the same motion for both task's obstacles
            for j, o in enumerate(task._obstacles):
                o.set_pose(c + 0.1 * np.array([np.sin(1.1 * t + j), np.cos(0.9 * t) - 0.5,
                                               0.3 * np.sin(2.3 * t + 2 * j)]))
        if k % 40 == 0:
            dq = rng.normal(scale=0.01, size=panda.nv)
        q = q + dq
        panda.update(q)
        ca, cb = assert_same_floor(fast, slow, fast.terms(panda, q, t, 0.01),
                                   slow.terms(panda, q, t, 0.01), exact=path == "numpy")
        # the rows' keys (what each row stands for: the QP's guess follows them), rising
        n_o = len(fast._obstacles)
        pts = slow.points
        want = np.sort(pts.geometry_indices * n_o + pts.obstacle_indices)[: ca.C.shape[0]]
        for term in (ca, cb):
            if want.shape[0]:
                assert term.keys is not None and np.array_equal(term.keys, want)
        _same_points(fast.points, slow.points)
        sizes.add(ca.C.shape[0])
        margins += fast.errors()["floor_margin"] > 0.0
        d = slow.points.distances
        swaps += len(d) > 1 and not np.array_equal(np.argsort(
            slow.points.geometry_indices * 2 + slow.points.obstacle_indices), np.arange(len(d)))
    assert len(taken) > 200  # the pair-order path ran
    assert len(sizes) >= 3 and margins > 20 and swaps > 20
    assert fast.capacity_growths == slow.capacity_growths == 1


def test_last_of_a_pair_order_cycle_survives_a_new_obstacle_list(panda, rng) -> None:
    """``last`` is built when read; a new obstacle list (or shape tables re-read) before the
    read builds it first, from the cycle it belongs to."""
    geom = RobotGeometry(panda)
    panda.update(random_configuration(panda, rng))
    geom.update(panda)
    c = geom.centers[len(geom) // 2].copy()
    fast = DistanceQuery(geom, _obstacles(c, False), 0.4, per="shape")
    slow = DistanceQuery(geom, _obstacles(c, False), 0.4, per="shape")
    done = 0
    for _ in range(10):
        panda.update(random_configuration(panda, rng))
        if fast.compute_in_pair_order(panda) is None:
            continue
        want = slow.compute(panda)
        assert fast._lazy is not None
        fast.set_obstacles(_obstacles(c + 0.5, True))
        assert fast._lazy is None
        _same_points(fast.last, want)
        for query in (fast, slow):  # (new coal pairs for both: the same warm starts)
            query.set_obstacles(_obstacles(c, False))
        done += 1
    assert done >= 5


def test_errors_of_a_pair_order_cycle_do_not_build_the_points(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    geom = RobotGeometry(panda)
    geom.update(panda)
    task = ObstacleAvoidance([Sphere(geom.centers[-3] + np.array([0.15, 0.0, 0.0]), 0.05)],
                             0.6, 1e-4, hard=True, rho_s=0.05, capacity=16)
    task.serve(Use.QP)
    task.bind(panda)
    task.terms(panda, q, 0.0, 0.01)
    assert task.query is not None and task.query._lazy is not None  # the pair-order cycle
    e = task.errors()
    assert task.query._lazy is not None  # errors() read the cycle's summary alone
    assert e["clearance"] == task.points.clearance  # one point per link (per="link"):
    assert e["active_points"] == len(set(task.points.links)) < len(task.points)
    assert e["penetrating"] == 0.0 and e["empty_obstacles"] == 0.0
