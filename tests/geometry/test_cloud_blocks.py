"""Block boxes of a replaced cloud (runs of consecutive points, a sensor's scan order):
their bounds against brute force, and scans that keep only the blocks meeting the marked
cells and some segment's own box of cells — in scan order, shuffled (no block is far),
with a lone near point in a far block, between two far segments, and with invalid points —
every cycle against brute force over all points."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from cloud_paths import numpy_path
from test_cloud_grid import check

import taskqp.geometry.point_cloud as point_cloud
from taskqp.errors import ObstacleError
from taskqp.geometry.cloud_grid import BOUND_BLOCK, block_bounds, block_runs
from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry


def scan_tunnel(rng: np.random.Generator, spacing: float = 0.1) -> np.ndarray:
    """Walls (y = ±3 m), roof (z = 5.5 m) and face (x = 7 m) of a tunnel in scan order
    (row by row, as a scanner lists them), 1 cm noise."""
    xs = np.arange(0.0, 7.0, spacing)
    ys = np.arange(-3.0, 3.0 + 1e-9, spacing)
    zs = np.arange(0.0, 5.5 + 1e-9, spacing)
    X, Z = np.meshgrid(xs, zs)
    walls = [np.c_[X.ravel(), np.full(X.size, y), Z.ravel()] for y in (-3.0, 3.0)]
    X, Y = np.meshgrid(xs, ys)
    roof = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 5.5)]
    Y, Z = np.meshgrid(ys, zs)
    face = np.c_[np.full(Y.size, 7.0), Y.ravel(), Z.ravel()]
    P = np.vstack([*walls, roof, face])
    return P + rng.normal(scale=0.01, size=P.shape)


def _count_keyed_blocks(monkeypatch) -> list[int]:  # type: ignore[no-untyped-def]
    """Spy on ``block_runs``: the list it returns gets, per call, the number of blocks
    whose points a replaced scan keyed."""
    kept: list[int] = []
    real = block_runs

    def spy(blocks, size, n, gap=0):  # type: ignore[no-untyped-def]
        out = real(blocks, size, n, gap)
        kept.append(sum(b - a for a, b in out))
        return out

    monkeypatch.setattr(point_cloud, "block_runs", spy)
    return kept


@pytest.mark.parametrize("n", [1, 5, 1023, 1024, 1025, 5000])
def test_block_bounds_and_columns_match_brute_force(rng, n: int) -> None:
    C = rng.normal(size=(3, n))
    for size in (1, 7, 1024):
        lo, hi = block_bounds(C, size)
        nb = math.ceil(n / size)
        assert lo.shape == hi.shape == (3, nb)
        for b in range(nb):
            part = C[:, b * size:(b + 1) * size]
            np.testing.assert_array_equal(lo[:, b], part.min(axis=1))
            np.testing.assert_array_equal(hi[:, b], part.max(axis=1))
        pick = np.flatnonzero(rng.uniform(size=nb) < 0.5)
        want = np.concatenate([C[:, b * size:(b + 1) * size] for b in pick.tolist()] +
                              [C[:, :0]], axis=1)
        runs = block_runs(pick, size, n)
        np.testing.assert_array_equal(
            np.concatenate([C[:, a:b] for a, b in runs] + [C[:, :0]], axis=1), want)
        stretches = 1 + int(np.count_nonzero(np.diff(pick) != 1)) if pick.size else 0
        assert len(runs) == stretches
        assert all(a < b <= n for a, b in runs)
        assert all(b0 < a1 for (_, b0), (a1, _) in itertools.pairwise(runs))
        for gap in (1, 2, 5):  # stretches at most gap blocks apart merged, blocks between kept
            merged = block_runs(pick, size, n, gap)
            cover = np.zeros(nb, dtype=bool)
            for a, b in merged:
                cover[a // size:-(-b // size)] = True
            assert np.all(cover[pick]) and all(a < b <= n for a, b in merged)
            assert all(a1 - b0 > gap * size for (_, b0), (a1, _) in itertools.pairwise(merged))
            assert all(a // size in pick.tolist() and -(-b // size) - 1 in pick.tolist()
                       for a, b in merged)
    C[1, n // 2] = np.nan
    lo, hi = block_bounds(C, 7)
    assert np.isnan(lo[1, n // 2 // 7]) and np.isnan(hi[1, n // 2 // 7])
    assert np.isnan(lo).sum() == np.isnan(hi).sum() == 1


def moving_boom(boom, rng: np.random.Generator, k: int) -> np.ndarray:
    q0 = boom.neutral()
    span = 0.25 * (boom.upper - boom.lower)
    span = np.where(np.isfinite(span), np.minimum(span, 0.6), 0.6)
    phase = np.random.default_rng(5).uniform(0, 2 * math.pi, q0.shape)
    return np.clip(q0 + span * np.sin(2 * math.pi * k / 40 + phase), boom.lower, boom.upper)


@pytest.mark.parametrize("order", ["scan", "scan, runs gathered", "shuffled"])
def test_replaced_frames_cull_by_blocks_exactly(boom, rng, monkeypatch, order: str) -> None:
    """A new tunnel scan every cycle while the boom moves: in scan order the scans key only
    the points of the blocks meeting the marked cells (in place, or gathered first when
    they make more than MAX_RUNS stretches); shuffled, no block is far and the scans fall
    back to the slab or to every point. Exact every cycle either way."""
    numpy_path(monkeypatch)  # the test inspects the numpy path's parts
    if order.endswith("gathered"):
        monkeypatch.setattr(point_cloud, "MAX_RUNS", 1)
    geom = RobotGeometry(boom)
    rho0 = 0.4
    base = scan_tunnel(rng)
    assert base.shape[0] >= point_cloud.BLOCKS_MIN * BOUND_BLOCK
    perm = rng.permutation(base.shape[0]) if order == "shuffled" else None
    cloud = PointCloud(base)
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    kept = _count_keyed_blocks(monkeypatch)
    for k in range(24):
        boom.update(moving_boom(boom, rng, k))
        geom.update(boom)
        frame = base + rng.normal(scale=0.003, size=base.shape)
        if perm is not None:
            frame = frame[perm]
        cloud.set_points(frame)
        check(qry.compute(boom), geom, frame, rho0, qry.horizon)
    assert cloud.scans >= 20  # replaced frames are scanned, not indexed
    if order.startswith("scan"):
        assert len(kept) >= 5 and min(kept) <= 0.5 * base.shape[0]
    else:
        assert not kept


def test_a_lone_near_point_in_a_far_block_is_kept(boom, rng) -> None:
    """Far points in scan order with one point within reach of the boom in the middle of
    a block (that block's box then reaches the robot): found exactly, frame after frame,
    wherever in the block it sits."""
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    geom.update(boom)
    rho0 = 0.6
    far = scan_tunnel(rng) + np.array([0.0, 0.0, 30.0])
    cloud = PointCloud(far)
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    qry.compute(boom)
    i = int(rng.integers(len(geom)))
    for at in (0, BOUND_BLOCK // 2, BOUND_BLOCK - 1, far.shape[0] - 1):
        frame = far.copy()
        frame[5 * BOUND_BLOCK + at if at < far.shape[0] - 1 else at] = \
            geom.B[i] + np.array([0.0, 0.0, geom[i].radius + 0.3])
        cloud.set_points(frame)
        ap = qry.compute(boom)
        check(ap, geom, frame, rho0, qry.horizon)
        assert len(ap) >= 1


@pytest.mark.parametrize("on_invalid", ["raise", "drop"])
def test_invalid_points_in_a_large_frame(boom, rng, on_invalid: str) -> None:
    """NaN, inf and out-of-range points in a frame large enough for block boxes: raised
    (the previous points kept) or dropped (the blocks of the points left used)."""
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    geom.update(boom)
    rho0 = 0.4
    base = scan_tunnel(rng)
    cloud = PointCloud(base, on_invalid=on_invalid)  # type: ignore[arg-type]
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    check(qry.compute(boom), geom, base, rho0, qry.horizon)
    for _ in range(3):  # the spare buffer in use from the second frame on
        bad = base + rng.normal(scale=0.003, size=base.shape)
        rows = rng.choice(base.shape[0], 3, replace=False)
        bad[rows[0], 0] = np.nan
        bad[rows[1], 2] = np.inf
        bad[rows[2], 1] = -2e7
        if on_invalid == "raise":
            with pytest.raises(ObstacleError, match="NaN"):
                cloud.set_points(bad)
            np.testing.assert_array_equal(cloud.points, base)
            check(qry.compute(boom), geom, base, rho0, qry.horizon)
        else:
            cloud.set_points(bad)
            assert cloud.dropped == 3
            good = np.delete(bad, rows, axis=0)
            np.testing.assert_array_equal(cloud.points, good)
            check(qry.compute(boom), geom, good, rho0, qry.horizon)


def test_segment_boxes_hold_their_segments_cells(rng) -> None:
    """Each segment's box (Marks.seg_boxes) holds every point of every cell marked for it:
    brute force over points drawn inside the marked cells, for segments far apart, a
    sphere, and a segment with no cell (outside the lattice)."""
    from taskqp.geometry.cloud_grid import Lattice, Marks
    lat = Lattice(-1.0, 12.0, 0.25)
    A = np.array([[0.0, 0.0, 0.0], [10.0, 1.0, 2.0], [5.0, 5.0, 5.0], [40.0, 40.0, 40.0]])
    B = A + np.array([[1.0, 0.5, 0.0], [0.0, 0.0, 1.5], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    reach = np.array([0.6, 0.9, 0.4, 0.3])
    m = Marks(lat, 4)
    m.mark(A, B, reach, 0.05, 1 << 22)
    assert m.seg_boxes is not None
    slo, shi = m.seg_boxes
    n = lat.side
    with_cells = [k for k in range(4) if np.any(m.table & m.bit[k])]
    assert with_cells == [0, 1, 2] and slo.shape == (3, 3)
    for col, k in enumerate(with_cells):
        keys = np.flatnonzero(m.table & m.bit[k])
        idx = np.stack((keys // (n * n), (keys // n) % n, keys % n), axis=1)
        P = (idx + lat.f0 + rng.uniform(0.0, 1.0, idx.shape)) * lat.cell  # inside the cells
        lo, hi = slo[:, col], shi[:, col]
        assert np.all((lo <= P) & (hi >= P))


def test_blocks_between_far_segments_are_not_keyed(rng, monkeypatch) -> None:
    """Two segments 10 m apart: the blocks of points between them meet the box of all the
    marked cells but no segment's own box, so a scan keys only the blocks near each
    segment; the nearest points are exact (brute force)."""
    numpy_path(monkeypatch)  # the test inspects the numpy path's parts
    near0 = rng.uniform(-0.5, 0.5, (BOUND_BLOCK, 3)) + np.array([0.5, 0.0, 1.0])
    mid = rng.uniform(-0.5, 0.5, (8 * BOUND_BLOCK, 3)) + np.array([5.0, 0.0, 0.5])
    near1 = rng.uniform(-0.5, 0.5, (BOUND_BLOCK, 3)) + np.array([10.0, 0.0, 1.0])
    P = np.vstack([near0, mid, near1])
    cloud = PointCloud(P)
    A = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    B = A + np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    reach = np.array([0.8, 0.8])
    kept = _count_keyed_blocks(monkeypatch)
    for _ in range(3):
        frame = P + rng.normal(scale=0.01, size=P.shape)
        cloud.set_points(frame)
        segs, X, d, _ = cloud.nearest(A, B, reach, 0.2)
        for s, x, dist in zip(segs.tolist(), X, d.tolist(), strict=True):
            D = B[s] - A[s]
            t = np.clip((frame - A[s]) @ D / (D @ D), 0.0, 1.0)
            best = np.sqrt(((frame - (A[s] + t[:, None] * D)) ** 2).sum(axis=1)).min()
            assert dist == pytest.approx(best, abs=1e-12)
            assert np.min(np.abs(frame - x).max(axis=1)) == 0.0
        assert sorted(segs.tolist()) == [0, 1]
    assert kept and max(kept) <= 2 * BOUND_BLOCK  # the middle blocks were never keyed
