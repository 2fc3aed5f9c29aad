"""The compiled pass of a PoseTask, 6-D or position-only (taskqp.tasks.pose_kernels),
against the float pass."""

from __future__ import annotations

import itertools
from threading import get_ident

import numpy as np
import pytest
from conftest import require_kernels

import taskqp
from taskqp.eval import bench_qp
from taskqp.terms import Offer


def _pair(**kw: object) -> tuple[taskqp.PoseTask, taskqp.PoseTask]:
    require_kernels()
    fast, slow = taskqp.PoseTask(**kw), taskqp.PoseTask(**kw)  # type: ignore[arg-type]
    if fast._kernels is None:
        pytest.skip("numba kernels unavailable (TASKQP_NUMBA=0)")
    slow._kernels = None
    return fast, slow


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


@pytest.mark.parametrize(("bounded", "ff", "flip", "oriented"),
                         list(itertools.product([False, True], repeat=4)))
def test_compiled_pass_bit_equal_to_the_float_pass(panda: taskqp.Robot, bounded: bool, ff: bool,
                                                   flip: bool, oriented: bool) -> None:
    """Random configurations and goals, the goal quaternion given with either sign, bounds
    that bind and that do not, a goal at the frame itself (e = 0), with and without the
    QP plan's rows offered (Feed), 6-D and position-only: e, ẋ, J and the pose bit for
    bit."""
    rows = 6 if oriented else 3
    rng = np.random.default_rng(11)
    for case in range(60):
        q = panda.neutral() + rng.normal(scale=0.4, size=panda.nq)
        panda.update(q)
        p, quat = panda.frame_pose(q, "panda_hand")
        goal = rng.normal(size=4)
        goal /= np.linalg.norm(goal)
        dp = rng.normal(scale=0.2, size=3)
        if case == 0:  # degenerate: the goal is where the frame is
            goal, dp = quat.copy(), np.zeros(3)
        if flip:
            goal = -goal
        fast, slow = _pair(frame="panda_hand", position=p + dp,
                           quaternion=goal if oriented else None, kv=3.0, kw=2.0,
                           v_max=0.05 if bounded else None, w_max=0.1 if bounded else None)
        for task in (fast, slow):
            task.bind(panda)
            if ff:
                task.set_target(task.position, velocity=np.linspace(-0.3, 0.4, rows))
        for fed in (False, True):
            outs = []
            for task in (fast, slow):
                if fed:  # the plan's rows: strided views of an [A | b] buffer
                    buf = np.zeros((rows, panda.nv + 1))
                    task._feed.offer = Offer(get_ident(), 0, (buf[:, :-1], buf[:, -1]))
                (term,) = task.terms(panda, q, 0.0, 0.01)
                assert (task._feed.written is not None) is fed
                outs.append((term, buf.copy() if fed else None, task.last_error.copy(),
                             task.current_position, task.current_quaternion))
            (ta, ba, ea, pa, qa), (tb, bb, eb, pb, qb) = outs
            assert ta.J.shape == (rows, panda.nv) and ta.xdot.shape == (rows,)
            assert _bits(ta.xdot) == _bits(tb.xdot) and _bits(ta.J) == _bits(tb.J)
            assert _bits(ea) == _bits(eb) and _bits(pa) == _bits(pb) and _bits(qa) == _bits(qb)
            if fed:
                assert _bits(ba) == _bits(bb)
                np.testing.assert_array_equal(ba[:, :-1], ta.J)


def test_the_float_pass_serves_what_the_compiled_pass_does_not_take(panda: taskqp.Robot) -> None:
    """Arrays without a signature switch the task to the float pass for good (logged), with
    the same term."""
    q = panda.neutral()
    panda.update(q)
    p, quat = panda.frame_pose(q, "panda_hand")
    fast, slow = _pair(frame="panda_hand", position=p + 0.1, quaternion=quat)
    for task in (fast, slow):
        task.bind(panda)
        # (past the check, which would make it float64) no signature for float32
        task._position = task.position.astype(np.float32)
    (ta,), (tb,) = fast.terms(panda, q, 0.0, 0.01), slow.terms(panda, q, 0.0, 0.01)
    assert fast._kernels is None
    assert _bits(ta.xdot) == _bits(tb.xdot)


@pytest.mark.parametrize("solver", ["qp", "reference"])
def test_closed_loop_with_and_without_the_compiled_pass_agree(panda: taskqp.Robot,
                                                              solver: str) -> None:
    runs = []
    for compiled in (True, False):
        q = panda.neutral()
        p0, quat0 = panda.frame_pose(q, "panda_hand")
        pose = taskqp.PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
        if pose._kernels is None:
            pytest.skip("numba kernels unavailable")
        if not compiled:
            pose._kernels = None
        ctrl = taskqp.Controller(panda, [pose, taskqp.PostureTask(q.copy(), weight=1e-4),
                                         taskqp.JointLimits()], solver=solver, damping=0.01,
                                 dt=0.01)
        out = []
        for k in range(300):
            pose.set_target(bench_qp.target(p0, k * 0.01))
            qd = ctrl.step(q, k * 0.01)
            out.append(qd.copy())
            q = panda.integrate(q, qd, 0.01)
        runs.append(np.array(out))
    assert np.abs(runs[0] - runs[1]).max() <= 1e-9
