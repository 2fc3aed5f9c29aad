"""Controller guards (issue 12): named errors for bad options, the output velocity guard,
items added between cycles."""

from __future__ import annotations

import numpy as np
import pytest

import taskqp
from taskqp.solvers.reference import ReferenceSolver


def _stack(robot, q, gain=1.0):
    p, quat = robot.frame_pose(q, robot.ee_frame)
    return [taskqp.PoseTask(None, p + np.array([0.2, 0.1, -0.1]), quat, gain, gain)]


def test_bad_options_are_named(panda) -> None:
    q = panda.neutral()
    with pytest.raises(taskqp.InputError, match="damping"):
        taskqp.Controller(panda, _stack(panda, q), damping=1e200)
    with pytest.raises(taskqp.InputError, match="law"):
        taskqp.Controller(panda, _stack(panda, q), solver="qp", law="eq318")
    with pytest.raises(taskqp.InputError, match="backend"):
        taskqp.Controller(panda, _stack(panda, q), solver="reference", backend="daqp")
    with pytest.raises(taskqp.InputError, match=r"max_iters.*max_iter"):
        taskqp.Controller(panda, _stack(panda, q), solver="qp", max_iters=5)


def test_time_accepts_any_real_number_but_not_bool(panda) -> None:
    q = panda.neutral()
    ctrl = taskqp.Controller(panda, _stack(panda, q))
    a = ctrl.step(q, t=np.int64(1))
    assert np.array_equal(a, ctrl.step(q, t=1.0))
    for bad in (True, float("nan"), "1", None):
        with pytest.raises(taskqp.InputError, match="t:"):
            ctrl.step(q, t=bad)


def test_items_added_between_cycles_are_bound(panda) -> None:
    q = panda.neutral()
    ctrl = taskqp.Controller(panda, _stack(panda, q), solver="qp")
    ctrl.step(q)
    ctrl.tasks.append(taskqp.PostureTask(q, 0.5, priority=1))
    ctrl.tasks.append(taskqp.JointLimits())
    assert np.all(np.isfinite(ctrl.step(q)))
    assert "posture_error" in ctrl.errors()


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_output_guard_keeps_every_joint_under_its_velocity_limit(panda, solver: str) -> None:
    """No JointLimits in the stack and a gain of 1e3: the command is scaled (direction kept)."""
    q = panda.neutral()
    ctrl = taskqp.Controller(panda, _stack(panda, q, gain=1e3), solver=solver)
    qdot = ctrl.step(q)
    vmax = panda.velocity_limit
    assert np.all(np.abs(qdot) <= vmax * (1 + 1e-12))
    assert ctrl.last_status == "ok:saturated"
    scale = ctrl.last_result.info["velocity_guard"]
    assert 0 < scale < 1
    if solver == "reference":  # the unguarded law, scaled: the same direction
        raw = ReferenceSolver(panda.nv, ctrl.damping).solve(ctrl.last_terms).qdot
        np.testing.assert_allclose(qdot, raw * scale, rtol=1e-12, atol=0)
        assert np.isclose(np.max(np.abs(raw) / vmax) * scale, 1.0)


def test_controllers_sharing_a_robot_in_threads_get_the_single_threaded_answers() -> None:
    """Issue 12 item 2: two controllers, one Robot, two threads: no raced kinematics."""
    import sys
    import threading

    robot = taskqp.load_robot("panda")
    rng = np.random.default_rng(3)
    qs = [robot.neutral() + 0.3 * rng.standard_normal(robot.nq) for _ in range(2)]
    ctrls = [taskqp.Controller(robot, _stack(robot, q)) for q in qs]
    expected = [c.step(q) for c, q in zip(ctrls, qs, strict=True)]
    wrong = [0, 0]

    def run(i: int) -> None:
        for _ in range(300):
            if not np.array_equal(ctrls[i].step(qs[i]), expected[i]):
                wrong[i] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can
    try:
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        sys.setswitchinterval(interval)
    assert wrong == [0, 0]


@pytest.mark.parametrize("solver", ["qp", "reference"])
@pytest.mark.parametrize("avoid", ["obstacle", "self"])
def test_a_strided_or_read_only_configuration_is_taken_as_a_copy(panda, solver: str,
                                                                 avoid: str) -> None:
    """q as a column of a matrix or a read-only view: the cycle (with the compiled damper
    kernels, whose signatures name C-contiguous writeable arrays) gives the q̇ of a clean
    copy — before, the QP's obstacle floor raised numba's TypeError."""
    from taskqp.model.robot import _KERNEL_READY

    q0 = panda.neutral()
    assert np.zeros(3).flags.num & _KERNEL_READY == _KERNEL_READY
    p, quat = panda.frame_pose(q0, "panda_hand")

    ball = taskqp.Sphere(p + np.array([0.0, 0.25, -0.1]), 0.08)

    def ctrl() -> taskqp.Controller:
        item: taskqp.StackItem = (
            taskqp.ObstacleAvoidance([ball], 0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5,
                                     capacity=12)
            if avoid == "obstacle" else taskqp.SelfCollisionAvoidance(0.05, 1e-4, hard=True))
        return taskqp.Controller(panda, [taskqp.PoseTask("panda_hand", p + 0.05, quat),
                                         taskqp.JointLimits(), item], solver=solver)

    clean, strided, frozen = ctrl(), ctrl(), ctrl()
    q = q0.copy()
    for k in range(6):
        Q = np.stack([q, -q], axis=1)
        ro = q.copy()
        ro.flags.writeable = False
        assert Q[:, 0].flags.num & _KERNEL_READY != _KERNEL_READY
        assert ro.flags.num & _KERNEL_READY != _KERNEL_READY
        want = clean.step(q.copy(), 0.01 * k)
        np.testing.assert_allclose(strided.step(Q[:, 0], 0.01 * k), want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(frozen.step(ro, 0.01 * k), want, rtol=0, atol=1e-9)
        q = panda.integrate(q, want, 0.01)


def test_integrate_names_what_it_cannot_take(panda) -> None:
    """Robot.integrate: a q or q̇ of the wrong shape, or no numbers, raises InputError
    naming the shapes expected and given (pinocchio's own error before)."""
    q = panda.neutral()
    for args, given in (((q, np.zeros(6), 0.01), "qdot (6,)"),
                        ((np.zeros(3), np.zeros(7), 0.01), "q (3,)"),
                        ((q, "abc", 0.01), "qdot str"),
                        ((q, np.zeros(7), "x"), "dt 'x'")):
        with pytest.raises(taskqp.InputError, match="expected q of shape") as err:
            panda.integrate(*args)
        assert given in str(err.value)
    np.testing.assert_array_equal(panda.integrate(q, np.ones(7), 0.5), q + 0.5)
