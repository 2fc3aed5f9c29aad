"""The peer adapters (taskqp.eval.peers): pink and mink given taskqp's problem."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from eval_support import needs_mink, needs_pink, tiny_task_file

import taskqp
from taskqp.errors import TaskqpError
from taskqp.eval import peers
from taskqp.eval.compare import make_controller


def _panda_pose_tasks(offset: float, angle: float, *, posture: bool = False
                      ) -> tuple[taskqp.Robot, list[taskqp.Task], np.ndarray]:
    import pinocchio as pin

    robot = taskqp.load_robot("panda")
    q = robot.neutral() + np.array([0.1, -0.1, 0.1, 0.2, -0.1, 0.1, 0.1])
    p, quat = robot.frame_pose(q, "panda_hand")
    R = pin.Quaternion(quat[0], quat[1], quat[2], quat[3]).toRotationMatrix()
    x, y, z, w = pin.Quaternion(pin.exp3(np.array([angle, -0.5 * angle, 0.0])) @ R).coeffs()
    tasks: list[taskqp.Task] = [taskqp.PoseTask("panda_hand", p + offset * np.array(
        [1.0, -1.0, 0.5]), [w, x, y, z], kv=2.0, kw=3.0, v_max=0.5)]
    if posture:  # same level, small weight: checks the cost = sqrt(weight) mapping
        tasks.append(taskqp.PostureTask(robot.neutral(), gain=1.5, weight=0.05))
    return robot, tasks, q


@needs_pink
@needs_mink
@pytest.mark.parametrize("posture", [False, True], ids=["pose", "pose+posture"])
@pytest.mark.parametrize("offset,angle", [(0.01, 0.02), (0.2, 0.3)], ids=["near", "far"])
def test_peers_first_cycle_velocity_matches_taskqp(posture: bool, offset: float,
                                                   angle: float) -> None:
    """Same target, same model: pink's and mink's first q̇ is taskqp's weighted LS solution."""
    robot, tasks, q = _panda_pose_tasks(offset, angle, posture=posture)
    # taskqp's weighted least squares, min Σ w‖J q̇ − ẋ‖² + λ²‖q̇‖², in closed form (one
    # level: the reference solver) and through the QP (to proxsuite's tolerance)
    want = taskqp.Controller(robot, tasks, solver="reference", damping=0.01).step(q)
    qp = taskqp.Controller(robot, tasks, solver="qp", damping=0.01).step(q)
    assert np.linalg.norm(qp - want) <= 1e-4 * np.linalg.norm(want)
    for cls in (peers.PinkController, peers.MinkController):
        ctrl = cls(robot, tasks, dt=0.01, damping=0.01)
        got = ctrl.step(q)
        assert ctrl.last_status == "ok"
        assert np.linalg.norm(got - want) <= 1e-3 * np.linalg.norm(want), cls.__name__
        assert ctrl.last_cycle_us is not None and ctrl.last_cycle_us > 0
    # a wrong mapping (e.g. the posture cost taken as the weight) would be caught
    if posture:
        bad = [tasks[0], taskqp.PostureTask(robot.neutral(), gain=1.5, weight=0.05**2)]
        other = taskqp.Controller(robot, bad, solver="reference", damping=0.01).step(q)
        assert np.linalg.norm(other - want) > 1e-2 * np.linalg.norm(want)


@needs_mink
def test_mink_models_have_pinocchio_kinematics() -> None:
    import mujoco

    for spec, frame in (("panda", "panda_hand"), ("drill_boom", "tool"), ("planar:4", "tool")):
        robot = taskqp.load_robot(spec)
        model, info = peers.mujoco_model(robot, frames=[frame])
        assert info["generated"] == (spec != "panda")
        data = mujoco.MjData(model)
        rng = np.random.default_rng(1)
        for _ in range(3):
            q = rng.uniform(robot.lower, robot.upper)
            data.qpos[info["perm"]] = q
            mujoco.mj_kinematics(model, data)
            p, _ = robot.frame_pose(q, frame)
            sid = model.site(info["sites"][frame]).id
            np.testing.assert_allclose(data.site_xpos[sid], p, atol=1e-9)


