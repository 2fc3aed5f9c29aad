"""SelfCollisionAvoidance's per-cycle shortcuts: the pair keys and link groups kept while
the query hands on the same rows give the terms a task computing them afresh every
cycle gives (bit for bit), along a closed loop whose selected pairs change."""

from __future__ import annotations

import numpy as np
import pytest

import taskqp
from taskqp.geometry import SelfDistanceQuery
from taskqp.terms import Constraint

EXCLUDE = [("panda_link1", "panda_link3")]


class Fresh(taskqp.SelfCollisionAvoidance):
    """The keys and groups computed anew every cycle (no reuse)."""

    def terms(self, robot, q, t, dt):
        self._keyed = None
        return super().terms(robot, q, t, dt)


def fresh_keys(task: taskqp.SelfCollisionAvoidance) -> tuple[np.ndarray, np.ndarray]:
    """The keys a·n + b and groups link(a)·n + link(b) of the last rows, from the
    geometry's tables (n shapes)."""
    assert task.query is not None
    pts, geom = task.points, task.query.geometry
    n = len(geom)
    li = geom.link_index
    return pts.shapes_a * n + pts.shapes_b, li[pts.shapes_a] * n + li[pts.shapes_b]


@pytest.mark.parametrize("per", ["link", "shape"])
def test_kept_keys_give_the_same_terms_along_a_loop(panda, per) -> None:
    kw = dict(hard=True, rho_s=0.02, xi=0.3, exclude=EXCLUDE, per=per, capacity=64)
    task, ref = (cls(0.1, 2e-5, **kw) for cls in (taskqp.SelfCollisionAvoidance, Fresh))
    task.bind(panda)
    ref.bind(panda)
    hand = taskqp.PoseTask("panda_hand", [-0.35, 0.25, 0.35], None, kv=1.5, v_max=0.3)
    driver = taskqp.SelfCollisionAvoidance(0.1, 2e-5, **kw)  # the loop's own task
    ctrl = taskqp.Controller(panda, [hand, driver, taskqp.JointLimits()], solver="qp",
                             dt=0.01)
    q = panda.neutral()
    reused = changed = 0
    last = None
    for k in range(300):
        t = 0.01 * k
        panda.update(q)
        ours = task.terms(panda, q, t, 0.01)
        keys, groups = task._row_keys(task.points) if len(task.points) else (None, None)
        theirs = ref.terms(panda, q, t, 0.01)
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs, strict=True):
            assert type(a) is type(b)
            for f in ("J", "xdot", "C", "lower", "upper"):
                if hasattr(a, f):
                    assert np.array_equal(getattr(a, f), getattr(b, f)), f
        floor = [c for c in ours if isinstance(c, Constraint)]
        if keys is not None:
            fk, fg = fresh_keys(task)
            assert np.array_equal(keys, fk)
            # the damper's rows in the order of their pair keys, which they carry
            assert len(floor) == 1 and floor[0].keys is not None
            assert np.array_equal(floor[0].keys, np.sort(fk))
            assert (groups is None) == (per == "shape")
            if groups is not None:
                assert np.array_equal(groups, fg)
            if last is not None:
                reused += keys is last
                changed += keys is not last
            last = keys
        qdot = ctrl.step(q, t)
        q = panda.integrate(q, qdot, 0.01)
    assert reused > 100 and changed > 3  # kept while the rows stayed, rebuilt when not


def test_query_hands_on_read_only_index_arrays(panda) -> None:
    query = SelfDistanceQuery(taskqp.geometry.RobotGeometry(panda), 0.1, per="shape")
    panda.update(panda.neutral())
    pts = query.compute(panda)
    assert len(pts) and not pts.shapes_a.flags.writeable and not pts.shapes_b.flags.writeable
