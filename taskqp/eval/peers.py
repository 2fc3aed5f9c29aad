r"""Adapters that pose taskqp's task objects to the peer libraries pink and mink.

:class:`PinkController` and :class:`MinkController` implement the
controller-like protocol :func:`taskqp.sim.simulate` accepts (``robot``,
``tasks``, ``dt``, ``step(q, t) -> q̇``, ``last_status``, ``solver_name``,
``last_cycle_us``). Every cycle they read taskqp's own task objects — the
PoseTask's target, frame, gains, bounds and feed-forward, the PostureTask's
target, the JointLimits options, the ObstacleAvoidance obstacles and their
current poses — and pose the same problem to the peer's ``solve_ik``: same
robot model (the pinocchio model itself for pink; for mink the same URDF
loaded into MuJoCo, or for DH robots a URDF written from the same pinocchio
model, checked against pinocchio's forward kinematics to 1e-9 at start), same
frame, same weights. pink, mink and mujoco are imported lazily: without them
the adapters raise :class:`PeerUnavailableError` (install ``taskqp[peers]``).

Posing the pose task (the derivation)
-------------------------------------
taskqp's weighted QP (and, for one level, Eq. 3.18) minimises, per cycle, ::

    Σ_tasks w ‖J q̇ − ẋ‖² + λ² ‖q̇‖²                                     (1)

with J the world-aligned frame Jacobian and ẋ = [ṗ; ω] the PoseTask's
desired velocity (Eqs 3.8–3.13: gains kv/kw, the bounds v_max/w_max, the
quaternion error of Eq. 3.9 and the optional feed-forward). pink and mink
both minimise, over the displacement Δq = q̇ dt, ::

    ½ Σ_tasks ‖W (J_p Δq + α e)‖² + ½ d ‖Δq‖²                           (2)

with, for a FrameTask, e = log₆(T_b⁻¹ T_t) the body twist from the frame's
pose T_b to the target T_t, J_p = −Jlog₆(T_t⁻¹ T_b) ᵇJ (ᵇJ the body-frame
Jacobian), α the task gain and W = diag(cost). The adapters set, every
cycle, the *one-step target* ::

    T_t = T_b · exp₆(ξ),   ξ = dt · [Rᵀ ṗ; Rᵀ ω]

(R the frame's rotation; ξ is taskqp's ẋ expressed in the frame, times dt)
with gain α = 1, so e = log₆(exp₆(ξ)) = ξ exactly, and with
ᵇJ = diag(Rᵀ, Rᵀ) J and Jlog₆(exp₆(−ξ)) = I + O(‖ξ‖) the task term of (2)
becomes ``½ c² dt² ‖diag(Rᵀ,Rᵀ)(J q̇ − ẋ)‖² (1 + O(‖ẋ‖ dt))``. The rotation
does not change the norm, so with **cost c = √w** (position and orientation
alike; orientation cost 0 for a position-only task) and **damping d = λ²**
every term of (2) is dt² times the matching term of (1): the unconstrained
minimisers agree up to a relative O(‖ẋ‖ dt) (1e-3 for 0.1 m/s at 10 ms). A
posture task ẋ = g (q_t − q), J = I is pink's/mink's PostureTask with cost √w
and gain α = g dt (its error q ⊖ q_t makes Δq = α (q_t − q) exactly).

What cannot be posed, and what is approximated
----------------------------------------------
* Strict priorities: neither peer has them. Lower levels become weights: a
  task at the k-th priority level (k = 0 the highest) gets weight
  ``w · priority_weight**k`` (:func:`flatten_weights`, default 1e-4) — the
  same flattening the comparison's "qp-weighted" variant applies to taskqp.
* ObstacleAvoidance: the peers have no repulsive objective (Eq. 3.17); they
  pose taskqp's *hard* form, the velocity damper
  ``nᵀ J_O q̇ ≥ −ξ (ρ − ρ_s)/(ρ₀ − ρ_s)`` (see :mod:`taskqp.tasks.avoidance`):

  - pink: ``SelfCollisionBarrier`` over an obstacle × robot-shape collision
    model built from the same coal geometries (the task's RobotGeometry and
    the obstacles). Its constraint ``∂h/∂q · q̇ ≥ −γ h``, h = d − d_min, is the
    damper with d_min = ρ_s and γ = ξ/(ρ₀ − ρ_s) (1/s); the barrier's
    safe-displacement cost is switched off (it would add damping). Unlike the
    damper it is active at every distance, not only within ρ₀. The barrier
    caches its rows while ``np.allclose(q, q_previous)`` holds, which ignores
    moving obstacles and slow joints; the adapter clears that cache every
    cycle.
  - mink: ``CollisionAvoidanceLimit`` over the same shapes added to the
    MuJoCo model (obstacles on mocap bodies, so mink's parent–child pair
    filter keeps the first link). Its bound is ``gain (d − d_min)/dt`` on the
    *displacement* nᵀJ Δq, i.e. ``gain (d − d_min)/dt²`` on the velocity; the
    adapter sets d_min = ρ_s, detection distance ρ₀ and, by default
    (``collision_gain="matched"``), gain = ξ dt²/(ρ₀ − ρ_s), which makes it
    the damper exactly. ``collision_gain="documented"`` uses the gain mink's
    documentation implies (fraction of the remaining distance per step,
    gain = ξ dt/(ρ₀ − ρ_s)), which lets the robot approach 1/dt times faster.
  - Obstacle shapes: pink takes every coal shape (point clouds through coal's
    OcTree of the same points); mink takes spheres, boxes, capsules,
    cylinders, planes and convex meshes — a triangle surface (Mesh) or a
    PointCloud raises :class:`PeerUnsupportedError`. Avoidance points given
    directly (``ObstacleAvoidance.from_pairs``) have no geometry: unsupported.
* JointLimits: pink's/mink's ConfigurationLimit (gain = the task's gain,
  margin as shrunk limits / ``min_distance_from_limits``) and VelocityLimit
  (the robot's limits × ``velocity_scale``): the same bounds.
* A hard PoseTask becomes an equality constraint (``constraints=``) — not
  for a position-only task (the peers constrain all six rows of a frame).
* Any other Task type raises :class:`PeerUnsupportedError`.

Timing
------
``last_cycle_us`` is the wall time of the peer's own work in one cycle: its
kinematics update (``Configuration.update``: FK, Jacobians and, for pink,
the collision-pair distances), the target update and ``solve_ik``. The
adapter also evaluates taskqp's tasks every cycle, outside that time, so that
the simulation log records the same errors and the same clearance (measured
by taskqp's distance query on the same geometry) for every solver.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from taskqp.errors import (
    InputError,
    PeerError,
    PeerUnavailableError,
    PeerUnsupportedError,
    SolverError,
)
from taskqp.limits.joint_limits import JointLimits
from taskqp.model.robot import Robot
from taskqp.spatial import matrix_to_quaternion
from taskqp.stack import as_stack as as_task_list
from taskqp.stack import merged_errors
from taskqp.tasks.base import Task
from taskqp.tasks.pose import PoseTask
from taskqp.tasks.posture import PostureTask
from taskqp.validation import as_float

__all__ = [
    "PEERS",
    "MinkController",
    "PeerError",
    "PeerUnavailableError",
    "PeerUnsupportedError",
    "PinkController",
    "flatten_weights",
    "mujoco_model",
    "peer_available",
    "urdf_from_model",
]

#: Peer library names the comparison knows.
PEERS = ("pink", "mink")

log = logging.getLogger("taskqp.eval.peers")


# ------------------------------------------------------------------ imports
def _import(peer: str) -> Any:
    try:
        if peer == "pink":
            import pink
            import pink.barriers
            import pink.limits
            import pink.tasks

            return pink
        if peer == "mink":
            import mink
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
        mod = _import(peer)
    except PeerUnavailableError as exc:
        return False, str(exc)
    return True, str(getattr(mod, "__version__", "?"))


# --------------------------------------------------------------- weighting
def _objective_like(task: Task) -> bool:
    return not isinstance(task, JointLimits)


def flatten_weights(tasks: Sequence[Task], priority_weight: float = 1e-4) -> dict[int, float]:
    """Weights that replace strict priorities: ``{id(task): w · priority_weight**k}``.

    k is the rank of the task's priority among the distinct priorities of the
    tasks that produce objectives (every task but JointLimits, which bounds
    every level); k = 0 for the highest level.
    """
    pw = as_float("priority_weight", priority_weight, minimum=0.0, strict=True)
    levels = sorted({t.priority for t in tasks if _objective_like(t)})
    rank = {p: i for i, p in enumerate(levels)}
    return {id(t): t.weight * pw ** rank[t.priority] for t in tasks if _objective_like(t)}


# ---------------------------------------------------------------- problem
class _Problem:
    """taskqp's task stack sorted into what the peers can express."""

    def __init__(self, robot: Robot, tasks: Sequence[Task], priority_weight: float,
                 peer: str) -> None:
        from taskqp.tasks.avoidance import ObstacleAvoidance

        if robot.nq != robot.nv:
            raise PeerUnsupportedError(f"{peer}: robot {robot.name!r} has nq != nv "
                                       "(continuous or spherical joints)")
        weights = flatten_weights(tasks, priority_weight)
        self.poses: list[tuple[PoseTask, float]] = []
        self.hard_poses: list[PoseTask] = []
        self.postures: list[tuple[PostureTask, float]] = []
        self.limits: JointLimits | None = None
        self.avoidance: list[Any] = []
        for task in tasks:
            if isinstance(task, PoseTask):
                if task.hard:
                    if task.quaternion is None:
                        raise PeerUnsupportedError(
                            f"{peer}: hard position-only PoseTask {task.name!r}: the peer's "
                            "equality constraints take all six rows of a frame task")
                    self.hard_poses.append(task)
                else:
                    self.poses.append((task, weights[id(task)]))
            elif isinstance(task, PostureTask):
                self.postures.append((task, weights[id(task)]))
            elif isinstance(task, JointLimits):
                if self.limits is not None:
                    raise PeerUnsupportedError(f"{peer}: more than one JointLimits task")
                self.limits = task
            elif isinstance(task, ObstacleAvoidance):
                if task.direct_pairs:
                    raise PeerUnsupportedError(
                        f"{peer}: ObstacleAvoidance {task.name!r} is fed avoidance points "
                        "directly (from_pairs): there is no geometry to pose")
                self.avoidance.append(task)
            else:
                raise PeerUnsupportedError(
                    f"{peer}: task {task.name!r} of type {type(task).__name__} has no "
                    "counterpart in the peer library")
        if not (self.poses or self.hard_poses or self.postures):
            raise PeerUnsupportedError(f"{peer}: no pose or posture task to pose")
        params = {(t.rho0, t.rho_s, t.xi) for t in self.avoidance}
        if len(params) > 1:
            raise PeerUnsupportedError(
                f"{peer}: obstacle avoidance tasks with different (rho0, rho_s, xi) "
                f"{sorted(params)}: the peer has one barrier/limit setting")
        self.rho0, self.rho_s, self.xi = next(iter(params)) if params else (0.0, 0.0, 0.0)
        self.obstacles: list[Any] = []
        seen: set[int] = set()
        for task in self.avoidance:
            for o in task.obstacles:
                if id(o) not in seen:
                    seen.add(id(o))
                    self.obstacles.append(o)
        self.shapes: list[Any] = []
        if self.avoidance:
            geometry = self.avoidance[0].geometry
            assert geometry is not None, "ObstacleAvoidance.bind() not called"
            names = geometry.names
            for task in self.avoidance[1:]:
                if task.geometry is None or task.geometry.names != names:
                    raise PeerUnsupportedError(
                        f"{peer}: obstacle avoidance tasks with different robot geometries")
            self.shapes = [s for s in geometry.shapes if s.enabled and s.joint_id > 0]


