"""The held cycle of the self-collision floor with fixed rows
(SelfCollisionAvoidance._held_cycle: pinocchio's distances of every pair, then one kernel
call, damper_kernels.steady_pair_floor).

Two controllers on the same robot and stack, one whose task holds its floor and one whose
task never does (its ``_hold`` gives None: the full cycle every time), run side by side
at the same configuration while what the held floor is made for changes in turn: the
damper's rows, bounds and keys must agree bit for bit, and the task's errors, points and
markers, and q̇ within proxsuite's rounding; the held cycle must really run (most
cycles), and hand over to the full cycle at a penetration, a touching contact and a
non-finite distance. The kernel itself is checked against pair_damper_rows on the same
rows."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import require_kernels

import taskqp
from taskqp.geometry.damper_kernels import kernels as damper_kernels
from taskqp.geometry.narrow_phase import EPS_WITNESS
from taskqp.terms import Constraint

EXCLUDE = [("panda_link1", "panda_link3")]
GOAL = np.array([-0.35, 0.25, 0.35])

_Stack = tuple[taskqp.Robot, taskqp.PoseTask, taskqp.SelfCollisionAvoidance, taskqp.Controller]


def _stack(held: bool, oriented: bool = False) -> _Stack:
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    quat = robot.frame_pose(q, "panda_hand")[1] if oriented else None
    pose = taskqp.PoseTask("panda_hand", GOAL, quat, kv=1.5, v_max=0.3)
    sc = taskqp.SelfCollisionAvoidance(0.1, 2e-5, hard=True, rho_s=0.02, xi=0.3,
                                       exclude=EXCLUDE)
    if not held:
        sc._hold = lambda rows, robot, dt: None  # type: ignore[method-assign]
    ctrl = taskqp.Controller(robot, [pose, taskqp.PostureTask(q.copy(), gain=1.0, weight=1e-2),
                                     sc, taskqp.JointLimits()],
                             solver="qp", damping=0.01, dt=0.01)
    return robot, pose, sc, ctrl


def _counting(sc: taskqp.SelfCollisionAvoidance) -> list[int]:
    """[held cycles that gave the terms] of ``sc``, counted from now on."""
    got = [0]
    inner = sc._held_cycle

    def held_cycle(*args: Any) -> Any:
        out = inner(*args)
        got[0] += out is not None
        return out

    sc._held_cycle = held_cycle  # type: ignore[method-assign, assignment]
    return got


def _damper(ctrl: taskqp.Controller, sc: taskqp.SelfCollisionAvoidance) -> Constraint:
    (term,) = [t for t in ctrl.last_terms if t.name == sc._damper_name]
    assert isinstance(term, Constraint)
    return term


def _same(a: _Stack, b: _Stack, da: np.ndarray, db: np.ndarray, k: int) -> None:
    np.testing.assert_allclose(da, db, rtol=0.0, atol=1e-6, err_msg=f"cycle {k}")
    ta, tb = _damper(a[3], a[2]), _damper(b[3], b[2])
    for field in ("C", "lower", "upper", "keys"):
        np.testing.assert_array_equal(getattr(ta, field), getattr(tb, field),
                                      err_msg=f"cycle {k} {field}")
    assert ta.priority == tb.priority and ta.capacity == tb.capacity, k
    assert a[2].errors() == b[2].errors(), k
    pa, pb = a[2].points, b[2].points
    for field in ("distances", "normals", "points_a", "points_b", "shapes_a", "shapes_b"):
        np.testing.assert_array_equal(getattr(pa, field), getattr(pb, field),
                                      err_msg=f"cycle {k} points.{field}")
    assert (pa.links_a, pa.links_b, pa.clearance) == (pb.links_a, pb.links_b, pb.clearance), k
    assert [m.position.tolist() for m in a[2].markers()] == \
        [m.position.tolist() for m in b[2].markers()], k
    for s in (a, b):  # the plan knows what the damper's rows stand for (its row keys)
        plan = s[3].solver.plan
        assert plan is not None
        (i,) = [i for i, t in enumerate(s[3].last_terms) if t is _damper(s[3], s[2])]
        assert plan.slots[i].keys is (ta.keys if s is a else tb.keys), k
    ca, cb = a[3].solver._cascade, b[3].solver._cascade
    assert (ca.shortcuts, ca.active_set_shortcuts) == (cb.shortcuts, cb.active_set_shortcuts), k


def _penetrating(robot: taskqp.Robot, sc: taskqp.SelfCollisionAvoidance) -> np.ndarray:
    """A configuration with some pair of capsules overlapping by 2–20 mm, none touching."""
    assert sc.query is not None
    rng = np.random.default_rng(3)
    for _ in range(5000):
        q = rng.uniform(robot.lower, robot.upper)
        robot.update(q)
        pts = sc.query.compute(robot)
        if -0.02 < pts.clearance < -0.002 and np.abs(pts.distances).min() > 10 * EPS_WITNESS:
            return q
    raise AssertionError("no penetrating configuration found")


#: changes to both stacks in turn: what the held floor is made for (its key), the clock,
#: Controller.reset, and the configuration (overlapping capsules for a few cycles)
_CHANGES: list[Callable[[_Stack], Any]] = [
    lambda s: setattr(s[2], "xi", 0.4),
    lambda s: setattr(s[2], "rho_s", 0.03),
    lambda s: setattr(s[2], "rho0", 0.12),
    lambda s: setattr(s[3], "dt", 0.005),
    lambda s: setattr(s[2], "priority", 1),
    lambda s: setattr(s[2], "priority", 0),
    lambda s: setattr(s[2], "capacity", 60),
    lambda s: s[3].reset(),
    lambda s: setattr(s[2], "name", "selfcol"),
    lambda s: setattr(s[3], "dt", 0.01),
]
_SPACING = 60


@pytest.mark.parametrize("oriented", [False, True], ids=["position", "pose"])
def test_the_held_floor_is_the_full_cycle_while_everything_changes(oriented: bool) -> None:
    require_kernels()
    A, B = _stack(True, oriented), _stack(False, oriented)
    held = _counting(A[2])
    robot = A[0]
    q = robot.neutral()
    t = 0.0
    within = overlapping = 0
    cycles = _SPACING * (len(_CHANGES) + 2)
    for k in range(cycles):
        i, at = divmod(k, _SPACING)
        if at == 0 and 0 < i <= len(_CHANGES):
            for s in (A, B):
                _CHANGES[i - 1](s)
        if k == cycles - 30:  # capsules overlapping (set, not reached: both alike)
            q = _penetrating(robot, A[2])
        if k == 200:
            t += 0.5  # a jump of the clock: no margin this cycle (Eq. (4))
        dt = A[3].dt
        before = held[0]
        da, db = A[3].step(q, t), B[3].step(q.copy(), t)
        _same(A, B, da, db, k)
        within += bool(np.isfinite(_damper(A[3], A[2]).lower).any())
        overlapping += A[2].errors()["penetrating"] > 0 and held[0] > before
        q = robot.integrate(q, da, dt)
        t += dt
    assert within > 0.5 * cycles, within  # (the floor's rows were in play)
    assert held[0] > 0.6 * cycles, held[0]
    assert overlapping >= 2, overlapping  # (held cycles with capsules overlapping)


def _held_after(cycles: int) -> tuple[taskqp.Robot, taskqp.SelfCollisionAvoidance, Any, Any,
                                      np.ndarray]:
    """The bench stack after ``cycles`` cycles: (robot, task, its held floor, the damper
    kernels, the configuration q of the next cycle)."""
    require_kernels()
    robot, _, sc, ctrl = _stack(True)
    q = robot.neutral()
    for k in range(cycles):
        q = robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
    held = sc._held
    assert held is not None
    kern = damper_kernels()
    assert kern is not None
    return robot, sc, held, kern, q


def test_the_held_floor_hands_over_at_touching_and_non_finite_distances() -> None:
    """A touching contact or a NaN distance in the result table: the kernel writes nothing
    and the held floor is dropped (the full cycle then takes it: coal's normal, fallbacks,
    its own refusal)."""
    robot, sc, held, kern, q = _held_after(5)
    view = held.pp.table.view
    k = held.keys.shape[0]
    J = robot.kinematics.J
    for spoil in ("touch", "nan", "coincide"):
        tab = np.array(view)  # (a copy of the table rows, spoiled)
        row = held.rows.idx[3]
        if spoil == "touch":
            tab[row, 0] = 0.0
        elif spoil == "nan":
            tab[row, 0] = np.nan
        else:
            tab[row, 4:7] = tab[row, 7:10]
        tab.flags.writeable = False
        C, lower = np.full((k, robot.nv), 7.0), np.full(k, 7.0)
        state = held.state.copy()
        live = np.zeros(k, dtype=bool)
        got = kern.steady_pair_floor(tab, held.rows.idx, np.empty((k, 10)), EPS_WITNESS, J,
                                     held.mask_a, held.mask_b, held.keys, q, state, C, lower,
                                     9.0, True, held.inner_below, sc.rho0, live)
        assert np.isnan(got[0]), spoil
        assert (C == 7.0).all() and (lower == 7.0).all() and not live.any(), spoil
        np.testing.assert_array_equal(state, held.state)


@pytest.mark.parametrize("margin", [False, True])
def test_the_held_kernel_gives_pair_damper_rows_on_the_same_rows(margin: bool) -> None:
    """steady_pair_floor on the table = pair_damper_rows on the rows copied out of it, bit
    for bit (rows, bounds, state, flags, the largest margin), with and without Eq. (4)'s
    margin, after a first call that kept rows for it."""
    robot, sc, held, kern, q = _held_after(40)
    view, idx = held.pp.table.view, held.rows.idx
    k, nv = held.keys.shape[0], robot.nv
    J = robot.kinematics.J
    w = view.take(idx, 0)
    closest = float(w[:, 0].min())
    inner_below = closest + (1.0 if margin else -1.0)  # the margin due, or not
    outs = []
    for steady in (True, False):
        st = held.state.copy()
        C, lower, live = np.empty((k, nv)), np.empty(k), np.zeros(k, dtype=bool)
        q_next = q + 1e-3
        got: tuple[float, ...]
        if steady:
            got = kern.steady_pair_floor(view, idx, np.empty((k, 10)), EPS_WITNESS, J,
                                         held.mask_a, held.mask_b, held.keys, q_next, st, C,
                                         lower, sc._pair_tick + 1.0, True, inner_below,
                                         sc.rho0, live)
            assert got[1] == w[:, 0].max()
            got = (got[0], *got[2:])
        else:
            top, changed = kern.pair_damper_rows(w, J, held.mask_a, held.mask_b, held.keys,
                                                 q_next, st, C, lower, sc._pair_tick + 1.0,
                                                 margin, sc.rho0, live)
            got = (closest, top, changed)
        outs.append((got, C, lower, st, live))
    (g1, *a1), (g2, *a2) = outs
    assert g1 == g2
    for x, y in zip(a1, a2, strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.isfinite(a1[1]).any()


def _declining_every(ctrl: taskqp.Controller, n: int) -> list[int]:
    """After every item of ``ctrl``'s replay ran, one more that declines every n-th cycle
    (a replay declined late: the full way then asks every task again); [declines]."""
    replay = ctrl._replay
    assert replay is not None
    count, seen = [0], [0]

    def late(*args: Any) -> bool:
        seen[0] += 1
        if seen[0] % n:
            return True
        count[0] += 1
        return False

    replay._replays = (*replay._replays, late)
    return count


@pytest.mark.parametrize("oriented", [False, True], ids=["position", "pose"])
def test_a_replay_declined_after_the_floor_ran_runs_the_floor_once(oriented: bool) -> None:
    """A cycle whose replay is declined after the held floor's replay ran goes the full
    way, which asks the floor again: it gives the same term, its margin's clock and memory
    advanced once — the full path's answer (bounds bit for bit)."""
    require_kernels()
    A, B = _stack(True, oriented), _stack(False, oriented)
    declined = _declining_every(A[3], 5)
    robot = A[0]
    q = robot.neutral()
    margins = 0
    for k in range(400):
        da, db = A[3].step(q, 0.01 * k), B[3].step(q.copy(), 0.01 * k)
        _same(A, B, da, db, k)
        margins += A[2]._margin.last_max > 0.0
        q = robot.integrate(q, da, 0.01)
    assert declined[0] > 20, declined[0]
    assert margins > 20, margins  # (Eq. (4)'s margin in play: what a second run loses)
