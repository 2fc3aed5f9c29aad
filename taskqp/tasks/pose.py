"""End-effector pose task, Eqs 3.8–3.13."""

from __future__ import annotations

import logging
import math
from threading import get_ident
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from taskqp import laws
from taskqp.errors import InputError
from taskqp.spatial import pose_parts, quaternion_angle
from taskqp.stack import Marker, MarkerKind
from taskqp.tasks import pose_kernels
from taskqp.tasks.base import Group, Task, contract_terms
from taskqp.terms import Constraint, Feed, Objective, Sense, Term
from taskqp.validation import (
    MAX_EXTENT,
    Checked,
    as_float,
    as_optional_float,
    as_quaternion,
    as_vector,
)

if TYPE_CHECKING:
    from taskqp.model.robot import Robot

__all__ = ["PoseTask"]

log = logging.getLogger(__name__)

_F64 = np.dtype(np.float64)
_XYZQUAT = pin.SE3ToXYZQUAT  # (x, y, z, qx, qy, qz, qw)
_FRAME_PLACEMENT = pin.updateFramePlacement  # returns data.oMf[fid] without a copy
_FRAME_JACOBIAN = pin.getFrameJacobian
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_quaternion_error = laws.quaternion_error_floats
_bound = laws.bound_floats


def _in_workspace(p: np.ndarray) -> np.ndarray:
    """``p`` (m) if every coordinate is within ±MAX_EXTENT, else InputError (issue 12: a
    target 1e20 m away made every cycle ill-conditioned)."""
    if not (abs(p[0]) <= MAX_EXTENT and abs(p[1]) <= MAX_EXTENT and abs(p[2]) <= MAX_EXTENT):
        raise InputError(f"position: {p.tolist()} lies beyond {MAX_EXTENT:g} m (targets must "
                         "lie within a workspace)")
    return p


def _check_position(task: PoseTask, value: Any) -> np.ndarray:
    return _in_workspace(as_vector("position", value, 3))


def _check_quaternion(task: PoseTask, value: Any) -> np.ndarray | None:
    return None if value is None else as_quaternion("quaternion", value)


def _check_kv(task: PoseTask, value: Any) -> float:
    return as_float("kv", value, minimum=0.0)


def _check_kw(task: PoseTask, value: Any) -> float:
    return as_float("kw", value, minimum=0.0)


def _check_w_max(task: PoseTask, value: Any) -> float | None:
    return as_optional_float("w_max", value, minimum=0.0, strict=True)


