"""OrientationTask (taskqp.tasks.orientation): Jacobian, error, closed loop, arguments."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_configuration

import taskqp
from taskqp.spatial import matrix_to_quaternion, skew

H = 1e-6  # central-difference step (rad)


def rotation(robot, q):
    return robot.frame_placement(q, "panda_hand").rotation.copy()


def test_jacobian_is_the_angular_velocity(panda, rng) -> None:
    """J = J_ω: column k is log(R(q + h e_k) R(q − h e_k)ᵀ)/2h, the world angular velocity."""
    task = taskqp.OrientationTask("panda_hand", [1, 0, 0, 0])
    task.bind(panda)
    for _ in range(5):
        q = random_configuration(panda, rng)
        panda.update(q)
        J = task.jacobian(panda, q)
        fd = np.column_stack([
            pin.log3(rotation(panda, q + H * e) @ rotation(panda, q - H * e).T) / (2 * H)
            for e in np.eye(panda.nv)])
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-7)


def test_error_decreases_along_minus_j(panda, rng) -> None:
    """The contract's sign: ė_O = −½ (η_e I + S(ε_e)) J q̇ for a fixed goal (Eq. 3.9)."""
    goal = matrix_to_quaternion(pin.exp3(rng.normal(size=3)))
    task = taskqp.OrientationTask("panda_hand", goal)
    task.bind(panda)

    def err(q):
        panda.update(q)
        return task.error(panda, q)

    for _ in range(5):
        q = random_configuration(panda, rng)
        e = err(q)
        J = task.jacobian(panda, q)
        eta = abs(float(panda.frame_pose(q, "panda_hand")[1] @ goal))
        fd = np.column_stack([(err(q + H * k) - err(q - H * k)) / (2 * H)
                              for k in np.eye(panda.nv)])
        np.testing.assert_allclose(fd, -0.5 * (eta * np.eye(3) + skew(e)) @ J, rtol=0, atol=1e-7)


def test_error_is_sin_half_angle_about_the_axis(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    R = rotation(panda, q)
    u = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    for angle in (0.0, 0.3, np.pi / 2, 3.0):
        goal = matrix_to_quaternion(pin.exp3(angle * u) @ R)  # world rotation by angle about u
        task = taskqp.OrientationTask(None, goal)
        task.bind(panda)
        assert task.frame == "panda_hand"  # None: the end effector
        (term,) = task.terms(panda, q, 0.0, 0.01)
        np.testing.assert_allclose(task.last_error, np.sin(angle / 2) * u, atol=1e-9)
        assert task.errors()["orientation_error"] == pytest.approx(angle, abs=1e-6)
        assert term.J.shape == (3, panda.nv)


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_orientation_reaches_its_goal_in_both_solvers(panda, solver: str) -> None:
    q0 = panda.neutral()
    goal = matrix_to_quaternion(pin.exp3(np.array([0.3, -0.2, 0.4])) @ rotation(panda, q0))
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    task = taskqp.OrientationTask("panda_hand", goal, gain=4.0, w_max=1.0, tolerance=1e-3)
    stack = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver=solver), q0, 4.0, 0.01)
    assert res.metrics["reached"] is True
    quat = panda.frame_pose(res.log["q_final"], "panda_hand")[1]
    assert taskqp.spatial.quaternion_angle(quat, goal) < 1e-3
    # the position is free: it is not what the task holds (the hand moved)
    assert np.linalg.norm(panda.frame_pose(res.log["q_final"], "panda_hand")[0] - p0) > 1e-3


def test_arguments_and_atomic_set_target() -> None:
    with pytest.raises(taskqp.InputError, match="quaternion"):
        taskqp.OrientationTask("panda_hand", [0, 0, 0, 0])
    with pytest.raises(taskqp.InputError, match="gain"):
        taskqp.OrientationTask("panda_hand", [1, 0, 0, 0], gain=-1.0)
    with pytest.raises(taskqp.InputError, match="w_max"):
        taskqp.OrientationTask("panda_hand", [1, 0, 0, 0], w_max=0.0)
    task = taskqp.OrientationTask("panda_hand", [1, 0, 0, 0])
    with pytest.raises(taskqp.InputError, match="velocity"):
        task.set_target([0, 1, 0, 0], velocity=[1.0, 2.0])
    np.testing.assert_array_equal(task.quaternion, [1, 0, 0, 0])
    assert task.feedforward is None and not task.goal_met(1.0, 1.0)  # no cycle yet
