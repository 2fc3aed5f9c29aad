"""What the pink and mink adapters share: the stack mapping, the generic task rows, the base.

* :func:`import_peer` / :func:`peer_available` — the lazy imports;
* :func:`flatten_weights` — strict priorities as weights (neither peer has them);
* :class:`PeerProblem` — taskqp's stack sorted into what a peer can express:
  native pose/posture tasks, joint limits, obstacle avoidance, and every other
  task through its error and Jacobian (:class:`TaskRows`);
* :class:`PeerController` — the controller protocol ``simulate`` drives, the
  untimed taskqp-side bookkeeping, the timed ``_solve`` of a subclass, and the
  per-cycle targets of the native tasks (:func:`target_step`, :func:`posture_step`).

The derivation of the mapping is in :mod:`taskqp.eval.peers`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import Any, ClassVar, TypedDict, Unpack

import numpy as np
import pinocchio as pin

from taskqp.errors import (
    InputError,
    PeerUnavailableError,
    PeerUnsupportedError,
    SolverError,
)
from taskqp.geometry.obstacles import Obstacle
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.geometry.robot_shapes import RobotShape
from taskqp.limits.acceleration import AccelerationLimit
from taskqp.limits.dof_freezing import DofFreezing
from taskqp.limits.joint_limits import JointLimits
from taskqp.model.robot import Robot
from taskqp.sim.scenario import Scenario
from taskqp.stack import StackItem, as_stack, merged_errors
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.tasks.avoidance_points import AvoidancePointsTask
from taskqp.tasks.base import Task, follows_contract
from taskqp.tasks.joint_coupling import JointCouplingTask
from taskqp.tasks.joint_velocity import JointVelocityTask
from taskqp.tasks.pose import PoseTask
from taskqp.tasks.posture import PostureTask
from taskqp.tasks.self_collision import SelfCollisionAvoidance
from taskqp.validation import as_float

__all__ = [
    "PEERS",
    "FrameSlot",
    "FrozenRows",
    "PeerController",
    "PeerOptions",
    "PeerProblem",
    "TaskRows",
    "TaskRowsTask",
    "flatten_weights",
    "import_peer",
    "peer_available",
    "posture_step",
    "target_step",
]

#: Peer library names the comparison knows.
PEERS = ("pink", "mink")
_DISTRIBUTIONS = {"pink": "pin-pink", "mink": "mink"}


# ------------------------------------------------------------------ imports
def import_peer(peer: str) -> Any:
    """The peer's top-level module (pink, or mink with mujoco), or PeerUnavailableError."""
    try:
        if peer == "pink":
            import pink
            import pink.barriers
            import pink.exceptions
            import pink.limits
            import pink.tasks

            return pink
        if peer == "mink":
            import mink
            import mink.exceptions
            import mujoco  # noqa: F401

            return mink
    except ImportError as exc:
        raise PeerUnavailableError(
            f"{peer} is not installed ({exc}); install the peers extra: pip install 'taskqp[peers]'"
        ) from None
    raise InputError(f"peer: expected one of {PEERS}, got {peer!r}")


def peer_available(peer: str) -> tuple[bool, str]:
    """``(True, version)`` when ``peer`` can be imported, else ``(False, reason)``."""
    try:
        import_peer(peer)
    except PeerUnavailableError as exc:
        return False, str(exc)
    try:
        return True, metadata.version(_DISTRIBUTIONS[peer])
    except metadata.PackageNotFoundError:  # importable but not installed as a distribution
        return True, "?"


# --------------------------------------------------------------- weighting
def flatten_weights(tasks: Sequence[StackItem], priority_weight: float = 1e-4
                    ) -> dict[int, float]:
    """Weights that replace strict priorities: ``{id(task): w · priority_weight**k}``.

    k is the rank of the task's priority among the distinct priorities of the
    tasks (the items that produce objectives; limits such as JointLimits bound
    every level); k = 0 for the highest level.
    """
    pw = as_float("priority_weight", priority_weight, minimum=0.0, strict=True)
    objectives = [t for t in tasks if isinstance(t, Task)]
    levels = sorted({t.priority for t in objectives})
    rank = {p: i for i, p in enumerate(levels)}
    return {id(t): t.weight * pw ** rank[t.priority] for t in objectives}