class PoseTask(Task):
    """End-effector path control, Eqs 3.8–3.13.

    e = [p_d − p; e_O] with e_O the quaternion error of Eq. 3.9, J the
    world-aligned frame Jacobian (6 rows, or the 3 linear rows when
    ``quaternion`` is None), and ẋ = [bound(kv e_p, v_max); bound(kw e_O,
    w_max)] (Eqs 3.8/3.10 with the bounds of 3.12/3.13). ``kv``/``kw`` in 1/s,
    ``v_max`` in m/s, ``w_max`` in rad/s. ``set_target`` moves the goal between
    cycles (a path is a target changed every cycle). ``hard=True`` makes the QP
    treat J q̇ = ẋ as an equality constraint. The run's goal: position within
    ``position_tolerance`` (m) and orientation within ``orientation_tolerance``
    (rad) of ``simulate``.

    ``position``, ``quaternion`` (None: position only), ``kv``, ``kw``, ``w_max`` and the
    base class's parameters may also be assigned between cycles, each checked on
    assignment (an :class:`~taskqp.errors.InputError` naming it, nothing changed).
    """

    position = Checked(_check_position)
    quaternion = Checked(_check_quaternion)
    kv = Checked(_check_kv)
    kw = Checked(_check_kw)
    w_max = Checked(_check_w_max)
    _position: np.ndarray
    _quaternion: np.ndarray | None
    _kv: float
    _kw: float
    _w_max: float | None

    has_goal = True
    _feeding = True  # its terms carry a Feed (StackItem.serve)
    #: e (see last_error); the compiled pass's: (its output, the rows of e)
    _error: np.ndarray | list[float] | tuple[np.ndarray, int] | None = None

    def __init__(
        self,
        frame: str | None,
        position: Any,
        quaternion: Any = None,
        kv: float = 1.0,
        kw: float = 1.0,
        v_max: float | None = None,
        w_max: float | None = None,
        *,
        priority: int = 0,
        weight: float = 1.0,
        hard: bool = False,
        goal: bool | None = None,
        name: str | None = None,
    ) -> None:
        position, quaternion = pose_parts(position, quaternion)  # pin.SE3 / 4x4 accepted
        kv = as_float("kv", kv, minimum=0.0)  # named as the caller wrote it
        super().__init__(gain=kv, v_max=v_max, priority=priority, weight=weight, hard=hard,
                         goal=goal, name=name or "pose")
        self.frame = frame
        self.kv = self._gain
        self.kw = kw
        self.w_max = w_max
        self.position = position
        self.quaternion = quaternion
        self._fid = -1  # pinocchio frame index (bind)
        cls = type(self)  # a subclass that changes a step of the contract gets the base terms
        self._fused = (cls.error is PoseTask.error and cls.error_at is PoseTask.error_at
                       and cls.jacobian is PoseTask.jacobian and cls.velocity is Task.velocity
                       and cls.groups is PoseTask.groups)
        #: the frame's pose of the last cycle, (x, y, z, w, qx, qy, qz) floats (m; unit
        #: quaternion), or an array ending with them (the compiled pass's output)
        self._pose: tuple[float, ...] | np.ndarray = (math.nan,) * 7
        self._feed = Feed()  # the solver's rows, when it offers them (terms; StackItem.serve)
        # a subclass with its own terms (which may change the term after this one) is not fed
        self._feeds = self._fused and cls.terms is PoseTask.terms
        #: the compiled pass (None: the float pass; tests set it to force one)
        self._kernels = pose_kernels.kernels()
        self._nv = 0  # the robot's nv (bind): the compiled pass takes a (6, nv > 1) J
        # the kernel's constants and what they were made from (quaternion, feed-forward, gains)
        self._par: tuple[Any, ...] = (None, None, None, np.empty(0))
        self._noA = np.empty((0, 0))  # no rows to write (the unfed term)

    @property
    def last_error(self) -> np.ndarray | None:
        """e of the last cycle (None before the first): the one pass keeps it as floats and
        makes the array when it is read (most cycles nobody reads it)."""
        e = self._error
        if isinstance(e, list):
            arr = np.array(e)
            self._error = arr
            return arr
        if isinstance(e, tuple):  # the compiled pass's output (13,): e is its first 6 (3)
            arr = e[0][:e[1]]
            self._error = arr
            return arr
        return e

    @last_error.setter
    def last_error(self, value: np.ndarray | None) -> None:
        self._error = value

    @property
    def current_position(self) -> np.ndarray:
        """The frame's position (3,) m at the last cycle (NaN before the first)."""
        return np.array(self._pose[-7:-4])  # (the compiled pass keeps the pose after e)

    @property
    def current_quaternion(self) -> np.ndarray:
        """The frame's orientation (w, x, y, z) at the last cycle (NaN before the first)."""
        return np.array(self._pose[-4:])

    def _make_groups(self) -> tuple[Group, ...]:
        linear: Group = (0, 3, self._kv, self._v_max)
        if self._quaternion is None:
            return (linear,)
        return (linear, (3, 6, self._kw, self._w_max))

    @property
    def oriented(self) -> bool:
        return self._quaternion is not None

    @property
    def rows(self) -> int:
        return 3 if self._quaternion is None else 6

    def feedforward_rows(self) -> int:
        return self.rows

    def set_target(self, position: Any, quaternion: Any = None, *,
                   velocity: Any = None) -> None:
        """New goal: position (3,) m and, for a 6-D task, quaternion (w, x, y, z).

        A task built position-only stays position-only; a 6-D task keeps its
        previous orientation goal when ``quaternion`` is None. ``velocity`` is
        an optional feed-forward of the target's own motion, [ṗ_d (m/s); ω_d
        (rad/s)] (3 or 6 values as the task's rows), added to the P-control
        terms of Eqs 3.8/3.10 before the bounds of 3.12/3.13 — for tracking a
        moving target without the steady lag ṗ_d/kv. None (the default) is the
        source's law exactly; the feed-forward is cleared by every call.
        Atomic: every argument is checked before anything changes.
        """
        if (quaternion is None and velocity is None and position.__class__ is np.ndarray
                and position.dtype is _F64 and position.shape == (3,)):
            # the per-cycle path (a clean position array): the same checks in plain floats
            x, y, z = position.tolist()
            if abs(x) <= MAX_EXTENT and abs(y) <= MAX_EXTENT and abs(z) <= MAX_EXTENT:  # NaN: no
                self._position = position.copy()  # (checked: stored as Checked stores it)
                self._feedforward = None
                return
        position, quaternion = pose_parts(position, quaternion)  # pin.SE3 / 4x4 accepted
        p = _check_position(self, position)
        ff = None if velocity is None else as_vector("velocity", velocity, self.rows)
        quat = self._quaternion
        if quaternion is not None:
            if quat is None:
                raise InputError(
                    f"{self.name}: quaternion given to a position-only PoseTask; "
                    "build it with a quaternion to control orientation"
                )
            quat = _check_quaternion(self, quaternion)
        self._position, self._feedforward, self._quaternion = p, ff, quat  # (all checked)

    def bind(self, robot: Robot) -> None:
        if self.frame is None:
            self.frame = robot.ee_frame
        self._fid = robot.frame_id(self.frame)  # raises FrameError for an unknown frame
        self._nv = robot.nv

    @contract_terms
    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        """The base class's term (error, Jacobian, Eqs 3.8–3.13) in one pass over plain floats.

        The same arithmetic as :meth:`error`, :meth:`jacobian` and
        :meth:`~taskqp.tasks.base.Task.velocity` (tests check it against them),
        with the frame's pose read once and no small-array temporaries. A
        subclass overriding one of those methods gets the base class's terms.

        With weight 1 and the QP plan's rows offered (:class:`~taskqp.terms.Feed`), J and ẋ
        are written straight into them: the term (the same object every such cycle) then
        holds pinocchio's J and a view of the rows for ẋ, valid until the next cycle.
        """
        if not self._fused:
            return super().terms(robot, q, t, dt)
        feed = self._feed
        if feed is not None:
            feed.written = None  # until the rows are written below
        data = robot.kinematics  # this frame's placement alone is asked for
        if self._kernels is not None and self._nv > 1 and not self.hard:
            got = self._compiled(robot, feed)
            if got is not None:
                return got
        x, y, z, qx, qy, qz, qw = _XYZQUAT(_FRAME_PLACEMENT(robot.model, data, self._fid)).tolist()
        if qw < 0.0:
            qx, qy, qz, qw = -qx, -qy, -qz, -qw
        self._pose = (x, y, z, qw, qx, qy, qz)
        xd, yd, zd = self._position.tolist()
        e = [xd - x, yd - y, zd - z]
        kv = self._kv
        ff = None if self._feedforward is None else self._feedforward.tolist()
        if ff is None:
            v = [kv * e[0], kv * e[1], kv * e[2]]
        else:
            v = [kv * e[0] + ff[0], kv * e[1] + ff[1], kv * e[2] + ff[2]]
        if self._v_max is not None:
            v = _bound(v, self._v_max)
        J = _FRAME_JACOBIAN(robot.model, data, self._fid, _LWA)
        if J.ndim == 1:  # pinocchio gives (6,) when nv == 1
            J = J.reshape(6, 1)
        if self._quaternion is None:
            J = J[:3]
        else:
            eo = _quaternion_error([qw, qx, qy, qz], self._quaternion.tolist())
            e += eo
            kw = self._kw
            if ff is None:
                w = [kw * eo[0], kw * eo[1], kw * eo[2]]
            else:
                w = [kw * eo[0] + ff[3], kw * eo[1] + ff[4], kw * eo[2] + ff[5]]
            v += w if self._w_max is None else _bound(w, self._w_max)
        self._error = e  # last_error makes it an array when read
        if self.hard:
            xdot = np.array(v)
            return [Constraint(self.name, J, xdot, xdot, self.priority, Sense.EQUALITY)]
        weight = self._weight
        if feed is None:  # the closed form alone reads the term
            return [Objective(self.name, J, np.array(v), weight, self.priority)]
        offer = feed.offer
        if (offer is not None and weight.__class__ is float and weight == 1.0 and self._feeds
                and offer.priority == self.priority and offer.thread == get_ident()):
            A, b = offer.rows  # the rows [√w J | √w ẋ] of the solver (Feed)
            if A.shape != J.shape:
                return [Objective(self.name, J, np.array(v), weight, self.priority, feed=feed)]
            A[...] = J
            b[...] = v
            return self._fed_objective(J, b, weight, feed, offer)
        return [Objective(self.name, J, np.array(v), weight, self.priority, feed=feed)]

    def _compiled(self, robot: Robot, feed: Feed | None) -> list[Term] | None:
        """The soft task's term by the compiled pass (:mod:`taskqp.tasks.pose_kernels`,
        the same floats as the pass of :meth:`terms`; a position-only task's pass for
        one); None when the arrays do not fit its signatures (the float pass then
        serves)."""
        kern = self._kernels
        assert kern is not None
        par = self._params()
        oriented = self._quaternion is not None
        pass_ = kern.pass_ if oriented else kern.pass_position
        xq, J = self._frame(robot)
        rows = 6 if oriented else 3
        out = np.empty(13)
        weight = self._weight
        offer = None if feed is None else feed.offer
        if (offer is not None and weight.__class__ is float and weight == 1.0 and self._feeds
                and offer.priority == self.priority and offer.thread == get_ident()):
            A, b = offer.rows  # the rows [√w J | √w ẋ] of the solver (Feed)
            if A.shape[0] == rows and A.shape[1] == J.shape[1]:
                try:
                    pass_(xq, self._position, par, J, A, b, out)
                except TypeError as exc:  # no signature for these arrays
                    self._no_kernels(exc)
                    return None
                self._error = (out, rows)  # last_error makes e when read
                self._pose = out  # (read from its end)
                assert feed is not None
                return self._fed_objective(J if oriented else J[:3], b, weight, feed, offer)
        xdot = np.empty(rows)
        try:
            pass_(xq, self._position, par, J, self._noA, xdot, out)
        except TypeError as exc:
            self._no_kernels(exc)
            return None
        self._error = (out, rows)
        self._pose = out
        return [Objective(self.name, J if oriented else J[:3], xdot, weight, self.priority,
                          feed=feed)]

    def _frame(self, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
        """The frame's pose (x, y, z, qx, qy, qz, qw) and world-aligned Jacobian (6, nv)
        as pinocchio gives them (its placement alone updated): the compiled pass's
        inputs."""
        model, data, fid = robot.model, robot.kinematics, self._fid
        return (_XYZQUAT(_FRAME_PLACEMENT(model, data, fid)),
                _FRAME_JACOBIAN(model, data, fid, _LWA))

    def _params(self) -> np.ndarray:
        """The compiled pass's constants (:func:`~taskqp.tasks.pose_kernels.pack`), made
        again for a new quaternion, feed-forward or gains."""
        quat, ff = self._quaternion, self._feedforward
        gains = (self._kv, self._kw, self._v_max, self._w_max)
        held = self._par
        if held[0] is not quat or held[1] is not ff or held[2] != gains:
            held = self._par = (quat, ff, gains, pose_kernels.pack(quat, *gains, ff))
        par: np.ndarray = held[3]
        return par

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides the compiled fed pass besides the goal, the quaternion and the
    #: feed-forward (read afresh by :meth:`replay`, as :meth:`terms` reads them)
    replay_state = ("_kernels", "_fid", "_nv", "hard", "_weight", "_weight.__class__",
                    "priority", "name", "_kv", "_kw", "_v_max", "_w_max", "_feed.offer")

    def replayable(self) -> bool:
        """Whether the last :meth:`terms` wrote the offered rows by the compiled pass."""
        feed = self._feed
        return (feed is not None and feed.written is not None and feed.written is feed.offer
                and self._kernels is not None and self._fused and self._nv > 1
                and not self.hard)

    def replay(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> bool:
        """The compiled fed pass of the last cycle again, into the same rows and term
        (:class:`~taskqp.replay.CycleReplay`: the state of :attr:`replay_state` the same);
        False: :meth:`terms` decides this cycle (also when the task turned 6-D or
        position-only: the offered rows are the other count)."""
        A, b = self._feed.offer.rows  # type: ignore[union-attr]
        kern = self._kernels
        assert kern is not None
        oriented = self._quaternion is not None
        if A.shape[0] != (6 if oriented else 3):
            return False
        par = self._params()
        xq, J = self._frame(robot)
        out = np.empty(13)
        try:
            (kern.pass_ if oriented else kern.pass_position)(xq, self._position, par, J, A, b,
                                                            out)
        except TypeError:
            return False
        if oriented:
            self.replayed(out, J)
        else:
            self.replayed(out, J[:3], 3)
        return True

    def replay_inputs(self, robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """A replayed pass's inputs besides the goal: the frame's pose (x, y, z, qx, qy,
        qz, qw), its Jacobian (6, nv) and the pass's constants (made again for a new
        quaternion or feed-forward); None for a task no longer 6-D."""
        if self._quaternion is None:
            return None
        xq, J = self._frame(robot)
        return xq, J, self._params()

    def replayed(self, out: np.ndarray, J: np.ndarray, rows: int = 6) -> None:
        """A replayed pass's outputs kept: e (``rows`` values) and the pose (``out``, 13),
        the term's J."""
        self._error = (out, rows)
        self._pose = out
        self._fed.J = J  # type: ignore[union-attr]  # (its ẋ: the rows b, as before)

    def _no_kernels(self, exc: TypeError) -> None:
        """The float pass from now on (arrays the compiled pass has no signature for: a
        mismatch costs far more than the pass), logged once."""
        log.warning("%s: the compiled pose pass does not take these arrays (%s); using the "
                    "float pass", self.name, exc)
        self._kernels = None

    # ------------------------------------------------------- the two methods
    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """[p_d − p (m); e_O (Eq. 3.9)] — or p_d − p alone for a position-only task."""
        assert self.frame is not None, "bind() not called"
        p, quat = robot.frame_pose(None, self.frame)
        self._pose = (*p.tolist(), *quat.tolist())
        return self.error_at(p, quat)

    def error_at(self, p: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """The error of :meth:`error` at a given frame pose (p (3,) m, quat w, x, y, z)."""
        x, y, z = np.asarray(p, dtype=np.float64).tolist()
        xd, yd, zd = self._position.tolist()
        e = [xd - x, yd - y, zd - z]
        if self._quaternion is not None:
            e += laws.quaternion_error_floats(np.asarray(quat, dtype=np.float64).tolist(),
                                              self._quaternion.tolist())
        return np.array(e)

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        """World-aligned frame Jacobian (6, nv), or its linear rows (3, nv)."""
        assert self.frame is not None, "bind() not called"
        J = robot.frame_jacobian(None, self.frame)
        return J if self._quaternion is not None else J[:3]

    def groups(self) -> tuple[Group, ...]:
        return self._make_groups()

    def desired_velocity(self, p: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """ẋ of Eq. 3.11 with the bounds of 3.12/3.13, world frame, at pose (p, quat)."""
        return self.velocity(self.error_at(p, quat))

    # ------------------------------------------------------------- reporting
    def measures(self) -> tuple[str, ...]:
        return ("position_error",) if self._quaternion is None else (
            "position_error", "orientation_error")

    def errors(self) -> dict[str, float]:
        """``position_error`` (m) and ``orientation_error`` (rad) of the last cycle."""
        e = self.last_error
        if e is None:
            return {}
        err = {"position_error": float(np.sqrt(e[:3] @ e[:3]))}
        if self._quaternion is not None:
            err["orientation_error"] = quaternion_angle(self.current_quaternion, self._quaternion)
        return err

    def goal_met(self, position_tolerance: float, orientation_tolerance: float) -> bool:
        err = self.errors()
        if not err:
            return False
        return err["position_error"] <= position_tolerance and (
            err.get("orientation_error", 0.0) <= orientation_tolerance)

    def markers(self) -> list[Marker]:
        return [Marker(MarkerKind.FRAME, self._position, self._quaternion)]
