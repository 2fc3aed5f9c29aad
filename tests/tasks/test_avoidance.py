"""ObstacleAvoidance: terms of Eq. 3.17 (point and line forms), the velocity damper,
given (J_Oi, ẋ_Oi) pairs, penetration and bad input; with both solvers."""

from __future__ import annotations

import math

import numpy as np
import pytest

import taskqp
from taskqp import laws
from taskqp.controller import Controller
from taskqp.errors import InputError, ObstacleError
from taskqp.geometry.obstacles import Box, Plane, PointCloud, Sphere
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.tasks.pose import PoseTask
from taskqp.terms import Constraint, Objective, Role, Use

RHO0, MU = 0.3, 1e-4


@pytest.fixture
def hand_setup(panda):
    q = panda.neutral()
    panda.update(q)
    p, _ = panda.frame_pose(q, "panda_hand")
    return panda, q, p


def test_point_form_terms(hand_setup) -> None:
    robot, q, p = hand_setup
    task = ObstacleAvoidance([Sphere(p + np.array([0.15, 0, 0]), 0.05)], RHO0, MU)
    task.bind(robot)
    (obj,) = task.terms(robot, q, 0.0, 0.01)
    ap = task.points
    k = len(ap)
    assert k > 0 and isinstance(obj, Objective)
    assert obj.role is Role.AVOIDANCE and obj.block == 3 and obj.use is Use.BOTH
    assert obj.J.shape == (3 * k, robot.nv) and obj.xdot.shape == (3 * k,)
    J3 = robot.point_jacobians(None, ap.joint_ids, ap.robot_points)
    np.testing.assert_allclose(obj.J, J3.reshape(3 * k, robot.nv))
    speed = laws.repulsive_speed(ap.distances, RHO0, MU)
    np.testing.assert_allclose(obj.xdot.reshape(k, 3), speed[:, None] * ap.normals)
    # Eq. 3.17 pushes each robot point away from its obstacle
    for i in range(k):
        assert obj.xdot[3 * i : 3 * i + 3] @ (ap.robot_points[i] - ap.obstacle_points[i]) > 0
    err = task.errors()
    assert err["active_points"] == k
    assert err["clearance"] == pytest.approx(ap.distances.min())


def test_line_form_terms(hand_setup) -> None:
    robot, q, p = hand_setup
    task = ObstacleAvoidance(Sphere(p + np.array([0.15, 0, 0]), 0.05), RHO0, MU, form="line")
    task.bind(robot)
    (obj,) = task.terms(robot, q, 0.0, 0.01)
    ap = task.points
    k = len(ap)
    assert obj.block == 1 and obj.J.shape == (k, robot.nv)
    J3 = robot.point_jacobians(None, ap.joint_ids, ap.robot_points)
    np.testing.assert_allclose(obj.J, np.einsum("ki,kin->kn", ap.normals, J3))
    np.testing.assert_allclose(obj.xdot, laws.repulsive_speed(ap.distances, RHO0, MU))


def _closest_per_link(ap) -> list[int]:
    """Rows of ``ap`` (closest first) that are the closest of their (link, obstacle)."""
    seen: set[tuple[str, int]] = set()
    rows = []
    for i, (link, j) in enumerate(zip(ap.links, ap.obstacle_indices.tolist(), strict=True)):
        if (link, j) not in seen:
            seen.add((link, j))
            rows.append(i)
    return rows


