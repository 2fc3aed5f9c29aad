"""The per-(point, segment) evaluation of scanned and gathered cloud candidates
(taskqp.geometry.cloud_grid.bit_pairs / nearest_pairs), the two ways of listing the
cells near segments, and clouds replaced every cycle by awkward frames (all far, all
near, empty, NaN) — all against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cloud_paths import numpy_path
from geometry_support import seg_dist
from test_cloud_grid import awkward_cloud, check

import taskqp.geometry.cloud_grid as cg
import taskqp.geometry.point_cloud as point_cloud
from taskqp.errors import ObstacleError
from taskqp.geometry.cloud_grid import Lattice, Marks, bit_pairs, nearest_pairs
from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry


@pytest.mark.parametrize(("dtype", "K"), [(np.uint8, 5), (np.uint8, 8), (np.uint8, 19),
                                          (np.uint16, 12), (np.uint64, 64)])
def test_bit_pairs_name_exactly_the_set_bits(rng, dtype, K: int) -> None:
    """Segment k gets point i when bit k mod W of its bits is set (K > W: aliased bits
    name a superset), grouped by segment with points in increasing order."""
    n = 300
    width = 8 * np.dtype(dtype).itemsize
    bits = rng.integers(0, 1 << min(width, 62), n, dtype=np.int64).astype(dtype)
    bits[:7] = 0
    out = bit_pairs(bits, n, K, 1 << 20)
    assert out is not None
    seg, pt = out
    expected = [(k, i) for k in range(K) for i in range(n)
                if (int(bits[i]) >> (k % width)) & 1]
    assert list(zip(seg.tolist(), pt.tolist(), strict=True)) == expected
    assert bit_pairs(bits, n, K, len(expected) - 1) is None  # over the budget
    every = bit_pairs(None, n, K, 1 << 20)
    assert every is not None and every[0].size == K * n


def test_nearest_pairs_match_brute_force(rng) -> None:
    X = rng.uniform(-1, 1, (2000, 3))
    X = np.vstack([X, X[:100]])  # duplicates: ties between equal points
    K = 6
    A, B = rng.uniform(-1, 1, (K, 3)), rng.uniform(-1, 1, (K, 3))
    B[2] = A[2]  # a sphere
    keep = rng.uniform(size=(K, X.shape[0])) < 0.3
    keep[4] = False  # a segment with no pair
    seg, pt = np.nonzero(keep)
    segs, j, d, foot, d2 = nearest_pairs(X, A, B, seg, pt)
    assert segs.tolist() == [k for k in range(K) if keep[k].any()]
    for r, k in enumerate(segs.tolist()):
        dk, _ = seg_dist(X[keep[k]], A[k], B[k])
        assert d[r] == pytest.approx(dk.min(), abs=1e-12)
        assert keep[k, j[r]]  # the witness is one of the segment's own points
        dj, fj = seg_dist(X[j[r]][None], A[k], B[k])
        assert dj[0] == pytest.approx(dk.min(), abs=1e-12)
        np.testing.assert_allclose(foot[r], fj[0], atol=1e-12)
    full, _ = zip(*(seg_dist(X[i][None], A[k], B[k]) for k, i in zip(seg, pt, strict=True)),
                  strict=True)
    np.testing.assert_allclose(np.sqrt(d2), np.concatenate(full), atol=1e-12)


@pytest.mark.parametrize("cell", [0.05, 0.3])
def test_cells_near_the_same_whole_or_box_by_box(rng, monkeypatch, cell: float) -> None:
    """The column-wise test of the cells near the segments gives every cell of the one-shot
    test (and a few more at the ends of oblique segments), distinct, and marks taken
    that way hold every point within reach."""
    P = rng.uniform(-2, 3, (4000, 3))
    A, B = rng.uniform(-1, 2, (5, 3)), rng.uniform(-1, 2, (5, 3))
    B[0] = A[0]
    reach = rng.uniform(0.1, 0.8, 5)
    lat = Lattice(float(P.min()), float(P.max()), cell)
    monkeypatch.setattr(cg, "FLAT_CELLS", 1 << 40)
    whole = lat.cells_near(A, B, reach, 1 << 24)
    monkeypatch.setattr(cg, "FLAT_CELLS", 0)
    boxes = lat.cells_near(A, B, reach, 1 << 24)
    assert whole is not None and boxes is not None
    for a, b in zip(whole, boxes, strict=True):
        assert np.unique(b).size == b.size and set(a.tolist()) <= set(b.tolist())
        assert b.size <= 1.2 * a.size + 2
    m = Marks(lat, 5)
    m.mark(A, B, reach, 0.0, 1 << 24)
    assert np.array_equal(m.ukeys, np.unique(np.concatenate(boxes)))
    keys = lat.keys(P, np.empty_like(P), np.empty(len(P)), np.empty(len(P), dtype=np.intp))
    for k in range(5):
        inside = seg_dist(P, A[k], B[k])[0] <= reach[k]
        assert np.all(m.table[keys[inside]] & m.bit[k])


def _frames(rng, geom: RobotGeometry, horizon: float) -> list[tuple[str, np.ndarray]]:
    """Awkward replacement frames around the boom's shapes."""
    lo, hi = geom.A.min(axis=0) - 1.0, geom.A.max(axis=0) + 1.0
    k = int(np.argmax(np.linalg.norm(geom.B - geom.A, axis=1)))
    mid = 0.5 * (geom.A[k] + geom.B[k])
    far = rng.uniform(lo, hi, (3000, 3)) + (hi - lo + 4.0 * horizon)  # beyond every reach
    near = mid + rng.normal(0.0, 0.05, (20_000, 3))  # a dense blob on one shape
    return [("awkward", awkward_cloud(rng, geom, 3000)), ("far", far), ("near", near),
            ("near+far", np.vstack([near[:5000], far])),
            ("one point", mid[None] + 0.3), ("awkward", awkward_cloud(rng, geom, 2000))]


