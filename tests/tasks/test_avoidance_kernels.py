"""The compiled damper rows (:mod:`taskqp.geometry.damper_kernels`) against their numpy
twins — the query's gather bit-equal, the rows nᵢᵀJ_Oi and the bounds of Eqs. (3)/(4)
to rounding with the same decisions — on random and degenerate inputs, on the scenes of
``test_avoidance_pair_order`` (moving obstacles, pairs entering and leaving ρ₀, ties,
capacity growth, margins) and in the bench's closed loop. Without numba they skip."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from conftest import (
    CountedDamper,
    Unfed,
    floor_task,
    near_hand,
    random_configuration,
    require_kernels,
)
from numpy.lib.stride_tricks import as_strided

from taskqp.controller import Controller
from taskqp.eval import bench_qp
from taskqp.geometry.damper_kernels import (
    HEAD,
    DamperKernels,
    gather_rows_numpy,
    kernels,
    state_size,
)
from taskqp.geometry.distance import DistanceQuery
from taskqp.geometry.obstacles import Box, Capsule, Sphere
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.limits import JointLimits
from taskqp.stack import StackItem
from taskqp.tasks import PoseTask, PostureTask
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.tasks.avoidance_points import MARGIN_CAP, FloorMargin, floor_lower_list
from taskqp.terms import Constraint


def _kernels() -> DamperKernels:
    require_kernels()
    k = kernels()
    assert k is not None
    return k


def _table(rng: np.random.Generator, n: int) -> np.ndarray:
    """A read-only strided (n, 10) view into wider records, as the result table's."""
    raw = rng.normal(size=(n, 14))
    raw[:, 0] = rng.uniform(0.01, 0.5, n)
    return as_strided(raw[:, 2:], shape=(n, 10), strides=raw.strides, writeable=False)


def test_gather_rows_is_its_twin_bit_for_bit(rng) -> None:
    """Rows, normals and the finiteness sum of the chosen pairs, repeated and reordered
    rows included, and the decisions at ρ = 0, a NaN witness point and a huge normal."""
    k = _kernels()
    view = _table(rng, 24)
    for idx in (np.arange(24, dtype=np.intp), rng.integers(0, 24, 9).astype(np.intp),
                np.array([5], dtype=np.intp), np.zeros(0, dtype=np.intp)):
        for frozen in (False, True):
            ix = idx.copy()
            ix.flags.writeable = not frozen
            w, n = np.empty((ix.size, 10)), np.empty((ix.size, 3))
            s = k.gather_rows(view, ix, w, n)
            w0, n0, s0 = gather_rows_numpy(view, ix)
            assert np.array_equal(w, w0) and np.array_equal(n, n0)
            assert s == pytest.approx(s0, rel=1e-12)
    for bad in ("zero", "nan", "huge"):
        raw = np.array(view)
        if bad == "zero":
            raw[3, 0] = 0.0
        elif bad == "nan":
            raw[3, 5] = np.nan
        else:
            raw[3, 0] = 1e-300
        ix = np.arange(6, dtype=np.intp)
        w, n = np.empty((6, 10)), np.empty((6, 3))
        s = k.gather_rows(raw, ix, w, n)
        with np.errstate(all="ignore"):
            w0, n0, s0 = gather_rows_numpy(raw, ix)
        assert np.array_equal(w, w0, equal_nan=True) and np.array_equal(n, n0, equal_nan=True)
        assert not np.isfinite(s) and not np.isfinite(s0)


