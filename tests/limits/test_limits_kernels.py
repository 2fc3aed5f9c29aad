"""The compiled joint-limit bounds (taskqp.limits.joint_limit_kernels) against their numpy twin."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_kernels

import taskqp
from taskqp.eval import bench_qp
from taskqp.limits import joint_limit_kernels as kernels_mod


def _pair(robot: taskqp.Robot, **kw: float) -> tuple[taskqp.JointLimits, taskqp.JointLimits]:
    """The same limit twice: compiled bounds and the numpy path."""
    require_kernels()
    fast, slow = taskqp.JointLimits(**kw), taskqp.JointLimits(**kw)
    if fast._kernels is None:
        pytest.skip("numba kernels unavailable (TASKQP_NUMBA=0)")
    slow._kernels = None
    fast.bind(robot)
    slow.bind(robot)
    return fast, slow


def test_kernel_bounds_bit_equal_to_numpy_on_random_and_degenerate_q(panda) -> None:
    fast, slow = _pair(panda, margin=0.01, gain=0.7, velocity_scale=0.5)
    rng = np.random.default_rng(3)
    lo, hi = panda.lower, panda.upper
    qs = [rng.uniform(lo - 0.5, hi + 0.5) for _ in range(200)]
    qs += [lo.copy(), hi.copy(), lo + 0.01, hi - 0.01, 0.5 * (lo + hi)]  # on the limits/margins
    ro = qs[0].copy()
    ro.flags.writeable = False
    qs.append(ro)
    qs.append(np.repeat(qs[1], 2)[::2])  # a strided view
    for q in qs:
        for dt in (0.01, 1e-3, 0.1):
            (a,), (b,) = fast.terms(panda, q, 0.0, dt), slow.terms(panda, q, 0.0, dt)
            assert a.lower.tobytes() == b.lower.tobytes()
            assert a.upper.tobytes() == b.upper.tobytes()


def test_kernel_keeps_nan_as_the_clip_ufunc_does() -> None:
    require_kernels()
    kern = kernels_mod.kernels()
    if kern is None:
        pytest.skip("numba kernels unavailable (TASKQP_NUMBA=0)")
    limits = np.array([[-1.0, -np.inf, np.nan], [1.0, np.inf, 2.0]])
    vmax2 = np.array([[2.0, np.inf, 1.0]] * 2)
    q = np.array([0.5, 0.0, 1.0])
    want = np.empty((2, 3))
    kernels_mod.bounds_numpy(limits, -vmax2, vmax2, np.full((2, 3), 10.0), q, want)
    got = np.empty((2, 3))
    kern.bounds(kernels_mod.pack(limits, -vmax2[0], vmax2[0]), q, 10.0, got)
    assert got.tobytes() == want.tobytes()


def test_kernel_bounds_on_a_robot_with_a_continuous_joint(tmp_path) -> None:
    from test_joint_limits import URDF

    path = tmp_path / "wheel_arm.urdf"
    path.write_text(URDF)
    r = taskqp.load_robot(str(path))
    fast, slow = _pair(r)
    assert not fast._all
    rng = np.random.default_rng(5)
    for _ in range(50):
        q = r.neutral()
        q[2] = rng.uniform(-1.5, 1.5)
        (a,), (b,) = fast.terms(r, q, 0.0, 0.01), slow.terms(r, q, 0.0, 0.01)
        assert a.lower.tobytes() == b.lower.tobytes() and a.upper.tobytes() == b.upper.tobytes()


@pytest.mark.parametrize("solver", ["qp", "reference"])
def test_closed_loop_with_and_without_the_kernel_agree(panda, solver: str) -> None:
    """The bench loop, 300 cycles, once with each path: the same q̇ (the bounds are
    bit-equal, so the loops are too)."""
    runs = []
    for compiled in (True, False):
        q = panda.neutral()
        p0, quat0 = panda.frame_pose(q, "panda_hand")
        pose = taskqp.PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
        lim = taskqp.JointLimits()
        if lim._kernels is None and compiled:
            pytest.skip("numba kernels unavailable")
        if not compiled:
            lim._kernels = None
        ctrl = taskqp.Controller(panda, [pose, taskqp.PostureTask(q.copy(), weight=1e-4), lim],
                                 solver=solver, damping=0.01, dt=0.01)
        out = []
        for k in range(300):
            pose.set_target(bench_qp.target(p0, k * 0.01))
            qd = ctrl.step(q, k * 0.01)
            out.append(qd.copy())
            q = panda.integrate(q, qd, 0.01)
        runs.append(np.array(out))
    assert np.abs(runs[0] - runs[1]).max() <= 1e-9
