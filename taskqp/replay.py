"""Replay of a control cycle that went through the Feed protocol from end to end.

A cycle on the common stack — a 6-D pose task, a posture, joint limits — takes the
shortest way the Feed protocol (:class:`~taskqp.terms.Feed`) allows: every task writes
its rows straight into the solver's buffers (the reference solver's float arena, the QP
plan's rows), and the solver answers from them (the arena in one compiled call; the QP's
one-level shortcut kernel, or proxsuite). What a cycle still spends is mostly the checks
that choose that way — the same few dozen attribute reads and comparisons, made again
every cycle by every task and by the solver (and, in QP mode, the plan's fill, which
compares every term's written offer with the one it expects).

:class:`CycleReplay` makes those checks once. After a cycle in which every item and the
solver took their fed path (each says so: ``replayable()``), it notes what decided it —
the objects named by each one's ``replay_state`` — and from then on, while none of them
has changed (compared by ``==`` with identity first: a float set to an equal value
counts as the same, an array or an offer only as the same object) and the cycle runs in
the thread of that cycle, runs only each one's ``replay()``: the fed path's own writes
(pinocchio's frame pose and Jacobian, the compiled passes into the arena, the terms and
errors the task reports) and the solver's answer from the rows (the reference solver's
arena call; the QP solver's solve of its plan without the fill). The per-cycle inputs —
``q``, ``t``, ``dt``, the targets set by ``set_target``, the gains and feed-forwards of the
posture and the limits — are read afresh every cycle, as the full path reads them. On
the common stack itself (at most one of each of the three, in any order, nq = nv)
:class:`CommonCycle` makes those writes and the arena's answer one compiled call
(:mod:`taskqp.replay_kernels`).

The answer is the full path's: the same kernels on the same inputs, the same terms,
errors and status, bit for bit (the tests run both side by side while changing every
parameter; in QP mode proxsuite's own rounding depends on where its buffers lie, so two
solvers agree to its tolerance whenever it iterates). Anything else — a changed
parameter, another thread, a task that cannot replay, an arena answer other than the
plain or saturated q̇ — runs the cycle the full way (for the last, the rows already
written: the solver's ``solve`` decides). After a
replay that found a change, and after a cycle that did not take the fed path, the next
attempt to note the state again waits a few cycles, doubling up to :data:`MAX_WAIT`, so
that a stack whose parameters change every cycle, or whose items do not feed (a hard
pose task), pays little for the attempts (a change after :data:`MAX_WAIT`
replays starts the wait afresh). Items opt in with the three members of :class:`Replayable`
(``replay_state``, ``replayable()``, ``replay(robot, q, t, dt)``; the solver's
``replay(terms)`` takes the cycle's terms, which the QP solver's padded slots read for
their row keys); an item without them (a user's task) keeps the whole
stack on the full path. :class:`~taskqp.tasks.avoidance.ObstacleAvoidance` has them for
its held floor (QP mode, hard: the damper's rows of a steady cycle written into the
plan's offer in one kernel call), and
:class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance` for its held floor of
fixed rows, so a stack with either replays too, each item's way; the plan's padded
constraint slots then copy nothing (:attr:`~taskqp.solvers.qp_plan.RowsSlot.fed_last`):
their fill only takes the terms' row keys (a fixed row's key changes as its pair comes
within reach or leaves it), in the QP solver's ``replay(terms)``. A held floor asked
again in the same cycle (a replay declined after it ran: the full way asks every task)
gives its term again, computed once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from operator import attrgetter, call
from threading import get_ident
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from taskqp import replay_kernels
from taskqp.limits.joint_limits import JointLimits
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.reference import ReferenceSolver
from taskqp.solvers.reference_kernels import HEAD
from taskqp.tasks.pose import PoseTask
from taskqp.tasks.posture import PostureTask

if TYPE_CHECKING:
    from taskqp.model.robot import Robot
    from taskqp.solvers.qp_plan import Plan
    from taskqp.terms import SolveResult, Term

__all__ = ["MAX_WAIT", "CommonCycle", "CycleReplay", "QPCommonCycle", "Replayable",
           "prepare", "replayable_stack"]

#: the most cycles a replay that found a change waits before noting the state again
MAX_WAIT = 64


@runtime_checkable
class Replayable(Protocol):
    """What a stack item (or the solver) offers :class:`CycleReplay`."""

    #: attribute names (dotted: attributes of attributes) whose values decide the fed path
    replay_state: tuple[str, ...]

    def replayable(self) -> bool:
        """Whether the last cycle took the path ``replay`` repeats (an item's
        ``replay(robot, q, t, dt) -> bool`` writes its fed rows again, False: it cannot;
        the solver's ``replay(terms)`` answers from them, None: its ``solve`` decides)."""
        ...


def prepare(items: Sequence[Any], solver: Any) -> None:
    """Make the common stack's compiled cycle (:mod:`taskqp.replay_kernels`) now, so that
    no cycle compiles: a controller calls it when it is built. The closed form's is made
    for every stack (a stack changed later may be the common one); the QP's only for a
    common stack (its first compile takes seconds), which a stack changed later into one
    does without (each item's replay serves it)."""
    if isinstance(solver, ReferenceSolver):
        replay_kernels.kernels()
    elif isinstance(solver, QPSolver) and _common_items(items) is not None:
        replay_kernels.qp_cycle_kernels()


def _common_items(items: Sequence[Any]
                  ) -> tuple[PoseTask | None, PostureTask | None, JointLimits | None] | None:
    """The pose task, posture and joint limits of a common stack (at most one of each,
    none of another class, subclasses neither), or None."""
    found: dict[type, Any] = {}
    for item in items:
        kind = type(item)
        if kind not in (PoseTask, PostureTask, JointLimits) or kind in found:
            return None
        found[kind] = item
    return found.get(PoseTask), found.get(PostureTask), found.get(JointLimits)


def replayable_stack(items: Sequence[Any], solver: Any) -> bool:
    """Whether every item and the solver have the replay members (their classes may say
    ``replay_state = ()``: never)."""
    return all(isinstance(x, Replayable) and x.replay_state for x in (*items, solver))


def _offered(item: Any) -> tuple[np.ndarray, ...]:
    """The rows of the offer an item's last cycle wrote (its feed's: it fed)."""
    rows: tuple[np.ndarray, ...] = item._feed.offer.rows
    return rows


class CycleReplay:
    """The replay of one controller's cycle (module docstring): :meth:`arm` after a full
    cycle, :meth:`run` for the next ones. (No ``__slots__``: a profile times :meth:`run`
    by a wrapper set on the instance, :class:`~taskqp.sim.profile.CycleProfile`.)"""

    def __init__(self, items: Sequence[Any], solver: Any, robot: Robot) -> None:
        self._robot = robot
        self._common: CommonCycle | None = None  # the one-call cycle (arm), if it fits
        self._items = (*items, solver)
        self._getters = tuple(attrgetter(*x.replay_state) for x in self._items)
        self._replays: tuple[Callable[[Robot, np.ndarray, float, float], bool], ...] = tuple(
            item.replay for item in items)
        self._solver = solver
        self._snapshot: list[Any] = []
        #: whether the next :meth:`run` may replay (read by the controller every cycle)
        self.armed = False
        self._thread = 0
        self._wait = 1  # cycles to wait before noting again after a change
        self._waited = 0
        self._runs = 0  # replays since the state was noted
        self._terms: list[Term] = []  # the fed terms (the same objects every such cycle)

    def disarm(self) -> None:
        """The next cycles run the full way until :meth:`arm` notes the state again."""
        self.armed = False

    def arm(self, terms: list[Term]) -> None:
        """After a full cycle of ``terms``: note the state when every item and the solver
        took their fed path (and the wait after a change is over)."""
        if self._waited < self._wait:
            self._waited += 1
            return
        for x in self._items:
            if not x.replayable():
                self._back_off()  # (a stack whose items do not feed: rare attempts)
                return
        try:
            self._snapshot = list(map(call, self._getters, self._items))
        except AttributeError:  # (an item's feed gone: it is not fed)
            self._back_off()
            return
        self._terms = list(terms)
        self._thread = get_ident()
        self.armed = True
        self._runs = 0
        self._common = CommonCycle.build(self._items[:-1], self._solver, self._robot)

    def _back_off(self) -> None:
        """Wait twice as long (up to :data:`MAX_WAIT` cycles) before the next note."""
        self._waited = 0
        self._wait = min(2 * self._wait, MAX_WAIT)

    def run(self, robot: Robot, q: np.ndarray, t: float, dt: float
            ) -> tuple[list[Term], SolveResult | None] | None:
        """The cycle's terms and the solver's answer (None: :meth:`solve` of the terms is
        the answer, the rows written), or None with nothing answered: the full way."""
        try:
            same = (list(map(call, self._getters, self._items)) == self._snapshot
                    and get_ident() == self._thread)
        except (ValueError, AttributeError):  # (an array replaced: == has no single truth)
            same = False
        if not same:  # a change: wait longer before noting again, unless it came late
            self.armed = False
            if self._runs >= MAX_WAIT:
                self._wait = 1
            self._back_off()
            return None
        self._runs += 1
        common = self._common
        if common is not None:
            answer = common.run(robot, q, dt)
            if answer is not False:
                return self._terms.copy(), answer  # type: ignore[return-value]
            self._common = None  # (what it cannot take: the items' replays from now on)
        for replay in self._replays:
            if not replay(robot, q, t, dt):
                self.armed = False
                return None
        return self._terms.copy(), self._solver.replay(self._terms)


class CommonCycle:
    """The replayed cycle of the common stack in one compiled call
    (:mod:`taskqp.replay_kernels`): at most one 6-D :class:`~taskqp.tasks.pose.PoseTask`,
    one :class:`~taskqp.tasks.posture.PostureTask` and one
    :class:`~taskqp.limits.joint_limits.JointLimits`, in any order, under the
    :class:`~taskqp.solvers.reference.ReferenceSolver` (this class) or the
    :class:`~taskqp.solvers.qp.QPSolver` on its one-level path (:class:`QPCommonCycle`),
    on a robot with nq = nv. Made by :meth:`build` when the items' fed rows are where the
    kernel finds them (columns of the arena's buffer, the arena's bound rows); :meth:`run`
    is the items' replays and the solver's in one call, the same floats."""

    __slots__ = ("_W", "_cols", "_cycle", "_limits", "_n", "_none", "_packed", "_pose",
                 "_posture", "_root")

    def __init__(self, cycle: Any, W: np.ndarray, cols: np.ndarray, pose: PoseTask | None,
                 posture: PostureTask | None, limits: JointLimits | None, n: int) -> None:
        self._cycle, self._W, self._cols, self._n = cycle, W, cols, n
        self._pose, self._posture, self._limits = pose, posture, limits
        self._none = np.zeros(0)
        self._root = self._none if posture is None else posture.replay_root
        self._packed = np.zeros((4, 0)) if limits is None else limits.replay_packed

    @classmethod
    def build(cls, items: Sequence[Any], solver: Any, robot: Robot) -> CommonCycle | None:
        """The one-call cycle of ``items`` (their last cycle fed), or None when they are
        not the common stack or their rows are not where the kernel reads them."""
        found = _common_items(items) if robot.nq == robot.nv else None
        if found is None:
            return None
        if isinstance(solver, QPSolver):
            return QPCommonCycle.build_qp(found, solver, robot)
        kern = replay_kernels.kernels()
        if kern is None or not isinstance(solver, ReferenceSolver):
            return None
        pose, posture, limits = found
        W, n = solver.arena, robot.nv
        rows = int(W[1]) + n  # the buffer Bᵀ: (n + 1) × rows after the header and bounds
        start = HEAD + 3 * n
        base = W.ctypes.data

        def column(view: np.ndarray, length: int) -> int:
            """s of a row view Bᵀ[n, s : s + length] of the arena's buffer (−1: not one)."""
            s = (view.ctypes.data - base) // 8 - start - n * rows
            fits = (view.shape == (length,) and view.strides == (8,) and s >= 0
                    and s + length <= rows)
            return s if fits else -1

        cols = np.full(3, -1, dtype=np.int64)
        if pose is not None:
            A, b = _offered(pose)
            cols[0] = s = column(b, 6)
            if s < 0 or A.shape != (6, n) or A.strides != (8, 8 * rows) \
                    or A.ctypes.data != base + 8 * (start + s):
                return None
        if posture is not None:
            cols[1] = column(_offered(posture)[1], n)
            if cols[1] < 0 or posture.replay_root.shape != (n,):
                return None
        if limits is not None:
            LU = _offered(limits)[0]
            if (LU.shape != (2, n) or LU.strides != (8 * n, 8) or LU.ctypes.data != base
                    + 8 * HEAD or limits.replay_packed.shape != (4, n)):
                return None
            cols[2] = 1
        return cls(kern.cycle, W, cols, pose, posture, limits, n)

    def _inputs(self, robot: Robot, dt: float) -> tuple[Any, ...] | None:
        """The kernel's per-cycle arguments from the items: (xq, J, pd, par, tq, ff, gain,
        klim, out, e, xdot), the outputs' arrays new (empty ones for an absent task), or
        None: arrays the kernel does not take."""
        none, n = self._none, self._n
        pose, posture = self._pose, self._posture
        xq = par = out = none
        J = self._packed[:0]  # (no pose: a (0, m) array for the kernel's 2-D argument)
        pd = tq = ff = e = xdot = none
        gain = klim = 1.0
        if pose is not None:
            got = pose.replay_inputs(robot)
            if got is None:
                return None
            xq, J, par = got
            pd = pose._position
            if pd.__class__ is not np.ndarray or pd.shape != (3,):
                return None
            out = np.empty(13)
        if posture is not None:
            tq, gain, given = posture._target_q, posture._gain, posture._feedforward
            shape = self._root.shape
            if tq.__class__ is not np.ndarray or tq.shape != shape or not (
                    given is None or (given.__class__ is np.ndarray and given.shape == shape)):
                return None
            e = np.empty(n)
            if given is not None:
                ff = given
            xdot = np.empty(n) if (gain != 1.0 or given is not None) else none
        if self._limits is not None:
            klim = self._limits._gain / dt
        return xq, J, pd, par, tq, ff, gain, klim, out, e, xdot

    def _kept(self, out: np.ndarray, J: np.ndarray, e: np.ndarray, xdot: np.ndarray) -> None:
        """The items' outputs of a cycle the kernel ran."""
        if self._pose is not None:
            self._pose.replayed(out, J)
        if self._posture is not None:
            self._posture.replayed(e, e if xdot is self._none else xdot)

    def run(self, robot: Robot, q: np.ndarray, dt: float) -> SolveResult | bool | None:
        """The cycle (the rows written, the items' outputs kept) and the solver's answer
        (None: :meth:`~taskqp.solvers.reference.ReferenceSolver.solve` decides), or False:
        arrays the kernel does not take (nothing kept; the full way)."""
        got = self._inputs(robot, dt)
        if got is None:
            return False
        xq, J, pd, par, tq, ff, gain, klim, out, e, xdot = got
        qd = np.empty(self._n)
        try:
            code, scale = self._cycle(self._W, self._cols, q, xq, J, pd, par,
                                      tq, ff, gain, self._root, self._packed, klim, out, e,
                                      xdot, qd)
        except TypeError:  # arrays or numbers the kernel has no signature for
            return False
        self._kept(out, J, e, xdot)
        return ReferenceSolver.arena_answer(code, scale, qd)


class QPCommonCycle(CommonCycle):
    """:class:`CommonCycle` under the :class:`~taskqp.solvers.qp.QPSolver`: the items'
    writes into the one-level plan's rows and the plan's shortcuts in one compiled call
    (:func:`taskqp.replay_kernels._qp_cycle`), the answer booked as the one-level path
    books it (:meth:`~taskqp.solvers.qp_cascade.Cascade.single_answer`). ``_W`` is the
    plan's float arena, ``_cols`` the first rows of the pose's and the posture's rows and
    the first column of the bounds (−1: no such task)."""

    __slots__ = ("_plan", "_solver")
    _plan: Plan
    _solver: QPSolver

    @classmethod
    def build_qp(cls, found: tuple[PoseTask | None, PostureTask | None, JointLimits | None],
                 solver: QPSolver, robot: Robot) -> QPCommonCycle | None:
        """The one-call cycle of a common stack under ``solver`` (the plan's one level),
        or None (the kernel not made when the controller was built, rows elsewhere)."""
        kern = replay_kernels.qp_cycle_kernels(make=False)  # (never compiled in a cycle)
        plan = solver.plan
        if kern is None or plan is None or not plan.single:
            return None
        pose, posture, limits = found
        n = robot.nv
        f, Jxd, lu = plan.arena, plan.Jxd, plan.lu
        mo, m = Jxd.shape[0], lu.shape[1]
        step = 8 * (n + 1)  # bytes from a row of [A | b] to the next
        if (Jxd.shape[1] != n + 1 or Jxd.ctypes.data != f.ctypes.data + 8
                or lu.ctypes.data != f.ctypes.data + 8 * (1 + mo * (n + 1) + (n + 1) ** 2 + m * n)
                or lu.strides != (8 * m, 8)):
            return None  # (not the arena layout qp_kernels.single_shortcut reads)

        def row(at: int, length: int) -> int:
            """The first row of ``length`` rows of [A | b] whose A starts at byte ``at``."""
            r, rest = divmod(at - Jxd.ctypes.data, step)
            return r if rest == 0 and r >= 0 and r + length <= mo else -1

        rows = np.full(3, -1, dtype=np.int64)
        if pose is not None:
            A, b = _offered(pose)
            rows[0] = r = row(A.ctypes.data, 6)
            if (r < 0 or A.shape != (6, n) or A.strides != (step, 8) or b.shape != (6,)
                    or b.strides != (step,) or b.ctypes.data != A.ctypes.data + 8 * n):
                return None
        if posture is not None:
            b = _offered(posture)[1]
            rows[1] = r = row(b.ctypes.data - 8 * n, n)
            if (r < 0 or b.shape != (n,) or b.strides != (step,)
                    or posture.replay_root.shape != (n,)):
                return None
        if limits is not None:
            LU = _offered(limits)[0]
            c, rest = divmod(LU.ctypes.data - lu.ctypes.data, 8)
            if (rest or not 0 <= c <= m - n or LU.shape != (2, n) or LU.strides != lu.strides
                    or limits.replay_packed.shape != (4, n)):
                return None
            rows[2] = c
        made = cls(kern.qp_cycle, f, rows, pose, posture, limits, n)
        made._solver, made._plan = solver, plan
        return made

    def run(self, robot: Robot, q: np.ndarray, dt: float) -> SolveResult | bool | None:
        """:meth:`CommonCycle.run` in QP mode: the shortcut's answer, None when no
        shortcut answered (the rows written: :meth:`~taskqp.solvers.qp.QPSolver.solve`
        decides, by the back-end), or False: the one-level path is not the way (a relaxed
        level kept: the cascade's) or arrays the kernel does not take."""
        solver, plan = self._solver, self._plan
        cascade = solver._cascade
        if (solver._sticky or plan.vacated or not cascade.shortcut or cascade._kern is None
                or solver.plan is not plan):
            return False  # (a relaxed level kept, no kernel: QPSolver.replay from now on)
        if plan.damp != cascade.d:  # the damping rows [√d I | 0] of a new λ, as single does
            plan.write_damping(cascade.d)
        got = self._inputs(robot, dt)
        if got is None:
            return False
        xq, J, pd, par, tq, ff, gain, klim, out, e, xdot = got
        t0 = cascade.clock()
        kept, guess = cascade.single_guess(plan)
        try:
            route, k = self._cycle(self._W, kept.iw, self._cols, q, xq, J, pd, par, tq, ff,
                                   gain, self._root, self._packed, klim, out, e, xdot)
        except TypeError:  # arrays or numbers the kernel has no signature for
            return False
        self._kept(out, J, e, xdot)
        answer = cascade.single_answer(route, k, kept, guess, t0)
        if answer is not None:
            solver.cycles += 1
        return answer
