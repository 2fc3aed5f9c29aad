"""LookAtTask (taskqp.tasks.look_at): a tool axis pointing at a (moving) world point."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_configuration

import taskqp
from taskqp.spatial import skew

H = 1e-6
TARGET = np.array([0.3, -0.4, 0.9])


def pose(robot, q):
    M = robot.frame_placement(q, "panda_hand")
    return M.translation.copy(), M.rotation.copy()


def sight(robot, q, target=TARGET):
    r = target - pose(robot, q)[0]
    return r / np.linalg.norm(r)


def central(f, q, nv):
    return np.column_stack([(f(q + H * k) - f(q - H * k)) / (2 * H) for k in np.eye(nv)])


def test_jacobian_matches_finite_differences(panda, rng) -> None:
    """J = Bᵀ (a × ∂a/∂q − d × ∂d/∂q): the axis's turn relative to the line of sight, whose
    own turn with the frame's motion is the S(d) J_v/ρ term."""
    task = taskqp.LookAtTask("panda_hand", TARGET, axis=(0.2, 1, 0.4))
    task.bind(panda)
    for _ in range(5):
        q = random_configuration(panda, rng)
        panda.update(q)
        J = task.jacobian(panda, q)
        B = np.array([task.tool.b1, task.tool.b2])
        a, d = np.array(task.tool.a), sight(panda, q)
        da = central(lambda x: pose(panda, x)[1] @ task.axis, q, panda.nv)
        dd = central(lambda x: sight(panda, x), q, panda.nv)
        np.testing.assert_allclose(J, B @ (skew(a) @ da - skew(d) @ dd), rtol=0, atol=1e-8)


def test_angle_decreases_exactly_along_the_rows(panda, rng) -> None:
    """θ̇ = −(e/θ)ᵀ J q̇ for a fixed target at any angle, the frame's own motion included."""
    task = taskqp.LookAtTask("panda_hand", TARGET)
    task.bind(panda)

    def angle(q):
        panda.update(q)
        task.error(panda, q)
        return task.angle

    for _ in range(5):
        q = random_configuration(panda, rng)
        panda.update(q)
        e, J = task.error(panda, q), task.jacobian(panda, q)
        theta = task.angle
        assert np.linalg.norm(e) == pytest.approx(theta, abs=1e-12)
        fd = central(lambda x: np.array([angle(x)]), q, panda.nv)[0]
        np.testing.assert_allclose(fd, -(e / theta) @ J, rtol=0, atol=1e-7)


def test_error_against_analytic_cases(panda) -> None:
    """On the axis ahead: 0; a quarter turn off: π/2; straight behind: π (no NaN)."""
    q = panda.neutral()
    panda.update(q)
    p, R = pose(panda, q)
    task = taskqp.LookAtTask("panda_hand", p + 0.4 * R[:, 2])
    task.bind(panda)
    np.testing.assert_allclose(task.error(panda, q), 0.0, atol=1e-12)
    b1 = R @ task.tool.local[:, 0]
    for angle, point in ((np.pi / 2, p - 0.3 * (R @ task.tool.local[:, 1])),
                         (np.pi, p - 0.5 * R[:, 2])):
        task.set_target(point)
        e = task.error(panda, q)
        assert task.angle == pytest.approx(angle, abs=1e-12)
        if angle == np.pi:
            np.testing.assert_allclose(e, [np.pi, 0], atol=1e-12)  # the turn about b1
        else:  # −l2 is reached from the axis by a quarter turn about +l1
            np.testing.assert_allclose(e, [np.pi / 2, 0], atol=1e-12)
    np.testing.assert_allclose(task.tool.b1, b1, atol=1e-15)


def test_a_target_at_the_frame_origin_asks_nothing(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    p, _ = pose(panda, q)
    task = taskqp.LookAtTask("panda_hand", p + np.array([0.004, 0, 0]))
    task.bind(panda)
    (term,) = task.terms(panda, q, 0.0, 0.01)
    assert task.degenerate
    np.testing.assert_array_equal(term.J, np.zeros((2, panda.nv)))
    np.testing.assert_array_equal(term.xdot, [0.0, 0.0])
    assert not task.goal_met(1.0, 1.0)  # no line of sight: not "looking at" it
    task.set_target(p + np.array([0.5, 0, 0]))
    task.terms(panda, q, 0.0, 0.01)
    assert not task.degenerate and np.isfinite(task.errors()["look_at_error"])
    for solver, hard in (("reference", False), ("qp", False), ("qp", True)):  # no NaN, not met
        near = taskqp.LookAtTask("panda_hand", p, hard=hard)
        ctrl = taskqp.Controller(panda, [near, taskqp.PostureTask(q, 0.1, priority=1)],
                                 solver=solver)
        res = taskqp.simulate(ctrl, q, 0.1, 0.01)
        assert np.all(np.isfinite(res.log["qdot"])) and res.metrics["reached"] is False


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_look_at_reaches_its_goal_in_both_solvers(panda, solver: str) -> None:
    q0 = panda.neutral()
    p0, R0 = pose(panda, q0)
    target = p0 + R0 @ np.array([0.25, 0.15, 0.5])  # about 30° off the hand's z
    task = taskqp.LookAtTask("panda_hand", target, gain=3.0, w_max=1.0, tolerance=1e-3)
    stack = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver=solver), q0, 4.0, 0.01)
    assert res.metrics["reached"] is True
    q = res.log["q_final"]
    assert np.arccos(min(1.0, pose(panda, q)[1][:, 2] @ sight(panda, q, target))) < 1e-3


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_look_at_tracks_a_moving_point(panda, solver: str) -> None:
    """The point circles at 0.2 m/s; with its velocity fed forward the lag stays small."""
    q0 = panda.neutral()
    p0, R0 = pose(panda, q0)
    centre = p0 + 0.6 * R0[:, 2]
    radius, rate = 0.1, 2.0
    task = taskqp.LookAtTask("panda_hand", centre + np.array([radius, 0, 0]), gain=5.0)
    worst = []

    def move(t, q):
        c, s = np.cos(rate * t), np.sin(rate * t)
        task.set_target(centre + radius * np.array([c, s, 0]),
                        velocity=radius * rate * np.array([-s, c, 0]))
        if t > 1.0:
            worst.append(task.angle)

    stack = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver=solver), q0, 3.0, 0.01, move)
    assert np.all(np.isfinite(res.log["qdot"]))
    assert max(worst) < 5e-3  # rad, after the first second (without feed-forward: 0.065)


def test_arguments_and_atomic_set_target() -> None:
    for kwargs, name in (({"target_point": [np.nan, 0, 0]}, "target_point"),
                         ({"axis": [0, 0, 0]}, "axis"), ({"min_distance": 0.0}, "min_distance"),
                         ({"gain": -1.0}, "gain"), ({"w_max": -1.0}, "w_max")):
        args = {"target_point": [0.3, 0, 0.5], **kwargs}
        with pytest.raises(taskqp.InputError, match=name):
            taskqp.LookAtTask("panda_hand", **args)
    task = taskqp.LookAtTask("panda_hand", [0.3, 0, 0.5])
    for kwargs in ({"point": [1e20, 0, 0]}, {"point": [0, 1, 0], "velocity": [1, 2]}):
        with pytest.raises(taskqp.InputError):
            task.set_target(**kwargs)
        np.testing.assert_array_equal(task.target_point, [0.3, 0, 0.5])
        assert task.feedforward is None
