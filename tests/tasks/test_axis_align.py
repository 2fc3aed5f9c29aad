"""AxisAlignTask (taskqp.tasks.axis_align), Waypoints over it and drill_holes (taskqp.sim)."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_configuration

import taskqp
from taskqp.spatial import skew
from taskqp.terms import Constraint, Sense

H = 1e-6
TASKS = Path(__file__).resolve().parents[2] / "tasks"


def placement(robot, q):
    M = robot.frame_placement(q, "panda_hand")
    return M.translation.copy(), M.rotation.copy()


def evaluated(task, robot, q):
    robot.update(q)
    return task.error(robot, q), task.jacobian(robot, q)


def basis(task):
    return np.array([task.tool.b1, task.tool.b2]), np.array(task.tool.a)


def test_jacobian_matches_finite_differences(panda, rng) -> None:
    """Rows 0–2: ∂p/∂q; rows 3–4: Bᵀ (a × ∂a/∂q), the angular velocity ⊥ a on the basis."""
    for axis in ((0, 0, 1), (1, 2, -0.5)):
        task = taskqp.AxisAlignTask("panda_hand", [0.4, 0.1, 0.5], [0, 1, 0], axis=axis)
        task.bind(panda)
        for _ in range(4):
            q = random_configuration(panda, rng)
            _, J = evaluated(task, panda, q)
            B, a = basis(task)
            dp = np.column_stack([(placement(panda, q + H * k)[0] - placement(panda, q - H * k)[0])
                                  / (2 * H) for k in np.eye(panda.nv)])
            da = np.column_stack([(placement(panda, q + H * k)[1] - placement(panda, q - H * k)[1])
                                  @ task.axis / (2 * H) for k in np.eye(panda.nv)])
            np.testing.assert_allclose(J[:3], dp, rtol=0, atol=1e-8)
            np.testing.assert_allclose(J[3:], B @ skew(a) @ da, rtol=0, atol=1e-8)
            np.testing.assert_allclose(B @ a, 0.0, atol=1e-12)  # the rows are ⊥ the axis


def test_angle_decreases_exactly_along_the_rows(panda, rng) -> None:
    """θ̇ = −(e_a/θ)ᵀ J_a q̇ at any angle (here random, up to 180°), not only near the goal."""
    task = taskqp.AxisAlignTask("panda_hand", [0.4, 0.1, 0.5], [0.3, -1, 0.2])
    task.bind(panda)

    def angle(q):
        evaluated(task, panda, q)
        return task.angle

    for _ in range(5):
        q = random_configuration(panda, rng)
        e, J = evaluated(task, panda, q)
        theta = task.angle
        fd = np.array([(angle(q + H * k) - angle(q - H * k)) / (2 * H) for k in np.eye(panda.nv)])
        np.testing.assert_allclose(fd, -(e[3:] / theta) @ J[3:], rtol=0, atol=1e-7)


def test_error_follows_minus_j_near_the_goal(panda, rng) -> None:
    """ė = −J q̇ to first order: the target 1 mrad and 1 mm off the current pose."""
    q = random_configuration(panda, rng)
    p, R = placement(panda, q)
    d = pin.exp3(np.array([1e-3, 0, 0])) @ R[:, 2]
    task = taskqp.AxisAlignTask("panda_hand", p + 1e-3, d)
    task.bind(panda)
    _, J = evaluated(task, panda, q)
    fd = np.column_stack([(evaluated(task, panda, q + H * k)[0]
                           - evaluated(task, panda, q - H * k)[0]) / (2 * H)
                          for k in np.eye(panda.nv)])
    np.testing.assert_allclose(fd, -J, rtol=0, atol=2e-3 * np.abs(J).max())


def test_error_is_the_rotation_vector(panda) -> None:
    """d = exp(α b1)·a gives e_a = [α, 0] (|e_a| = α), at 90° too; a = −d gives [π, 0]."""
    q = panda.neutral()
    p, R = placement(panda, q)
    task = taskqp.AxisAlignTask("panda_hand", p, R[:, 2])
    task.bind(panda)
    e, J = evaluated(task, panda, q)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    b1 = np.array(task.tool.b1)
    for alpha in (0.3, np.pi / 2, 2.5):
        task.set_target(p + np.array([0.01, 0, 0]), pin.exp3(alpha * b1) @ R[:, 2])
        e, _ = evaluated(task, panda, q)
        np.testing.assert_allclose(e, [0.01, 0, 0, alpha, 0], atol=1e-9)
        assert task.angle == pytest.approx(alpha, abs=1e-12)
    task.set_target(p, -R[:, 2])
    e, J = evaluated(task, panda, q)
    np.testing.assert_allclose(e, [0, 0, 0, np.pi, 0], atol=1e-12)
    assert np.all(np.isfinite(J))
    # the roll about the hand's z is free: joint 7 turns about it and moves nothing the task sees
    np.testing.assert_allclose(J[:, 6], 0.0, atol=1e-12)
    task.terms(panda, q, 0.0, 0.01)  # what the log reports: the last cycle's errors
    assert task.errors() == {"position_error": pytest.approx(0.0, abs=1e-12),
                             "orientation_error": pytest.approx(np.pi)}


@pytest.mark.parametrize("start", ["90deg", "antiparallel"])
@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_axis_align_reaches_its_goal_in_both_solvers(panda, solver: str, start: str) -> None:
    q0 = panda.neutral()
    p0, R0 = placement(panda, q0)
    if start == "90deg":  # the axis a quarter turn off, the point 5 cm away
        target = p0 + np.array([0.05, 0, 0])
        direction = R0 @ pin.exp3(np.array([np.pi / 2, 0, 0]))[:, 2]
    else:  # a = −d: the error is [π, 0], the turn about b1
        target, direction = p0, -R0[:, 2]
    task = taskqp.AxisAlignTask("panda_hand", target, direction, kv=2.0, kw=2.0)
    stack = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver=solver), q0, 8.0, 0.01,
                          orientation_tolerance=1e-3)
    assert res.metrics["reached"] is True
    assert res.metrics["final_position_error"] < 1e-3
    _, R = placement(panda, res.log["q_final"])
    assert np.arccos(min(1.0, R[:, 2] @ direction)) < 1e-3
    assert np.all(np.isfinite(res.log["qdot"]))


def test_hard_mode_is_a_five_row_equality(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    task = taskqp.AxisAlignTask("panda_hand", [0.3, 0, 0.5], [1, 0, 0], hard=True, kv=10.0,
                                v_max=0.1, w_max=0.2)
    task.bind(panda)
    (term,) = task.terms(panda, q, 0.0, 0.01)
    assert isinstance(term, Constraint) and term.sense is Sense.EQUALITY
    assert term.C is not None and term.C.shape == (5, panda.nv)
    assert np.abs(term.lower[:3]).max() == pytest.approx(0.1)  # Eq. 3.12 on the position rows
    assert np.abs(term.lower[3:]).max() <= 0.2 + 1e-12


def test_feedforward_of_the_direction_is_projected_on_the_rows(panda) -> None:
    q = panda.neutral()
    panda.update(q)
    p, R = placement(panda, q)
    task = taskqp.AxisAlignTask("panda_hand", p, R[:, 2], kv=0.0, kw=0.0)
    task.bind(panda)
    omega = np.array([0.1, -0.2, 0.3])
    task.set_target(p, R[:, 2], velocity=[0.01, 0.02, 0.03, *omega])
    (term,) = task.terms(panda, q, 0.0, 0.01)
    B, _ = basis(task)
    np.testing.assert_allclose(term.xdot, [0.01, 0.02, 0.03, *(B @ omega)], atol=1e-12)
    task.set_target(p, R[:, 2])  # cleared by every call
    assert task.feedforward is None


def test_arguments_are_checked_and_set_target_is_atomic() -> None:
    for kwargs, name in (({"direction": [0, 0, 0]}, "direction"), ({"axis": [0, 0, 0]}, "axis"),
                         ({"position": [1e20, 0, 0]}, "position"), ({"kw": -1.0}, "kw"),
                         ({"w_max": 0.0}, "w_max"), ({"kv": float("nan")}, "kv")):
        args = {"position": [0.3, 0, 0.5], "direction": [1, 0, 0], **kwargs}
        with pytest.raises(taskqp.InputError, match=name):
            taskqp.AxisAlignTask("panda_hand", **args)
    task = taskqp.AxisAlignTask("panda_hand", [0.3, 0, 0.5], [2, 0, 0])
    np.testing.assert_array_equal(task.direction, [1, 0, 0])  # normalised
    for kwargs in ({"direction": [0, 0, 0]}, {"direction": [0, 1, 0], "velocity": [1, 2]}):
        with pytest.raises(taskqp.InputError):
            task.set_target([0.4, 0.1, 0.2], **kwargs)
        np.testing.assert_array_equal(task.position, [0.3, 0, 0.5])
        np.testing.assert_array_equal(task.direction, [1, 0, 0])
        assert task.feedforward is None
    with pytest.raises(taskqp.InputError, match="set_target"):
        taskqp.Waypoints(taskqp.JointLimits(), [([0, 0, 0], [1, 0, 0])])
    with pytest.raises(taskqp.InputError, match=r"targets\[1\]: direction"):
        taskqp.Waypoints(task, [([0.3, 0, 0.5], [0, 1, 0]), ([0.3, 0, 0.5], [0, 0, 0])])
    with pytest.raises(taskqp.InputError, match=r"targets\[0\]"):  # wrong number of values
        taskqp.Waypoints(task, [([0.3, 0, 0.5],)])


def test_waypoints_visit_axis_goals(panda) -> None:
    q0 = panda.neutral()
    p0, R0 = placement(panda, q0)
    goals = [(p0 + np.array([0.05, 0, 0]), R0 @ pin.exp3(np.array([0.3, 0, 0]))[:, 2]),
             (p0 + np.array([0.0, 0.05, -0.05]), R0 @ pin.exp3(np.array([0, -0.3, 0]))[:, 2])]
    task = taskqp.AxisAlignTask("panda_hand", *goals[1], kv=3.0, kw=3.0)
    visit = taskqp.Waypoints(task, goals, position_tolerance=1e-3, orientation_tolerance=1e-3)
    np.testing.assert_array_equal(task.position, goals[0][0])  # starts at the first
    stack = [task, taskqp.PostureTask(q0, 0.1, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver="qp"), q0, 6.0, 0.01, visit,
                          orientation_tolerance=1e-3)
    assert res.metrics["reached"] is True
    assert res.metrics["waypoints_reached"] == res.metrics["waypoints_total"] == 2
    assert 0.0 < visit.reached_at[0] < visit.reached_at[1] == res.metrics["time_to_reach"]


def drill(name: str, hole_dof: int) -> taskqp.Scenario:
    scenario = runpy.run_path(str(TASKS / f"{name}.py"))["scenario"]
    scen: taskqp.Scenario = scenario(hole_dof=hole_dof)
    return scen


@pytest.mark.slow  # whole task files
@pytest.mark.parametrize("solver", ["reference", "qp"])
@pytest.mark.parametrize("name", ["drill_pattern", "drill_tunnel"])
def test_drill_files_keep_the_6d_holes_reachable(name: str, solver: str) -> None:
    """``hole_dof=6`` is the former full-pose task: it still reaches every hole, with the
    feed rotation turning to hold the roll the 5-D holes leave free."""
    scen = drill(name, 6)
    assert isinstance(scen.tasks[0], taskqp.PoseTask)
    res = scen.run(solver)
    m = res.metrics
    assert m["reached"] and m["joint_limit_violations"] == 0 and m["fallbacks"] == 0, m
    if scen.clearance_margin is not None:
        assert m["min_clearance"] >= scen.clearance_margin, m
    k = scen.robot.joint_names.index("feed_rotation")
    assert np.ptp(res.log["q"][:, k]) > np.radians(2.0)
    with pytest.raises(taskqp.InputError, match="hole_dof"):
        drill(name, 4)


@pytest.mark.slow
def test_5d_holes_leave_the_feed_rotation_to_the_posture() -> None:
    """The spare degree of freedom: the roll about the drilling axis is the feed rotation
    joint, which the 5-D task leaves in its null space and the posture keeps at mid-range."""
    scen = drill("drill_pattern", 5)
    assert isinstance(scen.tasks[0], taskqp.AxisAlignTask)
    res = scen.run("qp")
    assert res.metrics["reached"], res.metrics
    k = scen.robot.joint_names.index("feed_rotation")
    np.testing.assert_allclose(res.log["q"][:, k], scen.q0[k], atol=1e-6)


class _BasePath(taskqp.AxisAlignTask):
    """The same task through the base class's terms (error, jacobian, velocity)."""

    def error(self, robot, q):  # type: ignore[no-untyped-def]
        return super().error(robot, q)


