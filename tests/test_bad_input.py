"""Property-based: random (often invalid) inputs through the public API.

Every call either returns finite numbers or raises an exception defined by
taskqp (a TaskqpError) naming the problem — never NaN, never a foreign
exception from numpy, pinocchio or a solver.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import taskqp
from taskqp import laws

finite = st.floats(-1e3, 1e3, allow_nan=False)
anyfloat = st.one_of(finite, st.just(np.nan), st.just(np.inf), st.just(-np.inf),
                     st.floats(-1e12, 1e12))


def vectors(n_options=(0, 2, 3, 4, 6, 7, 8)):
    return st.integers(0, len(n_options) - 1).flatmap(
        lambda i: st.lists(anyfloat, min_size=n_options[i], max_size=n_options[i])
    )


SETTINGS = settings(max_examples=400, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def _finite_or_taskqp_error(fn, *args, **kwargs):
    try:
        out = fn(*args, **kwargs)
    except taskqp.TaskqpError as exc:
        assert str(exc), "exception without a message"
        return None
    arrays = out if isinstance(out, tuple) else (out,)
    for arr in arrays:
        assert np.all(np.isfinite(np.asarray(arr, dtype=float))), (fn, args, out)
    return out


@pytest.fixture(scope="module")
def panda_ctrl():
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p, quat = robot.frame_pose(q, "panda_hand")
    pose = taskqp.PoseTask("panda_hand", p, quat, kv=2.0, kw=2.0, v_max=1.0)
    stack = [pose, taskqp.PostureTask(q, 1.0, priority=1), taskqp.JointLimits()]
    ctrls = {
        "reference": taskqp.Controller(robot, stack),
        "qp": taskqp.Controller(robot, stack, solver="qp"),
    }
    return robot, pose, ctrls


@SETTINGS
@given(q=vectors(), t=anyfloat)
def test_controller_step_random_q(panda_ctrl, q, t) -> None:
    _robot, _, ctrls = panda_ctrl
    for ctrl in ctrls.values():
        _finite_or_taskqp_error(ctrl.step, q, t)


@SETTINGS
@given(position=vectors((2, 3, 4)), quaternion=vectors((3, 4, 5)), q=vectors((7,)))
def test_pose_targets_random(panda_ctrl, position, quaternion, q) -> None:
    _robot, pose, ctrls = panda_ctrl
    try:
        pose.set_target(position, quaternion)
    except taskqp.TaskqpError:
        return
    for ctrl in ctrls.values():
        _finite_or_taskqp_error(ctrl.step, q)


@SETTINGS
@given(kv=anyfloat, kw=anyfloat, v_max=st.one_of(st.none(), anyfloat),
       damping=anyfloat, weight=anyfloat, priority=st.integers(-3, 5))
def test_constructors_random(panda_ctrl, kv, kw, v_max, damping, weight, priority) -> None:
    robot, _, _ = panda_ctrl
    try:
        task = taskqp.PoseTask("panda_hand", [0.4, 0.0, 0.4], None, kv=kv, kw=kw, v_max=v_max,
                               weight=weight, priority=priority)
        ctrl = taskqp.Controller(robot, [task], damping=damping)
    except taskqp.TaskqpError:
        return
    _finite_or_taskqp_error(ctrl.step, robot.neutral())


@SETTINGS
@given(rows=st.integers(0, 8), cols=st.integers(1, 8), damping=anyfloat,
       data=st.data())
def test_laws_random(rows, cols, damping, data) -> None:
    J = np.array(data.draw(st.lists(finite, min_size=rows * cols, max_size=rows * cols)))
    J = J.reshape(rows, cols)
    x = np.array(data.draw(st.lists(finite, min_size=rows, max_size=rows)))
    _finite_or_taskqp_error(laws.damped_pinv, J, damping)
    _finite_or_taskqp_error(laws.null_space_law, J, x, [(J, x)] if rows else [], damping)


@SETTINGS
@given(quat=vectors((3, 4)), quat_d=vectors((4, 5)))
def test_quaternion_error_random(quat, quat_d) -> None:
    _finite_or_taskqp_error(laws.quaternion_error, quat, quat_d)


@SETTINGS
@given(rho=anyfloat, rho0=anyfloat, mu=anyfloat)
def test_repulsion_random(rho, rho0, mu) -> None:
    _finite_or_taskqp_error(laws.repulsive_speed, rho, rho0, mu)
    _finite_or_taskqp_error(laws.repulsive_potential, rho, rho0, mu)


@settings(max_examples=200, deadline=None)
@given(spec=st.one_of(st.text(max_size=20), st.sampled_from(["planar:-1", "planar:1e3",
                                                            "planar:", "x.urdf", "y.toml"])))
def test_load_robot_random(spec) -> None:
    with contextlib.suppress(taskqp.TaskqpError):
        taskqp.load_robot(spec)
