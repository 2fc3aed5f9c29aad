"""ComTask (taskqp.tasks.com): the Jacobian against finite differences, closed-loop convergence."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_configuration

import taskqp


def com(robot, q):
    return pin.centerOfMass(robot.model, robot.model.createData(), q)


def test_jacobian_matches_finite_differences(panda, rng) -> None:
    task = taskqp.ComTask(np.zeros(3))
    task.bind(panda)
    for _ in range(5):
        q = random_configuration(panda, rng)
        panda.update(q)
        J = task.jacobian(panda, q)
        np.testing.assert_allclose(task.error(panda, q), -com(panda, q), atol=1e-12)
        h = 1e-6
        fd = np.column_stack([(com(panda, q + h * e) - com(panda, q - h * e)) / (2 * h)
                              for e in np.eye(panda.nv)])
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8)


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_com_reaches_its_target(panda, solver: str) -> None:
    q0 = panda.neutral()
    target = com(panda, q0) + np.array([0.03, -0.02, 0.0])
    task = taskqp.ComTask(target, gain=2.0, goal=True, tolerance=1e-4)
    stack = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver=solver), q0, 5.0, 0.01)
    assert res.metrics["reached"] is True
    assert np.linalg.norm(com(panda, res.log["q_final"]) - target) < 1e-4