@pytest.mark.parametrize("hard", [False, True])
def test_one_pass_terms_equal_the_base_class_path(panda, rng, hard) -> None:
    """Bounds binding and not, with and without feed-forward (3 and 6 values), several
    axes: the fused terms give the base class's J and ẋ to the last bit."""
    for axis in ((0, 0, 1), (1, 2, -0.5)):
        for v_max, w_max in ((None, None), (0.05, 0.1), (10.0, None)):
            kw = dict(axis=axis, kv=2.0, kw=1.5, v_max=v_max, w_max=w_max, hard=hard)
            fused = taskqp.AxisAlignTask("panda_hand", [0.4, 0.1, 0.5], [0, 1, 0], **kw)
            base = _BasePath("panda_hand", [0.4, 0.1, 0.5], [0, 1, 0], **kw)
            assert fused._fused and not base._fused
            fused.bind(panda)
            base.bind(panda)
            for k in range(5):
                q = random_configuration(panda, rng)
                p = rng.uniform([0.2, -0.3, 0.2], [0.6, 0.3, 0.7])
                d = rng.normal(size=3)
                velocity = (None, rng.normal(size=3), rng.normal(size=6))[k % 3]
                for task in (fused, base):
                    task.set_target(p, d, velocity)
                panda.update(q)
                (a,) = fused.terms(panda, q, 0.0, 0.01)
                (b,) = base.terms(panda, q, 0.0, 0.01)
                assert type(a) is type(b) and a.priority == b.priority
                if hard:
                    np.testing.assert_array_equal(a.C, b.C)
                    np.testing.assert_array_equal(a.lower, b.lower)
                    np.testing.assert_array_equal(a.upper, b.upper)
                else:
                    np.testing.assert_array_equal(a.J, b.J)
                    np.testing.assert_array_equal(a.xdot, b.xdot)
                np.testing.assert_array_equal(fused.last_error, base.last_error)
                assert fused.angle == base.angle
                assert fused.errors() == base.errors()
