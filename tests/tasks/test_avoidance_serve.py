"""StackItem.serve and the floor-only path of hard avoidance tasks
(taskqp/tasks/avoidance_points.py): a hard task served by the QP alone builds the damper
and no repulsion objective, with the same logged values; its collision-line rows come from
``line_rows`` (no (k, 3, nv) point Jacobians), equal to nᵢᵀ J_Oi to rounding."""

from __future__ import annotations

import numpy as np
import pytest
from bare_rows import NV, bare_task

from taskqp.controller import Controller
from taskqp.eval import bench_qp
from taskqp.geometry.obstacles import Sphere
from taskqp.limits import JointLimits
from taskqp.tasks import PoseTask, PostureTask
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.tasks.avoidance_points import support_mask
from taskqp.terms import Constraint, Objective, Use


@pytest.mark.parametrize("form", ["point", "line"])
@pytest.mark.parametrize("capacity", [16, 5])
def test_floor_only_rows_and_logged_values_are_the_full_paths_bit_for_bit(
        panda, form: str, capacity: int) -> None:
    """Given the same J3, a task served by the QP alone emits the full path's damper bit for
    bit and no objective; active_points and max_repulsive_speed (the closest row's speed,
    ρ floored at rho_min, 0 beyond ρ₀) are the objective's, bit for bit."""
    rng = np.random.default_rng(3 + capacity)
    overflow = "drop" if capacity < 8 else "grow"
    full, only = bare_task(form, capacity, overflow), bare_task(form, capacity, overflow)
    only.serve(Use.QP)
    assert only.floor_only and not full.floor_only
    q = rng.normal(size=NV)
    orders: list[np.ndarray] = []
    for cycle in range(80):
        t = cycle * 0.01
        k = int(rng.integers(1, 10))
        if orders and rng.random() < 0.5 and orders[-1].shape[0] == k:
            keys = orders[-1]
        else:
            keys = rng.choice(12, size=k, replace=False).astype(np.int64)
            keys.flags.writeable = False
            orders.append(keys)
        groups = keys // 2
        groups.flags.writeable = False
        # closest first; some at contact (below rho_min) and some beyond rho0 (speed 0)
        d = np.sort(rng.choice([rng.uniform(-0.01, 2e-3), rng.uniform(0.05, 0.2),
                                rng.uniform(0.29, 0.31)], size=k))
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1)[:, None]
        J3 = rng.normal(size=(k, 3, NV))
        q = q + rng.normal(scale=0.01, size=NV)
        a = full.point_terms(J3, d, n, groups=groups, keys=keys, robot=panda, q=q, t=t, dt=0.01)
        b = only.point_terms(J3, d, n, groups=groups, keys=keys, robot=panda, q=q, t=t, dt=0.01)
        assert isinstance(a[0], Objective) and len(a) == 2
        assert len(b) == 1 and isinstance(b[0], Constraint)
        ca, cb = a[1], b[0]
        assert isinstance(ca, Constraint)
        assert ca.C is not None and cb.C is not None
        assert np.array_equal(ca.C, cb.C) and np.array_equal(ca.lower, cb.lower)
        assert full._cycle == only._cycle  # (active points, dropped, max speed) exactly
        assert full._margin.last_max == only._margin.last_max
        if form == "line":  # ẋ holds the speeds themselves: the largest is the one logged
            assert only._cycle[2] == float(a[0].xdot.max())


def test_line_rows_are_the_point_jacobians_collision_line_rows(panda, boom) -> None:
    """line_rows = nᵢᵀ point_jacobians(...)[i] to rounding, on random configurations, points
    and joints (the read-only id arrays' kept masks included)."""
    rng = np.random.default_rng(8)
    for robot in (panda, boom):
        task = bare_task("point", 16, "grow")
        task._support = support_mask(robot.model)
        task._nv = robot.nv
        ids_ro = rng.integers(0, robot.model.njoints, size=6)
        ids_ro.flags.writeable = False
        for _ in range(20):
            q = robot.neutral() + rng.normal(scale=0.3, size=robot.nq)
            robot.update(q)
            ids = ids_ro if rng.random() < 0.5 else rng.integers(0, robot.model.njoints, size=6)
            p = rng.normal(size=(6, 3))
            n = rng.normal(size=(6, 3))
            n /= np.linalg.norm(n, axis=1)[:, None]
            got = task.line_rows(robot, ids, p, n)
            J3 = robot.point_jacobians(None, ids, p)
            want = np.einsum("ki,kin->kn", n, J3)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
            assert np.all(got[ids == 0] == 0.0)  # the fixed base moves with no joint


