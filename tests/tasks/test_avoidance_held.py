"""The held floor cycle (ObstacleAvoidance._held_cycle): while nothing but the
configuration and the clock changes, a floor-only task repeats its last compiled cycle in
one kernel call (damper_kernels.steady_floor) on the query's steady pairs. Checked
against the same task with the held cycle switched off — the full cycle every time —
along closed loops whose obstacles jump and rest, whose closest pair leaves and enters
the margin's inner band, whose clock skips, and whose parameters change between cycles:
the same plan rows and bounds bit for bit, the same q̇, errors, points and margin memory,
and each kind of change seen by the held cycle (it hands the cycle back)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import require_kernels

from taskqp.controller import Controller
from taskqp.eval import bench_qp
from taskqp.geometry.obstacles import Sphere
from taskqp.limits import JointLimits
from taskqp.tasks import PoseTask, PostureTask
from taskqp.tasks.avoidance import ObstacleAvoidance

FIELDS = ("joint_ids", "robot_points", "obstacle_points", "distances", "normals",
          "geometry_indices", "obstacle_indices")


def _stack(panda: Any, center: np.ndarray, **kwargs: Any) -> tuple[Controller, PoseTask,
                                                                    ObstacleAvoidance]:
    q0 = panda.neutral()
    p0, quat0 = panda.frame_pose(q0, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
    opts: dict[str, Any] = {"hard": True, "rho_s": 0.05, "xi": 0.5, "capacity": 12}
    opts.update(kwargs)
    avoid = ObstacleAvoidance([Sphere(center, 0.08)], 0.6, 1e-4, **opts)
    tasks = [pose, PostureTask(q0.copy(), gain=1.0, weight=bench_qp.POSTURE_WEIGHT),
             JointLimits(), avoid]
    return Controller(panda, tasks, solver="qp", damping=0.01, dt=0.01), pose, avoid


def _counted(task: ObstacleAvoidance) -> dict[str, Any]:
    """Count the task's held cycles: taken (a term given) and handed back (None; their
    times in ``"at"``)."""
    seen: dict[str, Any] = {"held": 0, "handed": 0, "at": []}
    inner = task._held_cycle

    def counted(*a: Any) -> Any:
        out = inner(*a)
        seen["held" if out is not None else "handed"] += 1
        if out is None:
            seen["at"].append(round(a[3], 6))
        return out

    task._held_cycle = counted  # type: ignore[method-assign]
    return seen


def _same_cycle(a: ObstacleAvoidance, b: ObstacleAvoidance, ca: Controller,
                cb: Controller) -> None:
    pa, pb = ca.solver.plan, cb.solver.plan  # type: ignore[attr-defined]
    assert np.array_equal(pa.C, pb.C) and np.array_equal(pa.lu, pb.lu)
    assert np.array_equal(pa.Jxd, pb.Jxd)
    assert a.errors() == b.errors()
    ma, mb = a._margin, b._margin
    assert ma.last_max == mb.last_max or (ma.last_max != ma.last_max
                                          and mb.last_max != mb.last_max)
    assert (ma._last is None) == (mb._last is None)
    if ma._last is not None and mb._last is not None:
        assert ma._last[1] == mb._last[1]
        assert np.array_equal(ma._last[2], mb._last[2])
        assert np.array_equal(ma._q, mb._q) and ma._t == mb._t and ma._dt == mb._dt


def _same_points(a: Any, b: Any) -> None:
    assert len(a) == len(b)
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.geometry_names == b.geometry_names and a.links == b.links
    assert a.clearance == b.clearance and a.penetrating == b.penetrating


@pytest.mark.parametrize("velocity", [True, False])
def test_held_cycle_is_the_full_cycle(panda, velocity: bool) -> None:
    """The bench's scene, 600 cycles, against the full cycle: the obstacle jumps every 97
    cycles (then rests), far enough at times that no pair is within the inner band (the
    margin off) and once beyond ρ₀ for some pairs (not every pair a row); the clock skips
    two cycles once (the margin cannot use the last rows: the full cycle decides)."""
    require_kernels()
    q0 = panda.neutral()
    p0, _ = panda.frame_pose(q0, "panda_hand")
    base = p0 + np.array([0.0, 0.25, -0.1])
    shifts = [np.zeros(3), np.array([0.0, 0.15, 0.0]), np.array([0.0, 0.45, 0.2]),
              np.array([0.0, -0.05, 0.0]), np.array([0.3, 0.3, 0.3]), np.zeros(3),
              np.array([0.0, 0.1, -0.05])]
    ca, pose_a, held = _stack(panda, base, obstacle_velocity=velocity)
    cb, pose_b, full = _stack(panda, base, obstacle_velocity=velocity)
    full._hold = lambda *a: None  # type: ignore[method-assign]
    seen = _counted(held)
    q, t = q0.copy(), 0.0
    outer = inner_ = 0
    jumps, gap = [], 0.0
    for k in range(600):
        t += 0.03 if k == 333 else 0.01  # a gap in the clock once
        gap = round(t, 6) if k == 333 else gap
        if k % 97 == 0:
            jumps.append(round(t, 6))
            for task in (held, full):
                task._obstacles[0].set_pose(base + shifts[(k // 97) % len(shifts)])
        for pose in (pose_a, pose_b):
            pose.set_target(bench_qp.target(p0, t))
        x, y = ca.step(q, t).copy(), cb.step(q, t).copy()
        _same_cycle(held, full, ca, cb)
        np.testing.assert_allclose(x, y, rtol=0.0, atol=1e-9)  # (the solver's own routes)
        if k % 50 == 0:
            _same_points(held.points, full.points)
        clear = held.errors()["clearance"]
        outer += clear >= 0.05 + 0.5 * (0.6 - 0.05)
        inner_ += clear < 0.05 + 0.5 * (0.6 - 0.05)
        q = panda.integrate(q, x, 0.01)
    assert seen["held"] >= 350, seen  # (not every pair within ρ₀ for two of the seven rests)
    assert gap in seen["at"], seen  # the margin's rows unusable: handed back
    assert len(set(jumps) & set(seen["at"])) >= 3, (jumps, seen)  # jumps while held
    assert outer >= 20 and inner_ >= 200, (outer, inner_)
    assert full._held is None


@pytest.mark.parametrize("change", ["xi", "rho_s", "priority", "capacity", "dt", "obstacles",
                                    "reset"])
def test_held_cycle_sees_changes_between_cycles(panda, change: str) -> None:
    """A parameter, the obstacle list or the controller's dt changed between two held
    cycles takes effect at once, as in the full cycle."""
    require_kernels()
    q0 = panda.neutral()
    p0, _ = panda.frame_pose(q0, "panda_hand")
    center = p0 + np.array([0.0, 0.25, -0.1])
    ca, pose_a, held = _stack(panda, center)
    cb, pose_b, full = _stack(panda, center)
    full._hold = lambda *a: None  # type: ignore[method-assign]
    seen = _counted(held)
    q = q0.copy()
    for k in range(60):
        t = 0.01 * k
        if k == 30:
            for task, ctrl in ((held, ca), (full, cb)):
                if change == "xi":
                    task.xi = 0.3
                elif change == "rho_s":
                    task.rho_s = 0.08
                elif change == "priority":
                    task.priority = 2
                elif change == "capacity":
                    task.capacity = 16
                elif change == "dt":
                    ctrl.dt = 0.02
                elif change == "obstacles":
                    task.set_obstacles([Sphere(center + np.array([0.0, 0.05, 0.0]), 0.08)])
                else:
                    ctrl.reset()
        for pose in (pose_a, pose_b):
            pose.set_target(bench_qp.target(p0, t))
        before = seen["held"]
        x, y = ca.step(q, t).copy(), cb.step(q, t).copy()
        _same_cycle(held, full, ca, cb)
        np.testing.assert_allclose(x, y, rtol=0.0, atol=1e-9)
        if k == 30:
            assert seen["held"] == before  # the change: a full cycle
        q = panda.integrate(q, x, 0.01)
    assert seen["held"] >= 50, seen


def test_held_cycle_keeps_the_query_and_the_motion_current(panda) -> None:
    """After held cycles the query's last points are this cycle's (as compute gives them),
    and the motion sees a jump of the obstacle at once."""
    require_kernels()
    q0 = panda.neutral()
    p0, _ = panda.frame_pose(q0, "panda_hand")
    center = p0 + np.array([0.0, 0.25, -0.1])
    ctrl, pose, task = _stack(panda, center)
    seen = _counted(task)
    q = q0.copy()
    for k in range(40):
        t = 0.01 * k
        if k == 30:
            task._obstacles[0].set_pose(center + np.array([0.0, 0.02, 0.0]))
        pose.set_target(bench_qp.target(p0, t))
        x = ctrl.step(q, t)
        if k == 29:
            assert seen["held"] >= 25
            assert task.query is not None
            got = task.points
            want = task.query.compute(panda)  # (the same configuration)
            _same_points(got, want)
        if k == 30:
            assert task._motion.moving  # the jump: a velocity estimate, the full cycle
            assert task._held is None
        q = panda.integrate(q, x, 0.01)


def test_reset_forgets_the_margin_and_the_obstacle_motion(panda) -> None:
    """Controller.reset: the avoidance task's margin has no last rows and its obstacles no
    last poses (a moving obstacle's velocity is estimated afresh), as for a new task."""
    require_kernels()
    q0 = panda.neutral()
    p0, _ = panda.frame_pose(q0, "panda_hand")
    center = p0 + np.array([0.0, 0.25, -0.1])
    ctrl, pose, task = _stack(panda, center)
    q = q0.copy()
    for k in range(20):
        task._obstacles[0].set_pose(center + np.array([0.0, 0.001 * k, 0.0]))
        pose.set_target(bench_qp.target(p0, 0.01 * k))
        q = panda.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
    assert task._margin._last is not None and task._motion.moving
    ctrl.reset()
    assert task._margin._last is None and task._held is None
    assert not task._motion.moving and task._motion.linear.shape == (0, 3)
