"""A cloud that stays put, queried along a smooth motion: the shell answers most cycles,
and the marks are taken anew ahead of need in some of those cycles (``AHEAD``) so that the
cycle which takes the next shell does not also mark. Every cycle's per-shape minimum
distance and witness point against brute force over all points."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from geometry_support import tunnel_cloud
from test_cloud_grid import check

import taskqp.geometry.point_cloud as point_cloud
from taskqp.geometry.cloud_grid import Lattice
from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry


def wall_cloud(rng: np.random.Generator, n: int, x: float) -> np.ndarray:
    """A noisy 1 m × 1 m wall at ``x`` with duplicates and points off the wall."""
    P = np.c_[x + rng.normal(0, 0.01, n), rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 1.0, n)]
    return np.vstack([P, P[: n // 20], rng.uniform(-0.5, 1.0, (n // 10, 3))])


@pytest.mark.parametrize("which", ["panda", "boom"])
def test_moving_robot_every_cycle_matches_brute_force(which, panda, boom, rng) -> None:
    robot = panda if which == "panda" else boom
    geom = RobotGeometry(robot)
    q0 = robot.neutral()
    robot.update(q0)
    geom.update(robot)
    P = wall_cloud(rng, 4000, 0.45) if which == "panda" else tunnel_cloud(rng, 6000)
    rho0 = 0.2 if which == "panda" else 0.4
    cloud = PointCloud(P)
    qry = DistanceQuery(geom, [cloud], rho0, per="shape")
    span = 0.25 * (robot.upper - robot.lower)
    span = np.where(np.isfinite(span), np.minimum(span, 0.6), 0.6)
    phase = rng.uniform(0, 2 * math.pi, q0.shape)
    period = 600 if which == "panda" else 4000  # the boom's long links sweep faster
    stamps = []
    for k in range(150):
        q = np.clip(q0 + span * np.sin(2 * math.pi * k / period + phase),
                    robot.lower, robot.upper)
        robot.update(q)
        check(qry.compute(robot), geom, P, rho0, qry.horizon)  # brute force, every shape
        m = cloud._marks
        stamps.append((m.stamp if m is not None else 0, cloud.shell_hits))
    # the path this test is about was taken: marks renewed in cycles the shell answered
    ahead = sum(1 for (s0, h0), (s1, h1) in itertools.pairwise(stamps)
                if s1 > s0 and h1 > h0)
    assert cloud.index_info["shell_hits"] > 20 and ahead >= 2


def brute_nearest(P: np.ndarray, A: np.ndarray, B: np.ndarray, reach: np.ndarray
                  ) -> dict[int, float]:
    """Per segment with a point within reach: the least axis distance over all points."""
    out = {}
    for k in range(A.shape[0]):
        d = B[k] - A[k]
        t = np.clip((P - A[k]) @ d / (d @ d), 0.0, 1.0)
        W = P - (A[k] + t[:, None] * d)
        dk = float(np.sqrt(np.einsum("ij,ij->i", W, W)).min())
        if dk <= reach[k]:
            out[k] = dk
    return out


def check_nearest(cloud: PointCloud, P: np.ndarray, A: np.ndarray, B: np.ndarray,
                  reach: np.ndarray, cell: float) -> None:
    segs, X, d, _ = cloud.nearest(A, B, reach, cell)
    want = brute_nearest(P, A, B, reach)
    assert sorted(segs.tolist()) == sorted(want)
    for s, x, dist in zip(segs.tolist(), X, d.tolist(), strict=True):
        assert dist == pytest.approx(want[s], abs=1e-12)
        assert np.min(np.abs(P - x).max(axis=1)) == 0.0  # a cloud point


@pytest.mark.parametrize("jump", [0.0, 0.5])
def test_marks_planned_ahead_are_committed_only_while_they_hold(rng, monkeypatch,
                                                                jump: float) -> None:
    """Marks found ahead (a MarkPlan) in a cycle the shell answers are committed in the
    next query — by the shell's cycle, or by a query that takes a new shell — only while
    they hold for the segments there; after a jump of the segments they are dropped and
    the cells marked anew. Exact every query."""
    P = wall_cloud(rng, 6000, 0.6)
    cloud = PointCloud(P)
    A0 = np.array([[0.0, -0.3, 0.2], [0.0, 0.0, 0.5], [0.1, 0.2, 0.8]])
    D = np.array([[0.0, 0.4, 0.0], [0.0, 0.0, 0.3], [0.2, 0.0, 0.0]])
    reach = np.array([0.6, 0.7, 0.65])
    cell = 0.1
    found = []
    real_near = Lattice.cells_near

    def spy(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        found.append(1)
        return real_near(self, *args, **kwargs)

    monkeypatch.setattr(Lattice, "cells_near", spy)
    step = np.array([0.001, 0.0, 0.0])  # slow: marks last long enough to be split
    k = 0
    while cloud._plan is None:  # move slowly until marks are planned ahead
        check_nearest(cloud, P, A0 + k * step, A0 + D + k * step, reach, cell)
        k += 1
        assert k < 400
    stamp, calls, hits = cloud._marks.stamp, len(found), cloud.shell_hits
    # a move beyond the shell's margin (a new shell is taken) but within the plan's room
    # for it, or, with the jump, beyond the plan too
    move = np.array([jump + 1.1 * point_cloud.SHELL * cloud._lattice.cell, 0.0, 0.0])
    A1 = A0 + (k - 1) * step + move
    check_nearest(cloud, P, A1, A1 + D, reach, cell)
    assert cloud.shell_hits == hits  # the query took a new shell
    assert cloud._plan is None and cloud._marks.stamp == stamp + 1
    assert len(found) == calls + (1 if jump else 0)  # the plan's cells, or found anew


def _slow_walk_until_planned(rng):
    """Three segments moving 1 mm a query along a wall cloud, until new marks are planned
    ahead (every query checked exact): the cloud, its points, the segments (A0, D), their
    reach, the step and the number of queries taken."""
    P = wall_cloud(rng, 6000, 0.6)
    cloud = PointCloud(P)
    A0 = np.array([[0.0, -0.3, 0.2], [0.0, 0.0, 0.5], [0.1, 0.2, 0.8]])
    D = np.array([[0.0, 0.4, 0.0], [0.0, 0.0, 0.3], [0.2, 0.0, 0.0]])
    reach = np.array([0.6, 0.7, 0.65])
    step = np.array([0.001, 0.0, 0.0])
    k = 0
    while cloud._plan is None:
        check_nearest(cloud, P, A0 + k * step, A0 + D + k * step, reach, 0.1)
        k += 1
        assert k < 400
    return cloud, P, A0, D, reach, step, k


def test_marks_found_ahead_are_marked_then_gathered_on_later_cycles(rng) -> None:
    """Along a slow motion the three costs of new marks fall on three shell-answered
    queries: the cells found (a plan), marked (the marks' stamp moves, their points not yet
    gathered), then gathered; exact every query."""
    cloud, P, A0, D, reach, step, k = _slow_walk_until_planned(rng)
    stamp, hits = cloud._marks.stamp, cloud.shell_hits
    check_nearest(cloud, P, A0 + k * step, A0 + D + k * step, reach, 0.1)  # marks
    g = cloud._gathered
    assert cloud.shell_hits == hits + 1 and cloud._marks.stamp == stamp + 1
    assert cloud._gather_next and (g is None or g[0] != cloud._marks.stamp)
    check_nearest(cloud, P, A0 + (k + 1) * step, A0 + D + (k + 1) * step, reach, 0.1)
    g = cloud._gathered
    assert cloud.shell_hits == hits + 2 and not cloud._gather_next
    assert g is not None and g[0] == cloud._marks.stamp


@pytest.mark.parametrize("jump", [0.0, 0.5])
def test_a_shell_taken_right_after_marks_ahead_uses_the_old_marks_points(rng, jump) -> None:
    """Marks committed ahead, their points not yet gathered, and the next query needs a new
    shell: it takes it from the points gathered for the marks just replaced while those
    still hold (no gathering in that cycle), or, after a jump beyond them, gathers the
    new marks' points (or marks anew). Exact either way."""
    cloud, P, A0, D, reach, step, k = _slow_walk_until_planned(rng)
    check_nearest(cloud, P, A0 + k * step, A0 + D + k * step, reach, 0.1)  # marks ahead
    assert cloud._gather_next and cloud._held is not None
    stamp, hits = cloud._marks.stamp, cloud.shell_hits
    # from where the old marks were taken: back by 0.12 cells (beyond the shell, taken
    # later along the motion, but within the old marks' room for a shell), or a jump
    old = cloud._held[0][:3]
    c = cloud._lattice.cell
    A1 = old + np.array([jump if jump else -0.12 * c, 0.0, 0.0])
    check_nearest(cloud, P, A1, A1 + D, reach, 0.1)
    assert cloud.shell_hits == hits  # a new shell was taken
    g = cloud._gathered
    if jump:
        assert g is not None and g[0] == cloud._marks.stamp  # gathered (or marked anew)
    else:
        assert cloud._marks.stamp == stamp and (g is None or g[0] != stamp)  # held points
    check_nearest(cloud, P, A1 + step, A1 + D + step, reach, 0.1)