def test_hard_constraint_is_a_velocity_damper(hand_setup, caplog) -> None:
    """One floor row per shape–obstacle pair (the first cycle: no margin yet, a static
    obstacle: the damper itself); the objective keeps one point per link; a capacity too
    small grows once and drops nothing."""
    robot, q, p = hand_setup
    task = ObstacleAvoidance([Sphere(p + np.array([0.15, 0, 0]), 0.05)], RHO0, MU, hard=True,
                             rho_s=0.02, xi=0.4, capacity=3, priority=1)
    task.bind(robot)
    with caplog.at_level("WARNING", logger="taskqp.tasks.avoidance"):
        obj, con = task.terms(robot, q, 0.0, 0.01)
    assert obj.use is Use.REFERENCE and isinstance(con, Constraint)
    ap = task.points
    k = len(ap)
    assert len(set(ap.geometry_names)) == k > 3  # one row per shape
    assert con.use is Use.QP and con.priority == 1 and con.rows == k
    assert task.capacity == con.capacity == len(task.geometry) >= k  # shapes x 1 obstacle
    assert task.capacity_growths == 1 and caplog.text.count("capacity raised") == 1
    J3 = robot.point_jacobians(None, ap.joint_ids, ap.robot_points)
    by_key = np.argsort(ap.geometry_indices * 1 + ap.obstacle_indices)  # the rows' order
    np.testing.assert_allclose(
        con.C, np.einsum("ki,kin->kn", ap.normals, J3)[by_key], rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(con.lower,
                               (-0.4 * (ap.distances - 0.02) / (RHO0 - 0.02))[by_key])
    assert np.all(np.isinf(con.upper))
    err = task.errors()
    assert err["dropped_constraints"] == 0 and err["floor_margin"] == 0.0
    assert err["capacity"] == task.capacity
    rows = _closest_per_link(ap)
    assert len(rows) < k and err["active_points"] == len(rows)
    np.testing.assert_allclose(obj.J, J3[rows].reshape(-1, robot.nv), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        obj.xdot.reshape(-1, 3),
        laws.repulsive_speed(ap.distances[rows], RHO0, MU)[:, None] * ap.normals[rows])


def test_overflow_drop_is_an_opt_in(hand_setup, caplog) -> None:
    """overflow="drop" keeps the closest ``capacity`` rows and says so once."""
    robot, q, p = hand_setup
    task = ObstacleAvoidance([Sphere(p + np.array([0.15, 0, 0]), 0.05)], RHO0, MU, hard=True,
                             capacity=3, overflow="drop")
    task.bind(robot)
    with caplog.at_level("WARNING", logger="taskqp.tasks.avoidance"):
        _, con = task.terms(robot, q, 0.0, 0.01)
        task.terms(robot, q, 0.01, 0.01)
    ap = task.points
    assert con.rows == 3 and task.capacity == 3
    assert task.errors()["dropped_constraints"] == len(ap) - 3 > 0
    # the closest three, in the order of their pair keys
    by_key = np.argsort(ap.geometry_indices[:3] * 1 + ap.obstacle_indices[:3])
    np.testing.assert_allclose(con.lower, (-0.5 * (ap.distances[:3] - 0.2 * RHO0)
                                           / (0.8 * RHO0))[by_key])
    assert caplog.text.count("left out of the hard constraint") == 1
    with pytest.raises(InputError, match="overflow"):
        ObstacleAvoidance([], RHO0, MU, overflow="skip")


def test_nothing_in_range_gives_zero_rows(hand_setup) -> None:
    robot, q, p = hand_setup
    task = ObstacleAvoidance([Sphere(p + np.array([3.0, 0, 0]), 0.05)], RHO0, MU, hard=True)
    task.bind(robot)
    obj, con = task.terms(robot, q, 0.0, 0.01)
    assert obj.J.shape == (0, robot.nv) and obj.xdot.shape == (0,)
    assert con.C.shape == (0, robot.nv) and con.lower.shape == (0,) and con.upper.shape == (0,)
    assert task.errors()["active_points"] == 0
    assert task.errors()["clearance"] > RHO0


def test_reference_solver_applies_eq_318(hand_setup) -> None:
    robot, q, p = hand_setup
    pose = PoseTask("panda_hand", p + np.array([0.2, 0, 0]), None)
    avoid = ObstacleAvoidance([Sphere(p + np.array([0.12, 0.0, 0.0]), 0.05)], RHO0, MU)
    ctrl = Controller(robot, [pose, avoid], damping=0.01)
    qdot = ctrl.step(q)
    (goal,) = pose.terms(robot, q, 0.0, 0.01)
    (obj,) = avoid.terms(robot, q, 0.0, 0.01)
    pairs = [(obj.J[i : i + 3], obj.xdot[i : i + 3]) for i in range(0, obj.rows, 3)]
    expected = laws.null_space_law(goal.J, goal.xdot, pairs, 0.01)
    # the law itself, exactly; the controller's output guard then scales a command over
    # the Panda's velocity limits (this one asks 68 rad/s of joint 6), direction kept
    np.testing.assert_allclose(ctrl.solver.solve(ctrl.last_terms).qdot, expected, atol=1e-12)
    scale = ctrl.last_result.info["velocity_guard"]
    np.testing.assert_allclose(qdot, scale * expected, rtol=1e-12, atol=1e-15)
    assert np.max(np.abs(qdot) / robot.velocity_limit) == pytest.approx(1.0)


def test_from_pairs_and_set_pairs(panda) -> None:
    nv = panda.nv
    rng = np.random.default_rng(0)
    pairs = [(rng.normal(size=(3, nv)), rng.normal(size=3)) for _ in range(2)]
    task = ObstacleAvoidance.from_pairs(pairs, distances=[0.2, 0.1])
    q = panda.neutral()
    panda.update(q)
    task.bind(panda)
    (obj,) = task.terms(panda, q, 0.0, 0.01)
    assert obj.block == 3 and obj.rows == 6
    np.testing.assert_allclose(obj.J[3:], pairs[1][0])
    assert task.errors() == {"clearance": 0.1, "active_points": 2.0,
                             "max_repulsive_speed": pytest.approx(np.abs(obj.xdot).max())}
    task.set_pairs([(rng.normal(size=nv), 0.3)])  # one row along a collision line
    (obj,) = task.terms(panda, q, 0.0, 0.01)
    assert obj.block == 1 and obj.J.shape == (1, nv)
    task.set_pairs([])
    (obj,) = task.terms(panda, q, 0.0, 0.01)
    assert obj.J.shape == (0, nv)
    with pytest.raises(InputError, match="rows"):
        task.set_pairs([(np.zeros((3, nv)), np.zeros(3)), (np.zeros((1, nv)), [0.0])])
    with pytest.raises(InputError, match="NaN"):
        task.set_pairs([(np.full((3, nv), np.nan), np.zeros(3))])
    with pytest.raises(InputError, match="columns"):
        task.set_pairs([(np.zeros((3, nv + 1)), np.zeros(3))])
    hard = ObstacleAvoidance([], RHO0, MU, hard=True)
    with pytest.raises(InputError, match="hard"):
        hard.set_pairs(pairs)


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_penetrating_at_start_is_finite(hand_setup, solver, caplog) -> None:
    robot, q, p = hand_setup
    obstacles = [Sphere(p, 0.08), Box(p + np.array([0, 0, -0.1]), [0.1, 0.1, 0.1]),
                 PointCloud(p + np.zeros((3, 3))), Plane((0, 0, 1), p[2] - 0.05)]
    avoid = ObstacleAvoidance(obstacles, RHO0, MU, hard=solver == "qp")
    ctrl = Controller(robot, [PoseTask("panda_hand", p + np.array([0.1, 0, 0]), None), avoid],
                      solver=solver)
    qdot = ctrl.step(q)
    assert np.all(np.isfinite(qdot))
    err = avoid.errors()
    assert err["clearance"] < 0 and err["penetrating"] >= 1
    assert math.isfinite(err["max_repulsive_speed"])
    assert "overlap" in caplog.text
    for term in ctrl.last_terms:
        for arr in (getattr(term, "J", None), getattr(term, "xdot", None),
                    getattr(term, "C", None), getattr(term, "lower", None)):
            if arr is not None:
                assert np.all(np.isfinite(arr))


def test_empty_and_nan_clouds_never_give_nan(hand_setup) -> None:
    robot, q, p = hand_setup
    cloud = PointCloud(np.zeros((0, 3)), on_invalid="drop")
    avoid = ObstacleAvoidance([cloud], RHO0, MU)
    ctrl = Controller(robot, [PoseTask("panda_hand", p, None), avoid])
    assert np.all(np.isfinite(ctrl.step(q)))
    assert avoid.errors()["empty_obstacles"] == 1
    cloud.set_points(np.vstack([p + np.array([0.1, 0, 0]), [np.nan, 0, 0]]))
    assert np.all(np.isfinite(ctrl.step(q)))
    assert avoid.errors()["active_points"] >= 1
    strict = PointCloud(p[None] + [0.1, 0, 0])
    with pytest.raises(ObstacleError, match="NaN"):
        strict.set_points([[np.nan, 0, 0]])


def test_obstacles_moving_between_cycles(hand_setup) -> None:
    robot, q, p = hand_setup
    s = Sphere(p + np.array([1.0, 0, 0]), 0.05)
    avoid = ObstacleAvoidance([s], RHO0, MU)
    avoid.bind(robot)
    avoid.terms(robot, q, 0.0, 0.01)
    assert avoid.errors()["active_points"] == 0
    s.set_pose(p + np.array([0.15, 0, 0]))
    avoid.terms(robot, q, 0.01, 0.01)
    assert avoid.errors()["active_points"] > 0
    avoid.add_obstacle(Sphere(p + np.array([0, 0.15, 0]), 0.05))
    avoid.terms(robot, q, 0.02, 0.01)
    assert set(avoid.points.obstacle_indices.tolist()) == {0, 1}


def test_geometry_options(panda, boom) -> None:
    q = panda.neutral()
    panda.update(q)
    p, _ = panda.frame_pose(q, "panda_hand")
    task = ObstacleAvoidance([Sphere(p + np.array([0.15, 0, 0]), 0.05)], RHO0, MU,
                             geometry={"source": "fitted", "fit": "joints", "radius": 0.06})
    task.bind(panda)
    assert task.geometry is not None and task.geometry.source == "fitted"
    geom = RobotGeometry(panda)
    geom.exclude("panda_hand", "panda_leftfinger", "panda_rightfinger")
    task = ObstacleAvoidance([Sphere(p + np.array([0.15, 0, 0]), 0.05)], RHO0, MU, geometry=geom)
    task.bind(panda)
    task.terms(panda, q, 0.0, 0.01)
    assert not {"panda_hand", "panda_leftfinger"} & set(task.points.links)
    with pytest.raises(InputError, match="built for robot"):
        ObstacleAvoidance([], RHO0, MU, geometry=geom).bind(boom)


def test_closed_loop_qp_damper_keeps_clear_of_a_sphere(panda) -> None:
    """Drive the hand at a sphere below it: the QP's velocity damper holds the clearance
    near rho_s (first order; a few mm of second-order drift at most); the reference law
    stays finite (Eq. 3.18 lets the primary task win, so it may touch)."""
    q0 = panda.neutral()
    panda.update(q0)
    p, _ = panda.frame_pose(q0, "panda_hand")
    for solver in ("qp", "reference"):
        sphere = Sphere(p + np.array([0.03, 0.0, -0.30]), 0.05)
        avoid = ObstacleAvoidance([sphere], 0.15, 2e-4, hard=solver == "qp", rho_s=0.02, xi=0.3)
        pose = PoseTask("panda_hand", p + np.array([0.0, 0.0, -0.45]), None, kv=2.0, v_max=0.3)
        ctrl = Controller(panda, [pose, avoid], solver=solver, dt=0.01)
        res = taskqp.sim.simulate(ctrl, q0, 2.0, 0.01)
        assert np.all(np.isfinite(res.log["qdot"]))
        assert res.log["clearance"][0] > 0.1
        if solver == "qp":
            assert res.metrics["min_clearance"] >= 0.015


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rho0": 0.0}, "rho0"),
        ({"mu": -1.0}, "mu"),
        ({"form": "plane"}, "form"),
        ({"rho_s": 0.5}, "rho_s"),
        ({"xi": 0.0}, "xi"),
        ({"capacity": -1}, "capacity"),
        ({"rho_min": 0.5}, "rho_min"),
        ({"per": "joint"}, "per"),
        ({"geometry": "capsules"}, "geometry"),
        ({"obstacles": ["sphere"]}, "obstacles"),
        ({"obstacles": 3}, "obstacles"),
    ],
)
def test_bad_arguments(kwargs, match) -> None:
    args = {"obstacles": [], "rho0": RHO0, "mu": MU} | kwargs
    with pytest.raises(InputError, match=match):
        ObstacleAvoidance(**args)


