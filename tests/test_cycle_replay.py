"""The replay of fed cycles (taskqp.replay): the full path's answer.

Two controllers on two copies of the same robot and stack, one replaying and one not,
run side by side while every parameter the fed path reads is changed in turn: their q̇,
status, info, errors and terms must agree every cycle — bit for bit in the closed form;
in QP mode the rows the tasks write bit for bit and q̇ within proxsuite's rounding (its
floats depend on where its buffers lie) — and the replaying one must really replay
(most cycles)."""

from __future__ import annotations

import copy
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import taskqp
from taskqp.controller import Controller
from taskqp.limits import JointLimits
from taskqp.replay import MAX_WAIT, CommonCycle, CycleReplay, QPCommonCycle
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.reference import ReferenceSolver
from taskqp.tasks import PoseTask, PostureTask, Task

pytestmark = pytest.mark.skipif(
    ReferenceSolver(2)._kernels is None, reason="the replay needs the compiled kernels")

_Stack = tuple[taskqp.Robot, PoseTask, PostureTask, JointLimits, Controller]


def _near_limits(robot: taskqp.Robot) -> np.ndarray:
    """The ready pose with joints 4 and 6 within 1.5 and 2 cm of a limit (rad): their
    position bounds are not cut by the velocity limits there, so they shape q̇."""
    q = robot.neutral()
    q[3] = robot.upper[3] - 0.015
    q[5] = robot.lower[5] + 0.02
    return q


def _stack(replay: bool, solver: str = "reference") -> _Stack:
    robot = taskqp.load_robot("panda")
    q = _near_limits(robot)
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=10.0, kw=10.0)
    posture = PostureTask(q.copy(), gain=1.0, weight=1e-4)
    limits = JointLimits()
    ctrl = Controller(robot, [pose, posture, limits], solver=solver, damping=0.01, dt=0.01)
    if not replay:
        ctrl._allow_replay = False
        ctrl._replay = None
    return robot, pose, posture, limits, ctrl


@pytest.fixture(params=["one call", "each item"])
def replays(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
            ) -> tuple[list[int], bool]:
    """([cycles replayed] by CycleReplay.run, whether in one call), in both ways: the
    common stack's one compiled call (CommonCycle) and each item's replay (CommonCycle's
    build made to refuse)."""
    if request.param == "each item":
        monkeypatch.setattr(CommonCycle, "build", classmethod(lambda cls, *a: None))
    count = [0]
    inner = CycleReplay.run

    def run(self: CycleReplay, *args: Any) -> Any:
        got = inner(self, *args)
        count[0] += got is not None
        return got

    monkeypatch.setattr(CycleReplay, "run", run)
    return count, request.param == "one call"


#: the info of a QP cycle that two solvers share whatever the rounding of proxsuite's
#: iterations (proxsuite's floats depend on where its buffers lie: two QP objects given
#: the same problem can differ in the last bits, and so take another iteration or not)
_QP_INFO = ("backend", "levels", "levels_solved")


def _same_cycle(a: Controller, b: Controller, qa: np.ndarray, qb: np.ndarray, k: int,
                exact: bool = True) -> None:
    """The same cycle: q̇, status, info, errors and terms, bit for bit (``exact``: the
    closed form), or — the QP, whose back-end's rounding depends on the heap — q̇ within
    1e-6 rad/s (ten times proxsuite's tolerance) and the rows the tasks wrote bit for bit
    (at the same q)."""
    ra, rb = a.last_result, b.last_result
    assert ra is not None and rb is not None
    if exact:
        np.testing.assert_array_equal(qa.view(np.int64), qb.view(np.int64),
                                      err_msg=f"cycle {k}")
        assert ra.info == rb.info, k
    else:
        np.testing.assert_allclose(qa, qb, rtol=0.0, atol=1e-6, err_msg=f"cycle {k}")
        ia, ib = ra.info or {}, rb.info or {}
        assert [ia.get(x) for x in _QP_INFO] == [ib.get(x) for x in _QP_INFO], k
    assert ra.status == rb.status, k
    assert a.errors() == b.errors(), k
    assert [(t.name, type(t).__name__, t.priority) for t in a.last_terms] == \
        [(t.name, type(t).__name__, t.priority) for t in b.last_terms], k
    for ta, tb in zip(a.last_terms, b.last_terms, strict=True):
        for field in ("J", "xdot", "lower", "upper", "velocity"):
            va, vb = getattr(ta, field, None), getattr(tb, field, None)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb, err_msg=f"cycle {k} {ta.name}.{field}")
        if hasattr(ta, "weight"):
            assert ta.weight == tb.weight and type(ta.weight) is type(tb.weight), k


