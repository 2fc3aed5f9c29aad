"""SelfCollisionAvoidance: link–link avoidance points with relative Jacobians (Eqs 3.15–3.18),
the velocity damper on the pair distance, capacity growth, exclusions, both solvers, and the
two task files (Panda folding into itself, the twin-boom jumbo)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

import taskqp
from taskqp import laws
from taskqp.errors import FrameError, InputError
from taskqp.geometry import SelfDistanceQuery
from taskqp.stack import MarkerKind
from taskqp.tasks.avoidance_points import AvoidancePointsTask
from taskqp.terms import Constraint, Objective, Role, Use

TASKS = Path(__file__).resolve().parents[2] / "tasks"
EXCLUDE = [("panda_link1", "panda_link3")]  # Franka's capsules overlap in every posture
#: a folded Panda posture with 13 link pairs within 0.1 m, none overlapping
FOLDED = np.array([0.0, -0.785, 0.0, -2.9, 0.0, 1.57, 0.785])
RHO0, MU = 0.1, 1e-5


class MeasureOnly(taskqp.StackItem):
    """A self-collision task that still measures every cycle (the run's clearance) but
    hands the solver no term: the avoidance switched off."""

    def __init__(self, task: taskqp.SelfCollisionAvoidance) -> None:
        super().__init__(priority=task.priority, name=task.name)
        self.task = task

    def bind(self, robot: taskqp.Robot) -> None:
        self.task.bind(robot)

    def terms(self, robot, q, t, dt) -> list:
        self.task.terms(robot, q, t, dt)
        return []

    def errors(self) -> dict[str, float]:
        return self.task.errors()


def switched_off(scen: taskqp.Scenario) -> taskqp.Scenario:
    """The scene with its self-collision task measuring only."""
    scen.tasks = [MeasureOnly(t) if isinstance(t, taskqp.SelfCollisionAvoidance) else t
                  for t in scen.tasks]
    assert sum(isinstance(t, MeasureOnly) for t in scen.tasks) == 1
    return scen


@pytest.fixture(scope="module")
def jumbo() -> taskqp.Robot:
    return taskqp.load_robot(Path(__file__).resolve().parents[2] / "robots"
                             / "jumbo_twin_booms.toml")


def boom_links(robot: taskqp.Robot) -> tuple[list[str], list[str]]:
    return ([n for n in robot.joint_names if n.startswith("left_")],
            [n for n in robot.joint_names if n.startswith("right_")])


def folded(robot: taskqp.Robot, **kw) -> tuple[taskqp.SelfCollisionAvoidance, list]:
    task = taskqp.SelfCollisionAvoidance(RHO0, MU, **({"exclude": EXCLUDE} | kw))
    task.bind(robot)
    robot.update(FOLDED)
    return task, task.terms(robot, FOLDED, 0.0, 0.01)


# ----------------------------------------------------------------------- rows
def test_point_form_rows_are_relative_jacobians_and_eq_317(panda) -> None:
    task, terms = folded(panda)
    (obj,) = terms
    pts = task.points
    k = len(pts)
    assert k == 13 and isinstance(obj, Objective)
    assert obj.role is Role.AVOIDANCE and obj.block == 3 and obj.use is Use.BOTH
    Ja = panda.point_jacobians(None, pts.joint_ids_a, pts.points_a)
    Jb = panda.point_jacobians(None, pts.joint_ids_b, pts.points_b)
    np.testing.assert_allclose(obj.J, (Ja - Jb).reshape(3 * k, panda.nv), atol=1e-14)
    speed = laws.repulsive_speed(pts.distances, RHO0, MU)
    np.testing.assert_allclose(obj.xdot.reshape(k, 3), speed[:, None] * pts.normals)
    # Eq. 3.17 pushes each pair apart: p_a away from p_b
    for i in range(k):
        assert obj.xdot[3 * i: 3 * i + 3] @ (pts.points_a[i] - pts.points_b[i]) > 0
    assert not {("panda_link1", "panda_link3")} & set(zip(pts.links_a, pts.links_b,
                                                          strict=True))


def test_line_form_and_damper_rows(panda) -> None:
    """The floor has one row per shape pair (the first cycle: the damper itself); the
    objective one per link pair, the closest of its shape pairs."""
    task, (obj, con) = folded(panda, form="line", hard=True, rho_s=0.02, xi=0.4, priority=1)
    pts = task.points
    k = len(pts)
    rows = pts.distance_jacobians(panda)
    assert isinstance(con, Constraint) and con.use is Use.QP and con.priority == 1
    assert con.rows == k and len(set(zip(pts.shapes_a.tolist(), pts.shapes_b.tolist(),
                                         strict=True))) == k
    n_s = len(task.query.geometry)
    by_key = np.argsort(pts.shapes_a * n_s + pts.shapes_b)  # the floor's rows: by pair key
    np.testing.assert_allclose(con.C, rows[by_key], atol=1e-14)
    np.testing.assert_allclose(con.lower,
                               (-0.4 * (pts.distances - 0.02) / (RHO0 - 0.02))[by_key])
    assert np.all(np.isinf(con.upper))
    seen: set[tuple[str, str]] = set()
    first = []
    for i, pair in enumerate(zip(pts.links_a, pts.links_b, strict=True)):
        if pair not in seen:
            seen.add(pair)
            first.append(i)
    assert len(first) == 13 < k
    assert obj.block == 1 and obj.use is Use.REFERENCE and obj.J.shape == (13, panda.nv)
    np.testing.assert_allclose(obj.J, rows[first], atol=1e-14)
    np.testing.assert_allclose(obj.xdot, laws.repulsive_speed(pts.distances[first], RHO0, MU))


@pytest.mark.parametrize("robot_name", ["panda", "jumbo"])
def test_rows_are_finite_differences_of_the_pair_distances(robot_name, request) -> None:
    """Each row nᵀ(J_a − J_b) is the gradient of its link pair's distance ρ(q)."""
    robot = request.getfixturevalue(robot_name)
    if robot_name == "panda":
        q, kw = FOLDED, {"exclude": EXCLUDE}
    else:
        q = robot.neutral()
        q[[0, 1, 8, 9]] = -0.15, 0.1, 0.15, -0.1  # swung towards each other, one up one down
        kw = {"between": boom_links(robot)}
    task = taskqp.SelfCollisionAvoidance(2.0, MU, form="line", **kw)
    task.bind(robot)
    robot.update(q)
    (obj,) = task.terms(robot, q, 0.0, 0.01)
    pts = task.points
    assert len(pts) >= 4
    assert task.query is not None
    probe = SelfDistanceQuery(task.query.geometry, 5.0, exclude=task.query.pairs.exclude,
                              horizon=math.inf)

    def distances(qq: np.ndarray) -> dict[tuple[str, str], float]:
        robot.update(qq)
        p = probe.compute(robot)
        return dict(zip(zip(p.links_a, p.links_b, strict=True), p.distances.tolist(),
                        strict=True))

    eps = 1e-6
    fd = np.zeros((len(pts), robot.nv))
    for j in range(robot.nv):
        dq = np.zeros(robot.nv)
        dq[j] = eps
        up, down = distances(q + dq), distances(q - dq)
        for i, pair in enumerate(zip(pts.links_a, pts.links_b, strict=True)):
            fd[i, j] = (up[pair] - down[pair]) / (2 * eps)
    np.testing.assert_allclose(obj.J, fd, atol=1e-5)
    robot.update(q)


# ------------------------------------------------------------------ capacity
def test_capacity_grows_instead_of_dropping_rows(panda, caplog) -> None:
    """A hard constraint keeps every active pair: capacity 3, more shape pairs active ->
    the capacity becomes the number of shape pairs, once, with a warning; the QP replans
    once."""
    q0 = panda.neutral()
    task = taskqp.SelfCollisionAvoidance(RHO0, MU, hard=True, capacity=3, exclude=EXCLUDE)
    ctrl = taskqp.Controller(panda, [taskqp.PostureTask(q0), task], solver="qp")
    with caplog.at_level(logging.WARNING, logger="taskqp.tasks.self_collision"):
        ctrl.step(q0)  # 3 pairs within 0.1 m at the ready posture: fits
        assert task.capacity == 3 and task.capacity_growths == 0
        replans = ctrl.solver.replans
        ctrl.step(FOLDED)
        con = next(t for t in ctrl.last_terms if isinstance(t, Constraint))
        assert con.rows == len(task.points) > 13 and con.capacity == task.capacity
        assert task.query is not None
        n_pairs = len(task.query.pairs)
        assert task.capacity == n_pairs > len(task.query.pairs.link_pairs) == 29
        assert task.capacity_growths == 1 and ctrl.solver.replans == replans + 1
        for q in (q0, FOLDED, q0):
            ctrl.step(q)
    assert ctrl.solver.replans == replans + 1  # never again
    assert caplog.text.count(f"capacity raised to {n_pairs}") == 1
    err = task.errors()
    assert err["dropped_constraints"] == 0 and err["capacity"] == n_pairs


def test_obstacle_avoidance_grows_too_and_drops_only_when_asked(panda) -> None:
    """The shared code: ObstacleAvoidance grows by default; overflow="drop" keeps the
    closest rows."""
    q = panda.neutral()
    panda.update(q)
    p, _ = panda.frame_pose(q, "panda_hand")
    for overflow in ("grow", "drop"):
        avoid = taskqp.ObstacleAvoidance([taskqp.Sphere(p + np.array([0.12, 0, 0]), 0.05)],
                                         0.3, 1e-4, hard=True, capacity=1, overflow=overflow)
        avoid.bind(panda)
        _, con = avoid.terms(panda, q, 0.0, 0.01)
        if overflow == "grow":
            assert con.rows == len(avoid.points) > 1
            assert avoid.errors()["dropped_constraints"] == 0
        else:
            assert con.rows == 1 and avoid.capacity == 1
            assert avoid.errors()["dropped_constraints"] == len(avoid.points) - 1 > 0
    assert isinstance(avoid, AvoidancePointsTask)
    assert isinstance(taskqp.SelfCollisionAvoidance(0.1, 0.0), AvoidancePointsTask)


# ----------------------------------------------------------------- exclusion
def test_exclusion_and_adjacency(panda) -> None:
    task, _ = folded(panda, exclude=[("panda_link2", "panda_hand"), ("panda_link3",
                                                                     "panda_link1")])
    pairs = set(zip(task.points.links_a, task.points.links_b, strict=True))
    assert ("panda_link2", "panda_hand") not in pairs and ("panda_link1", "panda_link3") \
        not in pairs
    assert task.query is not None
    reasons = task.query.pairs.excluded()
    assert reasons[("panda_link2", "panda_hand")] == "excluded"
    assert reasons[("panda_link3", "panda_link4")] == "adjacent"
    full, _ = folded(panda, exclude=[])
    full_pairs = set(zip(full.points.links_a, full.points.links_b, strict=True))
    assert ("panda_link2", "panda_hand") in full_pairs
    assert ("panda_link1", "panda_link3") in full_pairs  # overlapping, left in when asked
    assert full.errors()["penetrating"] >= 1
    with pytest.raises(FrameError, match="panda_link99"):
        taskqp.SelfCollisionAvoidance(RHO0, MU, exclude=[("panda_link1", "panda_link99")]
                                      ).bind(panda)


def test_between_keeps_only_boom_boom_pairs(jumbo) -> None:
    left, right = boom_links(jumbo)
    task = taskqp.SelfCollisionAvoidance(3.0, MU, between=(left, right))
    task.bind(jumbo)
    assert task.query is not None
    pairs = task.query.pairs.link_pairs
    assert len(pairs) == 64  # 8 x 8 capsules, one per link
    assert all((a in left) != (b in left) for a, b in pairs)
    q = jumbo.neutral()
    jumbo.update(q)
    task.terms(jumbo, q, 0.0, 0.02)
    assert len(task.points) > 0
    assert all((a in left) != (b in left) for a, b in zip(task.points.links_a,
                                                         task.points.links_b, strict=True))
    with pytest.raises(FrameError, match="left_arm"):
        taskqp.SelfCollisionAvoidance(0.5, MU, between=(["left_arm"], right)).bind(jumbo)


# -------------------------------------------------------------- closed loop
def panda_file() -> taskqp.Scenario:
    return taskqp.load_scenario(TASKS / "panda_self_collision.py")()


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_panda_file_keeps_its_links_apart(solver: str) -> None:
    """QP: the damper holds every pair at >= ρ_s (first order: a mm of drift at most);
    reference: Eq. 3.18 keeps them apart (> 0) with the hand task on top; both reach."""
    scen = panda_file()
    (task,) = [t for t in scen.tasks if isinstance(t, taskqp.SelfCollisionAvoidance)]
    res = scen.run(solver)
    m = res.metrics
    assert m["reached"] and m["fallbacks"] == 0 and m["joint_limit_violations"] == 0, m
    assert m["collisions"] == 0 and m["min_clearance"] >= scen.clearance_margin
    if solver == "qp":
        assert m["min_clearance"] >= task.rho_s - 1e-3, m
    else:
        assert m["min_clearance"] > 0.0, m
    assert task.errors()["self_clearance"] == task.errors()["clearance"]


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_panda_file_collides_without_self_collision_avoidance(solver: str) -> None:
    m = switched_off(panda_file()).run(solver).metrics
    assert m["min_clearance"] < -0.02 and m["collisions"] > 0, m


def test_damper_in_closed_loop_with_the_point_form(panda) -> None:
    """The hard damper with the point form and another security distance, in a loop
    written out: every cycle's closest pair stays at >= ρ_s − 1 mm."""
    q = panda.neutral()
    hand = taskqp.PoseTask("panda_hand", [-0.35, 0.25, 0.35], None, kv=1.5, v_max=0.3)
    task = taskqp.SelfCollisionAvoidance(0.12, 1e-5, hard=True, rho_s=0.025, xi=0.2,
                                         exclude=EXCLUDE)
    ctrl = taskqp.Controller(panda, [hand, task, taskqp.JointLimits()], solver="qp", dt=0.01)
    lowest = math.inf
    for k in range(500):
        qdot = ctrl.step(q, 0.01 * k)
        assert ctrl.last_status == "ok"
        lowest = min(lowest, task.errors()["self_clearance"])
        q = panda.integrate(q, qdot, 0.01)
    assert 0.025 - 1e-3 <= lowest < 0.04


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_jumbo_file_drills_both_halves_apart(solver: str) -> None:
    scen = taskqp.load_scenario(TASKS / "jumbo_twin_booms.py")()
    (task,) = [t for t in scen.tasks if isinstance(t, taskqp.SelfCollisionAvoidance)]
    res = scen.run(solver)
    m = res.metrics
    assert m["reached"] and m["fallbacks"] == 0 and m["joint_limit_violations"] == 0, m
    for cb in scen.callbacks:
        done = cb.metrics()
        assert done["waypoints_reached"] == done["waypoints_total"] == 18
    assert m["min_clearance"] >= (task.rho_s - 1e-3 if solver == "qp" else 0.01), m


@pytest.mark.slow
def test_jumbo_file_collides_without_boom_boom_avoidance() -> None:
    scen = switched_off(taskqp.load_scenario(TASKS / "jumbo_twin_booms.py")())
    m = scen.run("qp").metrics
    assert m["min_clearance"] < -0.03 and m["collisions"] > 0, m


# ------------------------------------------------------------------ reporting
def test_errors_markers_and_repr(panda) -> None:
    task = taskqp.SelfCollisionAvoidance(RHO0, MU, exclude=EXCLUDE, marked_pairs=2)
    assert math.isinf(task.errors()["self_clearance"]) and task.markers() == []
    assert "unbound" in repr(task)
    task.bind(panda)
    panda.update(FOLDED)
    task.terms(panda, FOLDED, 0.0, 0.01)
    err = task.errors()
    assert set(err) == set(task.measures())
    pts = task.points
    assert err["self_clearance"] == pytest.approx(pts.distances.min())
    assert err["active_pairs"] == err["active_points"] == 13
    assert err["max_repulsive_speed"] == pytest.approx(
        laws.repulsive_speed(pts.distances.min(), RHO0, MU))
    markers = task.markers()
    assert len(markers) == 4 and all(m.kind is MarkerKind.POINT for m in markers)
    np.testing.assert_allclose(markers[0].position, pts.points_a[0])
    np.testing.assert_allclose(markers[1].position, pts.points_b[0])
    assert markers[0].label == f"{pts.links_a[0]}–{pts.links_b[0]}"
    assert "29 pairs" in repr(task)


def test_overlap_is_logged_once_per_episode(panda, caplog) -> None:
    task = taskqp.SelfCollisionAvoidance(RHO0, MU)  # link1–link3 left in: they overlap
    task.bind(panda)
    q = panda.neutral()
    with caplog.at_level(logging.WARNING, logger="taskqp.tasks.self_collision"):
        for k in range(3):
            task.terms(panda, q, 0.01 * k, 0.01)
    assert caplog.text.count("robot links overlap (clearance") == 1
    assert task.errors()["penetrating"] >= 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rho0": 0.0}, "rho0"),
        ({"mu": -1.0}, "mu"),
        ({"form": "plane"}, "form"),
        ({"rho_s": 0.1}, "rho_s"),
        ({"xi": 0.0}, "xi"),
        ({"capacity": -1}, "capacity"),
        ({"capacity": 2.5}, "capacity"),
        ({"rho_min": 0.5}, "rho_min"),
        ({"per": "joint"}, "per"),
        ({"geometry": "capsules"}, "geometry"),
        ({"exclude": ["panda_link1"]}, "exclude"),
        ({"exclude": 3}, "exclude"),
        ({"between": ["panda_link1"]}, "between"),
        ({"between": ("panda_link1", ["panda_link2"])}, r"between\[0\]"),
        ({"between": (["panda_link1"], ["panda_link1"])}, "share"),
        ({"between": ([], ["panda_link1"])}, r"between\[0\]"),
        ({"marked_pairs": -1}, "marked_pairs"),
    ],
)
def test_bad_arguments(kwargs, match) -> None:
    args = {"rho0": RHO0, "mu": MU} | kwargs
    with pytest.raises(InputError, match=match):
        taskqp.SelfCollisionAvoidance(**args)
