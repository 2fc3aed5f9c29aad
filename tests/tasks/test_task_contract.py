"""The task contract (taskqp.tasks.base): a task is error() and jacobian(), the base the rest."""

from __future__ import annotations

import numpy as np
import pytest

import taskqp
from taskqp.errors import SolverError
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.reference import ReferenceSolver
from taskqp.terms import Constraint, JointBounds, Objective, Sense, Use


class HandHeight(taskqp.Task):
    """A 1-D task written as a user would: the hand's height z (m) to ``z``."""

    def __init__(self, z: float, **options) -> None:
        super().__init__(**options)
        self.z = z

    def error(self, robot, q):
        return np.array([self.z - robot.frame_pose(None, "panda_hand")[0][2]])

    def jacobian(self, robot, q):
        return robot.frame_jacobian(None, "panda_hand")[2:3]


def test_base_forms_gain_bound_and_objective(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    z0 = panda.frame_pose(q, "panda_hand")[0][2]
    task = HandHeight(z0 + 0.5, gain=2.0, v_max=0.3, priority=1, weight=3.0, name="height")
    task.bind(panda)
    (term,) = task.terms(panda, q, 0.0, 0.01)
    assert isinstance(term, Objective) and term.priority == 1 and term.weight == 3.0
    # gain 2 on an error of 0.5 m asks 1 m/s; Eq. 3.12 bounds it to v_max
    np.testing.assert_allclose(term.xdot, [0.3], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(term.J, panda.frame_jacobian(q, "panda_hand")[2:3])
    assert task.errors() == {"height_error": pytest.approx(0.5, abs=1e-12)}
    hard = HandHeight(z0, hard=True)
    hard.bind(panda)
    (con,) = hard.terms(panda, q, 0.0, 0.01)
    assert isinstance(con, Constraint) and con.sense is Sense.EQUALITY


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_a_new_task_converges_in_both_solvers(panda, solver: str) -> None:
    """Closed loop: the custom task reaches its goal; the posture keeps the rest quiet."""
    q0 = panda.neutral()
    z0 = panda.frame_pose(q0, "panda_hand")[0][2]
    task = HandHeight(z0 - 0.1, gain=2.0, goal=True, tolerance=1e-4)
    tasks = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, tasks, solver=solver), q0, 4.0, 0.01)
    assert res.metrics["reached"] is True
    z = panda.frame_pose(res.log["q_final"], "panda_hand")[0][2]
    assert abs(z - (z0 - 0.1)) < 1e-4


def test_reached_waits_for_every_goal_task(panda) -> None:
    """Two goals: the run is reached only when both are; a posture alone is no goal."""
    q0 = panda.neutral()
    p, quat = panda.frame_pose(q0, "panda_hand")
    pose = taskqp.PoseTask("panda_hand", p + np.array([0.05, 0, 0]), quat, 2.0, 2.0)
    unreachable = HandHeight(5.0, goal=True, priority=1)  # 5 m up: never met
    ctrl = taskqp.Controller(panda, [pose, unreachable], solver="qp")
    assert taskqp.simulate(ctrl, q0, 2.0, 0.01).metrics["reached"] is False
    ctrl = taskqp.Controller(panda, [pose, HandHeight(5.0, priority=1)], solver="qp")
    assert taskqp.simulate(ctrl, q0, 2.0, 0.01).metrics["reached"] is True
    posture_only = taskqp.Controller(panda, [taskqp.PostureTask(q0)], solver="qp")
    assert taskqp.simulate(posture_only, q0, 0.1, 0.01).metrics["reached"] is False


def test_reference_solver_refuses_what_it_cannot_honour() -> None:
    n = 4
    solver = ReferenceSolver(n, 0.01)
    ineq = Constraint("keep_out", np.ones((1, n)), np.zeros(1), np.full(1, np.inf))
    with pytest.raises(SolverError, match=r"keep_out.*inequality"):
        solver.solve([Objective("goal", np.eye(n), np.ones(n)), ineq])
    # the same row meant for the QP only is the QP's business
    qp_only = Constraint("keep_out", np.ones((1, n)), np.zeros(1), np.full(1, np.inf), use=Use.QP)
    assert solver.solve([Objective("goal", np.eye(n), np.ones(n)), qp_only]).status == "ok"
    with pytest.raises(SolverError, match="does not know"):
        solver.solve(["not a term"])  # type: ignore[list-item]


def test_both_solvers_honour_joint_bounds() -> None:
    n = 3
    terms = [Objective("goal", np.eye(n), np.array([2.0, -2.0, 0.5])),
             JointBounds("limits", -np.ones(n), np.ones(n), np.ones(n))]
    for solver in (ReferenceSolver(n, 0.0), QPSolver(n, 0.0, regularization=1e-12)):
        qd = solver.solve(terms).qdot
        assert np.all(np.abs(qd) <= 1.0 + 1e-9), type(solver).__name__
    # the QP clips per joint, the closed form scales the whole command (direction kept)
    np.testing.assert_allclose(QPSolver(n, 0.0, regularization=1e-12).solve(terms).qdot,
                               [1.0, -1.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(ReferenceSolver(n, 0.0).solve(terms).qdot, [1.0, -1.0, 0.25],
                               atol=1e-12)


def test_degenerate_but_finite_values_are_refused(panda) -> None:
    """Issue 12 item 4: values that passed validation made cycles take seconds."""
    with pytest.raises(taskqp.InputError, match="rho_s"):
        taskqp.ObstacleAvoidance([taskqp.Sphere([1, 0, 0], 0.1)], 0.2, 1e-4, hard=True,
                                 rho_s=0.2 - 1e-12)
    taskqp.ObstacleAvoidance([taskqp.Sphere([1, 0, 0], 0.1)], 0.2, 1e-4, hard=True, rho_s=0.198)
    with pytest.raises(taskqp.InputError, match="position"):
        taskqp.PoseTask("panda_hand", [1e20, 0, 0])
    pose = taskqp.PoseTask("panda_hand", [0.3, 0, 0.5])
    with pytest.raises(taskqp.InputError, match="position"):
        pose.set_target([0, -2e7, 0])
    np.testing.assert_array_equal(pose.position, [0.3, 0, 0.5])  # atomic: unchanged


def test_set_target_is_atomic() -> None:
    """Issue 12 item 10: a bad quaternion or velocity leaves the old target in place."""
    pose = taskqp.PoseTask("panda_hand", [0.3, 0, 0.5], [1, 0, 0, 0])
    for kwargs in ({"quaternion": [0, 0, 0, 0]}, {"velocity": [1, 2]}):
        with pytest.raises(taskqp.InputError):
            pose.set_target([0.4, 0.1, 0.2], **kwargs)
        np.testing.assert_array_equal(pose.position, [0.3, 0, 0.5])
        np.testing.assert_array_equal(pose.quaternion, [1, 0, 0, 0])
        assert pose.feedforward is None