#: the changes made to both stacks in turn, every parameter the fed path reads, and
#: whether the stack replays after it (a hard task, λ = 0, joint limits
#: without position bounds, a position-only task, other levels: not the fed way)
_CHANGES: list[tuple[Callable[[_Stack], Any], bool | tuple[bool, bool]]] = [
    (lambda s: setattr(s[1], "kv", 5.0), True),
    (lambda s: setattr(s[1], "kw", 4.0), True),
    (lambda s: s[1].set_target(s[1].position, np.array([0.0, 1.0, 0.0, 0.0])), True),
    (lambda s: s[1].set_target(s[1].position + 0.01, velocity=np.full(6, 0.01)), True),
    (lambda s: setattr(s[1], "weight", 2.0), False),
    (lambda s: setattr(s[1], "weight", 1.0), True),
    (lambda s: setattr(s[1], "weight", 1), True),  # an int: checked into the float 1.0
    (lambda s: setattr(s[1], "weight", 1.0), True),
    (lambda s: setattr(s[1], "v_max", 0.05), True),
    (lambda s: setattr(s[1], "w_max", 0.1), True),
    (lambda s: (setattr(s[1], "v_max", None), setattr(s[1], "w_max", None)), True),
    (lambda s: s[2].set_target(s[2].target_q + 0.1), True),
    (lambda s: setattr(s[2], "gain", 2.0), True),
    (lambda s: setattr(s[2], "weight", 1e-3), True),
    (lambda s: setattr(s[2], "feedforward", np.full(7, 0.01)), True),
    (lambda s: setattr(s[2], "v_max", 0.5), False),
    (lambda s: (setattr(s[2], "v_max", None), setattr(s[2], "feedforward", None)), True),
    (lambda s: setattr(s[3], "gain", 0.5), True),
    (lambda s: setattr(s[4], "dt", 0.005), True),
    (lambda s: setattr(s[4].solver, "damping", 0.05), True),
    (lambda s: setattr(s[1], "priority", 1), (False, True)),  # (QP: two levels, fed)
    (lambda s: setattr(s[1], "priority", 0), True),
    (lambda s: setattr(s[1], "hard", True), False),
    (lambda s: setattr(s[1], "hard", False), True),
    (lambda s: s[4].reset(), True),
    (lambda s: setattr(s[1], "name", "hand"), True),
    (lambda s: setattr(s[3], "name", "limits"), True),
    (lambda s: setattr(s[2], "name", "rest"), True),
    (lambda s: setattr(s[3], "position", False), False),
    (lambda s: setattr(s[3], "position", True), True),
    (lambda s: setattr(s[2], "priority", 1), (False, True)),
    (lambda s: setattr(s[2], "priority", 0), True),
    (lambda s: s[2].bind(s[0]), True),  # new constant rows
    (lambda s: s[3].bind(s[0]), True),  # new bounds' constants
    (lambda s: setattr(s[4], "tasks", [s[3], s[2], s[1]]), True),  # another order
    (lambda s: setattr(s[4].solver, "damping", 0.0), (False, True)),  # λ = 0: no arena
    (lambda s: setattr(s[4].solver, "damping", 0.01), True),
    (lambda s: s[1].__setattr__("quaternion", None), True),  # position only: its own pass
]
#: cycles between two changes: more than a wait's longest plus MAX_WAIT replays
_SPACING = 2 * MAX_WAIT + 8


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_the_replay_is_the_full_path_while_everything_changes(
        replays: tuple[list[int], bool], solver: str) -> None:
    A, B = _stack(True, solver), _stack(False, solver)
    count = replays[0]
    qa, qb = _near_limits(A[0]), _near_limits(B[0])
    p0 = A[1].position.copy()
    replaying = True
    near = np.inf  # the closest a joint came to a limit (rad)
    for k in range(_SPACING * (len(_CHANGES) + 1)):
        i, at = divmod(k, _SPACING)
        if at == 0 and 0 < i <= len(_CHANGES):
            change, after = _CHANGES[i - 1]
            if isinstance(after, tuple):  # (reference, qp)
                after = after[solver == "qp"]
            replay = A[4]._replay
            # each change is made while the replay runs, so that it is the replay that
            # finds it (when the stack replayed before it)
            assert replay is not None and replay.armed is replaying, i
            for s in (A, B):
                change(s)
            replaying = after
        for s in (A, B):
            s[1].set_target(p0 + 0.05 * np.array([0.0, np.sin(0.02 * k), np.cos(0.02 * k) - 1]))
        da, db = A[4].step(qa, 0.01 * k), B[4].step(qb, 0.01 * k)
        _same_cycle(A[4], B[4], da, db, k, exact=solver == "reference")
        qa, qb = A[0].integrate(qa, da, 0.01), B[0].integrate(qb, db, 0.01)
        if solver == "qp":  # (the same q for both: the rows they write must be the same)
            qb = qa.copy()
        near = min(near, float(np.min(np.minimum(qa - A[0].lower, A[0].upper - qa))))
        if k == _SPACING * 30 + 20:  # a jump in q (a restart elsewhere)
            qa, qb = qa + 0.05, qb + 0.05
    assert count[0] > 0.6 * k, count[0]  # it did replay, most of the time
    assert near < 0.01  # (the position bounds were in play)