def test_overlap_is_logged_once_per_episode(hand_setup, caplog) -> None:
    """One warning when an overlap starts, one message when it ends (with its length in
    cycles), not one per cycle."""
    robot, q, p = hand_setup
    sphere = Sphere(p, 0.08, name="ball")
    task = ObstacleAvoidance([sphere], RHO0, MU)
    task.bind(robot)
    with caplog.at_level("WARNING", logger="taskqp.tasks.avoidance"):
        for k in range(5):
            task.terms(robot, q, 0.5 + 0.01 * k, 0.01)
        assert caplog.text.count("overlap (clearance") == 1
        assert "ended" not in caplog.text
        # the message names the time, the link and the obstacle of the deepest pair
        first = next(r.getMessage() for r in caplog.records if "overlap (" in r.getMessage())
        ap = task.points
        assert "at t = 0.5 s" in first and f"link {ap.links[0]!r}" in first
        assert "obstacle 'ball'" in first
        sphere.set_pose(p + np.array([0.0, 0.0, 2.0]))
        for k in range(3):
            task.terms(robot, q, 0.05 + 0.01 * k, 0.01)
        assert caplog.text.count("overlap ended after 5 cycle(s)") == 1
        sphere.set_pose(p)
        task.terms(robot, q, 0.1, 0.01)
        task.terms(robot, q, 0.11, 0.01)
    assert caplog.text.count("overlap (clearance") == 2
    assert task.errors()["penetrating"] >= 1


