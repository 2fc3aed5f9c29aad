"""Tasks writing their goal rows straight into the reference solver's buffer (taskqp.terms.Feed).

The reference solver's goal slots offer their rows as the QP plan's do: the pose and
posture tasks write [√w J | √w ẋ] there and _Layout.fill's first test (one comparison of
the offers) stands for the slots' checks and copies. Checked here: bit for bit against
the same closed loops with every term's feed removed (the solver then copies every value),
on the numpy path and on the compiled one; that the fed path is really taken (the slots'
own fills replaced by failing ones); the hazard of two same-shaped goal terms swapping
places (each one's ẋ a view of the other's rows); and a task held by a QP controller and
a reference controller at once (fed by copies, each answer its lone controller's).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from conftest import Unfed, copied_term, reference_path, require_kernels

import taskqp
from taskqp.solvers.objective_slot import ObjectiveSlot
from taskqp.solvers.reference import ReferenceSolver
from taskqp.stack import StackItem
from taskqp.terms import Feed, JointBounds, Objective, Term, Use


def _stack(robot: taskqp.Robot, q0: np.ndarray, posture_priority: int = 0) -> list[StackItem]:
    p0, quat0 = robot.frame_pose(q0, "panda_hand")
    return [taskqp.PoseTask("panda_hand", p0, quat0, kv=10.0, kw=10.0),
            taskqp.PostureTask(q0.copy(), gain=1.0, weight=1e-4, priority=posture_priority),
            taskqp.JointLimits()]


def _target(p0: np.ndarray, k: int) -> np.ndarray:
    a = 0.05 * k
    return p0 + np.array([0.0, 0.25 * np.sin(a), 0.25 * (np.cos(a) - 1.0)])


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _controllers(panda: taskqp.Robot, compiled: bool, posture_priority: int = 0
                 ) -> tuple[taskqp.Controller, taskqp.Controller, list[StackItem]]:
    q0 = panda.neutral()
    fed_stack = _stack(panda, q0, posture_priority)
    plain_stack = _stack(panda, q0, posture_priority)
    fed = taskqp.Controller(panda, fed_stack, solver="reference", damping=0.01, dt=0.01)
    plain = taskqp.Controller(panda, [Unfed(i, arrays=True) for i in plain_stack],
                              solver="reference", damping=0.01, dt=0.01)
    for ctrl in (fed, plain):
        reference_path(ctrl, compiled)
    return fed, plain, fed_stack


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("posture_priority", [0, 1])
def test_fed_goal_rows_give_the_copied_answer_bit_for_bit(
        panda: taskqp.Robot, compiled: bool, posture_priority: int) -> None:
    if compiled:
        require_kernels()
    fed, plain, fed_stack = _controllers(panda, compiled, posture_priority)
    q0 = panda.neutral()
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    qa, qb = q0.copy(), q0.copy()
    first = 0
    for k in range(150):
        for ctrl in (fed, plain):
            item = ctrl.tasks[0]
            pose = item.item if isinstance(item, Unfed) else item
            assert isinstance(pose, taskqp.PoseTask)
            pose.set_target(_target(p0, k))
        a, b = fed.step(qa), plain.step(qb)
        np.testing.assert_array_equal(_bits(a), _bits(b))
        assert fed.last_result is not None and plain.last_result is not None
        assert fed.last_result.status == plain.last_result.status
        assert fed.last_result.info == plain.last_result.info
        # the goal objectives (the pose, and the posture at priority 0) wrote their rows
        goal = [t for t in fed.last_terms if isinstance(t, Objective) and t.priority == 0]
        if all(t.feed is not None and t.feed.written is not None for t in goal):
            first = first or k
        qa, qb = panda.integrate(qa, a, 0.01), panda.integrate(qb, b, 0.01)
    assert 0 < first <= 2  # fed from the second cycle on
    assert fed_stack[0]._feed.written is not None  # type: ignore[attr-defined]
    assert float(np.max(np.abs(qa - q0))) > 0.1  # the loop moved


def test_a_fully_fed_layout_calls_no_slot(panda: taskqp.Robot) -> None:
    """_Layout.fill's first test: the goal producers wrote into their slots' offers. The
    slots' fill and accept are then never called (replaced by ones that fail the test)."""
    fed, plain, _ = _controllers(panda, compiled=False)
    q = panda.neutral() + 0.01
    for _ in range(3):
        fed.step(q)
    solver = fed.solver
    assert isinstance(solver, ReferenceSolver)
    lay = solver._layout
    assert lay is not None and lay.expect is not None and lay.tail == 2
    slots = [a for code, a in lay.roles if isinstance(a, ObjectiveSlot)]
    assert len(slots) == 2

    def refuse(_: Term) -> Any:
        raise AssertionError("a slot was asked although its producer wrote its rows")

    saved = ObjectiveSlot.fill, ObjectiveSlot.accept
    try:
        ObjectiveSlot.fill = refuse  # type: ignore[method-assign,assignment]
        ObjectiveSlot.accept = refuse  # type: ignore[method-assign,assignment]
        a = fed.step(q + 0.001)
    finally:
        ObjectiveSlot.fill, ObjectiveSlot.accept = saved  # type: ignore[method-assign]
    for _ in range(3):
        b = plain.step(q + 0.001)
    np.testing.assert_array_equal(_bits(a), _bits(b))
    assert solver._layout is lay  # the same layout: nothing laid out again


