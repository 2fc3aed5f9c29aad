"""The comparison harness (taskqp.eval.compare), the peer adapters (taskqp.eval.peers), bench."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import taskqp
from taskqp.errors import TaskqpError
from taskqp.eval import compare, peers
from taskqp.eval.compare import (
    NotApplicableError,
    compare_main,
    default_task_files,
    make_controller,
    randomise,
    sweep,
    trajectory_metrics,
)

ROOT = Path(__file__).resolve().parent.parent
PINK = peers.peer_available("pink")[0]
MINK = peers.peer_available("mink")[0]
needs_pink = pytest.mark.skipif(not PINK, reason="pink is not installed")
needs_mink = pytest.mark.skipif(not MINK, reason="mink/mujoco is not installed")

TINY_TASK = '''
"""A planar 3-link arm moving its tool past a small circle (test scenario)."""
import numpy as np
import taskqp


def scenario():
    robot = taskqp.load_robot("planar:3")
    q0 = np.array([0.8, -0.7, -0.6])
    p0, _ = robot.frame_pose(q0, "tool")
    tool = taskqp.PoseTask("tool", p0 + np.array([0.05, -0.15, 0.0]), kv=4.0, name="tool")
    circle = taskqp.Sphere([0.35, 0.45, 0.0], 0.05)
    avoid = taskqp.ObstacleAvoidance([circle], rho0=0.12, mu=1e-4, hard=True, rho_s=0.02,
                                     xi=0.3)
    posture = taskqp.PostureTask(q0, gain=0.5, priority=1)
    return taskqp.Scenario("tiny", robot, [tool, avoid, posture, taskqp.JointLimits()], q0,
                           1.0, 0.01, description="test scenario", obstacles=[circle])
'''


# ------------------------------------------------------------------ metrics
def _log(n: int, dt: float, nv: int = 1) -> dict[str, np.ndarray]:
    t = dt * np.arange(n)
    return {"t": t, "q": np.zeros((n, nv)), "qdot": np.zeros((n, nv)),
            "clearance": np.full(n, np.nan), "position_error": np.full(n, np.nan),
            "cycle_us": np.full(n, 10.0)}


def test_metrics_collision_counts_cycles_below_zero() -> None:
    log = _log(6, 0.1)
    log["clearance"] = np.array([0.10, 0.05, -0.01, -0.02, 0.0, 0.03])
    m = trajectory_metrics(log, lower=[-1.0], upper=[1.0], dt=0.1)
    assert m["collisions"] == 2
    assert m["min_clearance"] == pytest.approx(-0.02)
    clear = _log(4, 0.1)
    clear["clearance"] = np.array([0.2, 0.1, 0.05, 0.3])
    m = trajectory_metrics(clear, lower=[-1.0], upper=[1.0], dt=0.1)
    assert m["collisions"] == 0 and m["min_clearance"] == pytest.approx(0.05)
    assert trajectory_metrics(_log(3, 0.1), lower=[-1.0], upper=[1.0],
                              dt=0.1)["min_clearance"] is None


def test_metrics_joint_limit_overshoot_is_a_violation() -> None:
    log = _log(6, 0.1, nv=2)
    log["q"][:, 0] = [0.8, 0.95, 1.0, 1.01, 1.005, 0.9]  # upper limit 1.0, overshoot 1 cm
    log["q"][:, 1] = [0.0, -0.5, -1.0, -1.0, -0.5, 0.0]  # on the lower limit, not beyond
    m = trajectory_metrics(log, lower=[-1.0, -1.0], upper=[1.0, 1.0], dt=0.1)
    assert m["joint_limit_violations"] == 2
    assert m["max_limit_overshoot"] == pytest.approx(0.01)
    log["q"][:, 0] = np.clip(log["q"][:, 0], -1, 1)
    m = trajectory_metrics(log, lower=[-1.0, -1.0], upper=[1.0, 1.0], dt=0.1)
    assert m["joint_limit_violations"] == 0 and m["max_limit_overshoot"] == 0.0


def test_metrics_velocity_jerk_tracking_and_cycle_time() -> None:
    dt = 0.01
    log = _log(101, dt)
    t = log["t"]
    log["qdot"][:, 0] = t**2  # q = t³/3: the jerk d³q/dt³ = 2 everywhere
    m = trajectory_metrics(log, lower=[-10.0], upper=[10.0], velocity_limit=[0.5], dt=dt)
    assert m["jerk_rms"] == pytest.approx(2.0, rel=1e-9)
    assert m["jerk_peak"] == pytest.approx(2.0, rel=1e-9)
    assert m["qdot_peak"] == pytest.approx(1.0)
    assert m["qdot_peak_ratio"] == pytest.approx(2.0)
    assert m["velocity_limit_violations"] == int(np.count_nonzero(t**2 > 0.5 * (1 + 1e-6)))
    log["position_error"] = np.where(t < 0.5, 1.0, 0.003)
    m = trajectory_metrics(log, lower=[-10.0], upper=[10.0], dt=dt, settle=0.5)
    assert m["tracking_error_rms"] == pytest.approx(0.003)
    assert trajectory_metrics(log, lower=[-10.0], upper=[10.0], dt=dt)["tracking_error_rms"] \
        is None
    log["cycle_us"] = np.arange(1.0, 102.0)
    m = trajectory_metrics(log, lower=[-10.0], upper=[10.0], dt=dt)
    assert m["cycle_us_median"] == pytest.approx(51.0)
    assert m["cycle_us_p99"] == pytest.approx(100.0)


def test_metrics_agree_with_simulate_on_a_colliding_run() -> None:
    """An arm driven through a circle (no repulsion): the harness sees the collision too."""
    robot = taskqp.load_robot("planar:3")
    q0 = np.array([0.8, -0.7, -0.6])
    p0, _ = robot.frame_pose(q0, "tool")
    circle = taskqp.Sphere(p0 + np.array([0.0, -0.1, 0.0]), 0.04)
    tasks = [taskqp.PoseTask("tool", p0 + np.array([0.0, -0.2, 0.0]), kv=4.0),
             taskqp.ObstacleAvoidance([circle], rho0=0.1, mu=0.0)]  # measures only
    res = taskqp.sim.simulate(taskqp.Controller(robot, tasks), q0, 1.0, 0.01)
    m = trajectory_metrics(res.log, lower=robot.lower, upper=robot.upper, dt=0.01)
    assert res.metrics["collisions"] > 0
    for key in ("collisions", "min_clearance", "joint_limit_violations", "cycle_us_median"):
        assert m[key] == pytest.approx(res.metrics[key]), key


# --------------------------------------------------------------- harness
def test_default_task_files_are_every_file_in_tasks() -> None:
    found = {p.name for p in default_task_files()}
    assert found == {p.name for p in (ROOT / "tasks").glob("*.py") if not p.name.startswith("_")}
    assert "planar_line.py" in found


def test_randomise_is_seeded_feasible_and_keeps_planar_goals_in_plane(tmp_path: Path) -> None:
    path = tmp_path / "tiny.py"
    path.write_text(TINY_TASK)
    factory = taskqp.load_scenario(path)
    nominal = factory()
    a, b, c = factory(), factory(), factory()
    assert randomise(a, 3, 0, key="tiny.py") == {"nominal": True}
    ia = randomise(a, 3, 1, key="tiny.py")
    ib = randomise(b, 3, 1, key="tiny.py")
    ic = randomise(c, 3, 2, key="tiny.py")
    assert ia == ib and ia != ic
    assert np.allclose(a.q0, b.q0) and not np.allclose(a.q0, nominal.q0)
    assert np.all(a.q0 >= a.robot.lower) and np.all(a.q0 <= a.robot.upper)
    pose = a.tasks[0]
    assert pose.position[2] == pytest.approx(0.0, abs=1e-12)  # in the arm's plane
    assert not np.allclose(pose.position, nominal.tasks[0].position)
    circle = a.obstacles[0]
    shift = circle.position - nominal.obstacles[0].position
    assert 0 < np.linalg.norm(shift) <= 0.05 + 1e-12
    assert shift[2] == pytest.approx(0.0, abs=1e-12)  # a planar arm's obstacles stay in plane
    assert compare._start_clearance(a, a.q0) > 0.0
    circle.set_pose([0.0, 0.0, 0.0])  # later moves keep the offset
    assert np.allclose(circle.position, shift)


def test_variants_build_and_report_na(tmp_path: Path) -> None:
    line = taskqp.load_scenario(ROOT / "tasks" / "planar_line.py")
    with pytest.raises(NotApplicableError, match="no obstacle avoidance"):
        make_controller("qp-hard", line())
    scen = line()
    ctrl = make_controller("qp-weighted", scen)
    assert {t.priority for t in scen.tasks} == {0}
    assert scen.tasks[1].weight == pytest.approx(1e-4)
    assert ctrl.solver_name == "qp"
    with pytest.raises(TaskqpError):
        make_controller("nonsense", line())


@needs_pink
@needs_mink
def test_small_sweep_end_to_end(tmp_path: Path) -> None:
    tiny = tmp_path / "tiny.py"
    tiny.write_text(TINY_TASK)
    out = tmp_path / "report"
    code = compare_main([str(tiny), str(ROOT / "tasks" / "planar_line.py"), "--solvers",
                         "reference,qp-strict", "qp-hard", "pink", "mink", "--runs", "2",
                         "--duration", "0.4", "--workers", "2", "--out", str(out), "--quiet"])
    assert code == 0
    data = json.loads((out / "results.json").read_text())
    runs = data["runs"]
    assert len(runs) == 2 * 2 * 5
    assert {r["status"] for r in runs} == {"ok", "n/a"}
    na = [r for r in runs if r["status"] == "n/a"]
    assert {(r["file"], r["solver"]) for r in na} == {("planar_line.py", "qp-hard")}
    ok = [r for r in runs if r["status"] == "ok"]
    for r in ok:
        m = r["metrics"]
        for key in ("reached", "final_position_error", "min_clearance", "collisions",
                    "joint_limit_violations", "qdot_peak", "jerk_rms", "cycle_us_median",
                    "cycle_us_p99", "tracking_error_rms"):
            assert key in m, key
    # every solver saw the same randomised variant
    v = {r["solver"]: r["variant"]["q0"] for r in ok if r["file"] == "tiny.py" and r["run"] == 1}
    assert len({json.dumps(x) for x in v.values()}) == 1
    tiny_ok = [r for r in ok if r["file"] == "tiny.py"]
    assert all(r["metrics"]["min_clearance"] is not None for r in tiny_ok)
    report = (out / "report.md").read_text()
    assert "## tiny" in report and "## planar_line" in report
    assert "| qp-hard | n/a |" in report
    for png in ("tiny_errors.png", "tiny_joints.png", "planar_line_errors.png",
                "cycle_times.png"):
        assert (out / "plots" / png).stat().st_size > 1000
    header = (out / "results.csv").read_text().splitlines()[0]
    assert header.startswith("file,run,solver,status,reason")


def test_missing_peer_is_reported_unavailable(monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path) -> None:
    def missing(peer: str) -> None:
        raise peers.PeerUnavailableError(f"{peer} is not installed (test)")

    monkeypatch.setattr(peers, "_import", missing)
    rows = sweep([ROOT / "tasks" / "planar_line.py"], ["reference", "pink", "mink"],
                 duration=0.1, progress=False)
    assert [r["status"] for r in rows] == ["ok", "unavailable", "unavailable"]
    assert "not installed" in rows[1]["reason"]
    report = compare.write_report(rows, tmp_path, plots=False)
    assert "| pink | unavailable |" in report.read_text()


# ------------------------------------------------------------------ peers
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
    path = tmp_path / "tiny.py"
    path.write_text(TINY_TASK)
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


# ------------------------------------------------------------------ bench
def test_bench_json_has_machine_and_scaling(capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    from taskqp.eval.bench import bench_main

    assert bench_main(["--quick", "--only", "dof,points", "--json", "--out",
                       str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert data["machine"]["cpu"] and data["machine"]["versions"]["numpy"]
    assert {r["dof"] for r in data["dof"]} == {3, 10}
    assert all(math.isfinite(r["median_us"]) for r in data["points"])
    assert (tmp_path / "bench.png").stat().st_size > 1000
    assert json.loads((tmp_path / "bench.json").read_text())["dof"]
