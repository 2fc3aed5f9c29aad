r"""Adapters that pose taskqp's task objects to the peer libraries pink and mink.

:class:`PinkController` and :class:`MinkController` implement the
controller-like protocol :func:`taskqp.sim.simulate` accepts (``robot``,
``tasks``, ``dt``, ``step(q, t) -> q̇``, ``last_status``, ``solver_name``,
``last_cycle_us``). Every cycle they read taskqp's own task objects — the
PoseTask's target, frame, gains, bounds and feed-forward, the PostureTask's
target, the JointLimits options, the ObstacleAvoidance obstacles and their
current poses, any other task's error and Jacobian — and pose the same
problem to the peer's ``solve_ik``: same robot model (the pinocchio model
itself for pink; for mink the same URDF loaded into MuJoCo, or for DH robots
a URDF written from the same pinocchio model, checked against pinocchio's
forward kinematics to 1e-9 at start), same frame, same weights. pink, mink
and mujoco are imported lazily: without them the adapters raise
:class:`PeerUnavailableError` (install ``taskqp[peers]``).

This module gathers the adapters' names: the common mapping is in
:mod:`taskqp.eval.peer_common`, the adapters in :mod:`taskqp.eval.pink_adapter`
and :mod:`taskqp.eval.mink_adapter` (their peer-side classes in
:mod:`taskqp.eval.pink_tasks` and :mod:`taskqp.eval.mink_tasks`), the MuJoCo
model in :mod:`taskqp.eval.mujoco_model`.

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
    damper it is active at every distance, not only within ρ₀. pink's
    Barrier base class caches its rows while ``np.allclose(q, q_previous)``
    holds, which ignores moving obstacles and slow joints; the adapter's
    :class:`~taskqp.eval.pink_tasks.ObstacleBarrier` (a SelfCollisionBarrier)
    recomputes them in every solve through the barrier's public
    ``compute_barrier`` and ``compute_jacobian``.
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
* A hard PoseTask becomes an equality constraint (``constraints=``); a hard
  position-only one (three rows: a peer's FrameTask constrains six) is posed
  through the generic rows below.
* Any other Task — one that implements ``error`` and ``jacobian`` and keeps
  the base class's ``terms`` — is posed through its error and Jacobian as a
  custom task of the peer (``pink.tasks.Task`` and ``mink.Task`` subclasses in
  :mod:`taskqp.eval.pink_tasks` and :mod:`taskqp.eval.mink_tasks`). taskqp's
  error is desired − current with J = ∂x/∂q; the peers' is current − desired
  with J = ∂e/∂q, commanded as ``J Δq = −α e``. The adapter hands them
  ``e_p = −dt · ẋ`` (ẋ = ``task.velocity(e)``: taskqp's gain, row groups,
  bounds and feed-forward), ``J_p = J``, gain α = 1 and cost √w (w after the
  flattening above), so ``J_p Δq = −α e_p`` is ``J q̇ = ẋ`` and the term is
  dt² × taskqp's ``w ‖J q̇ − ẋ‖²``, like every other term of (2); with
  ``hard=True`` it is an equality constraint. For one group without bound or
  feed-forward this is the peer's own P-law with α = gain · dt. See
  :class:`~taskqp.eval.peer_common.TaskRows`.
* A task that overrides ``terms`` (other than ObstacleAvoidance), or a limit
  other than JointLimits, raises :class:`PeerUnsupportedError`.

Timing
------
``last_cycle_us`` is the wall time of the peer's own work in one cycle: its
kinematics update (``Configuration.update``: FK, Jacobians and, for pink,
the collision-pair distances), the target update and ``solve_ik`` (which
evaluates the generic tasks' rows, taskqp's kinematics included). The
adapter also evaluates taskqp's tasks every cycle, outside that time, so that
the simulation log records the same errors and the same clearance (measured
by taskqp's distance query on the same geometry) for every solver.
"""

from __future__ import annotations

from taskqp.errors import PeerError, PeerUnavailableError, PeerUnsupportedError
from taskqp.eval.mink_adapter import CollisionGain, MinkController
from taskqp.eval.mujoco_model import mujoco_model, urdf_from_model
from taskqp.eval.peer_common import (
    PEERS,
    PeerController,
    TaskRows,
    flatten_weights,
    import_peer,
    peer_available,
)
from taskqp.eval.pink_adapter import PinkController

__all__ = [
    "PEERS",
    "CollisionGain",
    "MinkController",
    "PeerController",
    "PeerError",
    "PeerUnavailableError",
    "PeerUnsupportedError",
    "PinkController",
    "TaskRows",
    "flatten_weights",
    "import_peer",
    "mujoco_model",
    "peer_available",
    "urdf_from_model",
]