def _target_step(task: PoseTask, R: np.ndarray, p: np.ndarray, dt: float) -> pin.SE3:
    """T_b · exp₆(dt · [Rᵀṗ; Rᵀω]) for the task's desired velocity at pose (R, p)."""
    x, y, z, w = pin.Quaternion(R).coeffs()
    xdot = task.desired_velocity(p, np.array([w, x, y, z]))
    xi = np.zeros(6)
    xi[:3] = R.T @ xdot[:3]
    if xdot.shape[0] == 6:
        xi[3:] = R.T @ xdot[3:]
    xi *= dt
    return pin.SE3(R, p) * pin.exp6(xi)


class _PeerBase:
    """What both adapters share: the protocol, the task bookkeeping, timing."""

    peer = "peer"

    def __init__(
        self,
        scenario_or_robot: Any,
        tasks: Sequence[Task] | None,
        solver: str,
        *,
        dt: float | None,
        damping: float | None,
        priority_weight: float,
    ) -> None:
        from taskqp.sim.scenario import Scenario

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
        tasks = as_task_list(tasks)
        self.robot = robot
        self.tasks = tasks
        self.dt = as_float("dt", 0.01 if dt is None else dt, minimum=0.0, strict=True)
        self.damping = as_float("damping", 0.01 if damping is None else damping, minimum=0.0)
        self.priority_weight = priority_weight
        self.qp_solver = str(solver)
        self.solver_name = f"{self.peer}/{solver}"
        import qpsolvers

        if self.qp_solver not in qpsolvers.available_solvers:
            raise SolverError(f"{self.peer}: QP solver {solver!r} is not available to qpsolvers "
                              f"({', '.join(qpsolvers.available_solvers)})")
        for task in tasks:
            task.bind(robot)
        self.problem = _Problem(robot, tasks, priority_weight, self.peer)
        self.last_status = "none"
        self.last_cycle_us: float | None = None
        self.cycles = 0
        self.failures = 0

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
        except PeerError:
            raise
        except Exception as exc:  # NoSolutionFound and the back-ends' own errors
            qdot = np.zeros(self.robot.nv)
            status = f"fallback:safe_stop({type(exc).__name__})"
            self.failures += 1
        self.last_cycle_us = (time.perf_counter() - t0) * 1e6
        if not np.all(np.isfinite(qdot)):
            qdot = np.zeros(self.robot.nv)
            status = "fallback:safe_stop(non-finite)"
        self.last_status = status
        self.cycles += 1
        return qdot

    def _solve(self, q: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.robot.name!r}, {len(self.tasks)} tasks, "
                f"solver={self.qp_solver!r})")