def _numpy_floor(task: ObstacleAvoidance, robot: Any, w: np.ndarray, n: np.ndarray,
                 jid: np.ndarray, closing: np.ndarray | None, margin: FloorMargin,
                 q: np.ndarray, t: float, dt: float, keys: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """The numpy twin: line_rows, FloorMargin.margin_list and floor_lower_list."""
    C = task.line_rows(robot, jid, w[:, 4:7], n)
    d = w[:, 0].tolist()
    cl = None if closing is None else closing.tolist()
    m = margin.margin_list(robot, q, t, keys, d, cl, MARGIN_CAP * (task.rho0 - task.rho_s))
    lower = np.array(floor_lower_list(d, task.rho0, task.rho_s, task.xi, dt, cl, m))
    return C, lower, margin.last_max


@pytest.mark.parametrize("case", ["plain", "closing", "capped", "nan", "none"])
def test_damper_rows_are_line_rows_and_the_floor_of_eqs_3_4(panda, rng, case: str) -> None:
    """The kernel's rows and bounds against line_rows + FloorMargin + floor_lower_list on
    the same random rows at the Panda's kinematics: equal to rounding, the same largest
    margin, the same rows without a margin (none positive, or a NaN remainder)."""
    kern = _kernels()
    task = ObstacleAvoidance([Sphere([0.3, 0.0, 0.5], 0.05)], 0.6, 1e-4, hard=True,
                             rho_s=0.05, xi=0.5)
    task.bind(panda)
    nv, dt = panda.nv, 0.01
    for _ in range(20):
        q = random_configuration(panda, rng)
        q_prev = q - rng.normal(scale=0.02, size=nv)
        panda.update(q)
        k = int(rng.integers(1, 13))
        jid = rng.integers(1, panda.model.njoints, k).astype(np.int64)
        jid.flags.writeable = False
        keys = np.arange(k, dtype=np.int64) * 3
        keys.flags.writeable = False
        w = rng.normal(size=(k, 10))
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1)[:, None]
        w[:, 0] = rng.uniform(0.05, 0.3, k)
        w[:, 4:7] = w[:, 7:10] + w[:, :1] * n  # witness points ρ apart along n
        n = (w[:, 4:7] - w[:, 7:10]) / w[:, :1]  # the normals as the query forms them
        w_prev = w.copy()
        w_prev[:, 0] += rng.normal(scale=1e-3 if case != "capped" else 0.5, size=k)
        if case == "capped":
            w_prev[0, 0] = w[0, 0] + 1.0  # a remainder beyond the cap
        if case == "none":
            w_prev[:, 0] -= 1.0  # every remainder negative: no margin
        if case == "nan":
            w_prev[k // 2, 0] = np.nan
        C_prev = rng.normal(size=(k, nv))
        closing = rng.normal(scale=0.1, size=k) if case == "closing" else None
        margin = FloorMargin()
        margin.keep_list(q_prev, 1.0, dt, keys, w_prev[:, 0].tolist(), C_prev)
        C0, lower0, top0 = _numpy_floor(task, panda, w, n, jid, closing, margin, q, 1.0 + dt,
                                        dt, keys)
        mask = task._support[jid]
        rate = -min(task.xi / (task.rho0 - task.rho_s), 1.0 / dt)
        cap = k + int(rng.integers(0, 3))  # rows reserved beyond the k used
        st = np.full(state_size(nv, cap), np.nan)
        st[:HEAD] = (rate, task.rho_s, 1.0 / dt, MARGIN_CAP * (task.rho0 - task.rho_s), cap)
        side = int(rng.integers(0, 2))
        o_c = HEAD + nv + cap
        rows = st[o_c + cap:].reshape(2, cap, nv)
        st[HEAD:HEAD + nv] = q_prev  # the last call's q, ρ and rows (the other buffer)
        st[HEAD + nv:HEAD + nv + k] = w_prev[:, 0]
        rows[1 - side, :k] = C_prev
        if closing is not None:
            st[o_c:o_c + k] = closing
        Cp, lower = np.full((k, nv), np.nan), np.empty(k)  # the solver's rows (Feed)
        top = kern.damper_rows(w, panda.kinematics.J, mask, q, st, Cp, lower, dt, side,
                               closing is not None, True)
        C = rows[side, :k].copy()
        assert np.array_equal(Cp, C)
        np.testing.assert_allclose(C, C0, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lower, lower0, rtol=1e-12, atol=1e-12)
        if case == "nan":
            assert np.isnan(top) and np.isnan(top0)
        else:
            assert top == pytest.approx(top0, rel=1e-9, abs=1e-15)
        if case in ("nan", "none"):  # no margin: the bounds of Eq. (3) alone
            np.testing.assert_array_equal(lower, (w[:, 0] - task.rho_s) * rate)
        if case == "capped":
            assert top == MARGIN_CAP * (task.rho0 - task.rho_s)
        # kept for the next call: this q and these distances
        assert np.array_equal(st[HEAD:HEAD + nv], q)
        assert np.array_equal(st[HEAD + nv:HEAD + nv + k], w[:, 0])
        # without the margin: Eq. (3) alone (the same rows), into the other buffer
        lower2 = np.empty(k)
        top2 = kern.damper_rows(w, panda.kinematics.J, mask, q, st, rows[1 - side, :k],
                                lower2, 0.0, 1 - side, closing is not None, False)
        assert top2 == 0.0 and np.array_equal(rows[1 - side, :k], C)
        want = np.array(floor_lower_list(w[:, 0].tolist(), task.rho0, task.rho_s, task.xi, dt,
                                         None if closing is None else closing.tolist()))
        np.testing.assert_array_equal(lower2, want)


def test_the_query_gives_the_same_rows_on_both_paths(panda, rng) -> None:
    """compute_in_pair_order and compute with and without the gather kernel: the same
    rows, normals and handovers, bit for bit (ties, partial pair sets)."""
    _kernels()
    geom = RobotGeometry(panda)
    panda.update(random_configuration(panda, rng))
    geom.update(panda)
    c = geom.centers[len(geom) // 2].copy()
    s = c + np.array([0.15, 0.0, 0.0])
    obstacles = [Sphere(s, 0.05), Sphere(s, 0.05), Box(c + np.array([0.0, 0.2, 0.0]),
                                                        [0.1, 0.1, 0.1]),
                 Capsule(c + np.array([0.0, -0.2, 0.0]), c + np.array([0.0, -0.2, 0.2]), 0.03)]
    fast = DistanceQuery(geom, obstacles, 0.4, per="shape")
    slow = DistanceQuery(geom, obstacles, 0.4, per="shape")
    assert fast._kernels is not None
    slow._kernels = None
    taken = 0
    for _ in range(40):
        panda.update(random_configuration(panda, rng))
        a, b = fast.compute_in_pair_order(panda), slow.compute_in_pair_order(panda)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            taken += 1
            assert a.rows is b.rows or np.array_equal(a.keys, b.keys)
            assert np.array_equal(a.w, b.w) and np.array_equal(a.normals, b.normals)
            assert a.distances == b.distances
        pa, pb = fast.compute(panda), slow.compute(panda)
        assert np.array_equal(pa.normals, pb.normals)
        assert np.array_equal(pa.distances, pb.distances)
    assert taken >= 30


@pytest.mark.parametrize("per", ["link", "shape"])
def test_compiled_floor_is_the_numpy_floor_on_moving_obstacles(panda, per: str) -> None:
    """Two floor-only tasks in pair order, compiled and numpy, on the moving scene of
    test_avoidance_pair_order: the same damper to rounding and the same logged values,
    while pairs enter and leave ρ₀, the capacity grows once, the margin runs in the kernel
    and the margin's other cases (a new set of pairs) go to FloorMargin."""
    kern = _kernels()
    rng = np.random.default_rng(11)
    q = panda.neutral()
    c = near_hand(panda)

    def make() -> ObstacleAvoidance:
        return floor_task(panda, [Sphere(c + np.array([0.12, 0.0, 0.0]), 0.05),
                                  Box(c + np.array([0.0, 0.2, 0.0]), [0.1, 0.1, 0.1])],
                          capacity=4, per=per)

    fast, slow = make(), make()
    counted = CountedDamper(kern)
    fast._kernels = counted  # type: ignore[assignment]
    slow._kernels = None
    sizes, margins = set(), 0
    dq = rng.normal(scale=0.01, size=panda.nv)
    for k in range(300):
        t = 0.01 * k
        for task in (fast, slow):
            for j, o in enumerate(task._obstacles):
                o.set_pose(c + 0.1 * np.array([np.sin(1.1 * t + j), np.cos(0.9 * t) - 0.5,
                                               0.3 * np.sin(2.3 * t + 2 * j)]))
        if k % 40 == 0:
            dq = rng.normal(scale=0.01, size=panda.nv)
        q = q + dq
        panda.update(q)
        a, b = fast.terms(panda, q, t, 0.01), slow.terms(panda, q, t, 0.01)
        assert len(a) == len(b) == 1
        ca, cb = a[0], b[0]
        assert isinstance(ca, Constraint) and isinstance(cb, Constraint)
        assert ca.C is not None and cb.C is not None and ca.C.shape == cb.C.shape
        np.testing.assert_allclose(ca.C, cb.C, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ca.lower, cb.lower, rtol=1e-12, atol=1e-12)
        assert np.array_equal(ca.upper, cb.upper) and ca.capacity == cb.capacity
        ea, eb = dict(fast.errors()), dict(slow.errors())
        assert ea["floor_margin"] == pytest.approx(eb["floor_margin"], rel=1e-9, abs=1e-15)
        ea.pop("floor_margin"), eb.pop("floor_margin")
        assert ea == eb
        sizes.add(ca.C.shape[0])
        margins += fast.errors()["floor_margin"] > 0.0
    assert len(sizes) >= 3 and margins > 20
    assert counted.calls.count(True) > 100 and counted.calls.count(False) > 10
    assert fast.capacity_growths == slow.capacity_growths == 1


def _bench(robot: Any, compiled: bool) -> tuple[Controller, ObstacleAvoidance, Any]:
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
    center = p0 + np.array([0.0, 0.15, -0.1])
    avoid = ObstacleAvoidance([Sphere(center + np.array([0.0, 0.10, 0.0]), 0.08)], 0.6, 1e-4,
                              hard=True, rho_s=0.05, xi=0.5, capacity=10)
    if not compiled:
        avoid._kernels = None
    ctrl = Controller(robot, [pose, PostureTask(q.copy(), gain=1.0,
                                                weight=bench_qp.POSTURE_WEIGHT),
                              JointLimits(), avoid], solver="qp", damping=0.01, dt=0.01)
    return ctrl, avoid, lambda t: pose.set_target(bench_qp.target(p0, t))


def test_bench_loop_agrees_on_both_paths(panda) -> None:
    """The real-avoidance bench loop, 300 cycles, compiled and numpy: the same q̇ to 1e-9."""
    _kernels()
    runs = []
    for compiled in (True, False):
        ctrl, avoid, aim = _bench(panda, compiled)
        q = panda.neutral()
        out = []
        for k in range(300):
            t = 0.01 * k
            aim(t)
            qdot = ctrl.step(q, t)
            out.append(qdot.copy())
            q = panda.integrate(q, qdot, 0.01)
        assert (avoid._kernels is not None) == compiled
        runs.append(np.array(out))
    np.testing.assert_allclose(runs[0], runs[1], rtol=0.0, atol=1e-9)


def test_no_kernels_with_taskqp_numba_0() -> None:
    """TASKQP_NUMBA=0: no kernels, the task and the query on the numpy path."""
    env = dict(os.environ, TASKQP_NUMBA="0")
    code = ("from taskqp.geometry.damper_kernels import kernels; "
            "from taskqp.tasks.avoidance import ObstacleAvoidance; "
            "from taskqp.geometry.obstacles import Sphere; "
            "t = ObstacleAvoidance([Sphere([0, 0, 0], 0.1)], 0.5, 1e-4, hard=True); "
            "print(kernels() is None, t._kernels is None)")
    got = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert got == ["True", "True"]


@pytest.mark.parametrize("scene", ["bench", "moving"])
def test_the_floor_written_into_the_plan_is_the_floor_copied(panda, scene: str) -> None:
    """The compiled floor written straight into the QP plan's rows (Feed) against the same
    task's terms copied by the plan, at the same configurations: the plan's rows and
    bounds bit for bit, q̇ to 1e-9; on the bench scene and on moving obstacles whose
    pairs enter and leave ρ₀ (a new row count is copied and padded, then fed again)."""
    _kernels()
    q0 = panda.neutral()
    p0, quat0 = panda.frame_pose(q0, "panda_hand")
    center = p0 + np.array([0.0, 0.15, -0.1])

    def make() -> tuple[list[StackItem], ObstacleAvoidance]:
        if scene == "bench":
            obstacles: list[Any] = [Sphere(center + np.array([0.0, 0.10, 0.0]), 0.08)]
            avoid = ObstacleAvoidance(obstacles, 0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5,
                                      capacity=10)
        else:
            obstacles = [Sphere(center, 0.05), Box(center + np.array([0.0, 0.2, 0.0]),
                                                   [0.1, 0.1, 0.1])]
            avoid = ObstacleAvoidance(obstacles, 0.25, 1e-4, hard=True, rho_s=0.03, xi=0.5,
                                      capacity=4, per="shape")
        pose = PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
        return [pose, PostureTask(q0.copy(), gain=1.0, weight=bench_qp.POSTURE_WEIGHT),
                JointLimits(), avoid], avoid

    a, fed = make()
    b, copied = make()
    ca = Controller(panda, a, solver="qp", damping=0.01, dt=0.01)
    cb = Controller(panda, [*b[:3], Unfed(copied)], solver="qp", damping=0.01, dt=0.01)
    q = q0.copy()
    written, sizes = 0, set()
    for k in range(300):
        t = 0.01 * k
        for stack in (a, b):
            stack[0].set_target(bench_qp.target(p0, t))  # type: ignore[attr-defined]
            if scene == "moving":
                for j, o in enumerate(stack[3]._obstacles):  # type: ignore[attr-defined]
                    o.set_pose(center + 0.15 * np.array([np.sin(1.1 * t + j),
                                                         np.cos(0.9 * t) - 0.5,
                                                         0.3 * np.sin(2.3 * t + 2 * j)]))
        x, y = ca.step(q, t).copy(), cb.step(q, t).copy()
        pa, pb = ca.solver.plan, cb.solver.plan  # type: ignore[attr-defined]
        assert np.array_equal(pa.C, pb.C) and np.array_equal(pa.lu, pb.lu)
        np.testing.assert_allclose(x, y, rtol=0.0, atol=1e-9)
        assert fed.errors() == copied.errors()
        written += fed._feed is not None and fed._feed.written is not None
        sizes.add(ca.last_terms[3].rows)
        q = panda.integrate(q, x, 0.01)
    assert fed._kernels is not None and copied._feed is not None
    assert copied._feed.written is None or copied._feed.offer is None
    if scene == "bench":
        assert written >= 290
    else:
        assert len(sizes) >= 3 and 100 <= written < 300
