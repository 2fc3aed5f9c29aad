"""The compiled floor's margin in the kernel (:meth:`FloorMargin.advance`) against the
numpy floor when the clock or the rows break the cycle-to-cycle chain: a repeated time, a
skipped cycle, the clock going back, a new dt, an obstacle list edited and an obstacle
moved in place between two cycles. Each must leave the kernel's margin for that cycle
(FloorMargin decides, as on the numpy path) and give the numpy path's floor. Without
numba they skip."""

from __future__ import annotations

import numpy as np
from conftest import CountedDamper, floor_task, near_hand, require_kernels

from taskqp.geometry.damper_kernels import kernels
from taskqp.geometry.obstacles import Sphere
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.terms import Constraint


def test_clock_and_list_events_leave_the_kernel_margin_and_match_numpy(panda) -> None:
    require_kernels()
    kern = kernels()
    assert kern is not None
    q = panda.neutral()
    c = near_hand(panda)

    def make() -> ObstacleAvoidance:
        return floor_task(panda, [Sphere(c + np.array([0.11, 0.0, 0.0]), 0.05)], capacity=40)

    fast, slow = make(), make()
    counted = CountedDamper(kern)
    fast._kernels = counted  # type: ignore[assignment]
    slow._kernels = None
    rng = np.random.default_rng(3)
    q0, dq = q.copy(), rng.normal(scale=0.05, size=panda.nv)
    # the cycles that break the chain, and how
    events = {20: "repeat", 30: "skip", 40: "back", 50: "dt", 60: "edit", 70: "move"}
    t, dt = 0.0, 0.01
    left: dict[str, bool] = {}
    margins = 0
    for k in range(90):
        event = events.get(k)
        if event == "repeat":
            pass  # the same t again
        elif event == "skip":
            t += 2 * dt
        elif event == "back":
            t -= 0.2
        elif event == "dt":
            dt = 0.005
            t += dt
        else:
            t += dt
        for task in (fast, slow):
            if event == "edit":  # the same sphere, in a new list
                task.set_obstacles([*task._obstacles])
            elif event == "move":  # the sphere moved in place (same object, same list)
                task._obstacles[0].set_pose(task._obstacles[0].position
                                            + np.array([0.0, 0.004, 0.0]))
        q = q0 + np.sin(0.2 * k) * dq  # swinging to and fro near the sphere
        panda.update(q)
        n_calls = len(counted.calls)
        a, b = fast.terms(panda, q, t, dt), slow.terms(panda, q, t, dt)
        assert len(counted.calls) == n_calls + 1
        ca, cb = a[0], b[0]
        assert isinstance(ca, Constraint) and isinstance(cb, Constraint)
        assert ca.C is not None and cb.C is not None and ca.C.shape == cb.C.shape
        np.testing.assert_allclose(ca.C, cb.C, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ca.lower, cb.lower, rtol=1e-12, atol=1e-12)
        ma, mb = fast.errors()["floor_margin"], slow.errors()["floor_margin"]
        assert abs(ma - mb) <= 1e-9 * max(abs(mb), 1e-6)
        margins += mb > 0.0
        if event is not None and event != "move":
            left[event] = not counted.calls[-1]
    # a broken chain never runs the margin in the kernel; the cycles between do
    assert left == {"repeat": True, "skip": True, "back": True, "dt": True, "edit": True}
    assert sum(counted.calls) > 60 and margins > 40