def _poses_through_contract(task: Task) -> bool:
    """Whether the task's terms are the base class's, from its own error and Jacobian
    (the one-pass ``terms`` marked :func:`~taskqp.tasks.base.contract_terms` — PoseTask's,
    PostureTask's, AxisAlignTask's — compute the same, and defer to the base class's
    for a subclass that overrides a step)."""
    cls = type(task)
    return (cls.error is not Task.error and cls.jacobian is not Task.jacobian
            and follows_contract(cls.terms))


def _one_geometry(tasks: Sequence[AvoidancePointsTask], what: str) -> RobotGeometry:
    """The robot geometry the (bound) avoidance ``tasks`` share; PeerUnsupportedError when
    they use different ones (a peer poses one geometry)."""
    geometry = tasks[0].geometry
    assert geometry is not None, f"{type(tasks[0]).__name__}.bind() not called"
    for task in tasks[1:]:
        if task.geometry is None or task.geometry.names != geometry.names:
            raise PeerUnsupportedError(f"{what} with different robot geometries")
    return geometry


# ---------------------------------------------------------------- problem
class PeerProblem:
    """taskqp's task stack sorted into what the peers can express."""

    def __init__(self, robot: Robot, tasks: Sequence[StackItem], priority_weight: float,
                 peer: str) -> None:
        if robot.nq != robot.nv:
            raise PeerUnsupportedError(f"{peer}: robot {robot.name!r} has nq != nv "
                                       "(continuous or spherical joints)")
        self.weights = flatten_weights(tasks, priority_weight)
        self.poses: list[tuple[PoseTask, float]] = []
        self.hard_poses: list[PoseTask] = []
        self.postures: list[tuple[PostureTask, float]] = []
        self.generic: list[tuple[Task, float]] = []
        self.hard_generic: list[Task] = []
        self.limits: JointLimits | None = None
        self.avoidance: list[ObstacleAvoidance] = []
        # issue 14: tasks a peer may have natively (it falls back to the generic rows),
        # the limits DofFreezing and AccelerationLimit, and self-collision avoidance
        self.native: list[tuple[Task, float]] = []
        self.freezing: list[DofFreezing] = []
        self.acceleration: AccelerationLimit | None = None
        self.self_collision: list[SelfCollisionAvoidance] = []
        for item in tasks:
            self._sort(item, peer)
        if not (self.poses or self.hard_poses or self.postures or self.generic
                or self.hard_generic or self.native):
            raise PeerUnsupportedError(f"{peer}: no task with an objective to pose")
        params = {(t.rho0, t.rho_s, t.xi) for t in (*self.avoidance, *self.self_collision)}
        if len(params) > 1:
            raise PeerUnsupportedError(
                f"{peer}: avoidance tasks with different (rho0, rho_s, xi) "
                f"{sorted(params)}: the peer has one barrier/limit setting")
        self.rho0, self.rho_s, self.xi = next(iter(params)) if params else (0.0, 0.0, 0.0)
        self.obstacles: list[Obstacle] = []
        seen: set[int] = set()
        for av in self.avoidance:
            for o in av.obstacles:
                if id(o) not in seen:
                    seen.add(id(o))
                    self.obstacles.append(o)
        self.shapes: list[RobotShape] = []
        if self.avoidance:
            geometry = _one_geometry(self.avoidance, f"{peer}: obstacle avoidance tasks")
            self.shapes = [s for s in geometry.shapes if s.enabled and s.joint_id > 0]
        self.self_shapes: list[RobotShape] = []
        self.self_pairs: list[tuple[int, int]] = []
        if self.self_collision:
            self._self_pairs(peer)

    def _self_pairs(self, peer: str) -> None:
        """The shape pairs of the self-collision tasks, as indices into ``self_shapes``
        (every shape of their geometry, obstacle avoidance's shapes by name among them)."""
        geometry = _one_geometry(self.self_collision, f"{peer}: self-collision tasks")
        names = geometry.names
        if self.avoidance and self.avoidance[0].geometry is not None \
                and self.avoidance[0].geometry.names != names:
            raise PeerUnsupportedError(
                f"{peer}: obstacle and self-collision avoidance on different robot geometries")
        self.self_shapes = list(geometry.shapes_view)
        pairs: set[tuple[int, int]] = set()
        for sc in self.self_collision:
            assert sc.query is not None, "SelfCollisionAvoidance.bind() not called"
            ps = sc.query.pairs
            pairs.update(zip(ps.a.tolist(), ps.b.tolist(), strict=True))
        self.self_pairs = sorted(pairs)

    def _sort(self, item: StackItem, peer: str) -> None:
        if isinstance(item, JointLimits):
            if self.limits is not None:
                raise PeerUnsupportedError(f"{peer}: more than one JointLimits task")
            self.limits = item
        elif isinstance(item, ObstacleAvoidance):
            if item.direct_pairs:
                raise PeerUnsupportedError(
                    f"{peer}: ObstacleAvoidance {item.name!r} is fed avoidance points "
                    "directly (from_pairs): there is no geometry to pose")
            self.avoidance.append(item)
        elif isinstance(item, PoseTask) and not (item.hard and item.quaternion is None):
            # (a hard position-only pose has three rows: the generic rows pose it)
            if item.hard:
                self.hard_poses.append(item)
            else:
                self.poses.append((item, self.weights[id(item)]))
        elif isinstance(item, PostureTask):
            self.postures.append((item, self.weights[id(item)]))
        elif isinstance(item, DofFreezing):
            self.freezing.append(item)
        elif isinstance(item, AccelerationLimit):
            if self.acceleration is not None:
                raise PeerUnsupportedError(f"{peer}: more than one AccelerationLimit")
            self.acceleration = item
        elif isinstance(item, SelfCollisionAvoidance):
            self.self_collision.append(item)
        elif isinstance(item, JointVelocityTask | JointCouplingTask) and not item.hard:
            self.native.append((item, self.weights[id(item)]))
        elif isinstance(item, Task) and _poses_through_contract(item):
            if item.hard:
                self.hard_generic.append(item)
            else:
                self.generic.append((item, self.weights[id(item)]))
        else:
            raise PeerUnsupportedError(
                f"{peer}: {item.name!r} of type {type(item).__name__} has no counterpart in "
                "the peer library (a Task is posed through its error and jacobian only when "
                "it implements both and keeps the base class's terms)")