def test_the_bounds_after_the_first_test_are_still_checked(panda: taskqp.Robot) -> None:
    fed, _, stack = _controllers(panda, compiled=False)
    q = panda.neutral()
    for _ in range(3):
        fed.step(q)
    solver = fed.solver
    assert isinstance(solver, ReferenceSolver)
    lay = solver._layout
    terms = stack[0].terms(panda, q, 0.0, 0.01) + stack[1].terms(panda, q, 0.0, 0.01)
    bounds = JointBounds("limits", -np.ones(8), np.ones(8))  # of another shape: refit
    assert lay is not None and lay.fill([*terms, bounds]) is None
    assert lay.fill([*terms, terms[0]]) is None  # not bounds at all


def _two_poses(panda: taskqp.Robot, q0: np.ndarray) -> list[taskqp.PoseTask]:
    out = []
    for frame, shift in (("panda_hand", 0.05), ("panda_link5", -0.04)):
        p, quat = panda.frame_pose(q0, frame)
        out.append(taskqp.PoseTask(frame, p + shift, quat, kv=5.0, kw=5.0))
    return out


@pytest.mark.parametrize("compiled", [False, True])
def test_same_shaped_goal_terms_that_swap_places_keep_their_rows(
        panda: taskqp.Robot, compiled: bool) -> None:
    """Each fed pose term's ẋ is a view of its slot's rows; with the two terms swapped,
    filling one slot from the other's term would overwrite the ẋ not yet read. The layout
    sees the move (a term written into another term's slot) and lays the terms out over a
    new buffer: the answer is that of the same terms copied."""
    if compiled:
        require_kernels()
    q0 = panda.neutral() + 0.05
    tasks = _two_poses(panda, q0)
    for task in tasks:
        task.bind(panda)
        task.serve(Use.REFERENCE)
    solver = ReferenceSolver(panda.nv, 0.05)
    if compiled and solver._kernels is None:
        pytest.skip("the compiled kernels are off")
    if not compiled:
        solver._kernels = None
    q = q0
    for k in range(12):
        panda.update(q)
        terms = [t for task in tasks for t in task.terms(panda, q, 0.0, 0.01)]
        if k >= 4 and k % 4 == 0:
            terms.reverse()  # the same producers, the terms in each other's place
        written = [t.feed.written for t in terms]  # type: ignore[union-attr]
        copies = [copied_term(t) for t in terms]
        reference = ReferenceSolver(panda.nv, 0.05)
        reference._kernels = None
        want = reference.solve(copies)
        got = solver.solve(terms)
        if k >= 4 and k % 4 == 0:
            assert all(w is not None for w in written)  # both were fed
        np.testing.assert_allclose(got.qdot, want.qdot, rtol=1e-12, atol=1e-15)
        assert got.status == want.status
        q = panda.integrate(q, got.qdot, 0.01)
    assert float(np.max(np.abs(q - q0))) > 1e-3


def test_a_task_held_by_a_qp_and_a_reference_controller(panda: taskqp.Robot) -> None:
    """Fed by copies: each controller's answer is that of the same stack held alone."""
    q0 = panda.neutral()
    shared = _stack(panda, q0)
    ref = taskqp.Controller(panda, shared, solver="reference")
    qp = taskqp.Controller(panda, shared, solver="qp")
    alone = [taskqp.Controller(panda, _stack(panda, q0), solver=s) for s in ("reference", "qp")]
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    for k in range(12):
        q = q0 + 0.002 * k
        for stack in (shared, alone[0].tasks, alone[1].tasks):
            stack[0].set_target(_target(p0, k))  # type: ignore[attr-defined]
        order = (ref, alone[0], qp, alone[1]) if k % 2 else (qp, alone[1], ref, alone[0])
        got = {id(c): c.step(q) for c in order}
        np.testing.assert_array_equal(_bits(got[id(ref)]), _bits(got[id(alone[0])]))
        np.testing.assert_array_equal(_bits(got[id(qp)]), _bits(got[id(alone[1])]))
    # the lone reference controller's goal and bounds are fed into its own rows
    solver = alone[0].solver
    assert isinstance(solver, ReferenceSolver) and solver._layout is not None
    expect = solver._layout.expect
    assert expect is not None and solver._layout.bounds_offer is expect[2]
    assert [t.feed.written for t in alone[0].last_terms] == expect  # type: ignore[union-attr]


