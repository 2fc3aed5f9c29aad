"""Joint position and velocity limits as bounds on q̇."""

from __future__ import annotations

from threading import get_ident
from typing import Any

import numpy as np

from taskqp.errors import InputError
from taskqp.limits import joint_limit_kernels
from taskqp.limits.base import Limit
from taskqp.model.robot import Robot
from taskqp.terms import Feed, JointBounds, Term
from taskqp.ufuncs import clip as _clip
from taskqp.validation import Checked, as_float

_bounds_numpy = joint_limit_kernels.bounds_numpy


def _check_gain(limits: JointLimits, value: Any) -> float:
    gain = as_float("gain", value, minimum=0.0, strict=True)
    if gain > 1.0:
        raise InputError(f"gain: must be in (0, 1] (1 stops exactly at the limit), got {value}")
    return gain


class JointLimits(Limit):
    """Joint position and velocity limits as bounds on q̇ (rad/s or m/s).

    lower = clip(gain (q_min + margin − q)/dt, −v_max, v_max) and
    upper = clip(gain (q_max − margin − q)/dt, −v_max, v_max): with gain = 1
    a joint moving at its bound reaches its position limit exactly at the end
    of the cycle, never beyond. Revolute and prismatic joints alike; joints
    without one position coordinate (continuous joints, stored as cos/sin, and
    floating bases) get their velocity bounds only. A configuration already
    beyond a limit gets bounds that move it back. A ``margin`` of more than
    half a joint's range is refused (``InputError``): it would forbid motion.

    In QP mode these are hard inequality rows (always applied, whatever the
    priority). The reference law is closed-form and has no inequalities: it
    applies the bounds after Eq. 3.18 by scaling q̇ uniformly (direction kept)
    until every joint is within them, clipping only where even zero velocity
    is outside (a joint beyond its limit). The scaling is reported in the log.

    Its term carries a :class:`~taskqp.terms.Feed`: offered the QP plan's rows, the
    bounds are computed straight into them (the same operations), and the term — the same
    object every such cycle — holds views of them (valid until the next cycle).

    The bounds of the one-coordinate joints are one compiled loop when numba is there
    (:mod:`taskqp.limits.joint_limit_kernels`, made when the limit is built), bit-equal to the numpy
    arithmetic that defines them.
    """

    #: checked whenever assigned (in (0, 1]); may change between cycles
    gain = Checked(_check_gain)
    _gain: float
    _feeding = True  # its terms carry a Feed (StackItem.serve)

    def __init__(
        self,
        *,
        position: bool = True,
        velocity: bool = True,
        gain: float = 1.0,
        margin: float = 0.0,
        velocity_scale: float = 1.0,
        priority: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(priority=priority, name=name or "joint_limits")
        self.position = bool(position)
        self.velocity = bool(velocity)
        self.gain = gain
        self.margin = as_float("margin", margin, minimum=0.0)
        self.velocity_scale = as_float("velocity_scale", velocity_scale, minimum=0.0, strict=True)
        self._vmax = np.empty(0)
        self._vmin = np.empty(0)
        self._limits = np.empty((2, 0))  # rows: q_min + margin, q_max − margin
        self._vmax2 = self._vmin2 = np.empty((2, 0))
        self._feed = Feed()  # the solver's rows, when it offers them (terms; StackItem.serve)
        self._scale = (np.nan, np.empty((2, 0)))  # (gain/dt, it in every entry) of the fed rows
        self._fed: JointBounds | None = None  # the term of the fed cycles (its rows: the offer)
        # a subclass with its own terms (which may change the term after this one) is not fed
        self._feeds = type(self).terms is JointLimits.terms
        #: the compiled bounds (None: the numpy path; tests set it to force one path)
        self._kernels = joint_limit_kernels.kernels()
        self._packed = np.empty((4, 0))  # the kernel's constants (bind)

    def bind(self, robot: Robot) -> None:
        vmax = robot.velocity_limit * self.velocity_scale
        self._vmax = np.where((vmax > 0) & self.velocity, vmax, np.inf)
        self._vmin = -self._vmax
        # position bounds on the joints with one coordinate and one velocity (revolute,
        # prismatic); continuous joints (cos, sin) and free flyers get velocity bounds only
        qi, vi = [], []
        for joint in robot.model.joints[1:]:
            if joint.nq == 1 and joint.nv == 1:
                qi.append(joint.idx_q)
                vi.append(joint.idx_v)
        self._qi = np.asarray(qi, dtype=int)
        self._vi = np.asarray(vi, dtype=int)
        self._all = robot.nq == robot.nv and len(qi) == robot.nv and bool(
            np.array_equal(self._qi, np.arange(robot.nv)) and np.array_equal(self._vi, self._qi))
        lo, hi = robot.lower[self._qi], robot.upper[self._qi]
        if self.position:
            narrow = np.flatnonzero(hi - lo < 2.0 * self.margin)
            if narrow.size:
                names = ", ".join(robot.joint_names[int(self._vi[i])] for i in narrow[:5])
                raise InputError(f"margin: {self.margin:g} is more than half the range of "
                                 f"joint(s) {names}: no velocity would be allowed")
        self._limits = np.vstack([lo + self.margin, hi - self.margin])
        # the velocity bounds broadcast to both rows once (a broadcasting ufunc costs ~2x)
        self._vmax2 = np.vstack([self._vmax[self._vi]] * 2)
        self._vmin2 = -self._vmax2
        self._packed = joint_limit_kernels.pack(self._limits, self._vmin2[0], self._vmax2[0])
        self._scale = (np.nan, np.empty((2, 0)))  # made again for these rows (terms)

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        vmax, vmin = self._vmax, self._vmin
        feed = self._feed
        if feed is not None:
            feed.written = None  # until the rows are written below
        if not self.position:
            return [JointBounds(self.name, vmin, vmax, vmax, self.priority, feed)]
        k = self._gain / dt
        kern = self._kernels
        if kern is None:
            scale = self._scale  # gain/dt in every entry (an array product is cheaper)
            if scale[0] != k:
                scale = self._scale = (k, np.full(self._limits.shape, k))
        if self._all:  # every joint has one coordinate: both rows in one pass
            offer = None if feed is None else feed.offer
            if (offer is not None and self._feeds and offer.priority == self.priority
                    and offer.thread == get_ident()
                    and offer.rows[0].shape == self._limits.shape):  # [lower; upper] (Feed)
                bounds, lower, upper = offer.rows
                if kern is None:  # joint_limit_kernels.bounds_numpy inline (the numpy cycle)
                    np.subtract(self._limits, q, bounds)
                    bounds *= scale[1]
                    _clip(bounds, self._vmin2, self._vmax2, bounds)
                else:
                    kern.bounds(self._packed, q, k, bounds)
                term = self._fed
                if term is None or term.lower is not lower:
                    term = self._fed = JointBounds(self.name, lower, upper, vmax,
                                                   self.priority, feed)
                term.name, term.velocity, term.priority = self.name, vmax, self.priority
                feed.written = offer  # type: ignore[union-attr]  # (an offer: a feed)
                return [term]
            if kern is None:  # joint_limit_kernels.bounds_numpy inline (the numpy cycle)
                bounds = self._limits - q
                bounds *= scale[1]
                _clip(bounds, self._vmin2, self._vmax2, bounds)
            else:
                bounds = np.empty(self._limits.shape)
                kern.bounds(self._packed, q, k, bounds)
            return [JointBounds(self.name, bounds[0], bounds[1], vmax, self.priority, feed)]
        vi = self._vi
        bounds = np.empty(self._limits.shape)
        if kern is None:
            _bounds_numpy(self._limits, self._vmin2, self._vmax2, scale[1], q[self._qi], bounds)
        else:
            kern.bounds(self._packed, q[self._qi], k, bounds)
        lower, upper = vmin.copy(), vmax.copy()
        lower[vi], upper[vi] = bounds[0], bounds[1]
        return [JointBounds(self.name, lower, upper, vmax, self.priority, feed)]

    # ------------------------------------------------- replay (taskqp.replay)
    #: what decides the fed bounds besides the gain and dt (read afresh by :meth:`replay`)
    replay_state = ("position", "priority", "name", "_kernels", "_packed", "_vmax",
                    "_feed.offer")

    def replayable(self) -> bool:
        """Whether the last :meth:`terms` wrote the offered rows by the compiled bounds."""
        feed = self._feed
        return (feed is not None and feed.written is not None and feed.written is feed.offer
                and self._kernels is not None)

    @property
    def replay_packed(self) -> np.ndarray:
        """The compiled bounds' constants (4, m): q_min + margin, q_max − margin, −v, v."""
        return self._packed

    def replay(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> bool:
        """The fed bounds of the last cycle again, into the same rows and term
        (:class:`~taskqp.replay.CycleReplay`: the state of :attr:`replay_state` the same)."""
        kern = self._kernels
        if kern is None:  # (the numpy path: terms() decides)
            return False
        kern.bounds(self._packed, q, self._gain / dt, self._feed.offer.rows[0])  # type: ignore[union-attr]
        return True