# ------------------------------------------------------------ generic rows
class TaskRows:
    """Any taskqp task as a peer's task: its error and Jacobian, signs and gain mapped.

    taskqp: e = x_d − x (desired − current), J = ∂x/∂q, and the objective
    ``w ‖J q̇ − ẋ‖²`` with ẋ = ``task.velocity(e)`` = bound(gain·e + ẋ_ff,
    v_max) per row group (hard: the equality ``J q̇ = ẋ``). The peers (pink and
    mink alike): an error e_p = current − desired with Jacobian J_p = ∂e_p/∂q,
    commanded as ``J_p Δq = −α e_p`` over the displacement Δq = q̇ dt, in the
    objective ``½ ‖c (J_p Δq + α e_p)‖²`` (equality constraint ``J_p Δq =
    −α e_p``). The rows handed to the peer are ::

        J_p = J,    e_p = −dt · ẋ,    α = 1,    c = √w

    so ``J_p Δq = −α e_p`` is ``J q̇ = ẋ`` and the objective is ½ w dt² ‖J q̇ −
    ẋ‖², dt² times taskqp's term as every other mapped term (damping d = λ²).
    taskqp's gain stays where taskqp applies it — inside ẋ, with the row
    groups' own gains, the bounds and the feed-forward — and the peer's gain
    α = 1 makes its step the one-step error: for a task with one group, no
    bound and no feed-forward, ``α e_p = −(gain·dt)(x − x_d)``, i.e. the
    peer's own P-control on the task error with α = gain·dt. (For a hard task
    the cost is irrelevant.) ``columns`` maps taskqp's joint order to the
    peer's (mink's MuJoCo order), ``to_taskqp`` a peer configuration back.

    The rows are evaluated once per cycle, at the peer's configuration, the
    first time the peer asks (inside its solve, so inside the timed part):
    ``robot.update(q)`` (a no-op after the adapter's own bookkeeping at the
    same q), then ``task.error`` and ``task.jacobian``.
    """

    def __init__(self, task: Task, robot: Robot, dt: float,
                 to_taskqp: Callable[[np.ndarray], np.ndarray] | None = None,
                 columns: np.ndarray | None = None) -> None:
        self.task = task
        self.robot = robot
        self.dt = dt
        self.to_taskqp = to_taskqp
        self.columns = columns
        self._rows: tuple[np.ndarray, np.ndarray] | None = None

    def start_cycle(self) -> None:
        """Forget the last cycle's rows (the adapter calls it before every solve)."""
        self._rows = None

    def rows(self, q_peer: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(e_p, J_p)`` at the peer's configuration (see the class docstring)."""
        if self._rows is None:
            robot, task = self.robot, self.task
            q = np.asarray(q_peer if self.to_taskqp is None else self.to_taskqp(q_peer),
                           dtype=float)
            robot.update(q)
            e = task.error(robot, q)
            J = task.jacobian(robot, q)
            e_p = -self.dt * task.velocity(e)
            if self.columns is not None:
                J_p = np.zeros((J.shape[0], robot.nv))
                J_p[:, self.columns] = J
                J = J_p
            self._rows = (e_p, J)
        return self._rows


class TaskRowsTask:
    """The peer-side half of a generic task: ``compute_error``/``compute_jacobian`` from rows.

    Mixed into the pink and mink task classes (:mod:`taskqp.eval.pink_tasks`,
    :mod:`taskqp.eval.mink_tasks`), ahead of the peer's base class.
    """

    rows: TaskRows

    def compute_error(self, configuration: Any) -> np.ndarray:
        """e_p = −dt · ẋ at the configuration (see :class:`TaskRows`)."""
        return self.rows.rows(configuration.q)[0]

    def compute_jacobian(self, configuration: Any) -> np.ndarray:
        """J_p = J at the configuration, in the peer's joint order."""
        return self.rows.rows(configuration.q)[1]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.rows.task.name!r})"