# -------------------------------------------------------------------- pink
class _DropPinkLimitWarning(logging.Filter):
    """pink's check_limits logs on the root logger every cycle a joint is out of range."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Value %f at index %d is out of limits")


_PINK_FILTER = _DropPinkLimitWarning()


def _se3(R: np.ndarray, p: np.ndarray) -> pin.SE3:
    return pin.SE3(np.asarray(R, dtype=float), np.asarray(p, dtype=float))


def _pink_obstacle_geometry(obstacle: Any) -> Any:
    from taskqp.geometry.obstacles import PointCloud

    if isinstance(obstacle, PointCloud):
        return obstacle.octree() if not obstacle.is_empty else None
    return obstacle.geometry


class PinkController(_PeerBase):
    """taskqp's task stack posed to ``pink.solve_ik`` (see the module docstring).

    Parameters
    ----------
    scenario_or_robot : Scenario or Robot
        A Scenario (robot, tasks, dt and damping taken from it) or a Robot.
    tasks : sequence of Task, optional
        The task stack (required with a Robot; overrides the scenario's).
    solver : str
        qpsolvers back-end for pink (``"daqp"``, ``"proxqp"``, ``"osqp"``, ...).
    dt : float, optional
        Control period (s); :func:`taskqp.sim.simulate` sets it.
    damping : float, optional
        taskqp's λ; pink's damping is λ².
    priority_weight : float
        Weight factor per priority level below the highest (see :func:`flatten_weights`).
    """

    peer = "pink"

    def __init__(
        self,
        scenario_or_robot: Any,
        tasks: Sequence[Task] | None = None,
        solver: str = "daqp",
        *,
        dt: float | None = None,
        damping: float | None = None,
        priority_weight: float = 1e-4,
    ) -> None:
        pink = _import("pink")
        super().__init__(scenario_or_robot, tasks, solver, dt=dt, damping=damping,
                         priority_weight=priority_weight)
        self._pink = pink
        robot, prob = self.robot, self.problem
        model = robot.model
        logging.getLogger().addFilter(_PINK_FILTER)
        self._frames: list[tuple[PoseTask, Any, int]] = []
        self._constraints: list[tuple[PoseTask, Any, int]] = []
        for task, w in prob.poses:
            c = float(math.sqrt(w))
            ft = pink.tasks.FrameTask(task.frame, position_cost=c,
                                      orientation_cost=c if task.oriented else 0.0, gain=1.0)
            self._frames.append((task, ft, robot.frame_id(task.frame)))
        for task in prob.hard_poses:
            ft = pink.tasks.FrameTask(task.frame, position_cost=1.0, orientation_cost=1.0,
                                      gain=1.0)
            self._constraints.append((task, ft, robot.frame_id(task.frame)))
        self._postures: list[tuple[PostureTask, Any]] = []
        for task, w in prob.postures:
            pt = pink.tasks.PostureTask(cost=float(math.sqrt(w)), gain=0.0)
            self._postures.append((task, pt))
        self._pink_tasks = [ft for _, ft, _ in self._frames] + [pt for _, pt in self._postures]
        self.limits: list[Any] = []
        jl = prob.limits
        if jl is not None:
            if jl.position:
                lim_model = pin.Model(model)
                lim_model.lowerPositionLimit = robot.lower + jl.margin
                lim_model.upperPositionLimit = robot.upper - jl.margin
                self.limits.append(pink.limits.ConfigurationLimit(lim_model,
                                                                  config_limit_gain=jl.gain))
            if jl.velocity:
                vmax = robot.velocity_limit * jl.velocity_scale
                vmax = np.where(vmax > 0, vmax, 1e21)
                self.limits.append(pink.limits.VelocityLimit(model, velocity_limit=vmax))
        self.barriers: list[Any] = []
        collision_model = collision_data = None
        self._obstacle_geoms: list[tuple[Any, int, int, int]] = []
        if prob.avoidance:
            collision_model = self._collision_model()
            collision_data = pin.GeometryData(collision_model)
            npairs = len(collision_model.collisionPairs)
            if npairs:
                gamma = prob.xi / (prob.rho0 - prob.rho_s)
                self.barriers.append(pink.barriers.SelfCollisionBarrier(
                    npairs, gain=gamma, safe_displacement_gain=0.0, d_min=prob.rho_s))
        self.collision_model = collision_model
        q0 = robot.neutral()
        self.configuration = pink.Configuration(model, model.createData(), q0,
                                                collision_model=collision_model,
                                                collision_data=collision_data)

    def _collision_model(self) -> pin.GeometryModel:
        """Obstacles (on the universe joint) first, then the robot shapes; all pairs."""
        prob = self.problem
        gm = pin.GeometryModel()
        obstacle_ids = []
        for i, o in enumerate(prob.obstacles):
            geom = _pink_obstacle_geometry(o)
            if geom is None:
                continue
            go = pin.GeometryObject(f"taskqp_obstacle_{i}", 0, _se3(o.rotation, o.position), geom)
            gid = gm.addGeometryObject(go)
            obstacle_ids.append(gid)
            self._obstacle_geoms.append((o, gid, o.version, o.geometry_version))
        robot_ids = []
        for k, s in enumerate(prob.shapes):
            M = s.placement
            go = pin.GeometryObject(f"taskqp_robot_{k}_{s.name}", int(s.joint_id),
                                    _se3(M[:3, :3], M[:3, 3]), s.geometry)
            robot_ids.append(gm.addGeometryObject(go))
        for a in obstacle_ids:
            for b in robot_ids:
                gm.addCollisionPair(pin.CollisionPair(a, b))
        return gm

    def _update_obstacles(self) -> None:
        gm = self.collision_model
        rebuilt = False
        for k, (o, gid, version, gversion) in enumerate(self._obstacle_geoms):
            if o.version == version:
                continue
            go = gm.geometryObjects[gid]
            go.placement = _se3(o.rotation, o.position)
            if o.geometry_version != gversion:
                geom = _pink_obstacle_geometry(o)
                if geom is not None:
                    go.geometry = geom
                rebuilt = True
            self._obstacle_geoms[k] = (o, gid, o.version, o.geometry_version)
        if rebuilt:
            self.configuration.collision_data = pin.GeometryData(gm)

    def _solve(self, q: np.ndarray) -> np.ndarray:
        pink = self._pink
        conf = self.configuration
        dt = self.dt
        if self._obstacle_geoms:
            self._update_obstacles()
        conf.update(q)
        oMf = conf.data.oMf
        for task, ft, fid in self._frames:
            M = oMf[fid]
            ft.set_target(_target_step(task, M.rotation, M.translation, dt))
        for task, ft, fid in self._constraints:
            M = oMf[fid]
            ft.set_target(_target_step(task, M.rotation, M.translation, dt))
        for task, pt in self._postures:
            alpha = task.gain * dt
            if alpha <= 1.0:
                pt.gain = alpha
                pt.set_target(task.target_q)
            else:  # one-step target with gain 1
                pt.gain = 1.0
                pt.set_target(q + alpha * self.robot.difference(q, task.target_q))
        for barrier in self.barriers:
            barrier._Barrier__q_cache = None  # rows depend on the obstacles too
        constraints = [ft for _, ft, _ in self._constraints] or None
        return pink.solve_ik(conf, self._pink_tasks, dt, solver=self.qp_solver,
                             damping=self.damping**2, limits=self.limits,
                             barriers=self.barriers or None, constraints=constraints,
                             safety_break=False)


# -------------------------------------------------------------------- mink
_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}
_INERTIAL = ('<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/>'
             '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>')


def _body_name(robot: Robot, jid: int, generated: bool) -> str:
    """The URDF link (MuJoCo body) carried by pinocchio joint ``jid``."""
    model = robot.model
    if generated:
        return "taskqp_base" if jid == 0 else f"taskqp_body_{model.names[jid]}"
    for f in model.frames:
        if (f.type == pin.FrameType.BODY and f.parentJoint == jid
                and f.placement.isIdentity(1e-12)):
            return str(f.name)
    raise PeerUnsupportedError(f"mink: no URDF link found for joint {model.names[jid]!r}")


def urdf_from_model(model: pin.Model, name: str = "robot") -> str:
    """A URDF text of a pinocchio model of revolute/prismatic joints (kinematics only).

    Links are ``taskqp_base`` and ``taskqp_body_<joint>`` (unit inertia, no
    geometry); each joint's origin is its pinocchio joint placement. Used to
    load taskqp's DH robots into MuJoCo for mink.
    """
    out = [f'<robot name="{name}">', f'<link name="taskqp_base">{_INERTIAL}</link>']
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        short = joint.shortname()
        m = re.fullmatch(r"JointModel([RP])([XYZ])", short)
        if m:
            kind = "revolute" if m.group(1) == "R" else "prismatic"
            axis = _AXES[m.group(2)]
        elif short in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
            kind = "revolute" if "Revolute" in short else "prismatic"
            axis = tuple(float(a) for a in joint.extract().axis)
        else:
            raise PeerUnsupportedError(f"urdf_from_model: joint {model.names[jid]!r} of type "
                                       f"{short} has no URDF counterpart here")
        parent = model.parents[jid]
        pname = "taskqp_base" if parent == 0 else f"taskqp_body_{model.names[parent]}"
        cname = f"taskqp_body_{model.names[jid]}"
        M = model.jointPlacements[jid]
        xyz = " ".join(repr(float(v)) for v in M.translation)
        rpy = " ".join(repr(float(v)) for v in pin.rpy.matrixToRpy(M.rotation))
        i = joint.idx_q
        lo, hi = float(model.lowerPositionLimit[i]), float(model.upperPositionLimit[i])
        vel = float(model.velocityLimit[joint.idx_v])
        out.append(f'<link name="{cname}">{_INERTIAL}</link>')
        out.append(
            f'<joint name="{model.names[jid]}" type="{kind}"><parent link="{pname}"/>'
            f'<child link="{cname}"/><origin xyz="{xyz}" rpy="{rpy}"/>'
            f'<axis xyz="{" ".join(repr(a) for a in axis)}"/>'
            f'<limit lower="{lo!r}" upper="{hi!r}" velocity="{vel!r}" effort="1.0"/></joint>')
    out.append("</robot>")
    return "\n".join(out)


def _urdf_for_mujoco(robot: Robot) -> tuple[str, bool]:
    """(URDF text, generated?) — the robot's own URDF file when it has one."""
    src = Path(robot.source) if robot.source else None
    if src is not None and src.suffix.lower() == ".urdf" and src.is_file():
        text = src.read_text()
        text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
        text = re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)
        text = re.sub(r"<mimic[^>]*/>", "", text)
        keep = set(robot.joint_names)

        def fix(m: re.Match[str]) -> str:
            name, kind = m.group(1), m.group(2)
            if kind in ("revolute", "prismatic", "continuous") and name not in keep:
                return m.group(0).replace(f'type="{kind}"', 'type="fixed"')
            return m.group(0)

        text = re.sub(r'<joint\s+name="([^"]+)"\s+type="([^"]+)"', fix, text)
        return text, False
    return urdf_from_model(robot.model, robot.name), True