def test_reference_mode_feeds_its_items(panda: taskqp.Robot) -> None:
    q0 = panda.neutral()
    stack = _stack(panda, q0)
    ctrl = taskqp.Controller(panda, stack, solver="reference")
    for _ in range(3):
        ctrl.step(q0)
    assert all(isinstance(item._feed, Feed) for item in stack)  # type: ignore[attr-defined]
    assert stack[0]._feed.written is not None  # type: ignore[attr-defined]


def test_accept_leaves_a_fed_term_to_fill_and_takes_an_unfed_one() -> None:
    n = 4
    J, x = np.arange(12.0).reshape(3, n), np.arange(3.0)
    buf = np.zeros((n + 1, 3)).T
    feeding = ObjectiveSlot(Objective("a", J, x), 0, buf, ignored=Use.QP, feed=True)
    assert feeding.accept(Objective("a", J, x, feed=Feed())) is None
    got = feeding.accept(Objective("a", J, x, 4.0))
    assert got is not None and got[2] == 2.0 and got[0] is J
    fed = Objective("a", J, x, 4.0, feed=Feed())
    assert feeding.fill(fed) and fed.feed is not None
    offer = fed.feed.offer
    assert offer is not None and offer.rows[0].base is buf.base
    np.testing.assert_array_equal(buf[:, :n], 2.0 * J)
    np.testing.assert_array_equal(buf[:, n], 2.0 * x)


# ------------------------------------------------------------ the arena kernel
EPS = float(np.finfo(float).eps)


def _fed_bounds(t: JointBounds) -> JointBounds:
    """``t`` as a joint-limit producer hands it when offered the solver's rows (Feed, step
    2): its values written into the offered [lower; upper], the term's arrays those rows."""
    feed = t.feed
    assert feed is not None
    offer = feed.offer
    if offer is None:
        return t
    LU, lower, upper = offer.rows
    LU[0], LU[1] = t.lower, t.upper
    feed.written = offer
    return dataclasses.replace(t, lower=lower, upper=upper)


def _random_cycle(rng: np.random.Generator, n: int, m: int, case: int, feeds: list[Feed]
                  ) -> list[Term]:
    """Goal objectives (one or two, no secondary term) and joint bounds of kind ``case``
    (none, with velocity limits, without, a zero and an infinite velocity limit), the
    degenerate ones among them (NaN ẋ, a huge J: the numpy path decides)."""
    J = rng.normal(size=(m, n))
    x = rng.normal(size=m) * rng.choice([0.1, 1.0, 30.0])
    bad = case // 4
    if bad == 1:
        x[0] = np.nan
    elif bad == 2:
        J *= 1e6  # tr G beyond MAX_CONDITION λ²: the numpy path
    terms: list[Term] = [Objective("goal", J, x, float(rng.choice([1.0, 0.3])), 0,
                                   feed=feeds[0])]
    if case % 2:
        terms.append(Objective("posture", np.eye(n), rng.normal(size=n), 1e-3, 0,
                               feed=feeds[1]))
    kind = case % 4
    if kind:
        lo, hi = -rng.uniform(0.05, 2.0, n), rng.uniform(0.05, 2.0, n)
        lo[0] = 0.1
        v = None if kind == 2 else rng.uniform(0.2, 3.0, n)
        if v is not None and kind == 3:
            v[1], v[2] = 0.0, np.inf
        terms.append(_fed_bounds(JointBounds("limits", lo, hi, v, 0, feeds[2])))
    return terms


class _Counted:
    """A solver's kernels, the arena kernel's calls counted in ``counter[0]``."""

    def __init__(self, kern: Any, counter: list[int]) -> None:
        self.eq318, self.filled, self._kern, self._counter = (kern.eq318, kern.filled, kern,
                                                              counter)

    def arena(self, *args: Any) -> Any:
        self._counter[0] += 1
        return self._kern.arena(*args)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("n", [3, 7])
