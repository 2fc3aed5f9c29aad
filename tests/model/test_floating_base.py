"""load_robot(..., floating_base=True): a free-flyer root, and everything downstream of it."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import taskqp
from taskqp.model.robot import FLOATING_BASE_ANGULAR_VELOCITY, FLOATING_BASE_LINEAR_VELOCITY
from taskqp.terms import JointBounds


def fd_jacobian(robot: taskqp.Robot, q: np.ndarray, frame: str, h: float = 1e-6) -> np.ndarray:
    """(6, nv) world-aligned frame Jacobian by central differences on the configuration
    manifold (pinocchio ``integrate``): [ṗ; ω] per unit velocity of each coordinate."""
    cols = []
    for v in np.eye(robot.nv) * h:
        after = robot.frame_placement(pin.integrate(robot.model, q, v), frame).copy()
        before = robot.frame_placement(pin.integrate(robot.model, q, -v), frame).copy()
        turn = pin.log3(after.rotation @ before.rotation.T)
        cols.append(np.concatenate([after.translation - before.translation, turn]) / (2 * h))
    return np.array(cols).T


def on_manifold(robot: taskqp.Robot, rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    """A configuration near the neutral one: neutral ⊕ a random tangent step, inside limits."""
    q = pin.integrate(robot.model, robot.neutral(), rng.uniform(-scale, scale, robot.nv))
    one = np.isfinite(robot.lower) & (robot.upper - robot.lower < 10)
    return np.where(one, np.clip(q, robot.lower, robot.upper), q)


@pytest.fixture(scope="module")
def ur5_floating() -> taskqp.Robot:
    return taskqp.load_robot("ur5", floating_base=True)


def test_free_flyer_root(ur5_floating: taskqp.Robot) -> None:
    robot = ur5_floating
    fixed = taskqp.load_robot("ur5")
    assert robot.floating_base and not fixed.floating_base
    assert robot.model.joints[1].shortname() == "JointModelFreeFlyer"
    assert (robot.nq, robot.nv) == (fixed.nq + 7, fixed.nv + 6)
    assert robot.nq == robot.nv + 1
    assert robot.joint_names[:6] == ["root_joint"] * 6
    assert robot.ee_frame == "tool0"


def test_neutral_is_valid(ur5_floating: taskqp.Robot) -> None:
    robot = ur5_floating
    q = robot.neutral()
    assert q.shape == (robot.nq,)
    np.testing.assert_allclose(q[:7], [0, 0, 0, 0, 0, 0, 1])  # at the origin, unrotated
    np.testing.assert_allclose(q[7:], taskqp.load_robot("ur5").neutral())  # same arm posture
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    assert abs(np.linalg.norm(q[3:7]) - 1.0) < 1e-12


def test_base_limits_are_documented_values(ur5_floating: taskqp.Robot) -> None:
    robot = ur5_floating
    assert np.all(np.isfinite(robot.velocity_limit)) and np.all(robot.velocity_limit > 0)
    np.testing.assert_array_equal(robot.velocity_limit[:3], FLOATING_BASE_LINEAR_VELOCITY)
    np.testing.assert_array_equal(robot.velocity_limit[3:6], FLOATING_BASE_ANGULAR_VELOCITY)
    np.testing.assert_array_equal(robot.velocity_limit[6:],
                                  taskqp.load_robot("ur5").velocity_limit)
    assert np.all(np.isinf(robot.lower[:3])) and np.all(np.isinf(robot.upper[:3]))
    np.testing.assert_array_equal(robot.lower[3:7], -1.0)
    np.testing.assert_array_equal(robot.upper[3:7], 1.0)


@pytest.mark.parametrize("spec", ["ur5", "drill_boom", "planar:3", "solo12"])
def test_jacobian_matches_finite_differences(spec: str, rng: np.random.Generator) -> None:
    robot = taskqp.load_robot(spec, floating_base=True)
    for _ in range(2):
        q = on_manifold(robot, rng)
        J = robot.frame_jacobian(q, robot.ee_frame)
        assert J.shape == (6, robot.nv)
        np.testing.assert_allclose(J, fd_jacobian(robot, q, robot.ee_frame),
                                   atol=1e-6 * max(1.0, np.abs(J).max()))


def test_dh_and_planar_robots_float(rng: np.random.Generator) -> None:
    for spec, n in (("planar:3", 3), ("drill_boom", 8)):
        robot = taskqp.load_robot(spec, floating_base=True)
        assert (robot.nq, robot.nv) == (n + 7, n + 6)
        assert robot.floating_base and robot.model.existFrame("base")
        q = robot.neutral()
        assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
        fixed = taskqp.load_robot(spec)
        assert [s.joint for s in robot.capsules] == [s.joint for s in fixed.capsules]
        # the floating robot at the neutral base is the fixed robot
        p_float, quat_float = robot.frame_pose(q, robot.ee_frame)
        p_fixed, quat_fixed = fixed.frame_pose(fixed.neutral(), fixed.ee_frame)
        np.testing.assert_allclose(p_float, p_fixed, atol=1e-12)
        np.testing.assert_allclose(quat_float, quat_fixed, atol=1e-12)


def test_urdf_path_floats() -> None:
    fixed = taskqp.load_robot("ur10")
    robot = taskqp.load_robot(fixed.source, floating_base=True)
    assert (robot.nq, robot.nv) == (fixed.nq + 7, fixed.nv + 6)


def test_reference_posture_places_the_base() -> None:
    """TALOS' SRDF half-sitting posture puts the pelvis at 1.02 m: the soles on the ground."""
    robot = taskqp.load_robot("talos", floating_base=True)
    q = robot.neutral()
    assert q[2] == pytest.approx(1.01927)
    for sole in ("left_sole_link", "right_sole_link"):
        assert abs(robot.frame_pose(q, sole)[0][2]) < 1e-3
    fixed = taskqp.load_robot("talos")
    np.testing.assert_allclose(fixed.neutral(), q[7:])