def _convex_vertices(geometry: Any) -> np.ndarray:
    pts = geometry.points() if callable(getattr(geometry, "points", None)) else geometry.points
    return np.array([np.asarray(p, dtype=float) for p in pts]).reshape(-1, 3)


def _add_geom(spec: Any, parent: Any, name: str, kind: str, geometry: Any, R: np.ndarray,
              p: np.ndarray, shape: Any = None) -> None:
    """A MuJoCo geom for one coal geometry at pose (R, p) in ``parent``'s frame."""
    import coal
    import mujoco

    G = mujoco.mjtGeom
    g = parent.add_geom()
    g.name = name
    if shape is not None and kind in ("capsule", "sphere"):
        if kind == "sphere" or np.allclose(shape.p0, shape.p1):
            g.type = G.mjGEOM_SPHERE
            g.size = [shape.radius, 0.0, 0.0]
            g.pos = shape.p0
        else:
            g.type = G.mjGEOM_CAPSULE
            g.size = [shape.radius, 0.0, 0.0]
            g.fromto = np.concatenate([shape.p0, shape.p1])
        return
    g.pos = np.asarray(p, dtype=float)
    g.quat = matrix_to_quaternion(R)
    if isinstance(geometry, coal.Sphere):
        g.type, g.size = G.mjGEOM_SPHERE, [geometry.radius, 0.0, 0.0]
    elif isinstance(geometry, coal.Capsule):
        g.type, g.size = G.mjGEOM_CAPSULE, [geometry.radius, geometry.halfLength, 0.0]
    elif isinstance(geometry, coal.Cylinder):
        g.type, g.size = G.mjGEOM_CYLINDER, [geometry.radius, geometry.halfLength, 0.0]
    elif isinstance(geometry, coal.Box):
        g.type, g.size = G.mjGEOM_BOX, np.asarray(geometry.halfSide, dtype=float)
    elif isinstance(geometry, coal.ConvexBase):
        mesh = spec.add_mesh()
        mesh.name = f"{name}_mesh"
        mesh.uservert = _convex_vertices(geometry).reshape(-1)
        g.type = G.mjGEOM_MESH
        g.meshname = mesh.name
    else:
        raise PeerUnsupportedError(f"mink: shape {name!r} ({type(geometry).__name__}) has no "
                                   "MuJoCo geom counterpart (a triangle surface or a point "
                                   "cloud would be convexified)")