def test_the_arena_kernel_gives_the_numpy_answer(n: int) -> None:
    """The kernel reading everything from the solver's arena (no secondary term, the bounds
    written into the arena by their producer) against the numpy path on copies of the same
    terms: q̇ to rounding, the same status and info; and it was the arena kernel."""
    require_kernels()
    rng = np.random.default_rng(n)
    counter = [0]
    statuses: set[str] = set()
    for case in range(12):
        compiled = ReferenceSolver(n, 0.05)
        kern = compiled._kernels
        if kern is None:
            pytest.skip("the compiled kernels are off")

        compiled._kernels = _Counted(kern, counter)  # type: ignore[assignment]
        feeds = [Feed(), Feed(), Feed()]
        m = int(rng.integers(1, n + 3))
        for cycle in range(4):  # a new layout (the offers made), then cycles fed through it
            terms = _random_cycle(rng, n, m, case, feeds)
            plain = ReferenceSolver(n, 0.05)
            plain._kernels = None
            b = plain.solve([copied_term(t) for t in terms])
            a = compiled.solve(terms)
            J = plain._buf[: plain._layout.m, :n] if plain._layout else np.zeros((0, n))
            kappa = float(np.vdot(J, J)) / 0.05**2 + n if np.isfinite(J).all() else 1.0
            assert a.status == b.status
            assert a.info is not None and b.info is not None
            assert a.info.keys() == b.info.keys()
            assert a.info["secondary"] == b.info["secondary"] == 0
            if "scale" in b.info:
                assert a.info["scale"] == pytest.approx(b.info["scale"],
                                                        rel=1e-12 + 4 * kappa * EPS)
            statuses.add(a.status)
            scale = float(np.nanmax(np.abs(b.qdot), initial=0.0))
            np.testing.assert_allclose(a.qdot, b.qdot, rtol=0,
                                       atol=1e-12 + (1e-12 + 4 * kappa * EPS) * scale)
            for t in terms:
                if isinstance(t, JointBounds):
                    assert t.feed is not None and (cycle == 0) is (t.feed.written is None)
    assert counter[0] >= 12 * 2  # the arena kernel answered (after each layout's first cycles)
    assert {"ok", "ok:saturated", "fallback:safe_stop(non-finite law output)"} <= statuses


def test_the_fed_cycle_is_the_short_paths_answer(panda: taskqp.Robot) -> None:
    """ReferenceSolver._solve_fed (every term written into its offer, the arena's λ and 1/v
    current) against the same closed loop with it switched off (the short path's arena
    call): bit for bit, while the damping and the velocity limits change under it."""
    require_kernels()
    fed, other, stack = _controllers(panda, compiled=True)
    other_stack = [item.item for item in other.tasks]  # type: ignore[attr-defined]
    other = taskqp.Controller(panda, other_stack, solver="reference", damping=0.01, dt=0.01)
    solver, plain = fed.solver, other.solver
    assert isinstance(solver, ReferenceSolver) and isinstance(plain, ReferenceSolver)
    fed._replay = None  # (the replay of its cycles would skip _solve_fed: test_cycle_replay)
    plain._solve_fed = lambda terms, lay: None  # type: ignore[method-assign]
    taken = [0]
    inner = solver._solve_fed

    def counted(terms: Any, lay: Any) -> Any:
        got = inner(terms, lay)
        taken[0] += got is not None
        return got

    solver._solve_fed = counted  # type: ignore[method-assign]
    q0 = panda.neutral()
    p0 = panda.frame_pose(q0, "panda_hand")[0]
    qa, qb = q0.copy(), q0.copy()
    for k in range(120):
        for s in (stack, other_stack):
            s[0].set_target(_target(p0, k))  # type: ignore[attr-defined]
            if k == 40:
                s[2]._vmax = s[2]._vmax * 0.5  # type: ignore[attr-defined]  # new limits
        if k == 80:
            solver.damping = plain.damping = 0.05
        a, b = fed.step(qa), other.step(qb)
        np.testing.assert_array_equal(_bits(a), _bits(b))
        assert fed.last_result is not None and other.last_result is not None
        assert fed.last_result.status == other.last_result.status
        assert fed.last_result.info == other.last_result.info
        qa, qb = panda.integrate(qa, a, 0.01), panda.integrate(qb, b, 0.01)
    assert taken[0] >= 110  # all but the first cycles and those after a change


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1.0001])
def test_set_targets_per_cycle_path_refuses_what_the_general_path_refuses(bad: float) -> None:
    """PoseTask.set_target's float test (the per-cycle path of a clean (3,) array): NaN,
    ±inf and a coordinate beyond MAX_EXTENT fail it and the general path raises; the
    extent itself passes; the task keeps a copy, and the feed-forward is cleared."""
    from taskqp.validation import MAX_EXTENT

    task = taskqp.PoseTask("panda_hand", np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    for i in range(3):
        p = np.array([0.1, -0.2, 0.3])
        p[i] = bad * MAX_EXTENT if np.isfinite(bad) else bad
        with pytest.raises(taskqp.InputError, match="position"):
            task.set_target(p)
        np.testing.assert_array_equal(task.position, np.zeros(3))  # unchanged (atomic)
    task.set_target(np.zeros(3), velocity=np.ones(6))
    edge = np.array([MAX_EXTENT, -MAX_EXTENT, 0.5])
    task.set_target(edge)
    assert task.feedforward is None
    edge[2] = 9.0
    np.testing.assert_array_equal(task.position, [MAX_EXTENT, -MAX_EXTENT, 0.5])
