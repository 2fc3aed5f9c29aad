"""The steady pair-order cycle (DistanceQuery._steady_cycle): once a cycle had every pair
as a row, the next cycles skip the layout and pair-set checks while the geometry's version
and the obstacles' change count stay. Checked against the same query without it
(``_use_steady = False``: every cycle the general pair order) bit for bit, with edits
between two cycles — an obstacle moved, disabled, enabled, given a new shape, a new
obstacle list, a robot shape excluded and included, a pair leaving ρ₀, a contact, a point
cloud added, its points replaced, switched off — each
of which a missed change would show; and the compiled test-and-gather kernel against its
numpy twin on random and degenerate rows."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import require_kernels
from numpy.lib.stride_tricks import as_strided

from taskqp.geometry.damper_kernels import gather_rows_numpy, kernels, steady_rows_numpy
from taskqp.geometry.distance import DistanceQuery, PairOrder
from taskqp.geometry.narrow_phase import EPS_WITNESS
from taskqp.geometry.obstacles import Box, Capsule, Sphere
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry

RHO0, HORIZON = 0.6, 1.2


def _same(a: PairOrder | None, b: PairOrder | None, qa: DistanceQuery, qb: DistanceQuery
          ) -> None:
    assert (a is None) == (b is None)
    if a is not None and b is not None:
        for f in ("w", "normals", "keys", "joint_ids", "geometry_indices", "obstacle_indices"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.shape == y.shape and np.array_equal(x, y), f
        assert a.distances == b.distances
        for f in ("closest", "clearance", "penetrating", "pairs_checked", "empty_obstacles"):
            assert getattr(a, f) == getattr(b, f), f
        assert not a.normals.flags.writeable and not a.keys.flags.writeable
    la, lb = qa.last, qb.last
    for f in ("joint_ids", "robot_points", "obstacle_points", "distances", "normals",
              "geometry_indices", "obstacle_indices"):
        assert np.array_equal(getattr(la, f), getattr(lb, f)), f
    assert la.geometry_names == lb.geometry_names and la.links == lb.links
    for f in ("clearance", "clearance_exact", "penetrating", "pairs_checked", "empty_obstacles"):
        assert getattr(la, f) == getattr(lb, f), f


def _counting(q: DistanceQuery) -> list[int]:
    """Count the cycles q answers on its steady path."""
    seen = [0]
    inner = q._steady_cycle

    def spy(*args):
        got = inner(*args)
        seen[0] += isinstance(got, PairOrder)
        return got

    q._steady_cycle = spy  # type: ignore[method-assign]
    return seen


def _pair(panda, obstacles):
    geom = RobotGeometry(panda)
    fast = DistanceQuery(geom, obstacles, RHO0, horizon=HORIZON, per="shape")
    slow = DistanceQuery(geom, [*obstacles], RHO0, horizon=HORIZON, per="shape")
    slow._use_steady = False
    return geom, fast, slow


def _cycle(panda, q, fast, slow):
    panda.update(q)
    a = fast.compute_in_pair_order(panda)
    b = slow.compute_in_pair_order(panda)
    _same(a, b, fast, slow)
    return a


@pytest.mark.parametrize("kernel", [True, False])
def test_steady_cycle_sees_every_edit_between_two_cycles(panda, kernel: bool) -> None:
    q0 = panda.neutral()
    panda.update(q0)
    p0, _ = panda.frame_pose(q0, "panda_hand")
    c = p0 + np.array([0.0, 0.25, -0.1])
    sphere, box = Sphere(c, 0.08), Box(c + np.array([0.0, 0.0, 0.3]), [0.05, 0.05, 0.05])
    geom, fast, slow = _pair(panda, [sphere, box])
    if not kernel:
        fast._kernels = None
    steady = _counting(fast)
    cloud_points = c + np.random.default_rng(3).uniform(-0.05, 0.05, (50, 3))
    cloud = PointCloud(cloud_points, 0.02)
    k = [0]

    def step(n: int = 1) -> None:
        for _ in range(n):
            k[0] += 1
            q = q0 + 0.05 * np.sin(0.3 * k[0] + np.arange(panda.nq))
            _cycle(panda, q, fast, slow)

    step(3)
    assert steady[0] == 2  # the first cycle found the steady state, the next two took it
    edits = [
        lambda: sphere.set_pose(c + np.array([0.0, 0.02, 0.0])),  # moved
        lambda: setattr(box, "enabled", False),  # disabled
        lambda: setattr(box, "enabled", True),  # enabled again
        lambda: sphere.set_pose(c + np.array([0.0, 2.0, 0.0])),  # every pair beyond ρ₀
        lambda: sphere.set_pose(c),  # back
        lambda: geom.exclude(geom.shapes_view[3].name),  # a robot shape removed
        lambda: geom.include(geom.shapes_view[3].name),  # and back
        lambda: (fast.set_obstacles([box, sphere]), slow.set_obstacles([box, sphere])),
        lambda: (fast.add_obstacle(Capsule(c, c + np.array([0.1, 0.0, 0.0]), 0.02)),
                 slow.add_obstacle(fast.obstacles[-1])),
        lambda: box.set_pose(p0 + np.array([0.0, 0.0, 0.02])),  # a contact: the general path
        lambda: box.set_pose(c + np.array([0.0, 0.0, 0.3])),
        lambda: (fast.add_obstacle(cloud), slow.add_obstacle(cloud)),  # a point cloud
        lambda: cloud.set_points(cloud_points + 0.05),  # its points replaced
        lambda: setattr(cloud, "enabled", False),  # and switched off: primitives only again
    ]
    for edit in edits:
        before = steady[0]
        edit()
        step(1)  # the edit's cycle: the general pair order (its result checked above)
        assert steady[0] == before
        step(2)
    assert steady[0] >= 2 * (len(edits) - 5)  # the steady path ran between the edits


def test_steady_cycle_hands_over_when_a_pair_leaves_rho0(panda) -> None:
    """No edit at all: the robot moves a pair beyond ρ₀ — the steady path hands its
    distances on to the general pair order and takes over again when they come back."""
    q0 = panda.neutral()
    panda.update(q0)
    p0, _ = panda.frame_pose(q0, "panda_hand")
    geom, fast, slow = _pair(panda, [Sphere(p0 + np.array([0.0, 0.55, 0.0]), 0.05)])
    steady = _counting(fast)
    partial = 0
    for k in range(60):
        q = q0.copy()
        q[0] = 1.2 * math.sin(0.1 * k)  # the arm swings towards and away from the sphere
        got = _cycle(panda, q, fast, slow)
        partial += got is not None and len(got) < len(geom)
    assert steady[0] > 5 and partial > 5


def _view(raw: np.ndarray) -> np.ndarray:
    n = raw.shape[0]
    return as_strided(raw[:, 2:], shape=(n, 10), strides=raw.strides, writeable=False)


def _rows(rng: np.random.Generator, n: int) -> np.ndarray:
    raw = rng.normal(size=(n, 14))
    raw[:, 2] = rng.uniform(0.01, 0.5, n)
    return raw


def test_steady_rows_is_its_twin_bit_for_bit(rng) -> None:
    """The kernel's decisions and rows are the numpy twin's, on random rows and on every
    case that refuses: a NaN or inf ρ, finite ρ whose sum overflows, a pair beyond ρ₀,
    every pair beyond the horizon, touching contacts (and a penetration that is not one),
    ρ = 0 and a huge normal."""
    require_kernels()
    kern = kernels()
    assert kern is not None
    cases = []
    for _ in range(20):
        cases.append(_rows(rng, int(rng.integers(1, 16))))

    def with_rho(values):
        raw = _rows(rng, len(values))
        raw[:, 2] = values
        return raw

    cases += [with_rho([0.1, math.nan, 0.2]), with_rho([0.1, math.inf]),
              with_rho([-math.inf, 0.1]), with_rho([1e308, 1e308]),
              with_rho([0.1, RHO0 + 1e-9]), with_rho([HORIZON + 1.0, HORIZON + 2.0]),
              with_rho([RHO0, 0.3]), with_rho([EPS_WITNESS, 0.3]), with_rho([-EPS_WITNESS, 0.3]),
              with_rho([-0.01, 0.3]), with_rho([0.0, 0.3]), with_rho([1e-300, 0.3])]
    refused = 0
    for raw in cases:
        view = _view(raw)
        for idx in (np.arange(raw.shape[0], dtype=np.intp), np.arange(raw.shape[0])[::-1].copy()):
            dist = view[idx, 0].tolist()
            want = steady_rows_numpy(view, idx, dist, RHO0, HORIZON, EPS_WITNESS)
            w, n = np.empty((idx.size, 10)), np.empty((idx.size, 3))
            ro = idx.copy()
            ro.flags.writeable = False
            for ix in (idx, ro):
                got = kern.steady_rows(view, ix, w, n, RHO0, HORIZON, EPS_WITNESS)
                if want is None:
                    assert math.isnan(got)
                    refused += 1
                    continue
                assert got == want[2] == min(dist)
                assert np.array_equal(w, want[0]) and np.array_equal(n, want[1])
                w0, n0, _ = gather_rows_numpy(view, idx)
                assert np.array_equal(w, w0) and np.array_equal(n, n0)
    assert refused >= 2 * 9
