"""roboplan as a benchmark peer (taskqp.eval.roboplan_adapter and its bench rows)."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

import taskqp
from taskqp.errors import PeerUnavailableError
from taskqp.eval import bench_qp, roboplan_adapter

needs_roboplan = pytest.mark.skipif(not roboplan_adapter.roboplan_available()[0],
                                    reason="roboplan not installed (the roboplan extra)")
DT, KV = 0.01, 10.0


@pytest.fixture(autouse=True)
def _keep_affinity() -> Any:
    """bench_qp.main pins the process to one CPU: give the test run its CPUs back."""
    cpus = os.sched_getaffinity(0)
    yield
    os.sched_setaffinity(0, cpus)


def _hand(robot: taskqp.Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, quat = robot.frame_pose(q, "panda_hand")
    return p, pin.Quaternion(quat[0], quat[1], quat[2], quat[3]).toRotationMatrix()


@needs_roboplan
def test_first_cycle_moves_the_hand_toward_the_target() -> None:
    """One solve at rest: through taskqp's own FK, the hand moves by ≈ α e = kv dt e
    (posture weight 1e-4, no limit active), along the position error and about the
    world-frame rotation error axis."""
    robot = taskqp.load_robot("panda")
    q0 = robot.neutral() + np.array([0.1, -0.1, 0.1, 0.2, -0.1, 0.1, 0.1])
    p0, R0 = _hand(robot, q0)
    ik = roboplan_adapter.RoboplanIK(robot, "panda_hand", DT, kv=KV)
    ik.set_posture(q0)
    np.testing.assert_allclose(ik.frame_position(q0), p0, atol=1e-12)
    d = np.array([0.02, -0.03, 0.01])  # m
    w = np.array([0.0, 0.0, 0.2])  # rad, a rotation about the *world* z axis
    ik.set_target(p0 + d, pin.exp3(w) @ R0)
    qdot = ik.step(q0)
    p1, R1 = _hand(robot, robot.integrate(q0, qdot, DT))
    np.testing.assert_allclose(p1 - p0, KV * DT * d, atol=0.03 * KV * DT * np.linalg.norm(d))
    np.testing.assert_allclose(pin.log3(R1 @ R0.T), KV * DT * w, atol=0.03 * KV * DT * 0.2)
    # position only: the orientation is left free
    ik2 = roboplan_adapter.RoboplanIK(robot, "panda_hand", DT, kv=KV, orientation=False)
    ik2.set_posture(q0)
    ik2.set_target(p0 - d)
    p2, _ = _hand(robot, robot.integrate(q0, ik2.step(q0), DT))
    np.testing.assert_allclose(p2 - p0, -KV * DT * d, atol=0.03 * KV * DT * np.linalg.norm(d))


@needs_roboplan
def test_bench_rows_run_and_carry_the_ratios(capsys: pytest.CaptureFixture[str]) -> None:
    robot = taskqp.load_robot("panda")
    res = bench_qp.bench_roboplan(robot, 30, DT)
    assert np.all(np.isfinite(res["times"])) and res["err"].max() < 0.05
    assert bench_qp.main(["--only", "taskqp,roboplan", "--cycles", "30", "--warmup", "10",
                          "--repeats", "2", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["results"]}
    assert rows["roboplan"]["ratio_to_roboplan"] == 1.0
    assert rows["taskqp"]["ratio_to_roboplan"] > 0
    assert len(rows["roboplan"]["rounds_median_us"]) == 2
    assert "ratio_to_pink" not in rows["taskqp"]  # no pink row in this run


def test_a_missing_roboplan_is_a_one_line_skip(monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    def missing() -> Any:
        raise PeerUnavailableError("roboplan is not installed (test); install the roboplan "
                                   "extra: pip install 'taskqp[roboplan]'")

    monkeypatch.setattr(roboplan_adapter, "import_roboplan", missing)
    assert roboplan_adapter.roboplan_available()[0] is False
    assert bench_qp.main(["--only", "roboplan", "--cycles", "20", "--warmup", "5"]) == 0
    line = next(s for s in capsys.readouterr().out.splitlines() if s.startswith("roboplan"))
    assert "skipped, not installed" in line and "taskqp[roboplan]" in line


@needs_roboplan
def test_self_collision_barrier_sees_taskqp_capsules_and_pairs() -> None:
    """The fold-back path (tasks/panda_self_collision.py's goal) cuts the fingers into the
    upper arm without a barrier; roboplan's barrier on taskqp's capsules and pairs keeps
    the clearance taskqp's own query measures near ρ_s = 2 cm."""
    from taskqp.eval import bench

    def run(with_barrier: bool) -> float:
        robot, _, sc = bench._self_collision_stack()
        sc.bind(robot)
        ik = roboplan_adapter.RoboplanIK(robot, "panda_hand", DT, kv=1.5, orientation=False,
                                         v_max=0.3, self_collision=sc if with_barrier else None)
        if with_barrier:
            assert ik.n_barrier_pairs == len(sc.query.pairs) == 42
            assert ("panda_link1", "panda_link3") not in ik.link_pairs
        ik.set_target(np.array(bench.SELF_GOAL))
        q, low = robot.neutral(), np.inf
        for k in range(400):
            q = robot.integrate(q, ik.step(q), DT)
            if k % 4 == 0:
                robot.update(q)
                sc.terms(robot, q, k * DT, DT)
                low = min(low, sc.errors()["self_clearance"])
        return float(low)

    free, held = run(False), run(True)
    assert free < 0.0, free
    assert held > 0.01, held


@needs_roboplan
def test_mesh_collision_geometry_keeps_the_link_pairs() -> None:
    """``collision_urdf``: the Panda's STL meshes with taskqp's link pairs; a wrong URDF
    (other kinematics) is refused."""
    from pathlib import Path

    from taskqp.errors import InputError
    from taskqp.eval import bench

    robot, _, sc = bench._self_collision_stack()
    sc.bind(robot)
    ik = roboplan_adapter.RoboplanIK(robot, "panda_hand", DT, self_collision=sc,
                                     collision_urdf=Path(robot.source).with_name("panda.urdf"))
    capsule_pairs = {tuple(sorted((sc.geometry.shapes_view[a].link,
                                   sc.geometry.shapes_view[b].link)))
                     for a, b in zip(sc.query.pairs.a.tolist(), sc.query.pairs.b.tolist(),
                                     strict=True)}
    assert set(ik.link_pairs) == capsule_pairs and len(capsule_pairs) == 29
    assert np.all(np.isfinite(ik.step(robot.neutral())))
    ur5 = taskqp.load_robot("ur5")
    with pytest.raises(InputError, match="different URDF"):
        roboplan_adapter.RoboplanIK(robot, "panda_hand", DT, collision_urdf=ur5.source)


@needs_roboplan
def test_self_collision_part_has_a_roboplan_row() -> None:
    from taskqp.eval import bench

    rows = {r["solver"]: r for r in bench.bench_self_collision(20, 5, repeats=2)}
    assert all(len(r["rounds_median_us"]) == 2 for r in rows.values())
    assert rows["roboplan"]["ratio_to_roboplan"] == 1.0
    assert rows["roboplan"]["shape_pairs"] == 42
    assert rows["taskqp"]["ratio_to_roboplan"] > 0
    assert rows["roboplan"]["min_clearance_mm"] > 10.0  # 20 cycles from the ready pose


@needs_roboplan
def test_self_collision_part_times_roboplan_meshes_once_in_the_same_run() -> None:
    from taskqp.eval import bench

    rows = {r["solver"]: r for r in bench.bench_self_collision(12, 2, meshes=True, repeats=2)}
    mesh = rows["roboplan/meshes"]
    assert len(mesh["rounds_median_us"]) == 1  # the slow barrier runs one round
    assert len(rows["taskqp"]["rounds_median_us"]) == 2
    assert mesh["ratio_to_roboplan_meshes"] == 1.0
    assert rows["taskqp"]["ratio_to_roboplan_meshes"] == pytest.approx(
        rows["taskqp"]["median_us"] / mesh["median_us"])
    assert np.isfinite(mesh["min_clearance_mm"])