def _bench(solver: str) -> tuple[object, ...]:
    from taskqp.model.loading import load_robot

    robot = load_robot("panda")
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
    center = p0 + np.array([0.0, 0.25, -0.1])
    avoid = ObstacleAvoidance([Sphere(center, 0.08)], 0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5,
                              capacity=12)
    stack = [pose, PostureTask(q.copy(), gain=1.0, weight=bench_qp.POSTURE_WEIGHT),
             JointLimits(), avoid]
    return robot, q, p0, pose, avoid, Controller(robot, stack, solver=solver, dt=0.01)


def test_qp_controller_serves_the_floor_alone_with_the_same_logged_values() -> None:
    """In a QP controller the hard task's terms are its damper alone; a twin task told
    nothing, fed the same cycles, builds the objective too and logs the same values (the
    margin to rounding: its rows are formed in another order)."""
    robot, q, p0, pose, avoid, ctrl = _bench("qp")
    twin = ObstacleAvoidance(avoid.obstacles, 0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5,
                             capacity=12)
    twin.bind(robot)
    assert avoid.floor_only and not twin.floor_only
    margins = swaps = 0
    for k in range(300):
        t = 0.01 * k
        pose.set_target(bench_qp.target(p0, t))
        qdot = ctrl.step(q, t)
        mine = [term for term in ctrl.last_terms if getattr(term, "name", "").startswith(
            avoid.name)]
        theirs = twin.terms(robot, q, t, 0.01)
        assert [type(term) for term in mine] == [Constraint]
        assert [type(term) for term in theirs] == [Objective, Constraint]
        con = theirs[1]
        assert isinstance(con, Constraint) and con.C is not None
        np.testing.assert_allclose(mine[0].C, con.C, rtol=0, atol=1e-13)
        # the rows go by pair key (shape · n_obstacles + obstacle), whatever their distances
        ap = avoid.points
        by_key = np.argsort(ap.geometry_indices * 1 + ap.obstacle_indices)
        J3 = robot.point_jacobians(None, ap.joint_ids, ap.robot_points)
        np.testing.assert_allclose(mine[0].C, np.einsum("ki,kin->kn", ap.normals, J3)[by_key],
                                   rtol=0, atol=1e-13)
        swaps += not np.array_equal(by_key, np.arange(len(ap)))
        np.testing.assert_allclose(mine[0].lower, con.lower, rtol=0, atol=1e-10)
        e, f = avoid.errors(), twin.errors()
        assert e.keys() == f.keys()
        for key in e:
            if key == "floor_margin":
                assert e[key] == pytest.approx(f[key], abs=1e-13)
                margins += e[key] > 0.0
            else:
                assert e[key] == f[key], key
        q = robot.integrate(q, qdot, 0.01)
    assert margins > 50  # the margin path ran
    assert swaps > 50  # (closest-first order is not key order)


def test_reference_controller_and_a_task_in_both_kinds_build_every_term() -> None:
    robot, q, _, _, avoid, ctrl = _bench("reference")
    ctrl.step(q, 0.0)
    got = [term for term in ctrl.last_terms if getattr(term, "name", "").startswith(avoid.name)]
    assert [type(term) for term in got] == [Objective, Constraint]
    assert got[0].use is Use.REFERENCE and got[1].use is Use.QP
    assert not avoid.floor_only
    avoid.serve(Use.QP)  # now also in a QP controller: both solvers read it
    assert not avoid.floor_only
    Controller(robot, [avoid], solver="qp")
    assert not avoid.floor_only and avoid._serves is Use.BOTH
