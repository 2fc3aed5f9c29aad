"""RelativeFrameTask (taskqp.tasks.relative_frame): one frame's pose in another's."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import random_configuration

import taskqp
from taskqp.spatial import matrix_to_quaternion

H = 1e-6
HAND, REF = "panda_hand", "panda_link3"


def relative(robot, q, ref=REF):
    return robot.frame_placement(q, ref).actInv(robot.frame_placement(q, HAND))


def test_jacobian_matches_finite_differences(panda, rng) -> None:
    """Rows 0–2: ∂p_rel/∂q; rows 3–5: the angular velocity of R_rel in the reference axes,
    log(R_rel(q + h e_k) R_rel(q − h e_k)ᵀ)/2h; columns of joints below the reference: 0."""
    task = taskqp.RelativeFrameTask(HAND, REF, [0.1, 0, 0.2], [1, 0, 0, 0])
    task.bind(panda)
    for _ in range(5):
        q = random_configuration(panda, rng)
        panda.update(q)
        J = task.jacobian(panda, q)
        cols = []
        for k in np.eye(panda.nv):
            up, down = relative(panda, q + H * k), relative(panda, q - H * k)
            cols.append(np.concatenate([(up.translation - down.translation) / (2 * H),
                                        pin.log3(up.rotation @ down.rotation.T) / (2 * H)]))
        np.testing.assert_allclose(J, np.column_stack(cols), rtol=0, atol=1e-8)
        np.testing.assert_allclose(J[:, :3], 0.0, atol=1e-12)  # joints 1–3 move both frames


def test_error_against_an_analytic_offset(panda, rng) -> None:
    """Goal = current relative pose moved by δ (reference axes) and turned by φ about u:
    e = [δ; sin(φ/2) u]; reported errors |δ| and φ."""
    q = random_configuration(panda, rng)
    panda.update(q)
    rel = relative(panda, q)
    delta, u, phi = np.array([0.02, -0.01, 0.03]), np.array([0.0, 0.6, 0.8]), 0.4
    goal = matrix_to_quaternion(pin.exp3(phi * u) @ rel.rotation)
    task = taskqp.RelativeFrameTask(HAND, REF, rel.translation + delta, goal)
    task.bind(panda)
    task.terms(panda, q, 0.0, 0.01)
    np.testing.assert_allclose(task.last_error, [*delta, *(np.sin(phi / 2) * u)], atol=1e-9)
    assert task.errors() == {"position_error": pytest.approx(np.linalg.norm(delta), abs=1e-12),
                             "orientation_error": pytest.approx(phi, abs=1e-6)}
    (marker,) = task.markers()  # the goal in the world, through the reference frame
    world = panda.frame_placement(q, REF) * pin.XYZQUATToSE3(
        [*task.position, *goal[1:], goal[0]])
    np.testing.assert_allclose(marker.position, world.translation, atol=1e-12)


def test_world_reference_is_the_pose_task(panda, rng) -> None:
    q = random_configuration(panda, rng)
    panda.update(q)
    target, quat = [0.4, 0.1, 0.5], matrix_to_quaternion(pin.exp3(np.array([0.1, 2.0, 0.3])))
    rel = taskqp.RelativeFrameTask(HAND, "universe", target, quat)
    pose = taskqp.PoseTask(HAND, target, quat)
    for task in (rel, pose):
        task.bind(panda)
    np.testing.assert_allclose(rel.error(panda, q), pose.error(panda, q), atol=1e-12)
    np.testing.assert_allclose(rel.jacobian(panda, q), pose.jacobian(panda, q), atol=1e-12)


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_relative_pose_is_held_while_the_reference_moves(panda, solver: str) -> None:
    """Hand relative to link 1 (6 joints for 6 rows) while the posture turns joint 1 by
    0.5 rad: the relative goal is reached, the hand's world pose follows the reference."""
    q0 = panda.neutral()
    rel0 = relative(panda, q0, "panda_link1")
    goal = matrix_to_quaternion(rel0.rotation @ pin.exp3(np.array([0.0, 0.2, 0.1])))
    offset = np.array([0.03, -0.02, 0.04])
    task = taskqp.RelativeFrameTask(HAND, "panda_link1", rel0.translation + offset, goal,
                                    kv=2.0, kw=2.0)
    q_turned = q0 + np.eye(panda.nq)[0] * 0.5
    stack = [task, taskqp.PostureTask(q_turned, 1.0, priority=1), taskqp.JointLimits()]
    res = taskqp.simulate(taskqp.Controller(panda, stack, solver=solver), q0, 5.0, 0.01)
    assert res.metrics["reached"] is True
    q = res.log["q_final"]
    assert q[0] == pytest.approx(0.5, abs=1e-2)  # the reference turned
    rel = relative(panda, q, "panda_link1")
    assert np.linalg.norm(rel.translation - task.position) < 1e-3
    assert taskqp.spatial.quaternion_angle(matrix_to_quaternion(rel.rotation), goal) < 1e-2


def test_position_only_and_arguments(panda) -> None:
    task = taskqp.RelativeFrameTask(HAND, REF, [0.1, 0, 0.2])
    task.bind(panda)
    q = panda.neutral()
    panda.update(q)
    assert task.jacobian(panda, q).shape == (3, panda.nv)
    assert task.measures() == ("position_error",)
    with pytest.raises(taskqp.InputError, match="position-only"):
        task.set_target([0.1, 0, 0.2], [1, 0, 0, 0])
    with pytest.raises(taskqp.InputError, match="velocity"):
        task.set_target([0.2, 0, 0.2], velocity=[0.0] * 6)
    np.testing.assert_array_equal(task.position, [0.1, 0, 0.2])  # atomic
    with pytest.raises(taskqp.InputError, match="reference_frame"):
        taskqp.RelativeFrameTask(HAND, HAND, [0, 0, 0])
    with pytest.raises(taskqp.InputError, match="reference_frame"):
        taskqp.RelativeFrameTask(None, "", [0, 0, 0])
    with pytest.raises(taskqp.InputError, match="reference_frame"):  # None resolves to it
        taskqp.RelativeFrameTask(None, HAND, [0, 0, 0]).bind(panda)
    with pytest.raises(taskqp.FrameError):
        taskqp.RelativeFrameTask(HAND, "no_such_frame", [0, 0, 0]).bind(panda)
    with pytest.raises(taskqp.InputError, match="quaternion"):
        taskqp.RelativeFrameTask(HAND, REF, [0, 0, 0], [0, 0, 0, 2])
