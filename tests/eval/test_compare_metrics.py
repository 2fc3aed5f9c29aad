"""Run metrics of the comparison harness (taskqp.eval.metrics)."""

from __future__ import annotations

import numpy as np
import pytest

import taskqp
from taskqp.eval.metrics import trajectory_metrics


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