def test_floating_base_argument_is_checked() -> None:
    with pytest.raises(taskqp.InputError, match="floating_base"):
        taskqp.load_robot("ur5", floating_base="yes")  # type: ignore[arg-type]


def test_body_without_joints_needs_a_floating_base() -> None:
    with pytest.raises(taskqp.RobotError, match="floating_base=True"):
        taskqp.load_robot("hector")
    robot = taskqp.load_robot("hector", floating_base=True)
    assert (robot.nq, robot.nv) == (7, 6)


def test_posture_task_uses_the_manifold_difference(ur5_floating: taskqp.Robot,
                                                   rng: np.random.Generator) -> None:
    robot = ur5_floating
    q, target = on_manifold(robot, rng), on_manifold(robot, rng)
    task = taskqp.PostureTask(target)
    task.bind(robot)
    robot.update(q)
    e = task.error(robot, q)
    assert e.shape == (robot.nv,)
    np.testing.assert_allclose(pin.integrate(robot.model, q, e), target, atol=1e-9)


def test_joint_limits_bound_positions_of_one_coordinate_joints_only(
        ur5_floating: taskqp.Robot) -> None:
    robot = ur5_floating
    limits = taskqp.JointLimits()
    limits.bind(robot)
    q = robot.neutral()
    q[7] = robot.upper[7]  # first arm joint on its upper limit
    (bounds,) = limits.terms(robot, q, 0.0, 0.01)
    assert isinstance(bounds, JointBounds)
    np.testing.assert_allclose(bounds.lower[:6], -robot.velocity_limit[:6])
    np.testing.assert_allclose(bounds.upper[:6], robot.velocity_limit[:6])
    assert bounds.upper[6] == pytest.approx(0.0, abs=1e-12)  # arm joint stopped at its limit


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_controller_and_simulate_integrate_on_the_manifold(ur5_floating: taskqp.Robot,
                                                           solver: str) -> None:
    """A floating UR5 reaching a point: the base moves too, its quaternion stays unit."""
    robot = ur5_floating
    q0 = robot.neutral()
    p, quat = robot.frame_pose(q0, robot.ee_frame)
    reach = taskqp.PoseTask(robot.ee_frame, p + np.array([0.3, 0.2, -0.1]), quat, kv=2.0, kw=2.0,
                            v_max=0.5)
    ctrl = taskqp.Controller(robot, [reach, taskqp.JointLimits()], solver=solver)
    res = taskqp.simulate(ctrl, q0, 4.0, 0.01)
    assert res.metrics["reached"], res.metrics
    assert res.metrics["joint_limit_violations"] == 0
    q_final = res.log["q"][-1]
    assert abs(np.linalg.norm(q_final[3:7]) - 1.0) < 1e-9
    assert np.linalg.norm(q_final[:3]) > 1e-3  # the base took part
    assert np.all(np.abs(res.log["qdot"]) <= robot.velocity_limit * (1 + 1e-6))