@pytest.mark.parametrize("replaced_every", [1, 3])
def test_replaced_awkward_frames_match_brute_force(boom, rng, replaced_every: int) -> None:
    """A cloud replaced by frames all far, all near, one point, empty or with NaN rows
    (``on_invalid='drop'``): every cycle exact; a frame of only invalid rows leaves an
    empty cloud (no rows, infinite clearance); the next frame is exact again."""
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    geom.update(boom)
    rho0 = 0.6
    cloud = PointCloud(awkward_cloud(rng, geom, 1000), on_invalid="drop")
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    frames = _frames(rng, geom, qry.horizon)
    k = 0
    for _ in range(2):
        for name, P in frames:
            for rep in range(replaced_every):
                q = np.clip(q + rng.normal(0, 0.003, q.shape), boom.lower, boom.upper)
                boom.update(q)
                geom.update(boom)
                if rep == 0:
                    bad = P.copy()
                    if k % 2:  # NaN and inf rows: dropped, the rest is the cloud
                        bad = np.vstack([P, [[np.nan, 0, 0], [0, np.inf, 1]]])
                    cloud.set_points(bad)
                    assert cloud.size == P.shape[0], name
                check(qry.compute(boom), geom, P, rho0, qry.horizon)
                k += 1
        cloud.set_points(np.full((4, 3), np.nan))  # nothing valid: empty
        assert cloud.is_empty
        ap = qry.compute(boom)
        assert len(ap) == 0 and ap.clearance == math.inf


def test_a_rejected_frame_keeps_the_previous_points(boom, rng) -> None:
    """``on_invalid='raise'``: a frame with a NaN raises and the cloud keeps its points
    (and its spare buffer) — the next query is exact for the previous frame."""
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    geom.update(boom)
    P0, P1 = awkward_cloud(rng, geom, 2000), awkward_cloud(rng, geom, 2000)
    cloud = PointCloud(P0)
    qry = DistanceQuery(geom, [cloud], 0.6, per="shape")
    cloud.set_points(P1)
    check(qry.compute(boom), geom, P1, 0.6, qry.horizon)
    bad = P0.copy()
    bad[17, 1] = np.nan
    with pytest.raises(ObstacleError, match="NaN"):
        cloud.set_points(bad)
    np.testing.assert_array_equal(cloud.points, P1)
    check(qry.compute(boom), geom, P1, 0.6, qry.horizon)
    cloud.set_points(P0)
    check(qry.compute(boom), geom, P0, 0.6, qry.horizon)


def test_replaced_points_never_overwrite_an_array_someone_holds(rng) -> None:
    """set_points reuses the buffer of the points replaced two calls before only when
    nothing outside the cloud refers to it (a view from ``points`` keeps it)."""
    frames = [rng.uniform(-1, 1, (500, 3)) for _ in range(4)]
    cloud = PointCloud(frames[0])
    held = cloud.points
    for i in range(1, 8):
        cloud.set_points(frames[i % 4])
        np.testing.assert_array_equal(cloud.points, frames[i % 4])
    np.testing.assert_array_equal(held, frames[0])  # never written into
    cloud.set_points(frames[1])
    first = cloud.points.__array_interface__["data"][0]
    cloud.set_points(frames[2])
    cloud.set_points(frames[3])  # nothing holds frames[1]'s copy: its buffer is reused
    if point_cloud._REFCOUNT_EXACT:  # (only where reference counts prove it unheld)
        assert cloud.points.__array_interface__["data"][0] == first
    np.testing.assert_array_equal(cloud.points, frames[3])
    cloud.set_points(frames[0].astype(np.float32))  # other dtypes are copied as float64
    np.testing.assert_array_equal(cloud.points, frames[0].astype(np.float32))
    assert cloud.points.dtype == np.float64


