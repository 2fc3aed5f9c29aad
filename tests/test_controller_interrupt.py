"""Ctrl-C in the middle of a control cycle: the controller stays usable.

CPython runs a signal's handler (Ctrl-C's KeyboardInterrupt) where the interpreter checks
for pending signals: at a function's entry and right after a call returns. The tests
raise KeyboardInterrupt at each such point of one cycle in turn, deterministically, from
a profile function (``sys.setprofile``: its ``call``, ``return`` and ``c_return``
events), as a user's Ctrl-C in a notebook or a loop that catches it would. After each:
the robot's lock is free (acquire() then try left it held: the next cycle hung) and the
next cycle gives the q̇ of a twin controller that was never interrupted.
"""

from __future__ import annotations

import sys
from types import FrameType
from typing import Any

import numpy as np
import pytest

import taskqp
from taskqp.eval import bench_qp

DT = 0.01


class Interrupt:
    """A profile function raising KeyboardInterrupt at its ``at``-th event of a kind the
    interpreter checks signals at (``at`` < 0: none; ``n`` counts them)."""

    def __init__(self, at: int) -> None:
        self.at, self.n = at, 0

    def __call__(self, frame: FrameType, event: str, arg: Any) -> None:
        if event in ("call", "return", "c_return"):
            self.n += 1
            if self.n == self.at:
                raise KeyboardInterrupt


def _controller(solver: str, stack: str) -> tuple[taskqp.Controller, taskqp.PoseTask]:
    """A fresh Panda (each controller its own robot, data and lock) with the bench's pose,
    posture and limits ("plain"), plus a hard obstacle damper ("avoid"), plus a hard
    self-collision damper over 42 capsule pairs ("selfcol"), or with the posture a
    priority level below the pose ("levels": the multi-level cascade)."""
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = taskqp.PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
    posture = taskqp.PostureTask(q.copy(), gain=1.0, weight=bench_qp.POSTURE_WEIGHT,
                                 priority=1 if stack == "levels" else 0)
    tasks: list[Any] = [pose, posture, taskqp.JointLimits()]
    if stack == "avoid":
        centre = p0 + np.array([0.0, 0.25, -0.1])
        tasks.append(taskqp.ObstacleAvoidance([taskqp.Sphere(centre, 0.08)], 0.6, 1e-4,
                                              hard=True, rho_s=0.05, xi=0.5,
                                              obstacle_velocity=False, capacity=12))
    if stack == "selfcol":
        tasks.append(taskqp.SelfCollisionAvoidance(0.10, 2e-5, hard=True, rho_s=0.02, xi=0.3,
                                                   exclude=(("panda_link1", "panda_link3"),),
                                                   capacity=64))
    return taskqp.Controller(robot, tasks, solver=solver, damping=0.01, dt=DT), pose


def _step(ctrl: taskqp.Controller, pose: taskqp.PoseTask, q: np.ndarray, t: float,
          p0: np.ndarray) -> np.ndarray:
    pose.set_target(bench_qp.target(p0, t))
    return ctrl.step(q, t)


@pytest.mark.parametrize(("solver", "stack", "atol"), [
    ("reference", "plain", 0.0),  # (no state carried between cycles: the same floats)
    ("qp", "plain", 1e-9),  # (warm starts: the same solution to the solver's tolerance)
    ("qp", "avoid", 1e-9),
    ("qp", "selfcol", 1e-9),
    ("qp", "levels", 1e-9),
])
def test_a_cycle_interrupted_anywhere_leaves_the_controller_usable(
        solver: str, stack: str, atol: float) -> None:
    ctrl, pose = _controller(solver, stack)
    twin, twin_pose = _controller(solver, stack)
    robot = ctrl.robot
    p0 = pose.position.copy()
    q = robot.neutral()
    for k in range(30):  # (into the steady cycles: fed rows, kept guesses)
        qd = _step(ctrl, pose, q, k * DT, p0)
        np.testing.assert_allclose(_step(twin, twin_pose, q, k * DT, p0), qd, rtol=0,
                                   atol=atol)
        q = robot.integrate(q, qd, DT)
    counter = Interrupt(-1)
    sys.setprofile(counter)
    try:
        _step(ctrl, pose, q, 30 * DT, p0)
    finally:
        sys.setprofile(None)
    assert counter.n > 20  # (the cycle has that many points to be interrupted at)
    interrupted = 0
    for at in range(1, counter.n + 1):
        t = (31 + 2 * at) * DT
        sys.setprofile(Interrupt(at))
        try:
            _step(ctrl, pose, q, t, p0)
        except KeyboardInterrupt:
            interrupted += 1
        finally:
            sys.setprofile(None)
        assert not robot.lock.locked(), f"the robot's lock is held after interrupt {at}"
        qd = _step(ctrl, pose, q, t + DT, p0)
        np.testing.assert_allclose(qd, _step(twin, twin_pose, q, t + DT, p0), rtol=0,
                                   atol=atol, err_msg=f"after interrupt {at}")
        assert np.all(np.abs(qd) <= robot.velocity_limit + 1e-9)
        q = robot.integrate(q, qd, DT)
    assert interrupted >= counter.n - 2  # (the last events may come after the step's end)