def test_damper_accounts_for_obstacle_velocity() -> None:
    """A sphere moving toward a link raises the floor's lower bound by nᵀv. The cycle it
    starts moving, its velocity is already known (estimated over the step it made), so
    the margin of Eq. (4) does not count that step again; the task told to ignore
    obstacle velocities (obstacle_velocity=False) catches it in its margin instead."""
    import taskqp

    robot = taskqp.load_robot("planar:2")
    q = np.array([0.3, 0.2])
    robot.update(q)
    c0 = np.array([0.3, 0.36, 0.0])  # m: within the inner half of the band (Eq. (4))
    ball = taskqp.Sphere(c0, 0.05)
    still = taskqp.ObstacleAvoidance([ball], rho0=0.4, mu=1e-4, hard=True, rho_s=0.02,
                                     obstacle_velocity=False)
    moving = taskqp.ObstacleAvoidance([ball], rho0=0.4, mu=1e-4, hard=True, rho_s=0.02)
    still.bind(robot)
    moving.bind(robot)
    dt, v = 0.01, np.array([0.0, -0.2, 0.0])  # m/s toward the arm
    rate = 0.5 / (0.4 - 0.02)

    def floors(k: int) -> tuple[Constraint, Constraint]:
        ball.set_pose(c0 + k * v * dt)
        cm = next(t for t in moving.terms(robot, q, k * dt, dt) if isinstance(t, Constraint))
        cs = next(t for t in still.terms(robot, q, k * dt, dt) if isinstance(t, Constraint))
        return cm, cs

    floors(0)
    d = moving.points.distances.copy()
    for k in (1, 2, 3):
        prev = d.copy()
        c_moving, c_still = floors(k)
        n = moving.points.normals[: c_moving.rows]
        d = moving.points.distances[: c_moving.rows]
        assert np.all(n @ v > 0)  # closing in: the arm must move away faster
        np.testing.assert_allclose((prev - d) / dt, n @ v, rtol=1e-2)  # the step it made
        # moving: nᵀv from the velocity estimate, and no margin beyond second order
        m = moving.errors()["floor_margin"]
        assert m < 1e-5  # m: second order (the normal turning), vs a 2 mm step
        extra = c_moving.lower - (-rate * (d - 0.02) + n @ v)
        assert np.all(extra >= -1e-12) and np.all(extra <= m / dt + 1e-12)
        # still: no velocity estimate; the margin is the step the sphere made, one late
        np.testing.assert_allclose(c_still.lower, -rate * (d - 0.02) + (prev - d) / dt,
                                   atol=1e-9)


