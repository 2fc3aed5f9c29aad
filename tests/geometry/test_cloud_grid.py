"""The voxel-grid point-cloud path (taskqp.geometry.cloud_grid) against brute force:
cell marks cover the reach, scans of replaced clouds, the cell index and the shell of a
cloud that stays put, the tightened reach of a scan and its widening, and the rules for
duplicate and zero-range points (issue 12 item 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cloud_paths import numpy_path
from conftest import random_configuration
from geometry_support import one_shape, seg_dist, tunnel_cloud

import taskqp
from taskqp.geometry.cloud_grid import CellIndex, Lattice, Marks, nearest_on_segments, unique_rows
from taskqp.geometry.distance import AvoidancePoints, DistanceQuery
from taskqp.geometry.point_cloud import SCANS_BEFORE_INDEX, PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry


def brute(geom: RobotGeometry, P: np.ndarray) -> np.ndarray:
    """Per shape: min over the points of |p − axis| − r (inf for no point)."""
    if P.shape[0] == 0:
        return np.full(len(geom), math.inf)
    return np.array([seg_dist(P, geom.A[i], geom.B[i])[0].min() - geom[i].radius
                     for i in range(len(geom))])


def check(ap: AvoidancePoints, geom: RobotGeometry, P: np.ndarray, rho0: float,
          horizon: float) -> None:
    """Every shape within rho0 reported with the brute-force distance and a witness that
    is a cloud point at that distance; the clearance exact below the horizon."""
    truth = brute(geom, P)
    expected = {i for i in range(len(geom)) if truth[i] <= rho0}
    assert set(ap.geometry_indices.tolist()) == expected
    for row in range(len(ap)):
        i = int(ap.geometry_indices[row])
        assert ap.distances[row] == pytest.approx(truth[i], abs=1e-9)
        po = ap.obstacle_points[row]
        assert np.min(np.abs(P - po).max(axis=1)) <= 1e-12  # one of the cloud's points
        d, _ = seg_dist(po[None], geom.A[i], geom.B[i])
        assert d[0] - geom[i].radius == pytest.approx(truth[i], abs=1e-9)
    best = truth.min()
    if best <= horizon:
        assert ap.clearance_exact and ap.clearance == pytest.approx(best, abs=1e-9)
    else:
        assert horizon - 1e-12 <= ap.clearance <= best + 1e-12


def awkward_cloud(rng: np.random.Generator, geom: RobotGeometry, n: int) -> np.ndarray:
    """Random points around the robot plus duplicates, points on capsule axes and at
    their ends (distance −r: the exact query locations)."""
    lo, hi = geom.A.min(axis=0) - 1.0, geom.A.max(axis=0) + 1.0
    P = rng.uniform(lo, hi, (n, 3))
    k = int(rng.integers(len(geom)))
    t = rng.uniform(0, 1, 5)[:, None]
    on_axis = geom.A[k] + t * (geom.B[k] - geom.A[k])
    ends = np.vstack([geom.A[k], geom.B[k]])
    dup = P[rng.integers(0, n, n // 10)]
    out = np.vstack([P, on_axis, ends, dup, on_axis[:2]])
    return out[rng.permutation(out.shape[0])]


# ------------------------------------------------------------------ building blocks
def test_marks_cover_every_point_within_reach(rng) -> None:
    P = rng.uniform(-2, 3, (4000, 3))
    A, B = rng.uniform(-1, 2, (5, 3)), rng.uniform(-1, 2, (5, 3))
    B[0] = A[0]  # a sphere
    reach = rng.uniform(0.1, 0.8, 5)
    for cell in (0.05, 0.3, 1.7):
        lat = Lattice(float(P.min()), float(P.max()), cell)
        keys = lat.keys(P, np.empty_like(P), np.empty(len(P)), np.empty(len(P), dtype=np.intp))
        assert keys.min() >= 0 and keys.max() < lat.cells
        m = Marks(lat, 5)
        m.mark(A, B, reach, 0.0, 1 << 20)
        bits = m.table[keys]
        for k in range(5):
            d, _ = seg_dist(P, A[k], B[k])
            inside = d <= reach[k]
            assert np.all(bits[inside] & m.bit[k])


def test_nearest_on_segments_and_cell_index(rng) -> None:
    X = rng.uniform(-1, 1, (3000, 3))
    X = np.vstack([X, X[:500], -0.0 * X[:3]])  # duplicates, and -0.0 rows
    A, B = rng.uniform(-1, 1, (4, 3)), rng.uniform(-1, 1, (4, 3))
    j, d, foot, _ = nearest_on_segments(X, A, B)
    for k in range(4):
        dk, fk = seg_dist(X, A[k], B[k])
        assert d[k] == pytest.approx(dk.min(), abs=1e-12)
        assert dk[j[k]] == pytest.approx(dk.min(), abs=1e-12)
        np.testing.assert_allclose(foot[k], fk[j[k]], atol=1e-12)
    u = unique_rows(X)
    assert u.size == len(np.unique(X + 0.0, axis=0))
    idx = CellIndex(X, Lattice(float(X.min()), float(X.max()), 0.2))
    assert idx.points.shape[0] == u.size and idx.removed == X.shape[0] - u.size
    assert np.all(np.diff(idx.sorted_keys) >= 0)


# ------------------------------------------------------------------ against brute force
@pytest.mark.parametrize("replaced", [False, True])
def test_random_awkward_clouds_match_brute_force(boom, rng, replaced: bool) -> None:
    """Static clouds (scans, then the index and its shell) and clouds replaced every
    cycle (scans with a tightened reach), along a random walk with small steps and jumps."""
    geom = RobotGeometry(boom)
    q = boom.neutral()
    boom.update(q)
    geom.update(boom)
    rho0 = 0.6
    P = awkward_cloud(rng, geom, 3000)
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    for k in range(40):
        step = 0.5 if k % 10 == 9 else 0.003  # mostly small moves: the shell is used
        q = np.clip(q + rng.normal(0, step, q.shape), boom.lower, boom.upper)
        boom.update(q)
        if replaced:
            P = P + rng.normal(0, 0.005, P.shape) if k % 7 else awkward_cloud(rng, geom, 3000)
            cloud.set_points(P)
        check(qry.compute(boom), geom, P, rho0, qry.horizon)
    info = cloud.index_info
    if replaced:
        assert info["scans"] >= 40 and info["builds"] == 0
    else:
        assert info["builds"] == 1 and info["scans"] == SCANS_BEFORE_INDEX
        assert info["shell_hits"] > 10


def test_scan_widens_a_reach_cut_too_short(rng) -> None:
    """A new frame much farther than the last one: the reach cut to the last distance
    finds nothing, and the shape is searched again with its full reach."""
    robot = taskqp.load_robot("planar:1")
    robot.update(np.zeros(1))
    geom = one_shape(robot, "capsule", p0=[0, 0, 0], p1=[1, 0, 0], radius=0.05)
    wall = np.c_[rng.uniform(-0.5, 1.5, 500), np.full(500, 0.15), rng.uniform(-1, 1, 500)]
    cloud = PointCloud(wall)
    qry = DistanceQuery(geom, [cloud], 1.0, per="shape")  # reach 2.05 m
    check(qry.compute(robot), geom, wall, 1.0, qry.horizon)
    for shift in (1.4, 0.0, 1.9, 3.0):  # beyond the cut reach; back; beyond; beyond reach
        P = wall + np.array([0.0, shift, 0.0])
        cloud.set_points(P)
        check(qry.compute(robot), geom, P, 1.0, qry.horizon)
    assert cloud.index_info["widened"] == 2


# ------------------------------------------------------------------ degenerate points
def test_identical_points_are_one_point() -> None:
    """Issue 12 item 5: 3e5 copies of one point near the hand (the issue's 1e6 cost
    seconds per cycle in the KD-tree's ball query): the index keeps one copy, a scan
    dedupes its candidates; distances are those of the single point."""
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    robot.update(q)
    geom = RobotGeometry(robot)
    geom.update(robot)
    p, _ = robot.frame_pose(q, "panda_hand")
    one = p + np.array([0.12, 0.0, 0.0])
    P = np.repeat(one[None], 300_000, axis=0)
    P[:5] += np.arange(5)[:, None] * np.array([0.0, 0.5, 0.0])  # a few other points
    distinct = np.unique(P, axis=0)
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], 0.2, per="shape")
    check(qry.compute(robot), geom, distinct, 0.2, qry.horizon)  # a scan
    assert cloud.index_info["duplicates_removed"] >= 299_990
    assert cloud.index_info["last_candidates"] <= 5
    for _ in range(SCANS_BEFORE_INDEX):
        check(qry.compute(robot), geom, distinct, 0.2, qry.horizon)
    info = cloud.index_info
    assert info["builds"] == 1 and info["last_candidates"] <= 5
    assert info["duplicates_removed"] == P.shape[0] - distinct.shape[0]


@pytest.mark.parametrize("drop_origin", [True, False])
def test_zero_range_points_are_not_obstacles(caplog, drop_origin: bool) -> None:
    """Issue 12 item 5: 3e5 points at the cloud frame's origin (a depth sensor's invalid
    pixels) gave a phantom penetration; by default they are not obstacle points."""
    robot = taskqp.load_robot("planar:2")
    q = np.zeros(2)
    robot.update(q)
    geom = RobotGeometry(robot)
    geom.update(robot)
    real = np.array([[0.5, 0.4, 0.0], [1.2, -0.5, 0.1]])
    P = np.vstack([np.zeros((300_000, 3)), real])
    kept = real if drop_origin else np.vstack([real, np.zeros((1, 3))])
    cloud = PointCloud(P, drop_origin=drop_origin)
    qry = DistanceQuery(geom, [cloud], 0.5, per="shape")
    for k in range(SCANS_BEFORE_INDEX + 3):  # scans, then the index
        if k == 2:
            cloud.set_points(P)  # a replaced frame, scanned again
        ap = qry.compute(robot)
        check(ap, geom, kept, 0.5, qry.horizon)
    if drop_origin:
        assert ap.penetrating == 0 and ap.clearance > 0
        assert cloud.index_info["origin_points_dropped"] == 300_000
        assert "origin" in caplog.text
    else:
        assert ap.penetrating > 0  # the origin lies on the first link
    with pytest.raises(taskqp.TaskqpError, match="drop_origin"):
        PointCloud(P, drop_origin="yes")  # type: ignore[arg-type]


def test_cloud_of_only_zero_range_points_is_clear() -> None:
    robot = taskqp.load_robot("planar:1")
    robot.update(np.zeros(1))
    geom = RobotGeometry(robot)
    cloud = PointCloud(np.zeros((1000, 3)))
    ap = DistanceQuery(geom, [cloud], 0.5).compute(robot)
    assert len(ap) == 0 and ap.penetrating == 0 and ap.clearance >= 1.0 - 1e-12


def test_random_configurations_with_moved_frame(boom, rng) -> None:
    """A cloud frame that moves and turns: distances in world coordinates still exact."""
    geom = RobotGeometry(boom)
    P = tunnel_cloud(rng, 4000) - [0, 0, 1.0]
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], 1.0, per="shape")
    for k in range(12):
        boom.update(random_configuration(boom, rng))
        ang = 0.05 * k
        quat = np.array([math.cos(ang / 2), 0.0, 0.0, math.sin(ang / 2)])
        cloud.set_pose([0.02 * k, 0.0, 0.01 * k], quat)
        check(qry.compute(boom), geom, cloud.world_points(), 1.0, qry.horizon)


def test_dense_wall_that_stays_put_goes_through_the_kd_tree(rng) -> None:
    """More than KD_MIN indexed points near the robot (a dense wall in front of the Panda):
    the static path searches them with the KD-tree, still exact."""
    from taskqp.geometry.cloud_kdtree import KD_MIN

    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    robot.update(q)
    geom = RobotGeometry(robot)
    p, _ = robot.frame_pose(q, "panda_hand")
    n = 45_000
    P = np.c_[p[0] + 0.2 + rng.normal(0, 0.01, n), p[1] + rng.uniform(-0.5, 0.5, n),
              p[2] + rng.uniform(-0.5, 0.5, n)]
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], 0.2, per="shape")
    for _ in range(SCANS_BEFORE_INDEX + 6):
        q = q + rng.normal(0, 0.02, q.shape)
        robot.update(q)
        check(qry.compute(robot), geom, P, 0.2, qry.horizon)
    assert cloud.index_info["last_candidates"] > KD_MIN
    assert cloud.index_info["builds"] == 2  # the cell index, then its KD-tree


def test_many_scanned_candidates_are_thinned_exactly(rng, monkeypatch) -> None:
    """A replaced cloud with more than REFINE_MIN points within reach, its nearest points
    far inside the reach: the candidates are thinned on a finer lattice, still exact."""
    numpy_path(monkeypatch)  # the test inspects the numpy path's parts
    import taskqp.geometry.cloud_grid as cg

    robot = taskqp.load_robot("planar:1")
    robot.update(np.zeros(1))
    geom = one_shape(robot, "capsule", p0=[0, 0, 0], p1=[1, 0, 0], radius=0.05)
    cloud = PointCloud(np.ones((1, 3)) * 5)
    qry = DistanceQuery(geom, [cloud], 1.0, per="shape")  # reach 2.05 m
    calls: list[tuple[int, int]] = []
    real = cg.refine

    def spy(X, *args):  # type: ignore[no-untyped-def]
        out = real(X, *args)
        calls.append((X.shape[0], out.shape[0]))
        return out

    monkeypatch.setattr("taskqp.geometry.point_cloud.refine", spy)
    monkeypatch.setattr("taskqp.geometry.point_cloud.MAX_PAIRS", 0)  # the matrix path
    for _ in range(3):
        P = rng.uniform([-1.0, 0.2, -1.0], [2.0, 1.5, 1.0], (cg.REFINE_MIN + 8000, 3))
        cloud.set_points(P)
        check(qry.compute(robot), geom, P, 1.0, qry.horizon)
    assert calls and all(after < before // 4 for before, after in calls)
