"""The control cycle: kinematics → tasks → terms → solver → q̇.

``Controller(robot, tasks, solver="reference" | "qp")`` uses exactly the
tasks it is given (nothing is added behind the user's back). One cycle:

1. ``robot.update(q)``: FK, joint Jacobians, frame placements (once);
2. every task turns that state into terms (its J and ẋ, or bounds);
3. the solver turns the terms into q̇ — the closed-form law of Eq. 3.18
   (:mod:`taskqp.solvers.reference`) or the strict-priority QP (:mod:`taskqp.solvers.qp`).

The command is always finite: a solver that cannot produce one takes its
documented fallback, reported in ``controller.last_status``. It is also never
over a joint's velocity limit (``robot.velocity_limit``, rad/s or m/s): the
output guard scales a command that would be (direction kept) and reports
``"ok:saturated"`` with the scale in ``last_result.info["velocity_guard"]``.
With a JointLimits in the stack that bounds every joint by its full velocity
limit, both solvers clip q̇ into those bounds themselves and the guard is
skipped. Items added to ``ctrl.tasks`` between
cycles are bound at the next cycle.

``ctrl.last_terms`` are the terms of the last cycle, valid until the next ``step``
(or ``terms``): the pose, posture and joint-limit tasks write their rows straight into
the solver's buffers (:class:`~taskqp.terms.Feed`: the QP plan's rows, or the reference
solver's goal rows and bounds) and hand over the same term objects every cycle, their
arrays views of those rows, overwritten by the next cycle. Copy what you keep.

Threading: a Controller is for one thread. Several controllers may share one
Robot in several threads: each holds ``robot.lock`` while it evaluates a cycle's
kinematics and tasks (the robot's pinocchio ``data`` is one buffer); other code
reading ``robot.data`` concurrently must hold it too.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from taskqp.errors import InputError
from taskqp.limits.joint_limits import JointLimits
from taskqp.model.robot import Robot
from taskqp.replay import CycleReplay, prepare, replayable_stack
from taskqp.solvers.base import Solver
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.reference import ReferenceSolver
from taskqp.stack import StackItem, as_stack, merged_errors
from taskqp.terms import SolveResult, Term, Use
from taskqp.validation import as_float

SOLVERS = ("reference", "qp")

#: Largest damping λ accepted (λ² must stay finite; λ ≈ 1 already all but stops the robot).
MAX_DAMPING = 1e6

_max = np.maximum.reduce
_GUARD_TOL = 1e-6  # relative overshoot a QP's tolerance explains (scaled, not reported)


def _qp_options() -> set[str]:
    """The keyword options :class:`QPSolver` takes beyond nv, damping and backend."""
    params = inspect.signature(QPSolver.__init__).parameters
    return {n for n, p in params.items() if p.kind is p.KEYWORD_ONLY}


class Controller:
    """Turns a task stack into joint velocities each cycle.

    Parameters
    ----------
    robot: the Robot to control.
    tasks: the stack: tasks (PoseTask, PostureTask, ObstacleAvoidance, ...) and limits
        (JointLimits).
    solver: ``"reference"`` (Eq. 3.18, closed form) or ``"qp"`` (proxsuite cascade).
    damping: λ of the damped pseudo-inverse (Eq. 3.6) / the QP's λ²‖q̇‖² term.
    dt: control period (s), used by joint position limits (stop within one cycle).
    law: reference mode only, ``"eq318"`` or ``"task_priority"``.
    damping_law: reference mode only, a callable ``J_G -> λ`` giving the damping of
        each cycle from the goal Jacobian (variable damping near singularities, e.g.
        ``functools.partial(taskqp.laws.singular_value_damping, threshold=0.05,
        damping_max=0.1)``); ``damping`` is then the fallback.
    backend: QP mode only, ``"proxsuite"`` (persistent, warm-started) or a
        qpsolvers back-end name (``"daqp"``, ``"osqp"``, ``"quadprog"``, ...).
    solver_options: passed to the QP solver (tolerances, iteration cap, ...).
    """

    #: replay the fed cycles of a replayable stack (:mod:`taskqp.replay`; the same q̇ bit
    #: for bit: tests set it False on a controller before its stack changes, to compare)
    _allow_replay = True

    def __init__(
        self,
        robot: Robot,
        tasks: Sequence[StackItem],
        solver: str = "reference",
        damping: float = 0.01,
        *,
        dt: float = 0.01,
        law: str | None = None,
        damping_law: Callable[[np.ndarray], float] | None = None,
        backend: str | None = None,
        **solver_options: Any,
    ) -> None:
        if not isinstance(robot, Robot):
            raise InputError(f"robot: expected a taskqp Robot, got {type(robot).__name__}")
        stack = as_stack(tasks)
        if solver not in SOLVERS:
            raise InputError(f"solver: expected one of {SOLVERS}, got {solver!r}")
        self.robot = robot
        self.tasks = stack
        self.solver_name = solver
        self.damping = as_float("damping", damping, minimum=0.0)
        if self.damping > MAX_DAMPING:
            raise InputError(f"damping: must be <= {MAX_DAMPING:g} (λ² must stay finite; "
                             f"λ ≈ 1 already all but stops the robot), got {damping!r}")
        self.dt = as_float("dt", dt, minimum=0.0, strict=True)
        self._bound: list[int] = []
        self._snapshot: list[StackItem] = []
        self._bind_new()
        # the output guard (module docstring): |q̇_i| <= the robot's velocity limit
        v = np.asarray(robot.velocity_limit, dtype=float)
        self._inv_vmax = np.where(np.isfinite(v) & (v > 0), 1.0 / np.where(v > 0, v, 1.0), 0.0)
        self._ratio = np.empty(robot.nv)  # |q̇| / v_max, reused every cycle
        self.solver: Solver
        if solver == "reference":
            if backend is not None or solver_options:
                given = sorted([*solver_options, *(["backend"] if backend is not None else [])])
                raise InputError(f"{', '.join(given)}: apply to solver='qp' only")
            self.solver = ReferenceSolver(robot.nv, self.damping, law or "eq318",  # type: ignore[arg-type]
                                          damping_law)
        else:
            if law is not None:
                raise InputError("law: applies to solver='reference' only (the QP has no law)")
            if damping_law is not None:
                raise InputError("damping_law: applies to solver='reference' only (the QP's "
                                 "damping is fixed: its QP objects keep their Hessian structure)")
            known = _qp_options()
            unknown = sorted(set(solver_options) - known)
            if unknown:
                raise InputError(f"solver options {unknown}: unknown; the QP solver takes "
                                 f"{', '.join(sorted(known))}")
            self.solver = QPSolver(robot.nv, self.damping, backend or "proxsuite",
                                   **solver_options)
        if self._allow_replay:
            prepare(self._snapshot, self.solver)  # (the replayed cycle's kernel, not in one)
        #: the terms of the last cycle: valid until the next step (module docstring)
        self.last_terms: list[Term] = []
        self.last_result: SolveResult | None = None
        self._replay = self._new_replay()

    def _bind_new(self) -> None:
        """Bind the stack's items not bound yet (``ctrl.tasks`` may change between cycles)."""
        stack = as_stack(self.tasks)
        ids = [id(item) for item in stack]
        # which solver reads the terms (StackItem.serve): the items may skip the rest
        use = Use.QP if self.solver_name == "qp" else Use.REFERENCE
        for item, key in zip(stack, ids, strict=True):
            if key not in self._bound:
                item.bind(self.robot)
            item.serve(use)
        self._bound = ids
        self._snapshot = list(stack)
        # the output guard is needed unless a JointLimits bounds every joint by its full
        # velocity limit: both solvers then clip q̇ into those bounds themselves
        self._guard = not any(isinstance(item, JointLimits) and item.velocity
                              and item.velocity_scale <= 1.0 for item in stack)
        # issue 14 hook: items that need the previous command (LowAccelerationTask,
        # AccelerationLimit) get each step's final q̇ through observe_command(qdot)
        self._observers = [obs for item in stack
                           if callable(obs := getattr(item, "observe_command", None))]
        solver = getattr(self, "solver", None)  # (None while __init__ binds the first stack)
        self._replay = None if solver is None else self._new_replay()

    def _new_replay(self) -> CycleReplay | None:
        """The replay of this stack's fed cycles (:mod:`taskqp.replay`), or None: there is
        one, for either solver, on a stack whose every item can replay its fed path."""
        stack = self._snapshot
        if not self._allow_replay or not replayable_stack(stack, self.solver):
            return None
        return CycleReplay(stack, self.solver, self.robot)

    def reset(self) -> None:
        """Start afresh, as after a pause or a robot's restart: the solver forgets its warm
        starts and plans, every task and limit its memory of earlier cycles (the previous
        command, obstacle velocities), and the last result is cleared. Targets, gains and
        the stack stay."""
        self.solver.reset()
        for item in as_stack(self.tasks):
            item.reset()
        if self._replay is not None:
            self._replay.disarm()
        self.last_terms = []
        self.last_result = None

    @property
    def last_status(self) -> str:
        return self.last_result.status if self.last_result is not None else "none"

    def terms(self, q: Any, t: float = 0.0) -> list[Term]:
        """The terms of every task at ``q`` (runs the kinematics once)."""
        q = self.robot.check_configuration(q)
        tasks = self.tasks
        if tasks != self._snapshot:  # identity comparison of the items (one C loop)
            self._bind_new()
        out: list[Term] = []
        dt = self.dt
        robot = self.robot
        with robot.lock:  # kinematics and tasks share robot.data (threading: module docstring)
            robot.update(q)
            for task in tasks:
                out.extend(task.terms(robot, q, t, dt))
        return out

    def step(self, q: Any, t: float = 0.0) -> np.ndarray:
        """Joint velocity (nv,) for configuration ``q`` at time ``t`` (s)."""
        if t.__class__ is not float:
            if isinstance(t, bool) or not isinstance(t, numbers.Real):
                raise InputError(f"t: expected a finite time in seconds, got {t!r}")
            t = float(t)
        if not t - t == 0.0:  # NaN or ±inf
            raise InputError(f"t: expected a finite time in seconds, got {t!r}")
        # the body of terms(), inline (one call less on the hot path)
        robot = self.robot
        q = robot.check_configuration(q)
        tasks = self.tasks
        if tasks != self._snapshot:  # identity comparison of the items (one C loop)
            self._bind_new()
        terms: list[Term] = []
        answer: SolveResult | None
        dt = self.dt
        # kinematics and tasks share robot.data (threading: module docstring). A with block,
        # not acquire() then try: a signal's KeyboardInterrupt is raised right after a call
        # returns, and between acquire() and try it left the lock held (the next step hung)
        with robot.lock:
            robot.update(q)
            replay = self._replay  # (taskqp.replay: the fed cycle without its checks)
            got = replay.run(robot, q, t, dt) if replay is not None and replay.armed else None
            if got is None:
                for task in tasks:
                    terms += task.terms(robot, q, t, dt)
                answer = None
            else:
                terms, answer = got
        if answer is not None:
            result = answer
        else:
            result = self.solver.solve(terms)
            if replay is not None and not replay.armed:
                replay.arm(terms)
        qdot = result.qdot
        # solvers guarantee a finite command; belt and braces (a sum overflowing to inf
        # means entries near 1e308, an unbounded command, and takes the safe stop too)
        if not math.isfinite(sum(qdot.tolist())):
            result = SolveResult(np.zeros(self.robot.nv), "fallback:safe_stop(non-finite)", {})
        elif self._guard:
            ratio = self._ratio
            np.abs(qdot, out=ratio)
            np.multiply(ratio, self._inv_vmax, out=ratio)
            peak = float(_max(ratio))
            if peak > 1.0:  # the output guard: scale under every joint's velocity limit
                result.qdot = qdot * (1.0 / peak)
                if peak > 1.0 + _GUARD_TOL:  # more than a QP's tolerance over: report it
                    if result.status == "ok":
                        result.status = "ok:saturated"
                    info = result.info if result.info is not None else {}
                    info["velocity_guard"] = 1.0 / peak
                    result.info = info
        self.last_terms = terms
        self.last_result = result
        for observe in self._observers:  # issue 14 hook (see _bind_new)
            observe(result.qdot)
        return result.qdot

    def errors(self) -> dict[str, float]:
        """The error measures every task reported in the last cycle."""
        return merged_errors(self.tasks)

    def __repr__(self) -> str:
        return (
            f"Controller({self.robot.name!r}, {len(self.tasks)} tasks, solver={self.solver_name!r})"
        )
