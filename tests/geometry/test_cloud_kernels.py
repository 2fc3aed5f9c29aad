"""The compiled kernels of :mod:`taskqp.geometry.cloud_kernels` against their numpy twins
(bit-equal), and point clouds on both paths against each other and brute force, on the
same inputs, hostile ones included. Without numba the kernel tests skip; the numpy
path is tested alone (here and in the other cloud tests)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from cloud_paths import compiled, numpy_path
from test_cloud_blocks import moving_boom, scan_tunnel
from test_cloud_grid import awkward_cloud, check

import taskqp.geometry.point_cloud as point_cloud
from taskqp.errors import ObstacleError
from taskqp.geometry.cloud_grid import BOUND_BLOCK, Lattice, Marks
from taskqp.geometry.cloud_kernels import (
    nearest_bits_numpy,
    scan_marked_numpy,
    store_columns_numpy,
)
from taskqp.geometry.distance import AvoidancePoints, DistanceQuery
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.validation import MAX_EXTENT


def _same_store(a: tuple, b: tuple) -> None:  # type: ignore[type-arg]
    assert a[5] == b[5]  # the count of invalid points
    if a[5] == 0:
        for x, y in zip(a[:3], b[:3], strict=True):
            np.testing.assert_array_equal(x, y)
        assert a[3] == b[3] and a[4] == b[4]


@pytest.mark.parametrize("n", [1, 7, 1023, 1024, 1025, 9000])
def test_store_columns_matches_its_twin(rng, n: int) -> None:
    """Copy, run boxes and bounds bit-equal; the invalid points counted alike (NaN, ±inf,
    beyond the range, on the boundary), also for an input with strides."""
    k = compiled()
    P = rng.uniform(-50, 50, (n, 3))
    _same_store(k.store_columns(P, BOUND_BLOCK, MAX_EXTENT),
                store_columns_numpy(P, BOUND_BLOCK, MAX_EXTENT))
    _same_store(k.store_columns(P, 5, MAX_EXTENT), store_columns_numpy(P, 5, MAX_EXTENT))
    wide = np.repeat(P, 2, axis=0)[::2]  # every other row: strides of two rows
    _same_store(k.store_columns(wide, 64, MAX_EXTENT), store_columns_numpy(wide, 64, MAX_EXTENT))
    Q = P.copy()
    Q[0, 0] = MAX_EXTENT  # on the boundary: valid
    Q[-1, 2] = -MAX_EXTENT
    got = k.store_columns(Q, 64, MAX_EXTENT)
    assert got[5] == 0
    _same_store(got, store_columns_numpy(Q, 64, MAX_EXTENT))
    for bad in (np.nan, np.inf, -np.inf, 2 * MAX_EXTENT, -1.5 * MAX_EXTENT):
        Q = P.copy()
        rows = rng.choice(n, min(n, 3), replace=False)
        Q[rows, rng.integers(0, 3, rows.size)] = bad
        got = k.store_columns(Q, 64, MAX_EXTENT)
        assert got[5] == rows.size
        _same_store(got, store_columns_numpy(Q, 64, MAX_EXTENT))
    Q = P.copy()
    Q[0] = [np.inf, -np.inf, 0.0]  # inf + (-inf): NaN in the sum, caught
    assert k.store_columns(Q, 64, MAX_EXTENT)[5] == 1
    into = np.empty((3, n))  # written into a given buffer
    assert k.store_columns(P, 64, MAX_EXTENT, into)[0] is into
    np.testing.assert_array_equal(into, P.T)


def _marks_for(boom, rng, P: np.ndarray, cell: float, k: int) -> tuple[Lattice, Marks]:
    geom = RobotGeometry(boom)
    boom.update(moving_boom(boom, rng, k))
    geom.update(boom)
    lat = Lattice(float(P.min()), float(P.max()), cell)
    m = Marks(lat, len(geom))
    m.mark(geom.A, geom.B, np.full(len(geom), 2.0), 0.3 * lat.cell, 1 << 20)
    return lat, m


@pytest.mark.parametrize("order", ["scan", "shuffled"])
def test_scan_marked_matches_its_twin(boom, rng, order: str) -> None:
    """The points in marked cells and their bits, in increasing order: the culled kernel
    (run boxes against the marked cells' box and the segments' boxes) equals the twin that
    keys every point; without run boxes, and with no cell marked, too."""
    k = compiled()
    P = scan_tunnel(rng)
    if order == "shuffled":
        P = P[rng.permutation(P.shape[0])]
    C, lo, hi, _, _, _ = store_columns_numpy(P, BOUND_BLOCK, MAX_EXTENT)
    n = C.shape[1]
    for step in range(4):
        lat, m = _marks_for(boom, rng, P, 0.25, 7 * step)
        want_idx, want_bits = scan_marked_numpy(C, lat.inv, lat.f0, lat.side, m.table)
        assert want_idx.size > 0
        for blocks, seg_boxes in (((lo, hi), m.seg_boxes), ((lo, hi), None), (None, None)):
            idx, out = np.empty(n, dtype=np.intp), np.empty(n, dtype=m.table.dtype)
            h = k.scan_marked(C, blocks, m.box, seg_boxes, BOUND_BLOCK, lat.inv, lat.f0,
                              lat.side, m.table, idx, out)
            np.testing.assert_array_equal(idx[:h], want_idx)
            np.testing.assert_array_equal(out[:h], want_bits)
    idx, out = np.empty(n, dtype=np.intp), np.empty(n, dtype=np.uint8)
    assert k.scan_marked(C, (lo, hi), None, None, BOUND_BLOCK, lat.inv, lat.f0, lat.side,
                         m.table, idx, out) == 0  # no cell marked
    far = Lattice(100.0, 101.0, 0.1)  # points outside the lattice: -1 (the numpy path's)
    assert k.scan_marked(C, None, m.box, None, BOUND_BLOCK, far.inv, far.f0, far.side,
                         np.ones(far.cells, dtype=np.uint8), idx, out) == -1


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "uint32", "uint64"])
@pytest.mark.parametrize("K", [1, 5, 11, 70])
def test_nearest_bits_matches_its_twin_bit_for_bit(rng, dtype: str, K: int) -> None:
    """Segments (some of zero length: spheres), points with random bits (more segments
    than bits: bit k mod W), ties (repeated points): the same segments, points, distances
    and feet, bit-equal; brute force over each segment's own points agrees."""
    k = compiled()
    width = 8 * np.dtype(dtype).itemsize
    A = rng.uniform(-1, 1, (K, 3))
    B = A + rng.uniform(-0.5, 0.5, (K, 3))
    B[::3] = A[::3]  # spheres
    for n in (0, 1, 3, 255, 256, 257, 2000):
        X = rng.uniform(-2, 2, (n, 3))
        if n > 10:
            X[n // 2:n // 2 + 5] = X[3]  # ties: the first in order wins
        bits = rng.integers(0, 1 << min(width, 62), n, dtype=np.uint64).astype(dtype)
        bits[::7] = 0
        for Xv in (X, np.ascontiguousarray(X.T).T):  # rows, or a view of columns
            got = k.nearest_bits(Xv, bits, A, B)
            want = nearest_bits_numpy(Xv, bits, A, B)
            for g, w in zip(got, want, strict=True):
                np.testing.assert_array_equal(g, w)
        segs, j, d, _ = got
        for s, jj, dd in zip(segs.tolist(), j.tolist(), d.tolist(), strict=True):
            own = np.flatnonzero((bits.astype(np.uint64) >> np.uint64(s % width)) & np.uint64(1))
            D = B[s] - A[s]
            L2 = float(D @ D)
            t = np.clip((X[own] - A[s]) @ D / L2, 0, 1) if L2 > 0 else np.zeros(own.size)
            dist = np.linalg.norm(X[own] - (A[s] + t[:, None] * D), axis=1)
            assert dd == pytest.approx(dist.min(), abs=1e-12)
            assert jj in own.tolist()


def _run(boom, rng, frames: list[np.ndarray], kern: bool, monkeypatch, **kw
         ) -> list[AvoidancePoints]:
    """One cloud replaced by ``frames`` while the boom moves (the same motion each run),
    queried each frame; on the kernels' path or the numpy path."""
    with monkeypatch.context() as mp:
        if not kern:
            numpy_path(mp)
        geom = RobotGeometry(boom)
        cloud = PointCloud(frames[0], **kw)
        assert (cloud._kern is not None) == kern
        qry = DistanceQuery(geom, [cloud], 0.4, per="shape")
        out = []
        for i, frame in enumerate(frames):
            boom.update(moving_boom(boom, np.random.default_rng(0), i))
            geom.update(boom)
            if i:
                cloud.set_points(frame)
            ap = qry.compute(boom)
            check(ap, geom, frame, 0.4, qry.horizon)
            out.append(ap)
        return out


def _same(a: list[AvoidancePoints], b: list[AvoidancePoints]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.geometry_indices, y.geometry_indices)
        np.testing.assert_allclose(x.distances, y.distances, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x.obstacle_points, y.obstacle_points, rtol=0, atol=1e-12)
        assert x.clearance == pytest.approx(y.clearance, abs=1e-12)


@pytest.mark.parametrize("order", ["scan", "shuffled", "awkward"])
def test_both_paths_agree_on_replaced_frames(boom, rng, monkeypatch, order: str) -> None:
    """A new frame every cycle while the boom moves: both paths give the same rows (the
    dense numpy evaluation and the kernels' pairs: distances within 1e-12) and both match
    brute force every cycle."""
    compiled()
    if order == "awkward":  # duplicates, points on the axes and at their ends
        geom = RobotGeometry(boom)
        boom.update(boom.neutral())
        geom.update(boom)
        base = awkward_cloud(rng, geom, 12000)
    else:
        base = scan_tunnel(rng)
    perm = rng.permutation(base.shape[0]) if order == "shuffled" else None
    frames = []
    for _ in range(12):
        f = base + rng.normal(scale=0.003, size=base.shape)
        frames.append(f if perm is None else f[perm])
    _same(_run(boom, rng, frames, True, monkeypatch), _run(boom, rng, frames, False, monkeypatch))


def test_hostile_frames_on_both_paths(boom, rng, monkeypatch) -> None:
    """NaN, inf and out-of-range points raise the same ObstacleError on both paths (the
    previous points kept), or are dropped alike; an empty frame raises or empties the cloud
    alike; a frame with no point near the boom gives no rows on either; points exactly at
    the origin are dropped and counted alike; int and float32 frames are accepted alike."""
    compiled()
    base = scan_tunnel(rng)
    bad = base.copy()
    bad[[5, 5000, 9000], [0, 1, 2]] = [np.nan, np.inf, -2e7]
    far = base + np.array([0.0, 0.0, 500.0])  # nothing within reach
    results = {}
    for kern in (True, False):
        with monkeypatch.context() as mp:
            if not kern:
                numpy_path(mp)
            geom = RobotGeometry(boom)
            boom.update(boom.neutral())
            geom.update(boom)
            strict = PointCloud(base)
            loose = PointCloud(base, on_invalid="drop")
            qs = DistanceQuery(geom, [strict], 0.4, per="shape")
            ql = DistanceQuery(geom, [loose], 0.4, per="shape")
            qs.compute(boom)
            msgs = []
            for frame in (bad, np.zeros((0, 3))):
                with pytest.raises(ObstacleError) as err:
                    strict.set_points(frame)
                msgs.append(str(err.value))
                np.testing.assert_array_equal(strict.points, base)
            check(qs.compute(boom), geom, base, 0.4, qs.horizon)
            loose.set_points(bad)
            dropped = loose.dropped
            rows_bad = ql.compute(boom)
            check(rows_bad, geom, np.delete(bad, [5, 5000, 9000], axis=0), 0.4, ql.horizon)
            loose.set_points(np.zeros((0, 3)))
            empty = (loose.is_empty, len(ql.compute(boom)))
            loose.set_points(far)
            none_near = ql.compute(boom)
            assert len(none_near) == 0
            # the cloud's frame at a point of the boom: its zero-range points are candidates
            o = 0.5 * (geom.A[2] + geom.B[2])
            at0 = base - o
            at0[[10, 20]] = 0.0
            shifted = PointCloud(base - o, position=o)
            q0 = DistanceQuery(geom, [shifted], 0.4, per="shape")
            q0.compute(boom)
            shifted.set_points(at0)
            rows0 = q0.compute(boom)
            check(rows0, geom, np.delete(at0, [10, 20], axis=0) + o, 0.4, q0.horizon)
            origin = shifted.index_info["origin_points_dropped"]
            strict.set_points(np.rint(base * 100).astype(np.int64))
            rows_int = qs.compute(boom)
            strict.set_points(base.astype(np.float32))
            rows_f32 = qs.compute(boom)
            results[kern] = (msgs, dropped, rows_bad, empty, none_near.clearance, rows0, origin,
                             rows_int, rows_f32)
    a, b = results[True], results[False]
    assert a[0] == b[0] and a[1] == b[1] == 3 and a[3] == b[3] == (True, 0)
    assert a[4] == b[4] and a[6] == b[6] == 2
    for i in (2, 5, 7, 8):
        _same([a[i]], [b[i]])


def test_kernel_path_cycles_two_buffers(rng) -> None:
    """A scanner's frames of one size cycle through two buffers on the kernels' path too
    (where reference counts are exact), and a view handed out is never written over."""
    compiled()
    frames = [rng.uniform(-1, 1, (3000, 3)) for _ in range(3)]
    cloud = PointCloud(frames[0])
    seen = set()
    for i in range(1, 7):
        cloud.set_points(frames[i % 3])
        seen.add(id(cloud._cols))
        np.testing.assert_array_equal(cloud.points, frames[i % 3])
    if point_cloud._REFCOUNT_EXACT:
        assert len(seen) == 2
    held = cloud.points
    for i in range(4):
        cloud.set_points(frames[i % 3])
    np.testing.assert_array_equal(held, frames[0])


def test_the_choice_is_made_at_the_first_cloud_not_at_import() -> None:
    """``import taskqp`` loads no numba; the first point cloud does (when installed), and
    TASKQP_NUMBA=0 keeps the numpy path."""
    code = ("import sys, numpy as np, taskqp\n"
            "from taskqp.geometry.point_cloud import PointCloud\n"
            "a = 'numba' in sys.modules\n"
            "c = PointCloud(np.ones((3, 3)))\n"
            "print(a, c._kern is not None)\n")
    env = dict(os.environ)
    for flag, want in (("1", None), ("0", "False False")):
        env["TASKQP_NUMBA"] = flag
        got = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True).stdout.split()
        assert got[0] == "False"
        if want is not None:
            assert " ".join(got) == want
        else:
            try:
                import numba  # noqa: F401
            except ImportError:
                assert got[1] == "False"
            else:
                assert got[1] == "True"


def test_kernels_do_not_compile_for_other_types(rng) -> None:
    """Fixed signatures: an argument of another type raises instead of compiling (no
    compilation can happen inside a control cycle)."""
    k = compiled()
    P = rng.uniform(-1, 1, (100, 3)).astype(np.float32)
    with pytest.raises(TypeError):
        k._store(P, np.empty((3, 100)), np.empty((3, 1)), np.empty((3, 1)), 128)