@pytest.mark.parametrize("solver", ["reference", "qp"])
def test_a_steady_loop_replays_every_cycle_after_the_first_ones(
        replays: tuple[list[int], bool], solver: str) -> None:
    robot, pose, _, _, ctrl = _stack(True, solver)
    count, one_call = replays
    q = robot.neutral()
    p0 = pose.position.copy()
    for k in range(300):
        pose.set_target(p0 + 0.05 * np.array([0.0, np.sin(0.02 * k), 0.0]))
        q = robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
    assert count[0] >= 294, count[0]  # (the first cycles make the offers and the note)
    assert ctrl.last_status == "ok"
    assert ctrl._replay is not None
    assert (ctrl._replay._common is not None) is one_call


def test_a_parameter_changed_every_cycle_costs_few_attempts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """After a change found by a replay, the next notes wait 2, 4, ... MAX_WAIT cycles:
    a gain changed every cycle makes about one attempt per MAX_WAIT cycles, and gives the
    full path's q̇."""
    attempts = [0]
    inner = CycleReplay.run

    def run(self: CycleReplay, *args: Any) -> Any:
        attempts[0] += 1
        return inner(self, *args)

    monkeypatch.setattr(CycleReplay, "run", run)
    A, B = _stack(True), _stack(False)
    qa = qb = A[0].neutral()
    for k in range(20 * MAX_WAIT):
        A[1].kv = B[1].kv = 10.0 + 1e-3 * k
        da, db = A[4].step(qa, 0.01 * k), B[4].step(qb, 0.01 * k)
        np.testing.assert_array_equal(da, db)
        qa, qb = A[0].integrate(qa, da, 0.01), B[0].integrate(qb, db, 0.01)
    assert 10 <= attempts[0] <= 20 + 6, attempts[0]


