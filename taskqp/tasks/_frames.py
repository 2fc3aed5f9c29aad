"""What the frame tasks share: their arguments, the two rows of a tool axis, pose reporting.

Used by :class:`~taskqp.tasks.orientation.OrientationTask`,
:class:`~taskqp.tasks.axis_align.AxisAlignTask`,
:class:`~taskqp.tasks.look_at.LookAtTask` and
:class:`~taskqp.tasks.relative_frame.RelativeFrameTask`.

The two rows of a tool axis
---------------------------
A tool axis is a unit vector ``axis`` fixed in the frame (its own axes); at
``q`` it points along ``a = R(q)·axis`` in the world. Only the two angular
velocity components perpendicular to ``a`` move it (``ȧ = ω × a``); the one
along ``a`` (the roll about the axis) leaves it where it is. Two unit vectors
``l1``, ``l2`` fixed in the frame complete ``(l1, l2, axis)`` to a right-handed
triad; their world images ``b_i = R(q)·l_i`` span the plane ⊥ ``a`` at every
``q`` (no singular direction: the basis turns with the tool). The rows are the
angular velocity's components on them, ``[b1ᵀ; b2ᵀ] ω`` — the frame's local
angular Jacobian rows along ``l1`` and ``l2``: for ``axis = z``, the x and y
rows in the tool's own axes.

The error is the rotation vector that takes ``a`` to the desired direction
``d`` the short way, ``φ = θ u`` with ``θ = atan2(|a × d|, a · d)`` ∈ [0, π]
and ``u = (a × d)/|a × d|`` (⊥ ``a``), in the same basis:
``e = [b1 · φ, b2 · φ]``, so ``|e| = θ`` (rad). Why the rotation vector and
not ``a × d`` (= ``sin θ u``): both agree to first order, but ``|a × d|``
falls back to 0 as ``θ`` goes from 90° to 180° — the law would slow down as
the misalignment grows and stall at ``a = −d`` with the goal unmet. With
``φ`` the angle itself decreases at the commanded rate: from
``θ̇ = −uᵀω`` (``d cos θ/dt = ȧ·d = ω·(a × d)``) and rows solved exactly,
``[b1ᵀ; b2ᵀ]ω = k e`` gives the component of ω ⊥ ``a`` equal to ``kθu``, so
``θ̇ = −kθ`` from any start (``u`` does not turn: the axis moves in the
plane of ``a`` and ``d``). At ``a = −d`` (``|a × d|`` below 1e-12 with
``a · d < 0``) ``u`` is undefined; ``u = b1`` is taken (every axis ⊥ ``a``
is a shortest way), the error is ``[π, 0]``, finite. The contract's
``ė = −J q̇`` holds to first order in ``θ`` (the basis turns with the roll:
``ḃ_i · φ`` is O(θ)); the angle's own rate ``θ̇ = −(e/θ)ᵀ J q̇`` is exact.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from taskqp.errors import InputError
from taskqp.validation import as_vector, check_extent

if TYPE_CHECKING:
    from taskqp.model.robot import Robot
    from taskqp.tasks.base import Group

__all__ = [
    "TASK_OPTIONS",
    "ToolAxis",
    "as_point",
    "as_unit",
    "bound_frame",
    "frame_goal_met",
    "pose_errors",
    "pose_groups",
    "rotation_between",
    "task_options",
]

#: |a × d| below which the axis counts as parallel to the direction (a = ±d)
PARALLEL = 1e-12

Vec = list[float]

#: the keyword options every frame task passes on to :class:`~taskqp.tasks.base.Task`
TASK_OPTIONS = ("priority", "weight", "hard", "goal", "tolerance", "name")


# ----------------------------------------------------------------- arguments
def as_unit(name: str, value: Any) -> np.ndarray:
    """``value`` (3,) normalised to a unit vector; InputError naming ``name`` when it is
    not 3 finite numbers or its norm is below 1e-9 (no direction)."""
    v = as_vector(name, value, 3)
    norm = math.sqrt(float(v @ v))
    if not norm >= 1e-9:
        raise InputError(f"{name}: must be a non-zero 3-vector (a direction), got {v.tolist()}")
    unit: np.ndarray = v / norm
    return unit


def as_point(name: str, value: Any) -> np.ndarray:
    """A world point (3,) m within ±MAX_EXTENT; InputError naming ``name``."""
    p = as_vector(name, value, 3)
    check_extent(name, p)
    return p


def task_options(options: dict[str, Any], name: str) -> dict[str, Any]:
    """``options`` for :class:`~taskqp.tasks.base.Task` (``name`` when none is given);
    InputError naming an option that is not one of :data:`TASK_OPTIONS`."""
    for key in options:
        if key not in TASK_OPTIONS:
            raise InputError(f"{key}: not an option of this task (the Task options are "
                             f"{', '.join(TASK_OPTIONS)})")
    return {**options, "name": options.get("name") or name}


def bound_frame(robot: Robot, frame: str | None) -> str:
    """``frame`` (None: the robot's end effector), checked against ``robot`` (FrameError)."""
    name = robot.ee_frame if frame is None else frame
    robot.frame_id(name)
    return name


# -------------------------------------------------------------- rotations
def rotation_between(a: Vec, d: Vec, fallback: Vec) -> tuple[Vec, float]:
    """``(φ, θ)``: the world rotation vector taking unit ``a`` to unit ``d`` the short way
    (⊥ ``a``, |φ| = θ ∈ [0, π] rad); at ``a = −d`` the turn is about ``fallback``
    (a unit vector ⊥ ``a``). Plain floats in and out (the per-cycle kernel)."""
    ax, ay, az = a
    dx, dy, dz = d
    cx, cy, cz = ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx
    s = math.sqrt(cx * cx + cy * cy + cz * cz)
    c = ax * dx + ay * dy + az * dz
    theta = math.atan2(s, c)
    if s > PARALLEL:
        k = theta / s
        return [k * cx, k * cy, k * cz], theta
    if c > 0.0:
        return [0.0, 0.0, 0.0], theta
    return [theta * fallback[0], theta * fallback[1], theta * fallback[2]], theta


class ToolAxis:
    """A unit ``axis`` fixed in a frame and the triad ``(l1, l2, axis)`` around it.

    :meth:`update` takes the frame's world rotation and gives the world axis ``a`` and
    the basis ``b1, b2`` of the plane ⊥ ``a`` (module docstring); :meth:`error` the two
    components of the rotation vector taking ``a`` to a direction, and the angle.
    """

    def __init__(self, axis: Any, name: str = "axis") -> None:
        z = as_unit(name, axis)
        # l1: the frame axis least aligned with z, made orthogonal to it; l2 = z × l1
        k = min(range(3), key=lambda i: abs(float(z[i])))
        l1 = -z[k] * z
        l1[k] += 1.0
        l1 /= np.linalg.norm(l1)
        self.axis = z
        #: columns l1, l2, axis: the local triad (right-handed, l1 × l2 = axis)
        self.local = np.column_stack([l1, np.cross(z, l1), z])
        self.a: Vec = [math.nan] * 3  # world axis of the last update
        self.b1: Vec = [math.nan] * 3
        self.b2: Vec = [math.nan] * 3

    def update(self, rotation: np.ndarray) -> None:
        """World ``b1``, ``b2``, ``a`` for a frame at world ``rotation`` (3, 3)."""
        (b1x, b2x, ax), (b1y, b2y, ay), (b1z, b2z, az) = (rotation @ self.local).tolist()
        self.a, self.b1, self.b2 = [ax, ay, az], [b1x, b1y, b1z], [b2x, b2y, b2z]

    def error(self, d: Vec) -> tuple[float, float, float]:
        """``(b1·φ, b2·φ, θ)``: the rotation taking the axis to unit ``d``, in the basis."""
        phi, theta = rotation_between(self.a, d, self.b1)
        b1, b2 = self.b1, self.b2
        return (b1[0] * phi[0] + b1[1] * phi[1] + b1[2] * phi[2],
                b2[0] * phi[0] + b2[1] * phi[1] + b2[2] * phi[2], theta)


# -------------------------------------------------------------- reporting
def pose_groups(kv: float, v_max: float | None, kw: float, w_max: float | None,
                angular: tuple[int, int] | None) -> tuple[Group, ...]:
    """Row groups of a frame task: rows 0–2 linear (``kv``, ``v_max``), then the angular
    rows ``angular`` = (start, stop) with ``kw``, ``w_max`` (None: no angular rows)."""
    linear: Group = (0, 3, kv, v_max)
    return (linear,) if angular is None else (linear, (*angular, kw, w_max))


def pose_errors(e: np.ndarray | None, angle: float | None) -> dict[str, float]:
    """``position_error`` = ‖e[:3]‖ (m) and, unless ``angle`` is None, ``orientation_error``
    = ``angle`` (rad); empty before the first cycle (``e`` None)."""
    if e is None:
        return {}
    x, y, z = e[:3].tolist()
    out = {"position_error": math.sqrt(x * x + y * y + z * z)}
    if angle is not None:
        out["orientation_error"] = angle
    return out


def frame_goal_met(errors: dict[str, float], tolerance: float | None,
                   position_tolerance: float, orientation_tolerance: float) -> bool:
    """Whether reported errors are within the tolerances: ``position_error`` (m) within
    ``position_tolerance``, ``orientation_error`` (rad) within ``orientation_tolerance``;
    the task's own ``tolerance``, when given, replaces the first of them it reports.
    False before any cycle (no errors) and for a NaN error."""
    if not errors:
        return False
    pos, ori = position_tolerance, orientation_tolerance
    if tolerance is not None:
        if "position_error" in errors:
            pos = tolerance
        else:
            ori = tolerance
    return errors.get("position_error", 0.0) <= pos and errors.get("orientation_error", 0.0) <= ori