def test_a_sparse_cloud_replaced_near_the_arm_runs(panda) -> None:
    """A sparse cloud beside the Panda, replaced every cycle once the arm moves (regression:
    a shell built with no point within its limits raised a ValueError in the cycle)."""
    import taskqp

    rng = np.random.default_rng(0)
    cloud = taskqp.PointCloud(rng.uniform([0.6, -0.2, 0.0], [0.7, 0.2, 0.4], (300, 3)))
    q = panda.neutral()
    hand = taskqp.PoseTask("panda_hand", [0.4, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], kv=2.0, kw=2.0)
    avoid = taskqp.ObstacleAvoidance([cloud], rho0=0.1, mu=0.001)
    ctrl = taskqp.Controller(panda, [hand, avoid, taskqp.PostureTask(q, priority=1)])
    for k in range(50):
        if k > 20:
            cloud.set_points(np.asarray(cloud.points) + 0.001)
        qdot = ctrl.step(q, 0.01 * k)
        assert np.isfinite(qdot).all()
        q = panda.integrate(q, qdot, 0.01)


def test_a_shell_with_no_point_within_its_limits(rng) -> None:
    """A few points out of reach (a sparse cloud, replaced every query, as a depth frame):
    the shell taken then holds no point at all and every query answers exactly none."""
    P = rng.normal(scale=0.02, size=(40, 3)) + np.array([1.0, 0.0, 0.5])
    cloud = PointCloud(P)
    A = np.array([[0.0, 0.0, 0.5], [0.0, 0.2, 0.5]])
    B = A + np.array([0.2, 0.0, 0.0])
    reach = np.array([0.3, 0.3])
    for k in range(30):
        P = P + 0.001
        cloud.set_points(P)
        step = np.array([0.002 * k, 0.0, 0.0])
        check_nearest(cloud, P, A + step, B + step, reach, 0.1)