def _mujoco_obstacle(spec: Any, i: int, obstacle: Any) -> str:
    """A mocap body carrying the obstacle's geom; returns the body name."""
    import mujoco

    from taskqp.geometry.obstacles import Plane, PointCloud

    if isinstance(obstacle, PointCloud):
        raise PeerUnsupportedError(f"mink: obstacle {obstacle.name!r} is a point cloud; MuJoCo "
                                   "has no point-cloud geom")
    body = spec.worldbody.add_body()
    body.name = f"taskqp_obstacle_{i}"
    body.mocap = True
    if isinstance(obstacle, Plane):
        g = body.add_geom()
        g.name = f"taskqp_obstacle_{i}_geom"
        g.type = mujoco.mjtGeom.mjGEOM_PLANE
        g.size = [0.0, 0.0, 1.0]
        return body.name
    _add_geom(spec, body, f"taskqp_obstacle_{i}_geom", "", obstacle.geometry, np.eye(3),
              np.zeros(3))
    return body.name


def _plane_pose(obstacle: Any) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo plane pose: local z along the free direction, origin on the plane."""
    from taskqp.spatial import matrix_to_quaternion, z_to_direction

    free = obstacle.free_direction
    point = obstacle.offset * obstacle.normal
    return point, matrix_to_quaternion(z_to_direction(free))


def mujoco_model(
    robot: Robot,
    *,
    frames: Sequence[str] = (),
    shapes: Sequence[Any] = (),
    obstacles: Sequence[Any] = (),
) -> tuple[Any, dict[str, Any]]:
    """The robot as a MuJoCo model for mink, plus what was added to it.

    The robot's own URDF (meshes stripped, joints taskqp locked made fixed,
    ``fusestatic="false"``) or, for a DH robot, :func:`urdf_from_model`.
    Adds a site ``taskqp_<frame>`` per pinocchio frame in ``frames``, a geom
    per robot shape (:class:`taskqp.geometry.robot_geometry.RobotShape`) on its link, and a
    mocap body with a geom per obstacle. Raises PeerUnsupportedError when the
    MuJoCo forward kinematics of the sites differ from pinocchio's by more
    than 1e-9 m (then retries with the URDF written from the pinocchio model).

    Returns ``(model, info)``; ``info`` has ``sites`` (frame -> site name),
    ``robot_geoms``, ``obstacle_bodies`` (names), ``perm`` (MuJoCo qpos index
    of each taskqp joint) and ``generated`` (bool).
    """
    import mujoco

    _import("mink")
    text, generated = _urdf_for_mujoco(robot)
    last_error = ""
    for attempt in range(2):
        if attempt == 1:
            if generated:
                break
            text, generated = urdf_from_model(robot.model, robot.name), True
        text2 = re.sub(r"(<robot[^>]*>)",
                       r'\1<mujoco><compiler fusestatic="false" discardvisual="true"/></mujoco>',
                       text, count=1)
        try:
            spec = mujoco.MjSpec.from_string(text2)
        except Exception as exc:
            last_error = f"MuJoCo could not load the URDF: {exc}"
            continue
        model_pin = robot.model
        info: dict[str, Any] = {"sites": {}, "robot_geoms": [], "obstacle_bodies": [],
                                "generated": generated}
        try:
            for frame in dict.fromkeys(frames):
                f = model_pin.frames[robot.frame_id(frame)]
                body = spec.body(_body_name(robot, int(f.parentJoint), generated))
                if body is None:
                    raise PeerUnsupportedError(f"mink: no MuJoCo body for frame {frame!r}")
                site = body.add_site()
                site.name = f"taskqp_{frame}"
                site.pos = np.array(f.placement.translation)
                site.quat = matrix_to_quaternion(f.placement.rotation)
                info["sites"][frame] = site.name
            for k, s in enumerate(shapes):
                body = spec.body(_body_name(robot, int(s.joint_id), generated))
                if body is None:
                    raise PeerUnsupportedError(f"mink: no MuJoCo body for shape {s.name!r}")
                name = f"taskqp_robot_{k}"
                _add_geom(spec, body, name, s.kind, s.geometry, s.placement[:3, :3],
                          s.placement[:3, 3], s)
                info["robot_geoms"].append(name)
            for i, o in enumerate(obstacles):
                info["obstacle_bodies"].append(_mujoco_obstacle(spec, i, o))
            model = spec.compile()
        except PeerUnsupportedError:
            raise
        except Exception as exc:
            last_error = f"MuJoCo could not build the model: {exc}"
            continue
        names = [model.joint(j).name for j in range(model.njnt)]
        if sorted(names) != sorted(robot.joint_names) or model.nq != robot.nq:
            last_error = (f"MuJoCo joints {names} do not match taskqp's {robot.joint_names}")
            continue
        perm = np.array([model.jnt_qposadr[model.joint(n).id] for n in robot.joint_names])
        info["perm"] = perm
        if _fk_matches(robot, model, perm, info["sites"]):
            return model, info
        last_error = "MuJoCo forward kinematics differ from pinocchio's"
    raise PeerUnsupportedError(f"mink: robot {robot.name!r}: {last_error}")


def _fk_matches(robot: Robot, model: Any, perm: np.ndarray, sites: dict[str, str]) -> bool:
    import mujoco

    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    pdata = robot.model.createData()
    for _ in range(3):
        q = rng.uniform(lo, hi)
        data.qpos[perm] = q
        mujoco.mj_kinematics(model, data)
        pin.framesForwardKinematics(robot.model, pdata, q)
        for frame, site in sites.items():
            M = pdata.oMf[robot.frame_id(frame)]
            sid = model.site(site).id
            if np.abs(data.site_xpos[sid] - M.translation).max() > 1e-9:
                return False
            if np.abs(data.site_xmat[sid].reshape(3, 3) - M.rotation).max() > 1e-9:
                return False
    return True


CollisionGain = Literal["matched", "documented"]


class MinkController(_PeerBase):
    """taskqp's task stack posed to ``mink.solve_ik`` (see the module docstring).

    Parameters are those of :class:`PinkController`, plus ``collision_gain``:
    ``"matched"`` (default) sets CollisionAvoidanceLimit's gain so that its
    bound is taskqp's velocity damper (compensating its division by dt);
    ``"documented"`` uses the gain its documentation implies.
    """

    peer = "mink"

    def __init__(
        self,
        scenario_or_robot: Any,
        tasks: Sequence[Task] | None = None,
        solver: str = "daqp",
        *,
        dt: float | None = None,
        damping: float | None = None,
        priority_weight: float = 1e-4,
        collision_gain: CollisionGain = "matched",
    ) -> None:
        mink = _import("mink")
        import mujoco

        super().__init__(scenario_or_robot, tasks, solver, dt=dt, damping=damping,
                         priority_weight=priority_weight)
        if collision_gain not in ("matched", "documented"):
            raise InputError(f"collision_gain: expected 'matched' or 'documented', got "
                             f"{collision_gain!r}")
        self.collision_gain = collision_gain
        self._mink = mink
        self._mujoco = mujoco
        robot, prob = self.robot, self.problem
        frames = [t.frame for t, _ in prob.poses] + [t.frame for t in prob.hard_poses]
        model, info = mujoco_model(robot, frames=frames, shapes=prob.shapes,
                                   obstacles=prob.obstacles)
        self.model, self.info = model, info
        self._perm = info["perm"]
        self._identity = bool(np.array_equal(self._perm, np.arange(robot.nq)))
        q0 = robot.neutral()
        self.configuration = mink.Configuration(model, self._to_mj(q0))
        self._frames: list[tuple[PoseTask, Any, int]] = []
        self._constraints: list[tuple[PoseTask, Any, int]] = []
        for task, w in prob.poses:
            c = float(math.sqrt(w))
            site = info["sites"][task.frame]
            ft = mink.FrameTask(site, "site", position_cost=c,
                                orientation_cost=c if task.oriented else 0.0, gain=1.0)
            self._frames.append((task, ft, model.site(site).id))
        for task in prob.hard_poses:
            site = info["sites"][task.frame]
            ft = mink.FrameTask(site, "site", position_cost=1.0, orientation_cost=1.0, gain=1.0)
            self._constraints.append((task, ft, model.site(site).id))
        self._postures: list[tuple[PostureTask, Any]] = []
        for task, w in prob.postures:
            pt = mink.PostureTask(model, cost=float(math.sqrt(w)), gain=0.0)
            self._postures.append((task, pt))
        self._mink_tasks = [ft for _, ft, _ in self._frames] + [pt for _, pt in self._postures]
        self.limits: list[Any] = []
        jl = prob.limits
        if jl is not None:
            if jl.position:
                self.limits.append(mink.ConfigurationLimit(
                    model, gain=jl.gain, min_distance_from_limits=jl.margin))
            if jl.velocity:
                vmax = robot.velocity_limit * jl.velocity_scale
                velocities = {n: float(v) for n, v in zip(robot.joint_names, vmax, strict=True)
                              if v > 0 and math.isfinite(v)}
                if velocities:
                    self.limits.append(mink.VelocityLimit(model, velocities))
        self.collision_limit: Any = None
        self._mocap: list[tuple[Any, int, int]] = []
        if prob.avoidance and info["robot_geoms"] and info["obstacle_bodies"]:
            obstacle_geoms = [f"{b}_geom" for b in info["obstacle_bodies"]]
            self.collision_limit = mink.CollisionAvoidanceLimit(
                model, [(info["robot_geoms"], obstacle_geoms)], gain=self._collision_gain(),
                minimum_distance_from_collisions=prob.rho_s,
                collision_detection_distance=prob.rho0)
            self.limits.append(self.collision_limit)
            for o, b in zip(prob.obstacles, info["obstacle_bodies"], strict=True):
                self._mocap.append((o, int(model.body_mocapid[model.body(b).id]), -1))
            self._update_obstacles()

    def _collision_gain(self) -> float:
        prob = self.problem
        slope = prob.xi / (prob.rho0 - prob.rho_s)  # 1/s
        return slope * self.dt**2 if self.collision_gain == "matched" else slope * self.dt

    def _to_mj(self, q: np.ndarray) -> np.ndarray:
        if self._identity:
            return np.array(q, dtype=float)
        out = np.empty(self.robot.nq)
        out[self._perm] = q
        return out

    def _update_obstacles(self) -> None:
        from taskqp.geometry.obstacles import Plane

        data = self.configuration.data
        for k, (o, mid, version) in enumerate(self._mocap):
            if o.version == version:
                continue
            if isinstance(o, Plane):
                pos, quat = _plane_pose(o)
            else:
                pos, quat = o.position, o.quaternion
            data.mocap_pos[mid] = pos
            data.mocap_quat[mid] = quat
            self._mocap[k] = (o, mid, o.version)

    def _solve(self, q: np.ndarray) -> np.ndarray:
        mink = self._mink
        conf = self.configuration
        dt = self.dt
        if self._mocap:
            self._update_obstacles()
            self.collision_limit.gain = self._collision_gain()
        qm = self._to_mj(q)
        conf.update(qm)
        data = conf.data
        for task, ft, sid in (*self._frames, *self._constraints):
            R = data.site_xmat[sid].reshape(3, 3)
            T = _target_step(task, R, data.site_xpos[sid], dt)
            ft.set_target(mink.SE3(wxyz_xyz=np.concatenate([matrix_to_quaternion(T.rotation),
                                                              T.translation])))
        for task, pt in self._postures:
            alpha = task.gain * dt
            target = self._to_mj(task.target_q)
            if alpha <= 1.0:
                pt.gain = alpha
                pt.set_target(target)
            else:
                pt.gain = 1.0
                pt.set_target(qm + alpha * (target - qm))
        constraints = [ft for _, ft, _ in self._constraints] or None
        v = mink.solve_ik(conf, self._mink_tasks, dt, self.qp_solver,
                          damping=self.damping**2, safety_break=False, limits=self.limits,
                          constraints=constraints)
        return v if self._identity else np.asarray(v)[self._perm]

