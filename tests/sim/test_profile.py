"""``CycleProfile`` / ``taskqp run --profile``: per-part accounting of a cycle.

The accounting is checked with an injected clock (each part's time is known
exactly), not with real timings.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import require_kernels

import taskqp
from taskqp.cli.main import main
from taskqp.errors import InputError
from taskqp.sim import profile as profile_module
from taskqp.sim.profile import CycleProfile
from taskqp.stack import StackItem
from taskqp.terms import Objective

ROOT = Path(__file__).resolve().parents[2]
PLANAR_LINE = str(ROOT / "tasks" / "planar_line.py")


class _Clock:
    """A fake ``perf_counter_ns``: only :class:`_SlowTask` moves it."""

    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now


class _SlowTask(StackItem):
    """Holds joint 0 still; its terms "take" ``ns`` of the fake clock."""

    def __init__(self, clock: _Clock, ns: int) -> None:
        super().__init__(name="slow")
        self.clock, self.ns = clock, ns

    def terms(self, robot, q, t, dt):  # type: ignore[no-untyped-def]
        self.clock.now += self.ns
        J = np.zeros((1, robot.nv))
        J[0, 0] = 1.0
        return [Objective(self.name, J, np.zeros(1), 1.0, self.priority)]


def _planar_controller(solver: str, tasks: list) -> tuple[taskqp.Controller, np.ndarray]:
    robot = taskqp.load_robot("planar:3")
    q = robot.neutral() + 0.3
    return taskqp.Controller(robot, tasks, solver=solver, dt=0.01), q


def _run(ctrl: taskqp.Controller, q: np.ndarray, n: int) -> None:
    for k in range(n):
        q = ctrl.robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)


def test_accounting_with_an_injected_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(profile_module, "_clock", clock)
    posture = taskqp.PostureTask(np.zeros(3), gain=1.0, priority=1)
    ctrl, q = _planar_controller("qp", [_SlowTask(clock, 50_000), posture])
    prof = CycleProfile(warmup=3).attach(ctrl)
    _run(ctrl, q, 13)
    r = prof.report()
    assert r["cycles"] == 10 and r["warmup"] == 3
    parts = {p["name"]: p for p in r["parts"]}
    assert set(parts) == {"cycle", "kinematics", "task slow", "task posture", "solver", "other"}
    assert parts["task slow"]["median_us"] == parts["cycle"]["median_us"] == 50.0
    assert parts["task slow"]["share"] == 1.0
    for name in ("kinematics", "task posture", "solver", "other"):
        assert parts[name]["mean_us"] == 0.0
    assert "50.0" in prof.table(r)


def test_a_replayed_cycle_is_a_part_of_its_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """A closed-form cycle replayed (taskqp.replay) is timed as "replayed cycle": the tasks'
    terms and the solver's solve are not called in it. A clock that moves 1 ns a read
    shows which parts ran."""
    require_kernels()  # (the replay is the compiled path's)
    ticks = [0]

    def clock() -> int:
        ticks[0] += 1
        return ticks[0]

    monkeypatch.setattr(profile_module, "_clock", clock)
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    ctrl = taskqp.Controller(robot, [taskqp.PoseTask("panda_hand", p0, quat0),
                                     taskqp.PostureTask(q.copy(), weight=1e-4),
                                     taskqp.JointLimits()], solver="reference")
    prof = CycleProfile(warmup=5).attach(ctrl)
    _run(ctrl, q, 25)
    parts = {p["name"]: p for p in prof.report()["parts"]}
    assert parts["replayed cycle"]["median_us"] > 0.0
    for name in ("task pose", "task posture", "task joint_limits", "solver"):
        assert parts[name]["median_us"] == 0.0, name
    prof.detach()
    assert "run" not in vars(ctrl._replay)


def test_distance_query_is_a_part_of_its_task() -> None:
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p, quat = robot.frame_pose(q, "panda_hand")
    avoid = taskqp.ObstacleAvoidance([taskqp.Sphere([0.35, 0.2, 0.5], 0.05)], rho0=0.15,
                                     mu=2e-4, hard=True, rho_s=0.02)
    ctrl = taskqp.Controller(robot, [taskqp.PoseTask("panda_hand", p + 0.05, quat), avoid],
                             solver="qp")
    prof = CycleProfile(warmup=2).attach(ctrl)
    _run(ctrl, q, 12)
    r = prof.report()
    names = [p["name"] for p in r["parts"]]
    assert "task obstacle_avoidance: distances" in names
    by = {p["name"]: p for p in r["parts"]}
    # a task's distances are inside the task's own time (timed on either of the query's
    # paths: compute, or compute_in_pair_order for the QP-only damper); the other parts add
    # up to the cycle
    assert 0.0 < by["task obstacle_avoidance: distances"]["mean_us"] <= \
        by["task obstacle_avoidance"]["mean_us"]
    top = [p for p in r["parts"] if p["name"] != "cycle" and not p["name"].endswith("distances")]
    assert sum(p["mean_us"] for p in top) == pytest.approx(by["cycle"]["mean_us"], rel=1e-9)
    paths = r["solver_paths"]
    assert 0 <= paths["cycles_reaching_backend"] <= r["cycles"]
    assert "distances" in prof.table(r)


def test_held_floor_cycles_time_their_distances() -> None:
    """The bench's real-avoidance scene, whose hard floor runs held cycles
    (ObstacleAvoidance._held_cycle: the query's steady_pairs, then one kernel call): the
    distance part is timed in those cycles too (its median is not 0), inside the part
    that ran them (the task's, or the replayed cycle's)."""
    from taskqp.eval import bench_qp

    require_kernels()  # (the held cycle is the compiled floor's)
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p, quat = robot.frame_pose(q, "panda_hand")
    centre = p + np.array([0.0, 0.25, -0.1])
    avoid = taskqp.ObstacleAvoidance([taskqp.Sphere(centre, 0.08)], 0.6, 1e-4, hard=True,
                                     rho_s=0.05, xi=0.5, capacity=12)
    pose = taskqp.PoseTask("panda_hand", p, quat, kv=bench_qp.KV, kw=bench_qp.KV)
    ctrl = taskqp.Controller(robot, [pose, taskqp.JointLimits(), avoid], solver="qp")
    prof = CycleProfile(warmup=5).attach(ctrl)
    held = []
    inner = avoid._held_cycle

    def counted(*a: object) -> object:
        out = inner(*a)  # type: ignore[arg-type]
        held.append(out is not None)
        return out

    avoid._held_cycle = counted  # type: ignore[method-assign]
    for k in range(40):
        pose.set_target(bench_qp.target(p, 0.01 * k))
        q = robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
    assert sum(held) >= 30
    by = {part["name"]: part for part in prof.report()["parts"]}
    assert by["task obstacle_avoidance: distances"]["median_us"] > 0.0
    # each cycle's distances inside the part that ran the held floor: the task's terms,
    # or (the stack replays its held floors: taskqp.replay) the replayed cycle
    parts = {p.name: np.asarray(p.times[5:]) for p in prof._parts}
    around = parts["task obstacle_avoidance"] + parts["replayed cycle"]
    assert (parts["task obstacle_avoidance: distances"] <= around).all()
    assert by["replayed cycle"]["median_us"] > 0.0


def test_solver_paths_count_the_shortcut_answers() -> None:
    """No inequality rows at all: every QP is answered by the unconstrained shortcut."""
    ctrl, q = _planar_controller("qp", [taskqp.PostureTask(np.zeros(3), gain=1.0)])
    prof = CycleProfile(warmup=4).attach(ctrl)
    _run(ctrl, q, 24)
    paths = prof.report()["solver_paths"]
    assert paths == {"unconstrained_shortcut_qps": 20, "active_set_shortcut_qps": 0,
                     "cycles_reaching_backend": 0}


def test_reference_mode_has_no_solver_paths_and_detach_restores() -> None:
    posture = taskqp.PostureTask(np.zeros(3), gain=1.0)
    ctrl, q = _planar_controller("reference", [posture, taskqp.JointLimits()])
    prof = CycleProfile(warmup=0).attach(ctrl)
    with pytest.raises(InputError, match="already attached"):
        prof.attach(ctrl)
    _run(ctrl, q, 5)
    r = prof.report()
    assert r["cycles"] == 5 and "solver_paths" not in r
    prof.detach()
    assert "step" not in vars(ctrl) and "terms" not in vars(posture)
    assert "update" not in vars(ctrl.robot) and "solve" not in vars(ctrl.solver)
    _run(ctrl, q, 3)  # still runs, untimed
    assert prof.report()["cycles"] == 5


def test_bad_arguments_and_too_few_cycles() -> None:
    with pytest.raises(InputError, match="warmup"):
        CycleProfile(warmup=-1)
    with pytest.raises(InputError, match="warmup"):
        CycleProfile(warmup=True)  # type: ignore[arg-type]
    ctrl, q = _planar_controller("qp", [taskqp.PostureTask(np.zeros(3))])
    prof = CycleProfile(warmup=10).attach(ctrl)
    _run(ctrl, q, 10)
    with pytest.raises(InputError, match="no cycle past the 10 warm-up"):
        prof.report()
    with pytest.raises(InputError, match="expected a taskqp Controller"):
        CycleProfile().attach(object())  # type: ignore[arg-type]


def test_cli_profile_table_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", PLANAR_LINE, "--solver", "qp", "--profile", "--duration", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "cycle profile" in out and "task " in out and "QP answers:" in out
    assert main(["run", PLANAR_LINE, "--profile", "--json", "--duration", "0.5"]) == 0
    data = json.loads(capsys.readouterr().out)
    names = [p["name"] for p in data["profile"]["parts"]]
    assert names[0] == "cycle" and "solver" in names and names[-1] == "other"
    assert data["profile"]["cycles"] == data["cycles"] - data["profile"]["warmup"]


def test_cli_profile_of_a_run_shorter_than_the_warmup_says_so(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", PLANAR_LINE, "--profile", "--json", "--duration", "0.05"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)  # the metrics still come, without a profile
    assert "profile" not in data and data["cycles"] == 5
    assert "--profile: CycleProfile: no cycle past the 10 warm-up" in captured.err
