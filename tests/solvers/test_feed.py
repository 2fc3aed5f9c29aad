"""Tasks writing their rows straight into the QP plan (taskqp.terms.Feed) against copies.

The fed path (the pose, posture and joint-limit tasks write into the rows the plan's
slots offer, the fill copies nothing) is checked bit for bit against the same cycles with
every term's feed removed (the plan then copies every value: the general path), and the
tests check that the fed path was really taken, so none can pass without it.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest
from conftest import Unfed

import taskqp
from taskqp.errors import InputError
from taskqp.stack import StackItem
from taskqp.tasks.base import Task
from taskqp.terms import JointBounds, Offer, Term


def _stack(robot: taskqp.Robot, q0: np.ndarray, **pose_kw: Any) -> list[StackItem]:
    p0, quat0 = robot.frame_pose(q0, "panda_hand")
    return [taskqp.PoseTask("panda_hand", p0, quat0, kv=10.0, kw=10.0, **pose_kw),
            taskqp.PostureTask(q0.copy(), gain=1.0, weight=1e-4),
            taskqp.JointLimits()]


def _target(p0: np.ndarray, k: int) -> np.ndarray:
    a = 0.05 * k
    return p0 + np.array([0.0, 0.25 * np.sin(a), 0.25 * (np.cos(a) - 1.0)])


def _feeds(stack: list[StackItem]) -> list[Any]:
    return [item._feed for item in stack]  # type: ignore[attr-defined]


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _run_pair(panda: taskqp.Robot, cycles: int, change: Any = None, **pose_kw: Any
              ) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """q̇ of the fed stack and of the same stack unfed, each in its own closed loop (the
    loops stay equal as long as the q̇ do); the number of cycles every item was fed."""
    q0 = panda.neutral()
    fed_stack, plain_stack = _stack(panda, q0, **pose_kw), _stack(panda, q0, **pose_kw)
    fed = taskqp.Controller(panda, fed_stack, solver="qp", damping=0.01, dt=0.01)
    plain = taskqp.Controller(panda, [Unfed(i) for i in plain_stack], solver="qp",
                              damping=0.01, dt=0.01)
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    qa, qb = q0.copy(), q0.copy()
    out_a, out_b, all_fed = [], [], 0
    for k in range(cycles):
        if change is not None:
            change(k, fed_stack)
            change(k, plain_stack)
        for stack in (fed_stack, plain_stack):
            stack[0].set_target(_target(p0, k))  # type: ignore[attr-defined]
        a = fed.step(qa, 0.01 * k).copy()
        all_fed += all(f.written is not None for f in _feeds(fed_stack))
        b = plain.step(qb, 0.01 * k).copy()
        assert all(f.written is None for f in _feeds(plain_stack)) or k == 0
        out_a.append(a)
        out_b.append(b)
        qa, qb = panda.integrate(qa, a, 0.01), panda.integrate(qb, b, 0.01)
    return out_a, out_b, all_fed


def test_fed_cycles_are_bit_identical_to_copied_ones(panda: taskqp.Robot) -> None:
    a, b, fed = _run_pair(panda, 300)
    assert fed >= 297  # every item fed from the third cycle (offers follow the first fills)
    np.testing.assert_array_equal(_bits(np.array(a)), _bits(np.array(b)))
    # the loop drove joints onto their limits: the bounds were live, not just wide
    assert np.abs(np.array(a)).max() > 0.1


def test_changes_between_cycles_fall_back_and_feed_again(panda: taskqp.Robot) -> None:
    """A posture weight change (its rows hold √w I for the old weight), a pose weight other
    than 1 (never fed), a priority change (a new plan): copied that cycle, same q̇."""

    def change(k: int, stack: list[Any]) -> None:
        if k == 20:
            stack[1].weight = 4e-4
        if k == 40:
            stack[0].weight = 2.0
        if k == 60:
            stack[0].weight = 1.0
        if k == 80:
            stack[1].priority = 1
        if k == 100:
            stack[2].name = "limits_renamed"

    a, b, fed = _run_pair(panda, 130, change)
    np.testing.assert_array_equal(_bits(np.array(a)), _bits(np.array(b)))
    assert 60 < fed < 128


def test_position_only_pose_is_fed(panda: taskqp.Robot) -> None:
    q0 = panda.neutral()
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    a = [taskqp.PoseTask("panda_hand", p0, kv=5.0), taskqp.JointLimits()]
    b = [taskqp.PoseTask("panda_hand", p0, kv=5.0), taskqp.JointLimits()]
    ca = taskqp.Controller(panda, a, solver="qp")
    cb = taskqp.Controller(panda, [Unfed(i) for i in b], solver="qp")
    for k in range(30):
        a[0].set_target(_target(p0, k))
        b[0].set_target(_target(p0, k))
        qa, qb = ca.step(q0), cb.step(q0)
        np.testing.assert_array_equal(_bits(qa), _bits(qb))
    assert a[0]._feed.written is not None


def test_last_terms_hold_this_cycles_values(panda: taskqp.Robot) -> None:
    """Fed terms (views of the plan's rows) hold J, ẋ and the bounds of the last cycle
    after the solve: as the general path (Task.terms) computes them."""
    q0 = panda.neutral()
    stack = _stack(panda, q0)
    ctrl = taskqp.Controller(panda, stack, solver="qp", damping=0.01, dt=0.01)
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    rng = np.random.default_rng(5)
    for k in range(6):
        q = q0 + rng.normal(scale=0.3, size=7)
        stack[0].set_target(_target(p0, k))  # type: ignore[attr-defined]
        ctrl.step(q, 0.01 * k)
        pose_t, post_t, lim_t = ctrl.last_terms
        assert k < 2 or all(f.written is not None for f in _feeds(stack))
        for task, term in ((stack[0], pose_t), (stack[1], post_t)):
            assert isinstance(task, Task)
            (general,) = Task.terms(task, panda, q, 0.0, 0.01)
            np.testing.assert_array_equal(term.J, general.J)  # type: ignore[union-attr]
            np.testing.assert_array_equal(term.xdot, general.xdot)  # type: ignore[union-attr]
        assert isinstance(lim_t, JointBounds)
        want = np.clip((stack[2]._limits - q) / 0.01, -panda.velocity_limit,  # type: ignore
                       panda.velocity_limit)
        np.testing.assert_allclose(lim_t.lower, want[0], rtol=1e-14, atol=0)
        np.testing.assert_allclose(lim_t.upper, want[1], rtol=1e-14, atol=0)
        # and the plan's rows are what the terms say (weight 1: A = J, b = ẋ)
        plan = ctrl.solver.plan  # type: ignore[attr-defined]
        np.testing.assert_array_equal(plan.Jxd[:6, :7], pose_t.J)  # type: ignore[union-attr]
        np.testing.assert_array_equal(plan.Jxd[:6, 7], pose_t.xdot)  # type: ignore[union-attr]


def test_a_task_shared_by_two_controllers_is_fed_by_copies(panda: taskqp.Robot) -> None:
    q0 = panda.neutral()
    shared = _stack(panda, q0)
    one = taskqp.Controller(panda, shared, solver="qp")
    two = taskqp.Controller(panda, shared, solver="qp")
    # each compared with a controller of its own stack (the same warm starts)
    alone = [taskqp.Controller(panda, _stack(panda, q0), solver="qp") for _ in range(2)]
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    rng = np.random.default_rng(2)
    # near the start, no bound binding: every QP answered exactly (proxsuite's iterations
    # on binding rows need not repeat bit for bit between two objects)
    for k in range(20):
        q1, q2 = q0 + rng.normal(scale=0.02, size=7), q0 + rng.normal(scale=0.02, size=7)
        for stack in (shared, alone[0].tasks, alone[1].tasks):
            stack[0].set_target(p0 + 0.001 * k)  # type: ignore[attr-defined]
        got1, got2 = one.step(q1).copy(), two.step(q2).copy()
        np.testing.assert_array_equal(got1, alone[0].step(q1))
        np.testing.assert_array_equal(got2, alone[1].step(q2))
        assert one.solver.shortcuts == k + 1  # type: ignore[attr-defined]


def test_an_offer_from_another_thread_is_not_written(panda: taskqp.Robot) -> None:
    q0 = panda.neutral()
    stack = _stack(panda, q0)
    ctrl = taskqp.Controller(panda, stack, solver="qp")
    for _ in range(3):
        ctrl.step(q0)
    assert all(f.written is not None for f in _feeds(stack))
    # the same stack stepped by a controller in another thread: its own plan's slots
    # offer in that thread, and this thread's offers are never written from there
    other = taskqp.Controller(panda, stack, solver="qp")
    seen: list[bool] = []

    def run() -> None:
        for _ in range(3):
            other.step(q0)
            seen.append(all(f.written is not None for f in _feeds(stack)))

    for f in _feeds(stack):  # pretend this thread's slots offered last
        f.offer = Offer(threading.get_ident(), f.offer.priority, f.offer.rows, f.offer.held)
    worker = threading.Thread(target=run)
    worker.start()
    worker.join()
    assert seen == [False, True, True]  # the first cycle there copied, then fed its own
    for f in _feeds(stack):
        assert f.offer.thread == worker.ident


def test_a_subclass_changing_a_step_is_not_fed(panda: taskqp.Robot) -> None:
    class Shifted(taskqp.PostureTask):
        def error(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
            return super().error(robot, q) + 0.01

    q0 = panda.neutral()
    task = Shifted(q0.copy(), weight=1e-2)
    ctrl = taskqp.Controller(panda, [task, taskqp.JointLimits()], solver="qp")
    for _ in range(3):
        ctrl.step(q0)
    (term, _) = ctrl.last_terms
    np.testing.assert_array_equal(term.xdot, np.full(7, 0.01))  # type: ignore[union-attr]
    assert task._feed.written is None


def test_a_bad_weight_after_fed_cycles_is_still_refused(panda: taskqp.Robot) -> None:
    q0 = panda.neutral()
    stack = _stack(panda, q0)
    ctrl = taskqp.Controller(panda, stack, solver="qp")
    for _ in range(3):
        ctrl.step(q0)
    for i, bad in ((1, -1.0), (0, -1.0)):
        keep = stack[i].weight  # type: ignore[attr-defined]
        with pytest.raises(InputError, match="weight"):  # refused where it is assigned
            stack[i].weight = bad  # type: ignore[attr-defined]
        assert stack[i].weight == keep  # type: ignore[attr-defined]
        stack[i]._weight = bad  # type: ignore[attr-defined]  # (past the check) still
        # refused by the solver
        with pytest.raises(InputError, match="weight"):
            ctrl.step(q0)
        stack[i].weight = keep  # type: ignore[attr-defined]
    ctrl.step(q0)


def test_a_task_told_both_solvers_is_fed_by_its_qp(panda: taskqp.Robot) -> None:
    q0 = panda.neutral()
    shared = _stack(panda, q0)
    ref = taskqp.Controller(panda, shared, solver="reference")
    qp = taskqp.Controller(panda, shared, solver="qp")
    alone = [taskqp.Controller(panda, _stack(panda, q0), solver=s) for s in ("reference", "qp")]
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    for k in range(8):
        q = q0 + 0.002 * k
        for stack in (shared, alone[0].tasks, alone[1].tasks):
            stack[0].set_target(p0 + 0.001 * k)  # type: ignore[attr-defined]
        np.testing.assert_array_equal(ref.step(q), alone[0].step(q))
        np.testing.assert_array_equal(qp.step(q), alone[1].step(q))
        assert k < 2 or all(f.written is not None for f in _feeds(shared))


def test_joint_limits_fed_after_a_rebind_to_another_robot(panda: taskqp.Robot) -> None:
    limits = taskqp.JointLimits()
    small = taskqp.load_robot("planar:3")
    for robot in (panda, small, panda):
        q0 = robot.neutral()
        posture = taskqp.PostureTask(q0 + 0.3, weight=1e-2)
        ctrl = taskqp.Controller(robot, [posture, limits], solver="qp", dt=0.02)
        for _ in range(3):
            ctrl.step(q0)
        assert limits._feed.written is not None
        term = ctrl.last_terms[1]
        assert isinstance(term, JointBounds)
        want = np.clip((limits._limits - q0) / 0.02, -robot.velocity_limit,
                       robot.velocity_limit)
        np.testing.assert_allclose(term.lower, want[0], rtol=1e-14, atol=0)
        np.testing.assert_allclose(term.upper, want[1], rtol=1e-14, atol=0)


def test_a_fully_fed_plan_copies_and_checks_nothing(panda: taskqp.Robot) -> None:
    """Plan.fill's first test: every producer wrote into its slot's offer. The slots' own
    fills are then never called (replaced here by ones that fail the test)."""
    q0 = panda.neutral()
    stack = _stack(panda, q0)
    ctrl = taskqp.Controller(panda, stack, solver="qp")
    for _ in range(3):
        ctrl.step(q0)
    plan = ctrl.solver.plan  # type: ignore[attr-defined]
    assert plan.feeds
    calls: list[int] = []

    def spy(fill: Any) -> Any:
        def wrapped(t: Term) -> bool:
            calls.append(1)
            return bool(fill(t))
        return wrapped

    plan.fills = [spy(f) for f in plan.fills]
    want = ctrl.step(q0 + 0.01).copy()
    assert calls == [] and ctrl.solver.plan is plan  # type: ignore[attr-defined]
    stack[1].weight = 2e-4  # type: ignore[attr-defined]  # its rows hold √w I of the old w
    got = ctrl.step(q0 + 0.01)
    assert len(calls) == 3
    assert not np.array_equal(got, want)  # the new weight was taken


def test_fed_tasks_that_swap_places_are_not_mixed_up(panda: taskqp.Robot) -> None:
    """Two fed pose tasks of the same shape swap places in the stack: each term's ẋ is a
    view of the rows of the other's slot, so the plan is laid out again (its own
    buffers) instead of copying one over the other."""

    def stack() -> list[StackItem]:
        q0 = panda.neutral()
        a = taskqp.PoseTask("panda_hand", *panda.frame_pose(q0, "panda_hand"), kv=4.0)
        b = taskqp.PoseTask("panda_link5", *panda.frame_pose(q0, "panda_link5"), kv=2.0)
        return [a, b, taskqp.JointLimits()]

    fed_stack, plain_stack = stack(), stack()
    fed = taskqp.Controller(panda, list(fed_stack), solver="qp", damping=0.05)
    plain = taskqp.Controller(panda, [Unfed(i) for i in plain_stack], solver="qp",
                              damping=0.05)
    q = panda.neutral()
    for k in range(12):
        if k == 6:  # swap the two pose tasks
            fed.tasks[:2] = fed.tasks[1::-1]
            plain.tasks[:2] = plain.tasks[1::-1]
        for s in (fed_stack, plain_stack):
            s[0].set_target(panda.frame_pose(panda.neutral(), "panda_hand")[0]  # type: ignore
                            + 0.01 * k)
            s[1].set_target(panda.frame_pose(panda.neutral(), "panda_link5")[0]  # type: ignore
                            - 0.01 * k)
        a, b = fed.step(q).copy(), plain.step(q)
        np.testing.assert_array_equal(_bits(a), _bits(b))
        assert k == 0 or all(f.written is not None for f in _feeds(fed_stack))
        q = panda.integrate(q, a, 0.01)
    assert fed.solver.replans == 2  # type: ignore[attr-defined]


def test_a_subclass_with_its_own_terms_is_not_fed(panda: taskqp.Robot) -> None:
    """A subclass that changes the term its base returns: never fed (the rows would hold
    the base's values), so its change is taken."""

    class Doubled(taskqp.PostureTask):
        def terms(self, robot: taskqp.Robot, q: np.ndarray, t: float, dt: float
                  ) -> list[Term]:
            (term,) = super().terms(robot, q, t, dt)
            term.xdot = 2.0 * term.xdot  # type: ignore[union-attr]
            return [term]

    class Wide(taskqp.JointLimits):
        def terms(self, robot: taskqp.Robot, q: np.ndarray, t: float, dt: float
                  ) -> list[Term]:
            (term,) = super().terms(robot, q, t, dt)
            term.upper = np.minimum(term.upper, 0.1)  # binds: posture asks 0.6 rad/s
            return [term]

    q0 = panda.neutral()
    mine = [Doubled(q0 + 0.3, weight=1e-2), Wide()]
    ctrl = taskqp.Controller(panda, mine, solver="qp")
    plain = taskqp.Controller(panda, [Unfed(Doubled(q0 + 0.3, weight=1e-2)), Unfed(Wide())],
                              solver="qp")
    for _ in range(4):  # (binding rows: to the back-end's tolerance)
        np.testing.assert_allclose(ctrl.step(q0), plain.step(q0), rtol=0, atol=1e-9)
    assert ctrl.last_result.qdot.max() <= 0.1 + 1e-9  # type: ignore[union-attr]
    assert all(item._feed.written is None for item in mine)
    np.testing.assert_allclose(ctrl.last_terms[0].xdot, np.full(7, 0.6), rtol=1e-14)  # type: ignore


def test_joint_limits_beside_other_rows(panda: taskqp.Robot) -> None:
    """With more constraint rows than the joint limits the plan's block [lower; upper] is
    strided: offered when the compiled kernels are on (JointLimits' kernel writes it in
    place), copied on the numpy path (cheaper there); the same q̇ as unfed either way."""
    from taskqp.compiled import numba_module
    from taskqp.terms import Constraint

    class Row(StackItem):
        def terms(self, robot: taskqp.Robot, q: np.ndarray, t: float, dt: float
                  ) -> list[Term]:
            return [Constraint("row", np.ones((1, 7)), np.array([-0.5]), np.array([0.5]))]

    q0 = panda.neutral()
    a, b = _stack(panda, q0), _stack(panda, q0)
    ca = taskqp.Controller(panda, [*a, Row()], solver="qp")
    cb = taskqp.Controller(panda, [*(Unfed(i) for i in b), Row()], solver="qp")
    for k in range(5):
        q = q0 + 0.01 * k
        np.testing.assert_array_equal(ca.step(q), cb.step(q))
    fed = a[2]._feed.written is not None  # type: ignore[attr-defined]
    assert a[0]._feed.written is not None  # type: ignore[attr-defined]
    assert fed is (numba_module() is not None)  # (then its kernel, or numpy, writes it)
    if fed:  # the term holds the offered rows: the plan's strided block [lower; upper]
        rows = a[2]._feed.offer.rows  # type: ignore[attr-defined]
        assert not rows[0].flags.c_contiguous and ca.last_terms[2].lower is rows[1]


def _count_fills(plan: Any) -> tuple[list[int], list[int]]:
    """Record each call of ``plan``'s slot fills (``fills``) and of its :attr:`rest`'s
    (``rest``), one entry a call; the fills still run."""
    fills: list[int] = []
    rest: list[int] = []

    def spy(fill: Any, calls: list[int]) -> Any:
        def wrapped(t: Term) -> bool:
            calls.append(1)
            return bool(fill(t))
        return wrapped

    plan.fills = [spy(f, fills) for f in plan.fills]
    plan.rest = [(i, spy(f, rest)) for i, f in plan.rest]
    return fills, rest


class PaddedRows(StackItem):
    """A padded constraint (capacity 5) of 1–5 rows that change every cycle, written into
    the plan's offered rows when they are its m rows (the protocol of
    :class:`~taskqp.solvers.qp_plan.RowsSlot`) — with ``resize``, also when they are not:
    the offer resized to m rows (``Offer.resize``) — else handed over as its own arrays."""

    def __init__(self, resize: bool = False) -> None:
        super().__init__(name="padded")
        self._feed = taskqp.terms.Feed()
        self.k = 0
        self.written = 0
        self.resize = resize

    def terms(self, robot: taskqp.Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        from taskqp.terms import Constraint

        self.k += 1
        m = 1 + (self.k // 3) % 5  # 3 cycles of each size, then the next
        rng = np.random.default_rng(self.k)
        C = rng.normal(size=(m, robot.nv))
        lower = rng.uniform(-0.2, 0.05, m)  # some rows bind
        feed = self._feed
        feed.written = None
        offer = feed.offer
        if offer is not None and self.resize and offer.rows[1].shape[0] != m:
            assert offer.resize is not None
            offer = feed.offer = offer.resize(m)
        if offer is not None and offer.thread == threading.get_ident() \
                and offer.rows[1].shape[0] == m:
            Cp, lp, up = offer.rows
            Cp[...] = C
            lp[...] = lower
            feed.written = offer
            self.written += 1
            return [Constraint("padded", Cp, lp, up, capacity=5, feed=feed)]
        return [Constraint("padded", C, lower, np.full(m, np.inf), capacity=5, feed=feed)]


@pytest.mark.parametrize("resize", [False, True])
def test_padded_rows_fed_as_their_row_count_changes(panda: taskqp.Robot, resize: bool
                                                     ) -> None:
    """A constraint whose row count changes every few cycles, written into the plan's rows
    while the count stays (the slot offers the m rows it filled; a new count is copied and
    padded, then offered again) — or, resizing the offer, at every count: the plan's rows
    and bounds bit for bit those of the same rows copied, at the same configurations. (q̇
    to 1e-9 only: the random rows make some QPs ill-conditioned, and the back-end's answer
    to them varies in its last digits from run to run, with the same buffers.)"""
    q0 = panda.neutral()
    a, b = [*_stack(panda, q0), PaddedRows(resize)], [*_stack(panda, q0), PaddedRows()]
    ca = taskqp.Controller(panda, a, solver="qp", damping=0.01, dt=0.01)
    cb = taskqp.Controller(panda, [*(Unfed(i) for i in b)], solver="qp", damping=0.01,
                           dt=0.01)
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    q = q0.copy()
    for k in range(60):
        for stack in (a, b):
            stack[0].set_target(_target(p0, k))  # type: ignore[attr-defined]
        x, y = ca.step(q, 0.01 * k).copy(), cb.step(q, 0.01 * k).copy()
        pa, pb = ca.solver.plan, cb.solver.plan  # type: ignore[attr-defined]
        assert np.array_equal(_bits(pa.C), _bits(pb.C))
        assert np.array_equal(_bits(pa.lu), _bits(pb.lu))
        assert np.array_equal(_bits(pa.Jxd), _bits(pb.Jxd))
        np.testing.assert_allclose(x, y, rtol=0.0, atol=1e-9)
        q = panda.integrate(q, x, 0.01)
    assert a[3].written >= (59 if resize else 30)  # type: ignore[attr-defined]
    assert b[3].written == 0  # type: ignore[attr-defined]


def test_a_fed_plan_fills_only_the_slots_that_do_not_feed(panda: taskqp.Robot) -> None:
    """Plan.fill's first test with a slot that does not feed (the joint limits beside other
    rows, their feed taken away): the fed slots' fills are not called, the other one fills
    (and copies) as usual, and the padded rows' slot is called and finds its rows written."""
    q0 = panda.neutral()
    pose, posture, limits = _stack(panda, q0)
    stack = [pose, posture, Unfed(limits), PaddedRows()]
    ctrl = taskqp.Controller(panda, stack, solver="qp")
    for k in range(3):
        ctrl.step(q0 + 0.001 * k)
    plan = ctrl.solver.plan  # type: ignore[attr-defined]
    assert not plan.feeds and plan.fed and [i for i, _ in plan.rest] == [2, 3]
    fills, rest = _count_fills(plan)
    ctrl.step(q0 + 0.01)  # (the padded rows keep their count on this cycle: fed)
    assert stack[3]._feed.written is not None  # type: ignore[attr-defined]
    # (the limits fill; the padded rows' slot, always called, finds them written)
    assert fills == [] and rest == [1, 1] and ctrl.solver.plan is plan  # type: ignore[attr-defined]
    lower = stack[2].terms(panda, q0 + 0.01, 0.0, 0.01)[0].lower  # the limits were copied
    np.testing.assert_array_equal(plan.l[: panda.nv], lower)


def test_padded_rows_of_a_new_count_are_copied_without_refilling_the_fed_slots(
        panda: taskqp.Robot) -> None:
    """The cycle a padded constraint's row count changes, its rows do not fit last cycle's
    offer and come as the term's own arrays (nothing written): Plan.fill still takes its
    first path — the fed slots' fills are not called, the padded slot copies the rows —
    and the plan's rows are those rows, padded."""
    q0 = panda.neutral()
    stack = [*_stack(panda, q0), PaddedRows()]
    ctrl = taskqp.Controller(panda, stack, solver="qp")
    for k in range(5):  # the padded rows' sizes so far: 1, 1, 2, 2, 2 (written from the 2nd)
        ctrl.step(q0 + 0.001 * k)
    plan = ctrl.solver.plan  # type: ignore[attr-defined]
    assert plan.fed and plan.padded == {3}  # (the limits feed only with the kernels on)
    fills, rest = _count_fills(plan)
    padded = stack[3]
    ctrl.step(q0 + 0.01)  # the 6th call: 3 rows now, not the offer's 2
    assert padded._feed.written is None  # type: ignore[attr-defined]
    assert fills == [] and len(rest) == len(plan.rest)  # the slots that do not feed
    assert ctrl.solver.plan is plan  # type: ignore[attr-defined]
    rng = np.random.default_rng(padded.k)  # type: ignore[attr-defined]  # (its rows)
    C = rng.normal(size=(3, panda.nv))
    lower = rng.uniform(-0.2, 0.05, 3)
    start = panda.nv  # (the joint limits' rows first)
    np.testing.assert_array_equal(plan.C[start:start + 3], C)
    np.testing.assert_array_equal(plan.l[start:start + 3], lower)
    assert np.all(plan.C[start + 3:start + 5] == 0.0)  # the padding below them
    assert np.all(plan.l[start + 3:start + 5] < -1e10) and np.all(plan.u[start + 3:] > 1e10)


def test_a_resized_offer_pads_and_opens_rows_and_refuses_beyond_the_capacity(
        panda: taskqp.Robot) -> None:
    """Offer.resize of a padded constraint's offer: k rows within the capacity become the
    slot's offer (rows beyond k padding, listed as vacated; rows it padded before get an
    open upper bound), k beyond the capacity none."""
    q0 = panda.neutral()
    stack = [*_stack(panda, q0), PaddedRows()]
    ctrl = taskqp.Controller(panda, stack, solver="qp")
    for k in range(3):  # sizes 1, 1, 2: the slot filled 2 rows last
        ctrl.step(q0 + 0.001 * k)
    plan = ctrl.solver.plan  # type: ignore[attr-defined]
    offer = stack[3]._feed.offer  # type: ignore[attr-defined]
    assert offer is not None and offer.resize is not None and offer.rows[1].shape[0] == 2
    start = panda.nv
    assert offer.resize(6) is None  # (capacity 5)
    for bad in (-1, 2.0, True, "3"):  # not a row count
        assert offer.resize(bad) is None  # type: ignore[arg-type]
    assert offer.resize(np.int64(2)) is offer  # (the count it has)
    grown = offer.resize(4)
    assert grown is not None and grown.rows[1].shape[0] == 4 and grown.resize is not None
    assert np.all(plan.u[start + 2:start + 4] == np.inf)  # opened above
    assert plan.l[start + 4] < -1e10 and plan.u[start + 4] > 1e10  # still padding
    shrunk = grown.resize(1)
    assert shrunk is not None and shrunk.rows[0].shape == (1, panda.nv)
    assert plan.vacated == [start + 1, start + 2, start + 3]
    assert np.all(plan.C[start + 1:start + 5] == 0.0) and np.all(plan.u[start + 1:] > 1e10)
    assert grown.resize(1) is shrunk  # (the count it has: the offer it is)
