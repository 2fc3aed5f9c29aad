"""A property-based sweep of hostile but legal input through the public API (issue 12).

Random robots, configurations (inside, on and far beyond the limits), task
stacks with extreme gains, bounds, targets and avoidance parameters, both
solvers and several back-ends. Every case must end in one of two ways: a
``TaskqpError`` (never another exception, never a crash), or a command that is
finite and within every joint's velocity limit, cycle after cycle.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import taskqp

ROBOTS = ("planar:3", "panda", "ur5", "drill_boom")
#: how many cases the sweep runs (reported in docs/robustness.md)
CASES = 400


@functools.cache
def robot(name: str) -> taskqp.Robot:
    return taskqp.load_robot(name)


magnitudes = st.sampled_from([0.0, 1e-9, 1e-3, 0.1, 1.0, 10.0, 1e3, 1e6])


@st.composite
def cases(draw: st.DrawFn) -> dict:
    name = draw(st.sampled_from(ROBOTS))
    r = robot(name)
    lo = np.where(np.isfinite(r.lower), r.lower, -np.pi)
    hi = np.where(np.isfinite(r.upper), r.upper, np.pi)
    where = draw(st.sampled_from(["inside", "on", "beyond", "far"]))
    u = np.array(draw(st.lists(st.floats(0, 1), min_size=r.nq, max_size=r.nq)))
    q = lo + (hi - lo) * u
    if where == "on":
        q = np.where(u > 0.5, hi, lo)
    elif where == "beyond":
        q = q + (hi - lo) * draw(st.sampled_from([0.1, 1.0]))
    elif where == "far":
        q = q + draw(st.sampled_from([1e2, 1e4]))
    offset = np.array(draw(st.lists(st.floats(-1, 1), min_size=3, max_size=3)))
    offset = offset * draw(magnitudes)
    return {
        "robot": name,
        "q": q,
        "offset": offset,
        "oriented": draw(st.booleans()),
        "kv": draw(st.sampled_from([0.0, 1.0, 50.0, 1e4])),
        "v_max": draw(st.sampled_from([None, 1e-6, 0.5, 1e3])),
        "hard_pose": draw(st.booleans()),
        "posture": draw(st.booleans()),
        "limits": draw(st.sampled_from([None, 0.0, 0.01])),
        "avoid": draw(st.booleans()),
        "ball_offset": draw(st.sampled_from([0.0, 0.02, 0.1, 0.5])),
        "rho0": draw(st.sampled_from([0.002, 0.05, 0.3, 10.0])),
        "mu": draw(st.sampled_from([0.0, 1e-8, 2e-4, 1e2])),
        "hard_avoid": draw(st.booleans()),
        "rho_s_frac": draw(st.sampled_from([0.0, 0.2, 0.99])),
        "solver": draw(st.sampled_from(["reference", "reference-tp", "qp", "qp-daqp",
                                        "qp-quadprog"])),
        "budget_us": draw(st.sampled_from([None, None, 1.0, 1e3])),
        "damping": draw(st.sampled_from([0.0, 1e-6, 0.01, 10.0])),
        "dt": draw(st.sampled_from([1e-4, 0.01, 0.5])),
    }


def build(case: dict) -> tuple[taskqp.Controller, np.ndarray]:
    r = robot(case["robot"])
    q = case["q"]
    p, quat = r.frame_pose(r.neutral(), r.ee_frame)
    stack: list[taskqp.StackItem] = [
        taskqp.PoseTask(None, p + case["offset"], quat if case["oriented"] else None,
                        kv=case["kv"], kw=case["kv"], v_max=case["v_max"],
                        hard=case["hard_pose"])]
    if case["posture"]:
        stack.append(taskqp.PostureTask(r.neutral(), 1.0, priority=1))
    if case["limits"] is not None:
        stack.append(taskqp.JointLimits(margin=case["limits"]))
    if case["avoid"]:
        ball = taskqp.Sphere(p + np.array([case["ball_offset"], 0.0, 0.0]), 0.05)
        stack.append(taskqp.ObstacleAvoidance(
            [ball], case["rho0"], case["mu"], hard=case["hard_avoid"],
            rho_s=case["rho_s_frac"] * case["rho0"]))
    solver, _, variant = case["solver"].partition("-")
    options: dict = {}
    if variant == "tp":
        options["law"] = "task_priority"
    elif variant:
        options["backend"] = variant
    if solver == "qp" and case["budget_us"] is not None:
        options["time_budget_us"] = case["budget_us"]
    ctrl = taskqp.Controller(r, stack, solver=solver, damping=case["damping"], dt=case["dt"],
                             **options)
    return ctrl, q


@pytest.mark.slow
@settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cases())
def test_hostile_input_ends_in_a_named_error_or_a_safe_command(case: dict) -> None:
    try:
        ctrl, q = build(case)
    except taskqp.TaskqpError as exc:
        event(f"refused: {type(exc).__name__}: {str(exc)[:40]}")
        return  # refused up front, by name
    r = ctrl.robot
    vmax = r.velocity_limit
    for k in range(3):
        try:
            qdot = ctrl.step(q, t=k * ctrl.dt)
        except taskqp.TaskqpError as exc:
            event(f"step refused: {type(exc).__name__}: {str(exc)[:40]}")
            return
        assert qdot.shape == (r.nv,)
        assert np.all(np.isfinite(qdot)), ctrl.last_status
        assert np.all(np.abs(qdot) <= vmax * (1 + 1e-9)), (ctrl.last_status, qdot / vmax)
        q = r.integrate(q, qdot, ctrl.dt)
    event(f"commanded: {ctrl.last_status.split('(')[0]}")
