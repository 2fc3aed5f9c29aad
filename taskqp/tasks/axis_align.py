"""5-D frame task: a point and one tool axis, the roll about that axis free."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from taskqp import laws
from taskqp.errors import InputError
from taskqp.stack import Marker, MarkerKind
from taskqp.tasks._frames import (
    ToolAxis,
    as_point,
    as_unit,
    bound_frame,
    frame_goal_met,
    pose_errors,
    pose_groups,
    task_options,
)
from taskqp.tasks.base import Group, Task, contract_terms
from taskqp.terms import Constraint, Objective, Sense, Term
from taskqp.validation import as_float, as_optional_float, as_vector

if TYPE_CHECKING:
    from taskqp.model.robot import Robot

__all__ = ["AxisAlignTask"]

_FRAME_PLACEMENT = pin.updateFramePlacement  # returns data.oMf[fid] without a copy
_FRAME_JACOBIAN = pin.getFrameJacobian
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_bound = laws.bound_floats


class AxisAlignTask(Task):
    """A frame's origin to ``position`` and its tool ``axis`` along ``direction``: 5 rows.

    The roll about the axis is left free (a drilling hole, a spray nozzle, a
    screwdriver: one spare degree of freedom over a full pose). With
    a = R(q)·``axis`` the tool axis in the world and b1, b2 = R(q)·l1, R(q)·l2
    the frame-fixed basis of the plane ⊥ a (:mod:`taskqp.tasks._frames`)::

        e = [p_d − p ;  b1·φ ;  b2·φ]      φ = θ u, the rotation taking a to d
        J = [J_v ;  b1ᵀ J_ω ;  b2ᵀ J_ω]    (5, nv)

    with J_v, J_ω the world-aligned frame Jacobian rows, θ = ∠(a, d) ∈ [0, π]
    (rad) and u = (a × d)/|a × d|. ẋ = [bound(kv e_p, v_max); bound(kw e_a,
    w_max)] (Eqs 3.8/3.10 with the bounds of 3.12/3.13: ``kv``, ``kw`` 1/s,
    ``v_max`` m/s, ``w_max`` rad/s). Signs: e is desired − current; the angular
    rows are the components of ω ⊥ a, and θ̇ = −(e_a/θ)ᵀ J_a q̇ exactly, so
    rows met as asked, ω⊥ = kw θ u, turn the axis straight at d with
    θ̇ = −kw θ (the bound w_max scales ω, not its direction) — from 90° or from
    a = −d alike (there the turn is about b1: e_a = [π, 0], no NaN);
    ė = −J q̇ holds to first order in θ (the contract's sign).

    ``axis`` is a unit vector in the frame's own axes (normalised; default the
    tool z), ``direction`` a world direction (normalised), ``position`` m.
    The run's goal: position within ``position_tolerance`` (m) and the axis
    angle θ within ``orientation_tolerance`` (rad). Reports ``position_error``
    (m) and ``orientation_error`` (θ, rad); ``tolerance`` (m) replaces the position one.
    Task options: :data:`~taskqp.tasks._frames.TASK_OPTIONS`.
    """

    has_goal = True

    def __init__(self, frame: str | None, position: Any, direction: Any,
                 axis: Any = (0.0, 0.0, 1.0), kv: float = 1.0, kw: float = 1.0,
                 v_max: float | None = None, w_max: float | None = None,
                 **options: Any) -> None:
        kv = as_float("kv", kv, minimum=0.0)
        super().__init__(gain=kv, v_max=v_max, **task_options(options, "axis_align"))
        self.frame = frame
        self.kv = self.gain
        self.kw = as_float("kw", kw, minimum=0.0)
        self.w_max = as_optional_float("w_max", w_max, minimum=0.0, strict=True)
        self.tool = ToolAxis(axis, "axis")
        self.axis = self.tool.axis
        self.position = as_point("position", position)
        self.direction = as_unit("direction", direction)
        self.angle = float("nan")  # θ of the last cycle (rad)
        self._omega_d: np.ndarray | None = None  # ω_d of the feed-forward (rad/s)
        self._rows = np.zeros((5, 6))  # J = rows @ [J_v; J_ω]
        self._rows[:3, :3] = np.eye(3)
        self._fid = -1  # pinocchio frame index (bind)
        cls = type(self)  # a subclass that changes a step of the contract gets the base terms
        self._fused = (cls.error is AxisAlignTask.error and cls.jacobian is AxisAlignTask.jacobian
                       and cls.velocity is Task.velocity and cls.groups is AxisAlignTask.groups)

    def set_target(self, position: Any, direction: Any, velocity: Any = None) -> None:
        """New goal: ``position`` (3,) m and a world ``direction`` for the axis (normalised).

        ``velocity`` is an optional feed-forward of the goal's own motion: ṗ_d (3,) m/s,
        or [ṗ_d; ω_d] (6,) with ω_d (rad/s) the world angular velocity of the
        direction (its component ⊥ the axis is used); cleared by every call.
        Atomic: every argument is checked before anything changes.
        """
        p = as_point("position", position)
        d = as_unit("direction", direction)
        ff = None if velocity is None else as_vector("velocity", velocity)
        if ff is not None and ff.shape[0] not in (3, 6):
            raise InputError(f"velocity: expected 3 values (m/s) or 6 (m/s, rad/s), got "
                             f"{ff.shape[0]}")
        self.position, self.direction = p, d
        self.feedforward = None if ff is None else np.concatenate((ff[:3], np.zeros(2)))
        self._omega_d = None if ff is None or ff.shape[0] == 3 else ff[3:]

    def bind(self, robot: Robot) -> None:
        self.frame = bound_frame(robot, self.frame)
        self._fid = robot.frame_id(self.frame)

    @contract_terms
    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        """The base class's term (:meth:`error`, :meth:`jacobian`, ẋ of
        :meth:`~taskqp.tasks.base.Task.velocity`) in one pass: the frame's placement
        and the tool triad read once, ẋ in plain floats (the same arithmetic; tests
        check it against the base class's path). A subclass overriding one of those
        methods gets the base class's terms."""
        if not self._fused:
            return super().terms(robot, q, t, dt)
        model, data, fid = robot.model, robot.data, self._fid
        M = _FRAME_PLACEMENT(model, data, fid)
        tool = self.tool
        tool.update(M.rotation)
        e1, e2, self.angle = tool.error(self.direction.tolist())
        x, y, z = M.translation.tolist()
        xd, yd, zd = self.position.tolist()
        ex, ey, ez = xd - x, yd - y, zd - z
        self.last_error = np.array([ex, ey, ez, e1, e2])
        kv, kw = self.kv, self.kw
        ff = self.feedforward
        if ff is None:
            v = [kv * ex, kv * ey, kv * ez]
            w = [kw * e1, kw * e2]
        else:
            omega = self._omega_d
            if omega is not None:  # ω_d on this cycle's basis (as error())
                ff[3:] = (float(np.dot(tool.b1, omega)), float(np.dot(tool.b2, omega)))
            f = ff.tolist()
            v = [kv * ex + f[0], kv * ey + f[1], kv * ez + f[2]]
            w = [kw * e1 + f[3], kw * e2 + f[4]]
        xdot = np.array(_bound(v, self.v_max) + _bound(w, self.w_max))
        rows = self._rows
        rows[3:, 3:] = (tool.b1, tool.b2)
        J6 = _FRAME_JACOBIAN(model, data, fid, _LWA)
        J: np.ndarray = rows @ (J6 if J6.ndim == 2 else J6.reshape(6, 1))  # (6,) when nv == 1
        if self.hard:
            return [Constraint(self.name, J, xdot, xdot, self.priority, Sense.EQUALITY)]
        return [Objective(self.name, J, xdot, self.weight, self.priority)]

    # ------------------------------------------------------- the two methods
    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """[p_d − p (m); b1·φ, b2·φ (rad)] (5,)."""
        assert self.frame is not None, "bind() not called"
        M = robot.frame_placement(None, self.frame)
        tool = self.tool
        tool.update(M.rotation)
        e1, e2, self.angle = tool.error(self.direction.tolist())
        x, y, z = M.translation.tolist()
        xd, yd, zd = self.position.tolist()
        w = self._omega_d
        if w is not None and self.feedforward is not None:  # ω_d on this cycle's basis
            self.feedforward[3:] = (float(np.dot(tool.b1, w)), float(np.dot(tool.b2, w)))
        return np.array([xd - x, yd - y, zd - z, e1, e2])

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """[J_v; b1ᵀ J_ω; b2ᵀ J_ω] (5, nv)."""
        assert self.frame is not None, "bind() not called"
        self.tool.update(robot.frame_placement(None, self.frame).rotation)
        rows = self._rows
        rows[3, 3:] = self.tool.b1
        rows[4, 3:] = self.tool.b2
        J: np.ndarray = rows @ robot.frame_jacobian(None, self.frame)
        return J

    def groups(self) -> tuple[Group, ...]:
        return pose_groups(self.kv, self.v_max, self.kw, self.w_max, (3, 5))

    # ------------------------------------------------------------- reporting
    def measures(self) -> tuple[str, ...]:
        return ("position_error", "orientation_error")

    def errors(self) -> dict[str, float]:
        """``position_error`` (m) and ``orientation_error`` — the axis angle θ (rad)."""
        return pose_errors(self.last_error, self.angle)

    def goal_met(self, position_tolerance: float, orientation_tolerance: float) -> bool:
        return frame_goal_met(self.errors(), self.tolerance, position_tolerance,
                              orientation_tolerance)

    def markers(self) -> list[Marker]:
        return [Marker(MarkerKind.POINT, self.position),
                Marker(MarkerKind.AXIS, self.position, direction=self.direction, label="axis")]