def test_reference_mode_warns_when_the_goal_leaves_no_redundancy(ur5, panda, caplog) -> None:
    """A 6-D pose task on the 6-DOF UR5 leaves Eq. 3.18 no null space for the repulsion:
    one warning (not one per cycle) suggesting QP mode or a 5-D/position task; a
    position-only task, or the 7-DOF Panda, has room and gets none."""
    from taskqp.solvers.redundancy import RedundancyWatch
    from taskqp.solvers.reference import ReferenceSolver

    def watch(robot, quaternion: bool) -> tuple[RedundancyWatch, list[bool]]:
        q = robot.neutral()
        p, quat = robot.frame_pose(q, robot.ee_frame)
        pose = PoseTask(robot.ee_frame, p, quat if quaternion else None)
        avoid = ObstacleAvoidance([Sphere(p + np.array([0.0, 0.0, 0.12]), 0.05)], RHO0, MU)
        ctrl = Controller(robot, [pose, avoid], solver="qp")  # the terms; QP mode never warns
        w, said = RedundancyWatch(), []
        for k in range(3):
            ctrl.step(q, 0.01 * k)
            assert avoid.errors()["active_points"] > 0
            J_G = ReferenceSolver(robot.nv).split(ctrl.last_terms)[0]
            said.append(w.check(J_G, ctrl.last_terms))
        return w, said

    with caplog.at_level("WARNING", logger="taskqp"):
        # the solver itself warns once, through its own watch
        q = ur5.neutral()
        p, quat = ur5.frame_pose(q, ur5.ee_frame)
        ctrl = Controller(ur5, [PoseTask(ur5.ee_frame, p, quat), ObstacleAvoidance(
            [Sphere(p + np.array([0.0, 0.0, 0.12]), 0.05)], RHO0, MU)])
        for k in range(3):
            ctrl.step(q, 0.01 * k)
        assert caplog.text.count("leaves no redundancy") == 1
        caplog.clear()
        w, said = watch(ur5, True)
        assert said == [True, False, False] and w.warned
        assert caplog.text.count("leaves no redundancy") == 1
        assert "'obstacle_avoidance'" in caplog.text and "solver='qp'" in caplog.text
        assert "position-only" in caplog.text and "5-D" in caplog.text
        caplog.clear()
        assert watch(ur5, False)[1] == [False] * 3
        assert watch(panda, True)[1] == [False] * 3
    assert "no redundancy" not in caplog.text