class FrozenRows(Task):
    """A :class:`~taskqp.limits.DofFreezing` as a hard task for the generic rows:
    e = 0, J = S (its selection rows), so the peer's equality is S q̇ = 0."""

    def __init__(self, freezing: DofFreezing, nv: int) -> None:
        super().__init__(hard=True, name=freezing.name)
        self.S = np.eye(nv)[freezing.indices]
        self._zero = np.zeros(freezing.indices.size)

    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        return self._zero

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        return self.S


# ----------------------------------------------------------------- targets
def target_step(task: PoseTask, R: np.ndarray, p: np.ndarray, dt: float) -> pin.SE3:
    """T_b · exp₆(dt · [Rᵀṗ; Rᵀω]) for the task's desired velocity at pose (R, p)."""
    x, y, z, w = pin.Quaternion(R).coeffs()
    xdot = task.desired_velocity(p, np.array([w, x, y, z]))
    xi = np.zeros(6)
    xi[:3] = R.T @ xdot[:3]
    if xdot.shape[0] == 6:
        xi[3:] = R.T @ xdot[3:]
    xi *= dt
    return pin.SE3(R, p) * pin.exp6(xi)


def posture_step(robot: Robot, task: PostureTask, q: np.ndarray, dt: float
                 ) -> tuple[float, np.ndarray]:
    """(peer gain, target) making the peer's posture step α (q_t ⊖ q), α = gain · dt.

    α <= 1 is the peer's own gain on the task's target; a larger α (the peers
    accept gains in [0, 1]) is the one-step target q ⊕ α (q_t ⊖ q) with gain 1.
    """
    alpha = task.gain * dt
    if alpha <= 1.0:
        return alpha, task.target_q
    return 1.0, q + alpha * robot.difference(q, task.target_q)


@dataclass(frozen=True, slots=True)
class FrameSlot:
    """A taskqp PoseTask and the peer's FrameTask standing for it."""

    task: PoseTask
    peer_task: Any
    handle: int  #: the peer's id of the frame (pinocchio frame id, MuJoCo site id)


# -------------------------------------------------------------- controller
class PeerOptions(TypedDict, total=False):
    """The keyword options every adapter takes (see :class:`PeerController`)."""

    dt: float | None
    damping: float | None
    priority_weight: float


