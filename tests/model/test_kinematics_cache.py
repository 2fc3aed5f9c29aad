"""Robot.update's frame placements on demand, and integrate, against
pinocchio's own full computations (bit for bit)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import taskqp


def _full(robot: taskqp.Robot, q: np.ndarray) -> list[np.ndarray]:
    data = robot.model.createData()
    pin.computeJointJacobians(robot.model, data, q)
    pin.updateFramePlacements(robot.model, data)
    return [np.array(M.homogeneous) for M in data.oMf]


def test_frames_follow_the_configuration_when_data_is_read(panda: taskqp.Robot) -> None:
    rng = np.random.default_rng(4)
    fid = panda.frame_id("panda_hand")
    for _ in range(3):
        q = panda.neutral() + rng.normal(scale=0.3, size=panda.nq)
        panda.update(q)
        want = _full(panda, q)
        # one frame asked for alone: that frame is current
        np.testing.assert_array_equal(panda.frame_placement(None, "panda_hand").homogeneous,
                                      want[fid])
        np.testing.assert_array_equal(panda.frame_pose(None, "panda_link3")[0],
                                      want[panda.frame_id("panda_link3")][:3, 3])
        # reading data brings every frame up to this configuration
        got = [np.array(M.homogeneous) for M in panda.data.oMf]
        assert len(got) == len(want)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
    # the frames really lag until data is read (else the test above proves nothing)
    q = panda.neutral() + 0.2
    panda.update(q)
    tip = panda.frame_id("panda_link7")
    stale = np.array(panda.kinematics.oMf[tip].homogeneous)
    assert not np.array_equal(stale, _full(panda, q)[tip])
    np.testing.assert_array_equal(panda.data.oMf[tip].homogeneous, _full(panda, q)[tip])


def test_integrate_is_pinocchios(panda: taskqp.Robot) -> None:
    rng = np.random.default_rng(1)
    q = panda.neutral()
    for dt in (0.01, 0.002, 0.01):
        qdot = rng.normal(size=panda.nv)
        want = pin.integrate(panda.model, q, qdot * dt)
        got = panda.integrate(q, qdot, dt)
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
    # other inputs take pinocchio's path as they are (a float32 q̇ stays a float32 product)
    q32 = rng.normal(size=panda.nv).astype(np.float32)
    np.testing.assert_array_equal(panda.integrate(q, q32, 0.01),
                                  pin.integrate(panda.model, q, q32 * 0.01))
    with pytest.raises(Exception):  # noqa: B017 - pinocchio's own error for a wrong size
        panda.integrate(q, np.zeros(panda.nv + 1), 0.01)


def test_floating_base_integrates_on_se3() -> None:
    robot = taskqp.load_robot("planar:3", floating_base=True)
    q = robot.neutral()
    qdot = np.linspace(-1.0, 1.0, robot.nv)
    want = pin.integrate(robot.model, q, qdot * 0.05)
    np.testing.assert_array_equal(robot.integrate(q, qdot, 0.05), want)


def test_an_avoidance_cycle_needs_no_frame_placements(panda: taskqp.Robot) -> None:
    """The distance query, the robot's shapes and the damper rows read joint placements and
    Jacobians only (``robot.kinematics``): a QP cycle with ObstacleAvoidance leaves the
    all-frames update undone, and its q̇ is the one computed with every frame brought up to
    date before each cycle."""
    from taskqp.geometry.obstacles import Sphere

    def run(force_frames: bool) -> tuple[np.ndarray, list[bool]]:
        robot = taskqp.load_robot("panda")
        q = robot.neutral()
        p0, quat0 = robot.frame_pose(q, "panda_hand")
        pose = taskqp.PoseTask("panda_hand", p0 + np.array([0.0, 0.2, -0.1]), quat0, kv=5.0)
        avoid = taskqp.ObstacleAvoidance([Sphere(p0 + np.array([0.0, 0.25, -0.1]), 0.08)],
                                         0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5)
        ctrl = taskqp.Controller(robot, [pose, avoid, taskqp.JointLimits()], solver="qp")
        stale, out = [], []
        for k in range(60):
            if force_frames:
                robot.update(q)
                robot.data  # noqa: B018 - reading it brings every frame up to date
            qd = ctrl.step(q, 0.01 * k)
            stale.append(robot._frames_stale)
            out.append(qd.copy())
            q = robot.integrate(q, qd, 0.01)
        assert avoid.errors()["active_points"] > 0  # the avoidance rows were in play
        return np.array(out), stale

    lazy, stale = run(False)
    forced, _ = run(True)
    assert all(stale[1:])  # no part of the cycle asked for every frame
    np.testing.assert_array_equal(lazy, forced)