@needs_pink
@needs_mink
def test_peers_position_only_task_on_a_dh_robot() -> None:
    robot = taskqp.load_robot("planar:4")
    q = np.array([0.9, -0.6, -0.5, -0.4])
    p, _ = robot.frame_pose(q, "tool")
    tasks = [taskqp.PoseTask("tool", p + np.array([0.02, -0.01, 0.0]), kv=5.0),
             taskqp.PostureTask(q, gain=0.5, priority=1)]
    flat = [tasks[0], taskqp.PostureTask(q, gain=0.5, weight=1e-4)]  # what the peers pose
    want = taskqp.Controller(robot, flat, solver="reference").step(q)
    for cls in (peers.PinkController, peers.MinkController):
        got = cls(robot, tasks, dt=0.01).step(q)
        assert np.linalg.norm(got - want) <= 1e-3 * np.linalg.norm(want), cls.__name__


@needs_pink
@needs_mink
def test_peers_hold_the_damper_distance_and_refuse_what_they_cannot_pose(tmp_path: Path
                                                                        ) -> None:
    path = tiny_task_file(tmp_path)
    factory = taskqp.load_scenario(path)
    for name in ("pink", "mink", "qp-hard"):
        scen = factory()
        scen.tasks[0].set_target(np.array([0.35, 0.45, 0.0]))  # the goal is inside the circle
        res = taskqp.sim.simulate(make_controller(name, scen), scen.q0, 1.5, 0.01)
        assert res.metrics["collisions"] == 0, name
        assert res.metrics["min_clearance"] >= 0.02 - 2e-3, (name, res.metrics["min_clearance"])
    # a wall (half-space): pink's coal Halfspace and mink's plane geom hold ρ_s like the QP
    robot = taskqp.load_robot("planar:3")
    q = np.array([0.3, -0.4, -0.3])
    p, _ = robot.frame_pose(q, "tool")
    for name in ("pink", "mink", "qp-hard"):
        wall = taskqp.Plane([1.0, 0.0, 0.0], p[0] + 0.08)
        tasks = [taskqp.PoseTask("tool", p + np.array([0.15, 0.05, 0.0]), kv=2.0),
                 taskqp.ObstacleAvoidance([wall], rho0=0.1, mu=1e-4, hard=True, rho_s=0.03,
                                          xi=0.3),
                 taskqp.PostureTask(q, gain=0.5, priority=1), taskqp.JointLimits()]
        scen = taskqp.Scenario("wall", robot, tasks, q, 2.0, 0.01, obstacles=[wall])
        res = taskqp.sim.simulate(make_controller(name, scen), q, 2.0, 0.01)
        assert res.metrics["min_clearance"] == pytest.approx(0.03, abs=1e-4), name
    cloud = taskqp.PointCloud(np.random.default_rng(0).uniform(-1, 1, (50, 3)))
    tasks = [taskqp.PoseTask("tool", [0.5, 0.5, 0.0]),
             taskqp.ObstacleAvoidance([cloud], rho0=0.1, mu=1e-4)]
    with pytest.raises(peers.PeerUnsupportedError, match="point cloud"):
        peers.MinkController(robot, tasks)
    peers.PinkController(robot, tasks)  # pink takes it (coal octree)

    class Custom(taskqp.Task):
        def terms(self, robot, q, t, dt):  # type: ignore[no-untyped-def]
            return []

    with pytest.raises(peers.PeerUnsupportedError, match="Custom"):
        peers.PinkController(robot, [taskqp.PoseTask("tool", [0.5, 0.5, 0.0]), Custom()])
    assert issubclass(peers.PeerUnsupportedError, TaskqpError)