def test_a_stack_with_a_task_of_its_own_does_not_replay() -> None:
    robot = taskqp.load_robot("panda")
    q = robot.neutral()

    class Mine(Task):
        def error(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
            return np.zeros(1)

        def jacobian(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
            return np.ones((1, robot.nv))

    mine = Controller(robot, [PostureTask(q.copy()), Mine(), JointLimits()])
    assert mine._replay is None
    ref = Controller(robot, [PostureTask(q.copy()), JointLimits()])
    full = Controller(robot, [PostureTask(q.copy()), JointLimits()])
    full._replay = None
    assert ref._replay is not None
    qa = q + 0.3
    for k in range(20):  # (no pose task: the one call still serves)
        da, db = ref.step(qa, 0.01 * k), full.step(qa, 0.01 * k)
        np.testing.assert_array_equal(da, db)
        qa = robot.integrate(qa, da, 0.01)
    assert ref._replay._common is not None
    ref.tasks = [*ref.tasks, Mine()]  # a new stack: its own (no) replay
    ref.step(q)
    assert ref._replay is None


def test_a_qp_stack_replays_its_fed_cycles() -> None:
    """A posture and joint limits alone (one level) and a pose above a posture (two
    levels: the cascade) replay in QP mode, with the full path's answer."""
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p, quat = robot.frame_pose(q, "panda_hand")
    for stack in ([PostureTask(q + 0.3), JointLimits()],
                  [PoseTask("panda_hand", p + 0.05, quat), PostureTask(q, priority=1),
                   JointLimits()]):
        rep = Controller(robot, stack, solver="qp")
        full = Controller(robot, [copy.deepcopy(x) for x in stack], solver="qp")
        full._replay = None
        assert rep._replay is not None
        replayed = [0]
        inner = rep._replay.run

        def run(*args: Any, inner: Any = inner, replayed: list[int] = replayed) -> Any:
            got = inner(*args)
            replayed[0] += got is not None
            return got

        rep._replay.run = run  # type: ignore[method-assign]
        qa = q.copy()
        for k in range(200):
            da, db = rep.step(qa, 0.01 * k), full.step(qa, 0.01 * k)
            np.testing.assert_allclose(da, db, rtol=0.0, atol=1e-6)
            assert rep.last_status == full.last_status
            qa = robot.integrate(qa, da, 0.01)
        assert replayed[0] > 150, replayed[0]


def test_a_qp_one_call_the_shortcut_declines_goes_to_the_back_end(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """QP mode's one call (QPCommonCycle) when no shortcut answers: the rows written, the
    solver's solve decides (proxsuite) — the full path's answer; a new damping's rows are
    written first, as the one-level path writes them."""
    outcomes: list[str] = []
    inner = QPCommonCycle.run

    def run(self: QPCommonCycle, *args: Any) -> Any:
        got = inner(self, *args)
        outcomes.append("declined" if got is False else "back-end" if got is None else "ok")
        return got

    monkeypatch.setattr(QPCommonCycle, "run", run)
    A, B = _stack(True, "qp"), _stack(False, "qp")
    solves = [0]
    qp_call = A[4].solver._qp  # type: ignore[attr-defined]

    def counted(*args: Any) -> Any:
        solves[0] += 1
        return qp_call(*args)

    A[4].solver._qp = counted  # type: ignore[attr-defined]
    q = _near_limits(A[0])
    p0 = A[1].position.copy()
    for k in range(1500):
        if k == 700:
            for s in (A, B):
                s[4].solver.damping = 0.2  # type: ignore[attr-defined]
        for s in (A, B):  # a fast circle: the joint limits bind and let go
            s[1].set_target(p0 + 0.3 * np.array([0.0, np.sin(0.2 * k), np.cos(0.2 * k) - 1]))
        da, db = A[4].step(q, 0.01 * k), B[4].step(q, 0.01 * k)
        _same_cycle(A[4], B[4], da, db, k, exact=False)
        q = A[0].integrate(q, da, 0.01)
    assert outcomes.count("ok") > 1400, outcomes.count("ok")
    assert outcomes.count("back-end") > 0 and solves[0] > 0
    assert "declined" not in outcomes  # (the new damping's rows: written by the one call)


def test_another_thread_takes_the_full_path() -> None:
    """The offers are a thread's: a cycle stepped in another thread is not replayed, and
    gives the full path's q̇."""
    A, B = _stack(True), _stack(False)
    qa = A[0].neutral()
    for k in range(10):
        da, db = A[4].step(qa, 0.01 * k), B[4].step(qa, 0.01 * k)
        np.testing.assert_array_equal(da, db)
        qa = A[0].integrate(qa, da, 0.01)
    assert A[4]._replay is not None and A[4]._replay.armed
    got: dict[str, np.ndarray] = {}
    worker = threading.Thread(target=lambda: got.update(a=A[4].step(qa, 0.2),
                                                       b=B[4].step(qa, 0.2)))
    worker.start()
    worker.join()
    np.testing.assert_array_equal(got["a"], got["b"])
    assert not A[4]._replay.armed


#: the public attributes of each replaying class that its replay reads afresh every cycle
#: or that no cycle reads (bind-time settings, reporting); every other public attribute
#: must be in its ``replay_state``. A new attribute fails here until it is placed.
_NOT_IN_STATE = {
    PoseTask: {"position", "quaternion", "feedforward",  # afresh
               "frame", "gain", "goal", "tolerance"},  # bind-time, unused by the pass, reports
    PostureTask: {"target_q", "gain", "feedforward",  # afresh
                  "goal", "tolerance", "last_error"},  # reports
    JointLimits: {"gain",  # afresh
                  "margin", "velocity", "velocity_scale"},  # bind-time
    ReferenceSolver: {"nv"},
    QPSolver: {"damping",  # afresh (the cascade's d: its rows written when it changed)
               "nv", "eps_abs", "max_iter", "regularization", "rank_tol", "mu_in",  # init
               "replans", "cycles"},  # counts
}


@pytest.mark.parametrize("cls", list(_NOT_IN_STATE), ids=lambda c: c.__name__)
def test_every_public_attribute_is_placed(cls: type) -> None:
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p, quat = robot.frame_pose(q, "panda_hand")
    ctrl = Controller(robot, [PoseTask("panda_hand", p, quat), PostureTask(q.copy()),
                              JointLimits()], solver="qp" if cls is QPSolver else "reference")
    ctrl.step(q)
    obj = ctrl.solver if cls in (ReferenceSolver, QPSolver) else next(
        x for x in ctrl.tasks if type(x) is cls)
    # (a parameter checked on assignment, taskqp.validation.Checked, is a property of
    # the class kept under its private name: public by its property)
    checked = {k for k in dir(cls) if isinstance(getattr(cls, k), property)
               and "_" + k in vars(obj)}
    public = {k for k in vars(obj) if not k.startswith("_")} | checked
    state = {name.split(".")[0] for name in cls.replay_state}  # type: ignore[attr-defined]
    state = {s[1:] if s[1:] in checked else s for s in state}
    assert public - state == _NOT_IN_STATE[cls], public - state



# ------------------------------------------------- a stack with obstacle avoidance (QP)
_AvoidStack = tuple[taskqp.Robot, PoseTask, Any, Any, Controller]


def _avoid_stack(replay: bool) -> _AvoidStack:
    """The bench's real-avoidance stack: pose, posture, joint limits and the hard floor of
    ObstacleAvoidance on a sphere the hand's circle comes near (QP mode)."""
    from taskqp.geometry.obstacles import Sphere
    from taskqp.tasks.avoidance import ObstacleAvoidance

    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=10.0, kw=10.0)
    sphere = Sphere(p0 + np.array([0.0, 0.25, -0.1]), 0.08)
    avoid = ObstacleAvoidance([sphere], 0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5,
                              capacity=12)
    ctrl = Controller(robot, [pose, PostureTask(q.copy(), gain=1.0, weight=1e-4),
                              JointLimits(), avoid], solver="qp", damping=0.01, dt=0.01)
    if not replay:
        ctrl._allow_replay = False
        ctrl._replay = None
    return robot, pose, avoid, sphere, ctrl


#: changes to both avoidance stacks in turn: what the held floor is made for (its key),
#: the obstacle's pose (moved, then at rest), an age watch (never replayed), the pose
#: task's gains, the solver's damping and the cycle's dt
_AVOID_CHANGES: list[Callable[[_AvoidStack], Any]] = [
    lambda s: setattr(s[2], "xi", 0.4),
    lambda s: setattr(s[2], "rho_s", 0.06),
    lambda s: s[3].set_pose(s[3].position + np.array([0.0, -0.01, 0.0])),
    lambda s: setattr(s[2], "capacity", 14),
    lambda s: setattr(s[2], "max_age", 10.0),
    lambda s: setattr(s[2], "max_age", None),
    lambda s: setattr(s[2], "obstacle_velocity", False),
    lambda s: setattr(s[2], "obstacle_velocity", True),
    lambda s: setattr(s[1], "kv", 5.0),
    lambda s: setattr(s[4].solver, "damping", 0.05),
    lambda s: setattr(s[4], "dt", 0.005),
    lambda s: setattr(s[2], "priority", 1),
    lambda s: setattr(s[2], "priority", 0),
]


def test_a_stack_with_obstacle_avoidance_replays_its_held_floor() -> None:
    """With ObstacleAvoidance's hard floor (held: ObstacleAvoidance._held_cycle) the QP
    stack replays: the same cycle as the full path — q̇ within proxsuite's rounding, the
    damper's rows and bounds bit for bit at the same q, status, errors — while what the
    held floor is made for, the obstacle, the solver and the clock change in turn; it
    replays most cycles, and never while an age watch is set."""
    A, B = _avoid_stack(True), _avoid_stack(False)
    assert A[4]._replay is not None
    replayed = [0]
    inner = A[4]._replay.run

    def run(*args: Any) -> Any:
        got = inner(*args)
        replayed[0] += got is not None
        return got

    A[4]._replay.run = run  # type: ignore[method-assign]
    q = A[0].neutral()
    p0 = A[1].position.copy()
    spacing = MAX_WAIT + 40
    active = 0
    for k in range(spacing * (len(_AVOID_CHANGES) + 1)):
        i, at = divmod(k, spacing)
        if at == 0 and 0 < i <= len(_AVOID_CHANGES):
            for s in (A, B):
                _AVOID_CHANGES[i - 1](s)
        watched = A[2].max_age is not None
        for s in (A, B):
            s[1].set_target(p0 + 0.15 * np.array([0.0, np.sin(0.02 * k), np.cos(0.02 * k) - 1]))
        before = replayed[0]
        da, db = A[4].step(q, 0.01 * k), B[4].step(q.copy(), 0.01 * k)
        _same_cycle(A[4], B[4], da, db, k, exact=False)
        for ta, tb in zip(A[4].last_terms, B[4].last_terms, strict=True):
            if ta.name == A[2]._damper_name:
                np.testing.assert_array_equal(ta.C, tb.C, err_msg=f"cycle {k}")
                active += ta.C.shape[0] > 0
        if watched:
            assert replayed[0] == before, k  # (the watch runs in terms(): the full way)
        q = A[0].integrate(q, da, 0.01)
    assert active > 0.8 * k, active  # (the floor's rows were in play)
    assert replayed[0] > 0.5 * k, replayed[0]
    assert A[4].last_status == B[4].last_status


def test_a_subclass_of_obstacle_avoidance_with_its_own_terms_does_not_replay() -> None:
    """A subclass that overrides terms() keeps the full path every cycle."""
    from taskqp.tasks.avoidance import ObstacleAvoidance

    robot, pose, _, sphere, _ = _avoid_stack(False)
    calls = [0]

    class Mine(ObstacleAvoidance):
        def terms(self, *args: Any) -> Any:
            calls[0] += 1
            return super().terms(*args)

    mine = Mine([sphere], 0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5, capacity=12)
    q = robot.neutral()
    ctrl = Controller(robot, [pose, PostureTask(q.copy(), weight=1e-4), JointLimits(), mine],
                      solver="qp", damping=0.01, dt=0.01)
    for k in range(100):
        q = robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
    assert calls[0] == 100
    assert ctrl._replay is None or not ctrl._replay.armed


def test_a_replay_declined_after_the_held_floor_ran_runs_it_once() -> None:
    """A replay declined after ObstacleAvoidance's held floor replayed (one more replay
    that declines every 5th cycle, last) goes the full way, which asks the floor again: it
    gives the same term, computed once — the full path's rows and bounds bit for bit."""
    A, B = _avoid_stack(True), _avoid_stack(False)
    replay = A[4]._replay
    assert replay is not None
    seen = [0]

    def late(*args: Any) -> bool:
        seen[0] += 1
        return seen[0] % 5 != 0

    replay._replays = (*replay._replays, late)
    q = A[0].neutral()
    p0 = A[1].position.copy()
    margins = 0
    for k in range(300):
        for s in (A, B):
            s[1].set_target(p0 + 0.15 * np.array([0.0, np.sin(0.02 * k), np.cos(0.02 * k) - 1]))
        da, db = A[4].step(q, 0.01 * k), B[4].step(q.copy(), 0.01 * k)
        _same_cycle(A[4], B[4], da, db, k, exact=False)
        for ta, tb in zip(A[4].last_terms, B[4].last_terms, strict=True):
            if ta.name == A[2]._damper_name:
                np.testing.assert_array_equal(ta.C, tb.C, err_msg=f"cycle {k}")
        margins += A[2]._margin.last_max > 0.0
        q = A[0].integrate(q, da, 0.01)
    assert seen[0] // 5 > 20, seen[0]
    assert margins > 20, margins


def test_a_step_again_at_the_same_time_sees_an_obstacle_moved_since() -> None:
    """A held floor asked again at the same t and q gives its last term only when nothing
    else changed: an obstacle moved between two steps at the same t and q makes its rows
    anew (the bounds of the moved distances), in either controller."""
    for replay in (True, False):
        robot, _, avoid, sphere, ctrl = _avoid_stack(replay)
        q = robot.neutral()
        for k in range(60):
            q = robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
        t = 0.6
        ctrl.step(q, t)
        first = [t_.lower.copy() for t_ in ctrl.last_terms if t_.name == avoid._damper_name]
        ctrl.step(q, t)  # nothing changed: the same rows
        again = [t_.lower.copy() for t_ in ctrl.last_terms if t_.name == avoid._damper_name]
        np.testing.assert_array_equal(first[0], again[0])
        sphere.set_pose(sphere.position + np.array([0.0, -0.02, 0.0]))
        ctrl.step(q, t)
        moved = [t_.lower.copy() for t_ in ctrl.last_terms if t_.name == avoid._damper_name]
        assert first[0].shape == moved[0].shape and not np.array_equal(first[0], moved[0])