class PeerController:
    """What both adapters share: the protocol, the task bookkeeping, timing.

    Parameters
    ----------
    scenario_or_robot : Scenario or Robot
        A Scenario (robot, tasks, dt and damping taken from it) or a Robot.
    tasks : sequence of Task, optional
        The task stack (required with a Robot; overrides the scenario's).
    solver : str
        qpsolvers back-end for the peer (``"daqp"``, ``"proxqp"``, ``"osqp"``, ...).
    dt : float, optional
        Control period (s); :func:`taskqp.sim.simulate` sets it.
    damping : float, optional
        taskqp's λ; the peer's damping is λ².
    priority_weight : float
        Weight factor per priority level below the highest (default 1e-4; see
        :func:`flatten_weights`).

    The peer is imported first (PeerUnavailableError), then the tasks are bound
    and sorted (:class:`PeerProblem`), then the subclass's ``_setup`` builds
    the peer's model and calls :meth:`_build_tasks`. A subclass implements
    the ``_frame_task``/``_posture_task``/``_generic_task`` factories,
    ``_frame_pose`` (the peer's pose of a frame after its kinematics update),
    ``_set_frame_target`` and ``_solve`` (the timed part of a cycle).
    """

    peer: ClassVar[str] = "peer"

    def __init__(
        self,
        scenario_or_robot: Scenario | Robot,
        tasks: Sequence[StackItem] | None = None,
        solver: str = "daqp",
        **options: Unpack[PeerOptions],
    ) -> None:
        self.lib: Any = import_peer(self.peer)  #: the peer's module (pink, mink)
        dt = options.get("dt")
        damping = options.get("damping")
        priority_weight = options.get("priority_weight", 1e-4)
        if isinstance(scenario_or_robot, Scenario):
            scen = scenario_or_robot
            robot = scen.robot
            tasks = scen.tasks if tasks is None else tasks
            dt = scen.dt if dt is None else dt
            if damping is None:
                damping = scen.controller_options.get("damping", 0.01)
        elif isinstance(scenario_or_robot, Robot):
            robot = scenario_or_robot
            if tasks is None:
                raise InputError("tasks: required when a Robot is given")
        else:
            raise InputError(f"scenario_or_robot: expected a taskqp Scenario or Robot, got "
                             f"{type(scenario_or_robot).__name__}")
        stack = as_stack(tasks)
        self.robot = robot
        self.tasks = stack
        self.dt = as_float("dt", 0.01 if dt is None else dt, minimum=0.0, strict=True)
        self.damping = as_float("damping", 0.01 if damping is None else damping, minimum=0.0)
        self.priority_weight = priority_weight
        self.qp_solver = str(solver)
        self.solver_name = f"{self.peer}/{solver}"
        import qpsolvers

        if self.qp_solver not in qpsolvers.available_solvers:
            raise SolverError(f"{self.peer}: QP solver {solver!r} is not available to qpsolvers "
                              f"({', '.join(qpsolvers.available_solvers)})")
        #: the peer's and the QP back-ends' own failures: a cycle ending in one is a safe stop
        self.solve_errors: tuple[type[Exception], ...] = (qpsolvers.QPError,)
        for item in stack:
            item.bind(robot)
        self.problem = PeerProblem(robot, stack, priority_weight, self.peer)
        self.frames: list[FrameSlot] = []
        self.frame_constraints: list[FrameSlot] = []
        self.postures: list[tuple[PostureTask, Any]] = []
        self.generic: list[TaskRows] = []
        self.peer_tasks: list[Any] = []
        self.peer_constraints: list[Any] = []
        self.peer_constraints_native: list[Any] = []
        self._observers = [obs for item in stack
                           if callable(obs := getattr(item, "observe_command", None))]
        self._observers.append(self.observe_command)
        self.last_status = "none"
        self.last_cycle_us: float | None = None
        self.cycles = 0
        self.failures = 0
        self._setup()

    # ------------------------------------------------------------ building
    def _setup(self) -> None:
        """The peer's model, tasks and limits (``self.problem`` is sorted)."""
        raise NotImplementedError

    def _build_tasks(self) -> None:
        """The peer's tasks and constraints for the problem (after the peer's model)."""
        prob = self.problem
        for pose, w in prob.poses:
            c = float(math.sqrt(w))
            self.frames.append(FrameSlot(pose, self._frame_task(pose, c, c if pose.oriented
                                                                  else 0.0),
                                         self._frame_handle(pose)))
        for pose in prob.hard_poses:
            self.frame_constraints.append(FrameSlot(pose, self._frame_task(pose, 1.0, 1.0),
                                                    self._frame_handle(pose)))
        for posture, w in prob.postures:
            self.postures.append((posture, self._posture_task(float(math.sqrt(w)))))
        generic = [self._generic_task(task, float(math.sqrt(w))) for task, w in prob.generic]
        hard = [self._generic_task(task, 1.0) for task in prob.hard_generic]
        self.native: list[tuple[Task, Any]] = []
        for task, w in prob.native:
            peer_task = self._native_task(task, float(math.sqrt(w)))
            if peer_task is None:  # no counterpart in this peer: the generic rows
                generic.append(self._generic_task(task, float(math.sqrt(w))))
            else:
                self.native.append((task, peer_task))
        for freezing in prob.freezing:
            peer_task = self._freezing_constraint(freezing)
            if peer_task is None:
                hard.append(self._generic_task(FrozenRows(freezing, self.robot.nv), 1.0))
            else:
                self.peer_constraints_native.append(peer_task)
        self.generic = [rows for _, rows in (*generic, *hard)]
        self.peer_tasks = [s.peer_task for s in self.frames] + [pt for _, pt in self.postures]
        self.peer_tasks += [pt for pt, _ in generic] + [pt for _, pt in self.native]
        self.peer_constraints = [s.peer_task for s in self.frame_constraints]
        self.peer_constraints += [pt for pt, _ in hard] + self.peer_constraints_native

    def _frame_task(self, task: PoseTask, position_cost: float, orientation_cost: float) -> Any:
        raise NotImplementedError

    def _frame_handle(self, task: PoseTask) -> int:
        raise NotImplementedError

    def _posture_task(self, cost: float) -> Any:
        raise NotImplementedError

    def _generic_task(self, task: Task, cost: float) -> tuple[Any, TaskRows]:
        raise NotImplementedError

    def _native_task(self, task: Task, cost: float) -> Any:
        """The peer's own counterpart of a joint-velocity or coupling task, or None
        (the generic rows then pose it)."""
        return None

    def _freezing_constraint(self, freezing: DofFreezing) -> Any:
        """The peer's own DOF-freezing constraint, or None (the generic hard rows)."""
        return None

    def _native_targets(self) -> None:
        """Per-cycle targets of the native joint-velocity tasks (their own ``set_target``)."""

    # ------------------------------------------------------------- a cycle
    def _frame_pose(self, handle: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, p) of a frame in the peer's kinematics of this cycle."""
        raise NotImplementedError

    def _set_frame_target(self, peer_task: Any, target: pin.SE3) -> None:
        raise NotImplementedError

    def _set_posture_target(self, peer_task: Any, target_q: np.ndarray) -> None:
        peer_task.set_target(target_q)

    def _update_targets(self, q: np.ndarray) -> None:
        """Every native task's target for this cycle (after the peer's kinematics update)."""
        dt = self.dt
        for slot in (*self.frames, *self.frame_constraints):
            R, p = self._frame_pose(slot.handle)
            self._set_frame_target(slot.peer_task, target_step(slot.task, R, p, dt))
        for task, pt in self.postures:
            pt.gain, target = posture_step(self.robot, task, q, dt)
            self._set_posture_target(pt, target)
        for rows in self.generic:
            rows.start_cycle()
        self._native_targets()

    # taskqp-side bookkeeping (untimed): errors and clearance for the log
    def _measure(self, q: np.ndarray, t: float) -> None:
        robot = self.robot
        robot.update(q)
        for task in self.tasks:
            task.terms(robot, q, t, self.dt)

    def errors(self) -> dict[str, float]:
        return merged_errors(self.tasks)

    def step(self, q: Any, t: float = 0.0) -> np.ndarray:
        """Joint velocity (nv,) from the peer's ``solve_ik`` at ``q``."""
        if not isinstance(t, int | float | np.floating) or not np.isfinite(t):
            raise InputError(f"t: expected a finite time in seconds, got {t!r}")
        q = self.robot.check_configuration(q)
        self._measure(q, float(t))
        t0 = time.perf_counter()
        try:
            qdot = self._solve(q)
            status = "ok"
        except self.solve_errors as exc:  # NoSolutionFound and the back-ends' own errors
            qdot = np.zeros(self.robot.nv)
            status = f"fallback:safe_stop({type(exc).__name__})"
            self.failures += 1
        self.last_cycle_us = (time.perf_counter() - t0) * 1e6
        if not np.all(np.isfinite(qdot)):
            qdot = np.zeros(self.robot.nv)
            status = "fallback:safe_stop(non-finite)"
        self.last_status = status
        self.cycles += 1
        for observe in self._observers:  # as the Controller does (LowAccelerationTask, ...)
            observe(qdot)
        return qdot

    def observe_command(self, qdot: np.ndarray) -> None:
        """The peer's own previous-command hooks (pink's ``set_last_integration``)."""

    def _solve(self, q: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.robot.name!r}, {len(self.tasks)} tasks, "
                f"solver={self.qp_solver!r})")