# ------------------------------------------------------- the generic rows
class PositionTask(taskqp.Task):
    """A position-only frame task written against the task contract alone."""

    has_goal = True

    def __init__(self, frame: str, target: Any, **options: Any) -> None:
        super().__init__(name="position", **options)
        self.frame = frame
        self.target = np.asarray(target, dtype=float)

    def error(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
        return self.target - robot.frame_pose(None, self.frame)[0]

    def jacobian(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
        return robot.frame_jacobian(None, self.frame)[:3]


def _panda_reach(robot: taskqp.Robot) -> tuple[np.ndarray, np.ndarray]:
    """The Panda's start (neutral) and a goal 15 cm from its hand."""
    q0 = robot.neutral()
    p0, _ = robot.frame_pose(q0, "panda_hand")
    return q0, p0 + np.array([0.1, -0.1, 0.05])


@needs_pink
@needs_mink
def test_peers_pose_a_custom_task_through_its_error_and_jacobian(panda: taskqp.Robot) -> None:
    robot = panda
    q0, goal = _panda_reach(robot)

    def stack() -> list[taskqp.StackItem]:
        return [PositionTask("panda_hand", goal, gain=3.0),
                taskqp.PostureTask(q0, gain=1.0, priority=1), taskqp.JointLimits()]

    # what the peers pose: the posture level flattened to weight 1e-4 (exact: no O(dt) term)
    flat = [PositionTask("panda_hand", goal, gain=3.0),
            taskqp.PostureTask(q0, gain=1.0, weight=1e-4), taskqp.JointLimits()]
    want = taskqp.Controller(robot, flat, solver="qp", damping=0.01).step(q0)
    for cls in (peers.PinkController, peers.MinkController):
        ctrl = cls(robot, stack(), dt=0.01, damping=0.01)
        got = ctrl.step(q0)
        assert ctrl.last_status == "ok"
        assert np.linalg.norm(got - want) <= 1e-6 * np.linalg.norm(want), cls.__name__
        res = taskqp.sim.simulate(cls(robot, stack(), dt=0.01), q0, 3.0, 0.01)
        assert res.metrics["reached"], cls.__name__
        assert res.metrics["final_position_error"] < 1e-3, cls.__name__


@needs_pink
@needs_mink
def test_custom_task_bounds_and_hard_mode_reach_the_peers(panda: taskqp.Robot) -> None:
    robot = panda
    q0, goal = _panda_reach(robot)
    J = robot.frame_jacobian(q0, "panda_hand")[:3]
    p0, _ = robot.frame_pose(q0, "panda_hand")
    for cls in (peers.PinkController, peers.MinkController):
        # v_max bounds taskqp's ẋ before the peer sees it: the step follows the bound
        bounded = PositionTask("panda_hand", goal, gain=3.0, v_max=0.05)
        ctrl = cls(robot, [bounded, taskqp.PostureTask(q0, weight=1e-4)], dt=0.01,
                   damping=1e-4)
        np.testing.assert_allclose(J @ ctrl.step(q0), bounded.velocity(goal - p0), atol=5e-4)
        # hard: an equality constraint J q̇ = ẋ; a hard position-only PoseTask alike
        for hard in (PositionTask("panda_hand", goal, gain=3.0, hard=True),
                     taskqp.PoseTask("panda_hand", goal, kv=3.0, hard=True)):
            ctrl = cls(robot, [hard, taskqp.PostureTask(q0)], dt=0.01, damping=0.01)
            np.testing.assert_allclose(J @ ctrl.step(q0), hard.velocity(goal - p0), atol=1e-8)
            assert ctrl.last_status == "ok"


def test_task_rows_map_sign_gain_and_joint_order(panda: taskqp.Robot) -> None:
    robot = panda  # (tests/conftest.py's session fixture)
    q0, goal = _panda_reach(robot)
    task = PositionTask("panda_hand", goal, gain=2.0)
    task.bind(robot)
    perm = np.array([1, 0, 2, 3, 4, 5, 6])  # a peer ordering its joints differently
    rows = peers.TaskRows(task, robot, 0.01, to_taskqp=lambda qp: qp[perm], columns=perm)
    q_peer = np.empty(7)
    q_peer[perm] = q0
    e_p, J_p = rows.rows(q_peer)
    p0, _ = robot.frame_pose(q0, "panda_hand")
    np.testing.assert_allclose(e_p, -0.01 * 2.0 * (goal - p0))  # current − desired, × gain dt
    np.testing.assert_allclose(J_p[:, perm], robot.frame_jacobian(q0, "panda_hand")[:3])


@needs_pink
def test_pink_barrier_rows_follow_an_obstacle_moving_at_a_fixed_configuration() -> None:
    robot = taskqp.load_robot("planar:3")
    q = np.array([0.8, -0.7, -0.6])
    p, _ = robot.frame_pose(q, "tool")
    ball = taskqp.Sphere(p + np.array([0.0, -0.12, 0.0]), 0.03)
    tasks = [taskqp.PoseTask("tool", p, kv=1.0),
             taskqp.ObstacleAvoidance([ball], rho0=0.2, mu=1e-4, hard=True, rho_s=0.02, xi=0.3)]
    ctrl = peers.PinkController(robot, tasks, dt=0.01)
    (barrier,) = ctrl.barriers
    ctrl.step(q)
    h0 = barrier.compute_qp_inequalities(ctrl.configuration, 0.01)[1]
    ball.set_pose(ball.position + np.array([0.0, 0.04, 0.0]))  # 4 cm closer, q unchanged
    ctrl.step(q)
    h1 = barrier.compute_qp_inequalities(ctrl.configuration, 0.01)[1]
    assert h1.min() == pytest.approx(h0.min() - 0.3 / 0.18 * 0.04, abs=2e-3)