def test_no_buffer_is_reused_where_reference_counts_are_not_exact(rng, monkeypatch) -> None:
    """On interpreters whose reference counts may under-count (Python 3.14's borrowed
    stack references, free-threaded builds) every frame gets a new array."""
    numpy_path(monkeypatch)  # the test inspects the numpy path's parts
    frames = [rng.uniform(-1, 1, (300, 3)) for _ in range(3)]
    reused = []
    real_copyto = np.copyto

    def spy(dst: np.ndarray, src: np.ndarray, **kw: object) -> None:
        reused.append(dst.shape)  # the spare path is the module's only copyto
        real_copyto(dst, src, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(point_cloud.np, "copyto", spy)
    for exact in (True, False):
        monkeypatch.setattr(point_cloud, "_REFCOUNT_EXACT", exact)
        reused.clear()
        cloud = PointCloud(frames[0])
        for i in range(6):
            cloud.set_points(frames[i % 3])
            np.testing.assert_array_equal(cloud.points, frames[i % 3])
        # where counts are exact (this CPython) the spare is reused; else never
        assert bool(reused) == (exact and point_cloud.sys.version_info < (3, 14)), exact


def test_scans_cull_by_the_marked_slab_exactly(boom, rng, monkeypatch) -> None:
    """A replaced tunnel scan whose walls lie outside the slab of marked cells along one
    axis: the scan computes cell keys only for the points inside the slab (one
    coordinate test first) and stays exact; a frame whose points all lie in the slab
    skips the test for a while, still exact."""
    numpy_path(monkeypatch)  # the test inspects the numpy path's parts
    from geometry_support import tunnel_cloud

    geom = RobotGeometry(boom)
    q = boom.neutral()
    rho0 = 0.6
    P = tunnel_cloud(rng, 20_000)
    P[:, 1] *= 2.5  # walls pushed out sideways: most points beyond the robot's reach in y
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    keyed: list[int] = []
    real = Lattice.col_keys

    def spy(self, C, *args):  # type: ignore[no-untyped-def]
        keyed.append(C.shape[1])
        return real(self, C, *args)

    monkeypatch.setattr(Lattice, "col_keys", spy)
    for k in range(12):
        q = np.clip(q + rng.normal(0, 0.01, q.shape), boom.lower, boom.upper)
        boom.update(q)
        geom.update(boom)
        frame = P + rng.normal(0, 0.003, P.shape) if k != 6 else \
            geom.A[-1] + rng.normal(0, 0.2, (3000, 3))  # all near: no cull pays
        cloud.set_points(frame)
        check(qry.compute(boom), geom, frame, rho0, qry.horizon)
    assert min(keyed[1:6]) < 0.5 * P.shape[0]  # culled scans
    assert 3000 in keyed[6:]  # the all-near frame keyed whole


def test_a_point_at_the_edge_of_the_slab_is_kept(boom, rng) -> None:
    """The slab cull keeps a point just within reach of the segment end that bounds the
    marked cells along the slab's axis (the only point near the robot)."""
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    geom.update(boom)
    rho0 = 0.6
    far = rng.uniform(-1, 1, (4000, 3)) + np.array([0.0, 40.0, 0.0])
    cloud = PointCloud(np.vstack([far, -far]))
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    qry.compute(boom)
    for sign in (1.0, -1.0):
        for _ in range(2):  # the second frame: the marks and slab of the first
            assert cloud._marks is not None and cloud._marks.slab is not None
            ax = cloud._marks.slab[0]
            ends = np.vstack([geom.A, geom.B])
            i = int(np.argmax(sign * ends[:, ax])) % len(geom)
            e = np.zeros(3)
            e[ax] = sign
            p = ends[int(np.argmax(sign * ends[:, ax]))] + e * 0.97 * (geom[i].radius
                                                                      + qry.horizon)
            frame = np.vstack([far, -far, p[None]])
            cloud.set_points(frame)
            check(qry.compute(boom), geom, frame, rho0, qry.horizon)
