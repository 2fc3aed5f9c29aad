"""What obstacle avoidance and self-collision avoidance share: avoidance points as terms.

:class:`AvoidancePointsTask` is the base of
:class:`~taskqp.tasks.avoidance.ObstacleAvoidance` (robot–obstacle pairs) and
:class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance` (link–link pairs
of one robot). A subclass measures the distances each cycle and hands the base
class, for its k avoidance points,

* ``J`` (k, 3, nv): the linear Jacobian of the first witness point's velocity
  *relative to* the second's — the robot point's own J_Oi against an obstacle
  (Eq. 3.15), ``J_a(p_a) − J_b(p_b)`` between two links;
* ``ρᵢ`` (k,): the signed distances (m), closest first;
* ``nᵢ`` (k, 3): unit normals from the second body towards the first, so
  that ``ρ̇ᵢ = nᵢᵀ J_i q̇`` (minus the obstacle's own motion, see ``closing``).

and :meth:`AvoidancePointsTask.point_terms` turns them into solver terms, the
same for both::

    ẋ_i = µ (1/ρᵢ − 1/ρ₀) (1/ρᵢ²) · nᵢ    for ρᵢ <= ρ₀ (Eq. 3.17), ρᵢ floored at rho_min

* ``form="point"``: the rows ``J_i`` and ``ẋ_i`` (3 per point, Eq. 3.18 as
  written); ``form="line"``: ``nᵢᵀ J_i`` and ``|ẋ_i|`` (1 per point) — an
  :class:`~taskqp.terms.Objective` of :attr:`~taskqp.terms.Role.AVOIDANCE`;
* ``hard=True``: the safety floor for the QP (:attr:`~taskqp.terms.Use.QP`, see
  below), and the objective kept for the closed-form law only
  (:attr:`~taskqp.terms.Use.REFERENCE`). A controller tells its items which solver
  reads them (:meth:`AvoidancePointsTask.serve`): served by the QP alone, the task
  builds the floor alone (no objective, no (k, 3, nv) point Jacobians: the rows
  nᵢᵀ J_i come from :meth:`AvoidancePointsTask.line_rows`), and logs the same values.

The safety floor (``hard=True``)
--------------------------------
In the QP the floor stands in for the avoidance terms of Eq. 3.18: the goal
of Eq. 3.14 keeps its level, and each obstacle avoidance point's secondary
task of Eq. 3.15, taken along its collision line (ρ̇ᵢ = nᵢᵀ J_i q̇), gets a
lower bound instead of the speed of Eq. 3.17 — the velocity damper. It is,
in continuous time, ``ρ̇ᵢ >= −ξ (ρᵢ − ρ_s)/(ρ₀ − ρ_s)``: the
approach speed is at most ξ at ρ₀ and zero at ρ_s, so ρᵢ(t) >= ρ_s for ever
if it starts there. The controller runs in steps of dt, though: q̇ is held
for one cycle and the distance is measured at the next. Over one step, with
q_{k+1} = q_k ⊕ q̇ dt and the obstacle moved by its own motion::

    ρᵢ(k+1) = ρᵢ + dt (nᵢᵀ J_i q̇ − cᵢ) + rᵢ                          (1)

with ``cᵢ = nᵢᵀ vᵢ`` the closing speed of a moving obstacle at its witness
point (m/s; 0 for links and static obstacles) and ``rᵢ`` the linearisation
remainder: the curvature of the robot point's path (J̇ q̇, a link turning),
the turn of the robot shape under the fixed normal, the obstacle's
acceleration. ``rᵢ = ½ dt² ρ̈ᵢ + O(dt³)``: second order in dt. (For a convex
obstacle the bending of its surface only adds distance: the separating plane
through the witness points bounds the obstacle, so ρ(k+1) is at least the
distance to that plane.) The floor asks the discrete-time damper of the
next-cycle distance::

    ρᵢ + dt (nᵢᵀ J_i q̇ − cᵢ) − mᵢ >= ρ_s + (1 − γ) (ρᵢ − ρ_s),
    γ = min(1, dt ξ / (ρ₀ − ρ_s))                                    (2)

i.e. the rows handed to the QP (m/s)::

    nᵢᵀ J_i q̇ >= −(γ/dt) (ρᵢ − ρ_s) + cᵢ + mᵢ/dt                    (3)

When γ < 1 (the usual case: dt ξ < ρ₀ − ρ_s), γ/dt = ξ/(ρ₀ − ρ_s) and (3)
is the continuous damper plus ``cᵢ`` and ``mᵢ/dt``; γ = 1 caps the step so
that a long cycle never jumps over ρ_s (the forward-Euler damper overshoots
once dt ξ > ρ₀ − ρ_s). With (1) and mᵢ >= −rᵢ, (2) gives
ρᵢ(k+1) − ρ_s >= (1 − γ)(ρᵢ − ρ_s) >= 0: the distance at the next cycle
stays at or above ρ_s, and a pair already inside is pushed back out
(at most all the way in one step).

The margin ``mᵢ`` is the second-order estimate of −rᵢ: the remainder the
same pair (same robot shape, same obstacle or link shape) showed over the
last step, measured, not modelled — the task keeps each row's ρᵢ and
nᵢᵀ J_i, and at the next cycle compares the distance it finds with (1)
evaluated at the configuration change that really happened,
``Δq = q_k ⊖ q_{k−1}``, and at the obstacle's step as this cycle's velocity
estimate sees it (cᵢ(k) is the closing speed over that same step, so a
moving obstacle's own motion is not counted twice when it starts)::

    mᵢ = min(m_max, max(0, ρᵢ(k−1) + nᵢᵀJ_i Δq − dt cᵢ(k) − ρᵢ(k)))    (4)

(measured while some pair is in the inner half of the band, ρ < ρ_s +
½(ρ₀ − ρ_s): farther out the floor still allows an approach of ξ/2 or more,
so a remainder of micrometres cannot take a pair to ρ_s in one step, and the
comparison is skipped.)

Since ρ̈ varies smoothly along the motion, ``r(k) = r(k−1) + O(dt³)``: the
floor then holds to third order in dt for the robot side of the remainder
(the obstacle's acceleration a leaves ½ a dt², e.g. 0.05 mm at 1 m/s² and
dt = 10 ms; with ``obstacle_velocity=False`` the margin takes the whole
obstacle step instead, one cycle late), and
mᵢ → 0 as dt² when dt → 0 (a point moving straight at a static convex
obstacle has rᵢ >= 0 and gets no margin at all). A pair seen for the first
time, or after a gap in the clock, gets mᵢ = 0; ``m_max = ¼ (ρ₀ − ρ_s)``
keeps a one-off jump (a new closest point of a point cloud) from asking
the impossible. The largest mᵢ of the cycle is logged as ``floor_margin`` (m).

One row per robot shape: a link may carry several shapes (the Panda's
link5 and link7 carry two capsules each). The damper takes one row per
*shape*–obstacle (or shape–shape) pair whatever ``per`` says: with one row
per link only the link's closest shape is bounded, and its other shape can
come in at full speed, unbounded, until it becomes the closest — measured
here: a Panda link7 whose two capsules took turns ratcheted 1.4 mm a cycle
past ρ_s. ``per="link"`` still gives the repulsion objective (Eq. 3.17, the
closed-form law) one point per link, the closest of its shapes.

Capacity
--------
The damper's rows are reserved in the QP (``capacity``) so that a changing
number of points changes no size. When more rows are active than
``capacity``, ``overflow="grow"`` (the default of both tasks) raises
``capacity`` to :meth:`capacity_bound` — the most rows the task can ever
have — so the QP replans once and no row is ever left out (one warning;
``capacity_growths`` counts it, ``errors()["capacity"]`` shows it). A hard
constraint is never dropped unless asked: ``overflow="drop"`` (opt-in, for a
QP of fixed size) keeps the closest ``capacity`` rows and counts the rest in
``dropped_constraints`` — those pairs are then *not* held at ρ_s.

Per cycle
---------
A cycle has a few dozen rows at most. Eq. 3.17's speeds, the margins of
Eq. (4) and the bounds of Eq. (3) are formed on plain floats (a numpy call
on arrays this small costs more than the rows' arithmetic), with the same
operations in the same order as the array form (:func:`floor_lower`): the
same values bit for bit. numpy does the products (nᵢᵀ J_i, C Δq). What a
task derives from the queries' read-only index arrays — pair keys, groups,
the first row of each group — is kept by array identity (:class:`ByArray`),
so rows that return to an order seen a few cycles before cost what steady
rows do, and the margin of rows that only changed order reads the last
cycle's rows reordered (no table lookup). A floor-only obstacle task takes
its rows from the query in pair order, already in key order
(:meth:`AvoidancePointsTask.floor_in_key_order`): no sort and no
permutation, and the same key array every cycle while the same pairs are
within ρ₀.

Also shared: the parameter checks (same messages for both tasks), the robot
geometry a task is given (a RobotGeometry, options for one, or None), and the
log of overlap episodes (one warning when an overlap starts — naming the time,
the deepest pair's link and obstacle (or link) — and one when it ends with its
length in cycles and its deepest clearance).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from threading import get_ident
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from taskqp.errors import InputError
from taskqp.geometry.damper_kernels import (
    HEAD,
    DamperKernels,
    pair_state_size,
    pair_state_views,
    state_size,
)
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.model.robot import Robot
from taskqp.tasks.base import Task
from taskqp.terms import Constraint, Feed, Objective, Offer, Role, Term, Use
from taskqp.validation import as_float

__all__ = ["MARGIN_CAP", "MIN_DAMPER_BAND", "AvoidancePointsTask", "ByArray", "FloorMargin", "Form",
           "HeldFloor", "Overflow", "first_per_group", "floor_lower", "floor_lower_list",
           "freeze_rows"]

log = logging.getLogger("taskqp.tasks.avoidance_points")

Form = Literal["point", "line"]
Overflow = Literal["drop", "grow"]

#: Smallest damper band ρ₀ − ρ_s as a fraction of ρ₀ (keeps the damper's slope ≤ 100 ξ/ρ₀).
MIN_DAMPER_BAND = 0.01

#: Cap of the floor margin mᵢ of Eq. (4) as a fraction of the damper band ρ₀ − ρ_s.
MARGIN_CAP = 0.25

_max = np.maximum.reduce

#: ``closing(k)``: nᵢᵀ vᵢ (m/s) of the first k points, or None when nothing moves.
Closing = Callable[[int], np.ndarray | None]


def _shift_tables() -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` with ``p @ A + b`` the (3, 6) block ``[I | −S(p)]`` flattened row-major
    (S(p) w = p × w): entry (r, 3 + c) of −S(p) is −ε_{r j c} p_j."""
    A = np.zeros((3, 18))
    for r in range(3):
        for c in range(3):
            for j in range(3):
                eps = (r - j) * (j - c) * (c - r) / 2  # Levi-Civita symbol ε_{rjc}
                A[j, 6 * r + 3 + c] -= eps
    b = np.zeros(18)
    b[[0, 7, 14]] = 1.0
    return A, b


_SHIFT, _SHIFT0 = _shift_tables()


def support_mask(model: pin.Model) -> np.ndarray:
    """(njoints, nv) float mask: 1.0 where velocity k moves the body of joint j (k among
    the velocities of j and of its ancestors), else 0.0."""
    mask = np.zeros((model.njoints, model.nv))
    for jid in range(1, model.njoints):
        for anc in model.supports[jid]:
            if anc > 0:
                joint = model.joints[anc]
                mask[jid, joint.idx_v:joint.idx_v + joint.nv] = 1.0
    return mask


def floor_lower(distances: np.ndarray, rho0: float, rho_s: float, xi: float, dt: float,
                closing: np.ndarray | None = None, margin: np.ndarray | None = None
                ) -> np.ndarray:
    """The lower bounds (m/s) of the safety floor's rows, Eq. (3) of the module docstring:
    ``−(γ/dt)(ρᵢ − ρ_s) + cᵢ + mᵢ/dt``, ``γ = min(1, dt ξ/(ρ₀ − ρ_s))``.

    ``distances`` ρᵢ (k,) m; ``rho0``, ``rho_s`` m; ``xi`` m/s; ``dt`` s (> 0);
    ``closing`` cᵢ (k,) m/s or None (0); ``margin`` mᵢ (k,) m or None (0).
    A new array (the inputs are not changed)."""
    return np.array(floor_lower_list(
        distances.tolist(), rho0, rho_s, xi, dt, None if closing is None else closing.tolist(),
        None if margin is None else margin.tolist()), dtype=float)


def floor_lower_list(distances: list[float], rho0: float, rho_s: float, xi: float, dt: float,
                     closing: list[float] | None = None, margin: list[float] | None = None
                     ) -> list[float]:
    """:func:`floor_lower` on plain floats (the per-cycle path: a few dozen rows at most,
    where each numpy call costs more than the row's arithmetic). The same operations in
    the same order, so the same values bit for bit."""
    rate = -min(xi / (rho0 - rho_s), 1.0 / dt)  # −γ/dt, 1/s
    if closing is None and margin is None:
        return [(x - rho_s) * rate for x in distances]
    if margin is None:
        assert closing is not None
        return [(x - rho_s) * rate + c for x, c in zip(distances, closing, strict=True)]
    inv = 1.0 / dt
    if closing is None:
        return [(x - rho_s) * rate + m * inv for x, m in zip(distances, margin, strict=True)]
    return [(x - rho_s) * rate + c + m * inv
            for x, c, m in zip(distances, closing, margin, strict=True)]


def _within(keys: np.ndarray, n: int) -> bool:
    """Every key of ``keys`` in [0, n) (the keys a pair state can hold)."""
    return keys.shape[0] == 0 or (int(keys.min()) >= 0 and int(keys.max()) < n)


def _use(task: AvoidancePointsTask) -> Use:
    """The objective's ``use``: a hard task's is the closed form's alone (the QP takes
    the floor instead)."""
    return Use.REFERENCE if task.hard else Use.BOTH


def freeze_rows(*arrays: np.ndarray | None) -> None:
    """Make a task's per-row arrays (pair keys, groups) read-only before it hands the same
    ones on cycle after cycle: :class:`FloorMargin` and :meth:`AvoidancePointsTask.point_terms`
    reuse what they derived from an array only while it is that very, read-only array."""
    for a in arrays:
        if a is not None:
            a.flags.writeable = False


class ByArray:
    """What a task derived from a read-only per-row array (pair keys, groups), kept by
    the array's identity: the distance queries hand on the same read-only arrays while
    the same pairs come in the same order, and again when an order seen a few cycles
    before comes back. At most ``size`` entries (the oldest made goes first); each holds
    its array, so an id is never reused while its entry lives. Writeable arrays are not
    kept (their owner may change them)."""

    __slots__ = ("_kept", "_size")

    def __init__(self, size: int = 32) -> None:
        self._kept: dict[int, tuple[np.ndarray, Any]] = {}
        self._size = size

    def get(self, a: np.ndarray) -> Any:
        """The value kept for ``a`` (this very array), else None."""
        got = self._kept.get(id(a))
        return got[1] if got is not None and got[0] is a else None

    def put(self, a: np.ndarray, value: Any) -> None:
        if a.flags.writeable:
            return
        kept = self._kept
        if len(kept) >= self._size and id(a) not in kept:
            del kept[next(iter(kept))]
        kept[id(a)] = (a, value)

    def clear(self) -> None:
        self._kept.clear()


def first_per_group(groups: np.ndarray) -> np.ndarray | None:
    """Indices of the first row of each group in ``groups`` (k,) int, in row order (rows
    sorted closest first: the closest row of each group); None when every row is its own
    group (nothing to reduce). k is a few dozen rows at most: plain Python is the fastest."""
    g = groups.tolist()
    if len(set(g)) == len(g):
        return None
    seen: set[int] = set()
    first = [i for i, x in enumerate(g) if not (x in seen or seen.add(x))]  # type: ignore[func-returns-value]
    return np.array(first, dtype=np.int64)


def _lookup(old: np.ndarray, new: np.ndarray) -> tuple[list[int], list[bool] | None] | None:
    """Where each key of ``new`` was in ``old``: ``(idx, kept)`` with ``new[i] ==
    old[idx[i]]`` where ``kept[i]`` (``idx[i]`` 0 elsewhere; ``kept`` None when every key
    was there), None when none was."""
    at = {key: i for i, key in enumerate(old.tolist())}
    idx = [at.get(key, -1) for key in new.tolist()]
    if -1 not in idx:
        return idx, None
    kept = [i >= 0 for i in idx]
    if not any(kept):
        return None
    return [i if i >= 0 else 0 for i in idx], kept


class HeldFloor:
    """What a held floor cycle keeps of the cycle that made it (the held floors of
    :class:`~taskqp.tasks.avoidance.ObstacleAvoidance` and
    :class:`~taskqp.tasks.self_collision.SelfCollisionAvoidance` add their own parts):
    its rows' pair keys (k,), the task's feed, the QP plan's offer and the term fed
    through it, the key of what it was made for, the compiled floor's state and the
    distance (m) below which Eq. (4)'s margin is formed; ``t`` the time (s) of its last
    held cycle (NaN: none yet) and ``q`` the state's view of that cycle's
    configuration."""

    __slots__ = ("feed", "inner_below", "key", "keys", "offer", "q", "state", "t", "term")

    def __init__(self, keys: np.ndarray, feed: Feed, offer: Offer, term: Constraint,
                 key: tuple[Any, ...], state: np.ndarray, inner_below: float,
                 q: np.ndarray) -> None:
        self.keys, self.feed, self.offer, self.term, self.key = keys, feed, offer, term, key
        self.state, self.inner_below, self.q = state, inner_below, q
        self.t = math.nan

    def again(self, t: float, q: np.ndarray) -> list[Term] | None:
        """The term again, its rows written already, when asked at the time and
        configuration of the last held cycle (a cycle whose replay another item declined:
        the full way then asks every task), else None. Called after the held cycle's own
        checks found nothing else changed: a floor's cycle runs once per cycle, its
        margin's clock and memory advancing once."""
        if t == self.t and np.array_equal(q, self.q):
            self.feed.written = self.offer
            return [self.term]
        return None


class FloorMargin:
    """The margin mᵢ of Eq. (4) (module docstring): the one-step linearisation remainder
    each row's pair showed over the last step, from the rows kept at the previous cycle.

    :meth:`margins` is called each cycle with the rows' pair keys (ints >= 0, one per
    shape–obstacle or shape–shape pair) and distances before the rows are formed;
    :meth:`keep` stores the rows (ρᵢ, nᵢᵀ J_i) for the next cycle. While a cycle's keys
    are the very array of the last one (the distance query reuses its index arrays
    while the same pairs stay selected), the last rows are used as they are; otherwise
    each row's pair is looked up among the last cycle's by its key, and a pair that was
    not a row then has no margin this cycle.
    """

    def __init__(self) -> None:
        self._last: tuple[np.ndarray, list[float], np.ndarray] | None = None  # keys, ρ, C
        self.reset()

    def reset(self) -> None:
        """Forget the previous cycle (the next cycle gets no margin)."""
        self._q: np.ndarray | None = None
        self._t = math.nan
        self._dt = math.nan
        self._last = None
        self.last_max = 0.0  #: largest margin of the last cycle (m)

    def margins(self, robot: Robot, q: np.ndarray, t: float, keys: np.ndarray,
                distances: np.ndarray, closing: np.ndarray | None, cap: float
                ) -> np.ndarray | None:
        """mᵢ (k,) m for the rows ``keys`` (k,) at distances ``distances`` (k,) m with this
        cycle's closing speeds ``closing`` (k,) m/s (None: 0), or None when no row has a
        margin."""
        m = self.margin_list(robot, q, t, keys, distances.tolist(),
                             None if closing is None else closing.tolist(), cap)
        return None if m is None else np.array(m, dtype=float)

    def margin_list(self, robot: Robot, q: np.ndarray, t: float, keys: np.ndarray,
                    distances: list[float], closing: list[float] | None, cap: float
                    ) -> list[float] | None:
        """:meth:`margins` on plain floats: ``distances`` and ``closing`` (m/s, None: 0)
        as lists of the k rows, the margins as a list (or None). Eq. (4) row by row."""
        self.last_max = 0.0
        q_prev = self._q
        if q_prev is None or not keys.shape[0]:
            return None
        step = t - self._t
        if not (0.0 < step <= 1.5 * self._dt) or q_prev.shape != q.shape:
            return None  # a gap in the clock (a new run, a skipped cycle): no estimate
        last = self._last
        kept: list[bool] | None = None
        if last is None:
            return None
        # the same rows as last cycle, in order: the very same read-only array
        if last[0] is keys and not keys.flags.writeable:
            _, pred, C = last
        else:  # each row's pair among last cycle's rows (kept: it was one of them)
            found = _lookup(last[0], keys)
            if found is None:
                return None  # no pair of last cycle's: no estimate yet
            idx, kept = found
            C = last[2].take(idx, axis=0)
            pred = [last[1][i] for i in idx]
        # the step that really happened (q ⊖ q_prev; a plain difference when nq = nv)
        dq = q - q_prev if q.shape[0] == C.shape[1] else pin.difference(robot.model, q_prev, q)
        short = C.dot(dq).tolist()  # Eq. (1) without its remainder, plus ρᵢ(k−1) ...
        if closing is None:  # ... minus what was found: −rᵢ of the pair over the last step
            rem = [x + p - d for x, p, d in zip(short, pred, distances, strict=True)]
        else:  # (less the obstacle's step, as the velocity estimate sees it now)
            h = self._dt
            rem = [x + p - h * c - d
                   for x, p, c, d in zip(short, pred, closing, distances, strict=True)]
        if kept is not None:
            rem = [x * w for x, w in zip(rem, kept, strict=True)]
        top = 0.0
        out: list[float] = []
        for x in rem:  # clipped to [0, cap]; a NaN stays NaN (and then no row has a margin)
            if x > 0.0:
                if x > cap:
                    x = cap
                if x > top:
                    top = x
            elif x <= 0.0:
                x = 0.0
            else:
                top = math.nan
            out.append(x)
        self.last_max = top
        return out if top > 0.0 else None

    def advance(self, q: np.ndarray, t: float, dt: float, keys: np.ndarray,
                distances: list[float], C: np.ndarray, kept: list[float] | None
                ) -> float | None:
        """For a caller that forms Eq. (4) itself from its own copy of the last rows (the
        compiled floor): when :meth:`margin_list` would take the last cycle's rows as they
        are — ``keys`` the very read-only array kept last cycle, a step
        ``0 < t − t_prev <= 1.5 h`` of the clock (h the last cycle's dt, s) and nq = nv —
        and they were kept with the distances list ``kept`` (this very list: the caller's
        last rows are the ones kept here), this cycle's rows (``keys``, ``distances`` ρᵢ
        m, ``C`` (k, nv)) are kept at once, as :meth:`keep_list` keeps them, and h is
        returned; else nothing changes and None is returned (then :meth:`margin_list`
        serves). The caller sets :attr:`last_max`."""
        h = self.usable(q, t, keys, kept)
        if h is not None:
            self.keep_same(q, t, dt, keys, distances, C)
        return h

    def usable(self, q: np.ndarray, t: float, keys: np.ndarray, kept: list[float] | None
               ) -> float | None:
        """:meth:`advance`'s test alone (nothing changes): h, the last cycle's dt (s), when
        the rows kept with the distances list ``kept`` for the very read-only ``keys``
        serve Eq. (4) at ``q`` and time ``t`` (s); else None."""
        q_prev, last = self._q, self._last
        if q_prev is None or last is None or last[0] is not keys or last[1] is not kept \
                or keys.flags.writeable:
            return None
        h = self._dt
        if not (0.0 < t - self._t <= 1.5 * h) or q_prev.shape != q.shape \
                or q.shape[0] != last[2].shape[1]:
            return None
        return h

    def keep_same(self, q: np.ndarray, t: float, dt: float, keys: np.ndarray,
                  distances: list[float], C: np.ndarray) -> None:
        """:meth:`keep_list` for the keys array kept last cycle, after :meth:`usable` gave
        h: this cycle's rows (``distances`` ρᵢ m, ``C`` (k, nv), held) kept for the next."""
        self._last = (keys, distances, C)
        self._q[:] = q  # type: ignore[index]  # (usable: not None)
        self._t, self._dt = t, dt

    def last_rows(self) -> tuple[np.ndarray, list[float], np.ndarray, np.ndarray, float, float
                                 ] | None:
        """``(keys, ρ, C, q, t, dt)`` of the rows kept last (None: none kept)."""
        if self._last is None or self._q is None:
            return None
        keys, rho, C = self._last
        return keys, rho, C, self._q, self._t, self._dt

    def keep(self, q: np.ndarray, t: float, dt: float, keys: np.ndarray,
             distances: np.ndarray, C: np.ndarray) -> None:
        """Store this cycle's rows (``keys`` (kc,), ρᵢ (kc,) m, nᵢᵀ J_i (kc, nv)) for the
        next cycle's margins. ``C`` is held, not copied (the caller's own new array, which
        the solvers copy and never change); ``distances`` is copied."""
        self.keep_list(q, t, dt, keys, distances.tolist(), C)

    def keep_list(self, q: np.ndarray, t: float, dt: float, keys: np.ndarray,
                  distances: list[float], C: np.ndarray) -> None:
        """:meth:`keep` with the distances as a list (held, not copied: the caller's own)."""
        # a read-only keys array is held as it is (the same-rows test is by identity);
        # a writeable one is copied (its owner may change it before the flush)
        held = keys if not keys.flags.writeable else keys.copy()
        self._last = (held, distances, C)
        if self._q is None or self._q.shape != q.shape:
            self._q = q.copy()
        else:
            self._q[:] = q
        self._t, self._dt = t, dt


class AvoidancePointsTask(Task):
    """Avoidance points as solver terms (see the module docstring); a base class.

    Parameters
    ----------
    rho0, mu : float
        Influence distance ρ₀ (m, > 0) and repulsion gain µ (m⁴/s, >= 0) of Eq. 3.17.
    form : "point" | "line"
        3 rows per point or 1 row along the collision line.
    hard : bool
        Also emit the velocity damper for the QP.
    rho_s : float | None
        Security distance ρ_s (m, 0 <= ρ_s <= 0.99 ρ₀) of the damper; default 0.2 ρ₀.
    xi : float
        Damper speed ξ (m/s, > 0): the allowed approach speed at ρ₀.
    rho_min : float
        Distance floor (m) of Eq. 3.17 (contact/penetration saturation).
    capacity : int
        Rows reserved for the damper.
    overflow : "grow" | "drop"
        What happens to rows beyond ``capacity`` (see the module docstring; "drop"
        leaves pairs out of the hard constraint).
    geometry : RobotGeometry | dict | None
        The robot's collision geometry, options for one, or None for ``RobotGeometry(robot)``.
    logger : logging.Logger
        Where the overlap and capacity messages go (the subclass's module logger).
    subject : str
        What overlaps, for the messages ("robot and obstacle", "robot links").
    """

    def __init__(
        self,
        rho0: float,
        mu: float,
        *,
        form: Form,
        hard: bool,
        rho_s: float | None,
        xi: float,
        rho_min: float,
        capacity: int,
        overflow: Overflow,
        geometry: RobotGeometry | dict[str, Any] | None,
        priority: int,
        weight: float,
        name: str,
        logger: logging.Logger,
        subject: str,
    ) -> None:
        super().__init__(priority=priority, weight=weight, name=name)
        self._log = logger
        self._subject = subject
        if form not in ("point", "line"):
            raise InputError(f"form: expected 'point' or 'line', got {form!r}")
        self.form: Form = form
        self.hard = bool(hard)
        self.rho0 = as_float("rho0", rho0, minimum=0.0, strict=True)
        self.mu = as_float("mu", mu, minimum=0.0)
        self.rho_min = as_float("rho_min", rho_min, minimum=0.0, strict=True)
        if self.rho_min >= self.rho0:
            raise InputError(f"rho_min: must be < rho0 ({self.rho0:g} m), got {self.rho_min:g}")
        self.rho_s = 0.2 * self.rho0 if rho_s is None else as_float("rho_s", rho_s, minimum=0.0)
        if self.rho_s > (1.0 - MIN_DAMPER_BAND) * self.rho0:
            # the damper's slope ξ/(ρ₀ − ρ_s) would make the QP arbitrarily stiff (issue 12:
            # ρ_s = ρ₀ − 1e-12 took seconds per cycle)
            raise InputError(f"rho_s: must be <= {1.0 - MIN_DAMPER_BAND:g} rho0 "
                             f"({(1.0 - MIN_DAMPER_BAND) * self.rho0:g} m), got {self.rho_s:g}")
        self.xi = as_float("xi", xi, minimum=0.0, strict=True)
        if isinstance(capacity, bool) or not isinstance(capacity, int | np.integer) \
                or capacity < 0:
            raise InputError(f"capacity: expected an int >= 0, got {capacity!r}")
        self.capacity = int(capacity)
        if overflow not in ("drop", "grow"):
            raise InputError(f"overflow: expected 'drop' or 'grow', got {overflow!r}")
        self.overflow: Overflow = overflow
        if geometry is not None and not isinstance(geometry, RobotGeometry | dict):
            raise InputError(f"geometry: expected a RobotGeometry, a dict of options or None, got "
                             f"{type(geometry).__name__}")
        self._geometry_spec = geometry
        self.geometry: RobotGeometry | None = geometry if isinstance(geometry,
                                                                     RobotGeometry) else None
        self._nv = 0
        self._cycle: tuple[int, int, float] = (0, 0, 0.0)  # active, dropped, max speed
        self._overlap_cycles = 0  # length of the current overlap episode (0: none)
        self._overlap_min = math.inf
        self._warned_capacity = False
        self.capacity_growths = 0  #: times ``overflow="grow"`` raised the capacity
        self._margin = FloorMargin()
        #: (first_per_group(groups), the same as a list) by groups array
        self._first_of = ByArray()
        self._support = np.zeros((0, 0))  # (njoints, nv): 1.0 where velocity k moves joint j
        #: support rows (k, nv) of a read-only joint-id array (:meth:`line_rows`)
        self._mask_of = ByArray()
        #: (joint ids, support rows) of the compiled floor's last cycle (read-only ids)
        self._mask_last: tuple[np.ndarray, np.ndarray] | None = None
        #: (perm, the same as an array, sorted keys) of a read-only key array (the
        #: floor's rows in key order, :meth:`_key_order`)
        self._order_of = ByArray()
        self._keys_named: dict[tuple[int, ...], np.ndarray] = {}  # sorted keys, one array
        #: the last plan offer found to fit the compiled floor's rows (:meth:`floor_compiled`)
        self._offer_ok: Offer | None = None
        self._fed_floor: Constraint | None = None  # the fed cycles' term (rows: the offer)
        #: the compiled floor's state (:meth:`_state_of`), made for ``_state_key``, its
        #: closing speeds and two row buffers (views), the buffer of the last call, and the
        #: distances list of the rows it kept (None: none kept)
        self._state = np.zeros(0)
        self._state_key: tuple[int, int, float, float, float, float] | None = None
        self._closing_rows = self._state
        self._row_buffers = (np.zeros((0, 0)), np.zeros((0, 0)))
        self._side = 0
        self._kept_by: list[float] | None = None
        #: the compiled pair floor's state (:meth:`pair_floor_compiled`), made for
        #: ``_pair_key``; the number of its last call, and the keys, t (s) and dt (s) of
        #: the last call whose rows it keeps (None: its memory is FloorMargin's, or none)
        self._pair_state = np.zeros(0)
        self._pair_key: tuple[int, int, float, float, float, float] | None = None
        self._pair_tick = 0.0
        self._pair_last: tuple[np.ndarray, float, float] | None = None
        #: fixed rows (:meth:`fixed_keys`): which rows were pairs within ρ₀ last cycle, and
        #: (the pair keys, the term's keys) for those flags (None: made again)
        self._live = np.zeros(0, dtype=bool)
        self._live_keys: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget earlier cycles (:meth:`Controller.reset
        <taskqp.controller.Controller.reset>`): the next cycle finds no last rows for
        Eq. (4)'s margin (the compiled floors' memories included)."""
        self._margin.reset()
        self._kept_by = None
        self._pair_last = None
        self._pair_tick += 1.0  # (no row the pair floor's state holds is the last call's)

    # ------------------------------------------------------------- binding
    def bind_geometry(self, robot: Robot) -> RobotGeometry:
        """The task's RobotGeometry for ``robot`` (given, built from options, or the
        default), and the per-cycle buffers for its nv."""
        self._nv = robot.nv
        spec = self._geometry_spec
        if isinstance(spec, RobotGeometry):
            if spec.robot.model.nv != robot.nv or spec.robot.model.njoints != robot.model.njoints:
                raise InputError(f"{self.name}: the RobotGeometry was built for robot "
                                 f"{spec.robot.name!r}, not {robot.name!r}")
            self.geometry = spec
        elif isinstance(spec, dict):
            self.geometry = RobotGeometry(robot, **spec)
        else:
            self.geometry = RobotGeometry(robot)
        self._empty_J = np.zeros((0, robot.nv))
        self._support = support_mask(robot.model)
        self._mask_of.clear()
        self._mask_last = None
        self._reserve_upper()
        self._damper_name = f"{self.name}.damper"
        self._empty_x = np.zeros(0)
        return self.geometry

    def _reserve_upper(self, size: int | None = None) -> None:
        """The damper's upper bounds, +inf (its rows are one-sided): ``size`` (default the
        capacity) of them, read-only."""
        self._no_upper = np.full(self.capacity if size is None else size, np.inf)
        self._no_upper.flags.writeable = False

    def _upper(self, k: int) -> np.ndarray:
        """The first k upper bounds of :meth:`_reserve_upper` (made again, longer, for a
        capacity raised by hand after bind)."""
        if self._no_upper.shape[0] < k:
            self._reserve_upper(max(k, self.capacity))
        return self._no_upper[:k]

    @property
    def floor_only(self) -> bool:
        """True when the task emits the safety floor alone: ``hard`` and served by the QP
        solver alone (:meth:`~taskqp.stack.StackItem.serve`, called by the controller). It
        then builds no repulsion objective, which is ``Use.REFERENCE`` and has no QP rows;
        told both solvers (one task in controllers of both kinds), it builds every term
        from then on. :meth:`errors` reports the same values either way."""
        return self.hard and self._serves is Use.QP

    def line_rows(self, robot: Robot, joint_ids: np.ndarray, points: np.ndarray,
                  normals: np.ndarray) -> np.ndarray:
        """The collision-line rows nᵢᵀ J_Oi (k, nv) of points ``points`` (k, 3) (world, m)
        fixed on the bodies of pinocchio joints ``joint_ids`` (k,), unit ``normals`` (k, 3),
        at the cycle's kinematics — without the (k, 3, nv) point Jacobians: with ``data.J``
        the joints' spatial Jacobian at the world origin (rows [linear; angular]), a point's
        velocity is v + ω × p, so nᵀ J_p = [nᵀ, (p × n)ᵀ] J over the columns that move the
        body. The row vectors [nᵀ, (p × n)ᵀ] = nᵀ [I | −S(p)] are one (k, 1, 3) @ (k, 3, 6)
        product. Equal to ``nᵢᵀ robot.point_jacobians(...)[i]`` to rounding (the sums run in
        another order)."""
        J = robot.kinematics.J  # joint Jacobians only (no frame placements needed)
        if J.ndim == 1:  # pinocchio hands a one-joint model's (6, 1) as (6,)
            J = J.reshape(6, robot.nv)
        k = points.shape[0]
        blocks = np.matmul(points, _SHIFT)  # (k, 18): [I | −S(pᵢ)] row-major, less I
        blocks += _SHIFT0
        w = np.matmul(normals[:, None, :], blocks.reshape(k, 3, 6))  # (k, 1, 6)
        C: np.ndarray = w.reshape(k, 6) @ J
        C *= self._support_rows(joint_ids)
        return C

    def capacity_bound(self) -> int:
        """The most avoidance points the task can have in one cycle (``overflow="grow"``
        raises the capacity to it); subclasses that grow override it."""
        raise NotImplementedError(f"{type(self).__name__}.capacity_bound")

    # ----------------------------------------------------------- the rows
    def point_terms(self, J3: np.ndarray | None, distances: np.ndarray, normals: np.ndarray,
                    closing: Closing | None = None, *, groups: np.ndarray | None = None,
                    keys: np.ndarray | None = None, robot: Robot | None = None,
                    q: np.ndarray | None = None, t: float = 0.0, dt: float = 0.01,
                    lines: np.ndarray | None = None) -> list[Term]:
        """The objective (and with ``hard`` the safety floor) of k avoidance points:
        ``J3`` (k, 3, nv) relative point Jacobians (None when k = 0), ``distances``
        (k,) m closest first, ``normals`` (k, 3) unit; ``closing`` the obstacles'
        closing speeds for the floor (see the module docstring).

        ``groups`` (k,) int: the objective takes the first (closest) row of each group
        (one point per link when the rows are per shape), None: every row. ``keys``
        (k,) int, one per pair, with ``robot``, ``q`` (the cycle's configuration),
        ``t`` and ``dt`` (s): the floor's margin of Eq. (4); None: no margin.

        ``lines`` (k, nv): the rows nᵢᵀ J_i already formed (:meth:`line_rows`), for a task
        that is :attr:`floor_only` (then ``J3`` may be None). A floor-only task emits the
        damper alone; the logged ``active_points`` and ``max_repulsive_speed`` are those the
        objective would have had (the largest speed of Eq. 3.17 is the closest row's: the
        speed falls with ρ, in floating point too)."""
        k = int(distances.shape[0])
        dl: list[float] = []
        floor_only = self.hard and self._serves is Use.QP
        if not floor_only:
            lines = None
        if k and (J3 is not None or lines is not None):
            dl = distances.tolist()
            first: np.ndarray | None = None
            rows: list[int] | range = range(k)
            if groups is not None:
                got = self._first_of.get(groups)  # this read-only groups array: these rows
                if got is None:
                    f = first_per_group(groups)
                    got = (f, None if f is None else f.tolist())
                    self._first_of.put(groups, got)
                if got[0] is not None:
                    first, rows = got
            ko = len(rows)
            if floor_only:  # no objective: its largest speed only, that of the closest row
                vmax = self._speed(min(dl) if first is None else min(map(dl.__getitem__, rows)))
                out: list[Term] = []
            else:
                J, xdot, vmax = self._objective_rows(J3, dl, normals, first, rows, ko)
                out = [Objective(self.name, J, xdot, self.weight, self.priority,
                                 Role.AVOIDANCE, 3 if self.form == "point" else 1, _use(self))]
        else:
            J3 = lines = None
            vmax, ko = 0.0, 0
            out = [] if floor_only else [
                Objective(self.name, self._empty_J, self._empty_x, self.weight, self.priority,
                          Role.AVOIDANCE, 3 if self.form == "point" else 1, _use(self))]
        dropped = 0
        if self.hard:
            if k > self.capacity and self.overflow == "grow":
                self._grow(k)
            kc = min(k, self.capacity)
            dropped = k - kc
            if kc:
                # n_i^T J_i: the collision-line rows of the floor
                if lines is not None:
                    C = lines if kc == k else lines[:kc]
                else:
                    assert J3 is not None
                    C = np.matmul(normals[:kc, None, :], J3[:kc] if kc < k else J3
                                  ).reshape(kc, -1)
                d = dl if kc == k else dl[:kc]
                approach_a = closing(kc) if closing is not None else None
                approach = None if approach_a is None else approach_a.tolist()
                inner = d[0] < self.inner_below()  # (d closest first)
                kk = None
                if keys is not None:
                    # the rows in the order of their pair keys, the same from cycle to
                    # cycle while the same pairs are chosen (a row index means a pair)
                    kk = keys if kc == keys.shape[0] else keys[:kc]
                    got = self._order_of._kept.get(id(kk))  # (ByArray.get, inline)
                    order: tuple[list[int] | None, np.ndarray | None, np.ndarray] = (
                        got[1] if got is not None and got[0] is kk else self._key_order(kk))
                    perm, taken, kk = order
                    if perm is not None:
                        assert taken is not None
                        C = C.take(taken, axis=0)
                        d = [d[i] for i in perm]
                        if approach is not None:
                            approach = [approach[i] for i in perm]
                # Eq. (4) where it can matter: some pair in the inner half of the band (kk:
                # one read-only array per set of pairs; the margin's same-rows test is by
                # identity)
                lower = self._floor_lower(
                    kk is not None and robot is not None and q is not None and inner,
                    robot, q, t, dt, kk, d, approach, C)
                upper = self._upper(kc)
            else:
                C, lower, upper = self._empty_J, self._empty_x, self._empty_x
                kk = None
                self._margin.reset()  # no row: nothing to compare at the next cycle
            out.append(Constraint(self._damper_name, C, lower, upper, self.priority,
                                  capacity=self.capacity, use=Use.QP, keys=kk))
        if dropped and not self._warned_capacity:
            self._log.warning("%s: %d active rows, capacity %d: the farthest %d are left out "
                              "of the hard constraint (overflow='drop')", self.name, k,
                              self.capacity, dropped)
            self._warned_capacity = True
        self._cycle = (ko, dropped, vmax)
        return out

    def _speed(self, rho: float) -> float:
        """Eq. 3.17's repulsion speed (m/s) at distance ``rho`` (m), on floats:
        :func:`taskqp.laws.repulsive_speed` for parameters checked at construction (the
        largest speed a floor-only cycle logs, that of its closest row)."""
        r = rho if rho > self.rho_min else self.rho_min
        v = 1.0 / r - 1.0 / self.rho0
        return self.mu * v / (r * r) if v > 0.0 else 0.0

    def _floor_lower(self, inner: bool, robot: Any, q: Any, t: float, dt: float,
                     keys: Any, distances: list[float], closing: list[float] | None,
                     C: np.ndarray) -> np.ndarray:
        """The damper's lower bounds (m/s) of Eq. (3) for rows ``C`` at ``distances`` ρᵢ
        (m), with Eq. (4)'s margin when ``inner`` (some pair in the inner half of the
        band: the margin is measured, and this cycle's rows kept for the next), else
        without (the margin's memory cleared)."""
        margin = None
        if inner:
            margin = self._margin.margin_list(robot, q, t, keys, distances, closing,
                                              MARGIN_CAP * (self.rho0 - self.rho_s))
            self._margin.keep_list(q, t, dt, keys, distances, C)
        else:
            self._margin.reset()
        return np.fromiter(floor_lower_list(distances, self.rho0, self.rho_s, self.xi, dt,
                                            closing, margin), float, len(distances))

    def floor_in_key_order(self, C: np.ndarray, distances: list[float], closest: float,
                           keys: np.ndarray, points: int, closing: list[float] | None,
                           robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        """The safety floor alone (:attr:`floor_only`) of k rows already in the order of
        their pair keys: what :meth:`point_terms` gives for them (its rows sorted by key),
        without the sort. ``C`` (k, nv) the rows nᵢᵀ J_i (:meth:`line_rows`), ``distances``
        ρᵢ (k,) m and ``closest`` their minimum, ``keys`` (k,) rising, read-only (the
        margin's same-rows test is by identity), ``points`` the objective's point count
        (logged as ``active_points``), ``closing`` cᵢ (k,) m/s or None; k <= ``capacity``.
        Eq. 3.17's largest speed is the closest row's (logged), Eqs. (3)/(4) the bounds."""
        k = len(distances)
        vmax = self._speed(closest)
        # Eq. (4) where it can matter
        lower = self._floor_lower(closest < self.rho_s + 0.5 * (self.rho0 - self.rho_s),
                                  robot, q, t, dt, keys, distances, closing, C)
        self._cycle = (points, 0, vmax)
        return [Constraint(self._damper_name, C, lower, self._upper(k), self.priority,
                           capacity=self.capacity, use=Use.QP, keys=keys)]

    def floor_compiled(self, kern: DamperKernels, w: np.ndarray, joint_ids: np.ndarray,
                       distances: list[float], closest: float, keys: np.ndarray, points: int,
                       closing: np.ndarray | None, robot: Robot, q: np.ndarray, t: float,
                       dt: float) -> list[Term]:
        """:meth:`floor_in_key_order` of the rows :meth:`line_rows` makes, both in one
        call of the compiled :func:`~taskqp.geometry.damper_kernels.damper_rows`: ``w``
        (k, 10) the rows' distance results (ρ, coal's normal, robot point, obstacle point;
        m; the unit normals ``(p_r − p_o)/ρ`` are formed again from them, as the query
        forms them: rows without a plane), ``joint_ids`` (k,) the joints carrying the
        robot points; the rest as :meth:`floor_in_key_order` (``closing`` as an array).
        The margin of Eq. (4) is formed in the kernel when the last cycle's rows are these
        pairs in this order (:meth:`FloorMargin.advance`), else by
        :meth:`FloorMargin.margin_list` on the kernel's rows. Equal to the numpy path to
        rounding (the sums run in another order), with the same decisions.

        When the QP plan offers the k rows it filled from this task last cycle
        (:class:`~taskqp.terms.Feed`), the kernel writes the rows and their bounds into
        them too and the plan copies nothing (not when :class:`FloorMargin` forms the
        bounds: then the plan copies them)."""
        k = len(distances)
        nv = self._nv
        J = robot.kinematics.J
        if J.ndim == 1:
            J = J.reshape(6, nv)
        last = self._mask_last  # the last cycle's joint ids, most often these very ones
        if last is not None and last[0] is joint_ids:
            mask = last[1]
        else:
            mask = self._support_rows(joint_ids)
            self._mask_last = None if joint_ids.flags.writeable else (joint_ids, mask)
        inner = closest < self.inner_below()
        margin = self._margin
        st = self._state_of(nv, dt)
        side = self._side = 1 - self._side
        C = self._row_buffers[side][:k]
        # the margin's last rows are the kernel's last call's (its other buffer, its q and
        # ρ): then this cycle's rows are kept at once and the kernel forms Eq. (4)
        h = margin.advance(q, t, dt, keys, distances, C, self._kept_by) if inner else None
        in_kernel = h is not None
        offer = self._offer_for(k, nv) if in_kernel or not inner else None
        if offer is not None:
            Cp, lower, upper = offer.rows
        else:
            Cp, lower, upper = C, np.empty(k), self._upper(k)
        use_c = closing is not None
        if use_c:
            self._closing_rows[:k] = closing
        if h is not None:
            margin.last_max = kern.damper_rows(w, J, mask, q, st, Cp, lower, h, side,
                                               use_c, True)
        else:
            kern.damper_rows(w, J, mask, q, st, Cp, lower, 0.0, side, use_c, False)
            if inner:  # a new set of pairs or a step of the clock: FloorMargin decides
                lower = self._floor_lower(True, robot, q, t, dt, keys, distances,
                                          None if closing is None else closing.tolist(), C)
            else:
                margin.reset()
        self._kept_by = distances if inner else None
        self._cycle = (points, 0, self._speed(closest))
        return self._floor_term(Cp, lower, upper, offer, keys)

    def pair_floor_compiled(self, kern: DamperKernels, w: np.ndarray, joint_ids_a: np.ndarray,
                            joint_ids_b: np.ndarray, distances: list[float], closest: float,
                            keys: np.ndarray, n_keys: int, points: int, robot: Robot,
                            q: np.ndarray, t: float, dt: float, fixed: bool = False
                            ) -> list[Term]:
        """:meth:`floor_in_key_order` of the rows nᵢᵀ (J_a(p_a) − J_b(p_b)) of k pairs of
        the robot's own shapes (the self-collision floor), rows and bounds in one call of
        the compiled :func:`~taskqp.geometry.damper_kernels.pair_damper_rows`: ``w`` (k,
        10) the pairs' distance results (ρ, coal's normal, p_a, p_b; m), ``joint_ids_a``,
        ``joint_ids_b`` (k,) the joints carrying the points, ``keys`` (k,) the pair keys,
        rising, each below ``n_keys``; the rest as :meth:`floor_in_key_order` (no closing
        speed). The kernel keeps the margin's memory of Eq. (4) by pair key, so a cycle
        whose pairs changed costs it nothing more; the memory moves to and from
        :class:`FloorMargin` when a cycle takes the numpy path (:meth:`pair_floor_handover`).
        ``fixed``: the rows are every pair of the task, within ρ₀ or not (``closest`` the
        smallest distance of all); a row beyond ρ₀ is padding, and the term's keys are
        :meth:`fixed_keys`. Equal to the numpy path to rounding (the sums run in another
        order), with the same decisions. For a robot whose q and q̇ have one size
        (nq = nv)."""
        k = len(distances)
        nv = self._nv
        J = robot.kinematics.J
        if J.ndim == 1:
            J = J.reshape(6, nv)
        mask_a, mask_b = self._support_rows(joint_ids_a), self._support_rows(joint_ids_b)
        inner = closest < self.inner_below()
        st = self._pair_state_of(nv, n_keys, dt)
        margin = self._margin
        if self._pair_last is None and margin.last_rows() is not None:
            self._pair_take(st, nv)  # the numpy path kept last cycle's rows: in the state
        last = self._pair_last
        # FloorMargin.margin_list's clock: a step 0 < t − t_prev <= 1.5 h of the last dt
        use_m = inner and last is not None and 0.0 < t - last[1] <= 1.5 * last[2]
        offer = self._offer_for(k, nv)
        if offer is not None:
            Cp, lower, upper = offer.rows
        else:
            Cp, lower, upper = np.empty((k, nv)), np.empty(k), self._upper(k)
        live = self.live_flags(k)
        self._pair_tick += 1.0
        top, changed = kern.pair_damper_rows(w, J, mask_a, mask_b, keys, q, st, Cp, lower,
                                             self._pair_tick, use_m, self.rho0, live)
        margin.last_max = top if use_m else 0.0
        if inner:  # this cycle's rows kept for the next (in the state)
            self._pair_last = (keys, t, dt)
        else:  # no memory (the numpy path resets FloorMargin): the next call finds none
            self._pair_last = None
            self._pair_tick += 1.0
        self._cycle = (points, 0, self._speed(closest))
        if fixed:
            return self._floor_term(Cp, lower, upper, offer, self.fixed_keys(keys, live, changed))
        self._live_keys = None  # (the flags of rows that move: no fixed rows' keys)
        return self._floor_term(Cp, lower, upper, offer, keys)

    def live_flags(self, k: int) -> np.ndarray:
        """The flags (>= k,) of which fixed rows were pairs within ρ₀ at the last cycle
        (:meth:`fixed_keys`); made again, all False, when too short (no keys kept then)."""
        live = self._live
        if live.shape[0] < k:
            live = self._live = np.zeros(k, dtype=bool)
            self._live_keys = None
        return live

    def fixed_keys(self, keys: np.ndarray, within: np.ndarray, changed: bool) -> np.ndarray:
        """The damper term's keys of fixed rows (one row per pair, ``keys`` (k,) theirs):
        the pair's key on a row whose pair is within ρ₀ (``within[:k]``), −1 on padding — a
        row that stands for no pair, so a guess that held it drops it when the pair leaves
        (:func:`~taskqp.solvers.qp_shortcut.carried`). The same read-only array while the
        flags stay the same (``changed`` False) for the same ``keys``."""
        got = self._live_keys
        if changed or got is None or got[0] is not keys:
            out = np.where(within[:keys.shape[0]], keys, -1)
            freeze_rows(out)
            got = self._live_keys = (keys, out)
        return got[1]

    def pair_floor_handover(self) -> None:
        """Before a cycle of the numpy path after :meth:`pair_floor_compiled`: the rows the
        kernel kept go to :class:`FloorMargin` (whose margin the numpy path forms)."""
        last = self._pair_last
        if last is None:
            return
        keys, t, dt = last
        st = self._pair_state
        self._pair_last = None
        self._pair_tick += 1.0  # (the state's rows are FloorMargin's now)
        if not _within(keys, int(st[4])):
            return  # (keys the state cannot hold were kept nowhere: no memory)
        q_prev, ticks, rho, rows = pair_state_views(st, self._nv)
        kept = ticks[keys] == self._pair_tick - 1.0  # (fixed rows: padding kept nothing)
        if not kept.all():
            keys = keys[kept]
            freeze_rows(keys)
        self._margin.keep_list(q_prev.copy(), t, dt, keys, rho[keys].tolist(),
                               rows.take(keys, axis=0))

    def _pair_take(self, st: np.ndarray, nv: int) -> None:
        """The rows FloorMargin kept last cycle into the pair state (as the kernel's last
        call would have kept them); FloorMargin's memory then cleared."""
        got = self._margin.last_rows()
        assert got is not None
        keys, rho, C, q_prev, t, dt = got
        if q_prev.shape[0] == nv and C.shape[1] == nv and _within(keys, int(st[4])):
            q_kept, tick, rho_kept, rows = pair_state_views(st, nv)
            q_kept[:] = q_prev
            tick[keys] = self._pair_tick
            rho_kept[keys] = rho
            rows[keys] = C
            self._pair_last = (keys, t, dt)
        self._margin.reset()

    def _pair_state_of(self, nv: int, n_keys: int, dt: float) -> np.ndarray:
        """The compiled pair floor's state (:func:`~taskqp.geometry.damper_kernels.\
        pair_state_size`), made again (no row kept) when nv, the keys, dt, ξ, ρ₀ or ρ_s
        changed."""
        key = (nv, n_keys, dt, self.xi, self.rho0, self.rho_s)
        if key != self._pair_key:
            st = self._pair_state = np.zeros(pair_state_size(nv, n_keys))
            st[:HEAD] = self._floor_head(dt, n_keys)
            pair_state_views(st, nv)[1][:] = -1.0  # (no tick: no row kept)
            self._pair_key = key
            self._pair_last = None
        return self._pair_state

    def _support_rows(self, joint_ids: np.ndarray) -> np.ndarray:
        """The support rows (k, nv) of the joints ``joint_ids`` (kept for read-only ids)."""
        mask: np.ndarray | None = self._mask_of.get(joint_ids)
        if mask is None:
            mask = self._support.take(joint_ids, 0)
            self._mask_of.put(joint_ids, mask)
        return mask

    def _offer_for(self, k: int, nv: int) -> Offer | None:
        """The QP plan's offer of this task's damper rows when the compiled floor can write
        its ``k`` rows and their bounds there (:class:`~taskqp.terms.Feed`: float64, C
        order, k rows of nv, this priority and thread; an offer of another row count
        resized to k: ``Offer.resize``, the damper's rows open above), else None."""
        feed = self._feed
        if feed is None:
            return None
        offer = feed.offer
        if offer is None or offer.priority != self.priority or offer.thread != get_ident():
            return None
        if offer.rows[1].shape[0] != k:  # another row count: the slot's first k rows
            resize = offer.resize
            offer = None if resize is None else resize(k)
            if offer is None:
                return None
            feed.offer = offer
        if offer is not self._offer_ok:  # a new offer: its rows fit the kernel's?
            rows = offer.rows
            ok = (len(rows) == 3 and rows[0].ndim == 2 and rows[0].shape[1] == nv
                  and rows[0].flags.c_contiguous and rows[1].flags.c_contiguous
                  and rows[0].dtype == np.float64 and rows[1].dtype == np.float64)
            self._offer_ok = offer if ok else None
            if not ok:
                return None
        return offer  # (its thread, priority and k rows checked above)

    def _floor_term(self, C: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                    offer: Offer | None, keys: np.ndarray) -> list[Term]:
        """The compiled floor's damper term of rows ``C``, bounds ``lower``, ``upper`` and
        pair ``keys``: when they are ``offer``'s rows (written there), one term kept while
        the offer stands, told written (the plan then copies nothing)."""
        feed = self._feed
        if offer is None:
            if feed is not None:
                feed.written = None
            return [Constraint(self._damper_name, C, lower, upper, self.priority,
                               capacity=self.capacity, use=Use.QP, feed=feed, keys=keys)]
        term = self._fed_floor  # the offer's rows: one term kept while the offer stands
        if term is None or term.C is not C or term.feed is not feed:
            term = self._fed_floor = Constraint(self._damper_name, C, lower, upper,
                                                self.priority, capacity=self.capacity,
                                                use=Use.QP, feed=feed, keys=keys)
        else:
            term.name, term.priority, term.capacity, term.keys = (
                self._damper_name, self.priority, self.capacity, keys)
        assert feed is not None
        feed.written = offer
        return [term]

    def inner_below(self) -> float:
        """The distance (m) below which a floor measures Eq. (4)'s margin: the inner half
        of the damper band, ρ_s + ½(ρ₀ − ρ_s) (module docstring)."""
        return self.rho_s + 0.5 * (self.rho0 - self.rho_s)

    def _floor_head(self, dt: float, size: int) -> tuple[float, float, float, float, float]:
        """The :data:`~taskqp.geometry.damper_kernels.HEAD` constants of a compiled floor's
        state: −γ/dt (1/s, Eq. (3)), ρ_s (m), 1/dt (1/s), the margin cap m_max (m, Eq. (4))
        and ``size`` (the rows or keys it holds)."""
        band = self.rho0 - self.rho_s
        return (-min(self.xi / band, 1.0 / dt), self.rho_s, 1.0 / dt, MARGIN_CAP * band,
                float(size))

    def _state_of(self, nv: int, dt: float) -> np.ndarray:
        """The compiled floor's state (:func:`~taskqp.geometry.damper_kernels.state_size`)
        for nv, the capacity and the cycle's dt (made again when one of them, ξ, ρ₀ or ρ_s
        changed: then no row of the last call is kept)."""
        key = (nv, self.capacity, dt, self.xi, self.rho0, self.rho_s)
        if key != self._state_key:
            cap = self.capacity
            st = self._state = np.zeros(state_size(nv, cap))
            st[:HEAD] = self._floor_head(dt, cap)
            o_c = HEAD + nv + cap
            self._closing_rows = st[o_c:o_c + cap]
            rows = st[o_c + cap:].reshape(2, cap, nv)
            self._row_buffers = (rows[0], rows[1])
            self._state_key = key
            self._kept_by = None
        return self._state

    def _key_order(self, keys: np.ndarray
                   ) -> tuple[list[int] | None, np.ndarray | None, np.ndarray]:
        """``(perm, perm as an array, sorted keys)`` of the rows ``keys`` (kc,):
        ``keys[perm]`` rises (None: it already does), and the sorted keys as one read-only
        array per set of pairs (the same array whenever the same pairs come, in whatever
        order). Kept by the identity of a read-only ``keys``."""
        kl = keys.tolist()
        perm: list[int] | None = sorted(range(len(kl)), key=kl.__getitem__)
        assert perm is not None
        if all(i == r for r, i in enumerate(perm)):
            perm = None
            named = tuple(kl)
        else:
            named = tuple(kl[i] for i in perm)
        canon = self._keys_named.get(named)
        if canon is None:
            canon = np.array(named, dtype=np.int64)
            canon.flags.writeable = False
            if len(self._keys_named) >= 64:  # (the oldest made goes first)
                del self._keys_named[next(iter(self._keys_named))]
            self._keys_named[named] = canon
        order = (perm, None if perm is None else np.array(perm, dtype=np.intp), canon)
        self._order_of.put(keys, order)
        return order

    def _objective_rows(self, J3: np.ndarray | None, dl: list[float], normals: np.ndarray,
                        first: np.ndarray | None, rows: list[int] | range, ko: int
                        ) -> tuple[np.ndarray, np.ndarray, float]:
        """(J, ẋ, the largest speed) of the repulsion objective over the rows ``rows``
        (``first`` the same as an array, None: every row) of ``J3`` (k, 3, nv) at
        distances ``dl`` (k,) m with ``normals`` (k, 3)."""
        assert J3 is not None
        nv = self._nv
        # Eq. 3.17 as laws.repulsive_speed (the parameters were checked at
        # construction and the distances are finite) and ẋ_i = speed·n_i: a few
        # rows, plain floats (the same products as the arrays' ``speed[:, None] * n``)
        rmin, inv0, mu = self.rho_min, 1.0 / self.rho0, self.mu
        speeds = []
        point = self.form == "point"
        nl = normals.tolist() if point else []
        xs: list[float] = []
        for i in rows:
            x = dl[i]
            r = x if x > rmin else rmin
            v = 1.0 / r - inv0
            sp = mu * v / (r * r) if v > 0.0 else 0.0
            speeds.append(sp)
            if point:
                a, b, c = nl[i]
                xs += (sp * a, sp * b, sp * c)
        Jo = J3 if first is None else J3.take(first, axis=0)
        if point:
            J = Jo.reshape(3 * ko, nv)
            xdot = np.fromiter(xs, float, 3 * ko)
        else:
            no = normals if first is None else normals.take(first, axis=0)
            J = np.einsum("ki,kin->kn", no, Jo)
            xdot = np.fromiter(speeds, float, ko)
        return J, xdot, max(speeds)

    def _grow(self, k: int) -> None:
        """Raise the capacity to the task's bound (at least ``k``): the QP replans once."""
        old = self.capacity
        self.capacity = max(k, self.capacity_bound())
        self._reserve_upper()
        self.capacity_growths += 1
        self._log.warning("%s: %d hard rows exceed the capacity of %d; capacity raised to %d "
                          "(the QP replans once, no row is dropped)", self.name, k, old,
                          self.capacity)

    # -------------------------------------------------------------- logging
    def log_overlap(self, penetrating: int, clearance: float, t: float = math.nan,
                    where: str | Callable[[], str] = "") -> None:
        """One warning when an overlap episode starts — at time ``t`` (s), ``where`` naming
        the deepest pair (its link and obstacle, or its two links; a callable is only
        called then) — and one message when
        it ends (with its length in cycles and its deepest clearance), not one per cycle."""
        if penetrating > 0:
            if self._overlap_cycles == 0:
                at = "" if math.isnan(t) else f" at t = {t:.4g} s"
                named = where() if callable(where) else where
                deepest = f", deepest: {named}" if named else ""
                self._log.warning("%s: %s overlap (clearance %.4g m, %d pair(s))%s%s; the "
                                  "repulsion saturates at rho_min = %g m", self.name,
                                  self._subject, clearance, penetrating, at, deepest,
                                  self.rho_min)
                self._overlap_min = clearance
            self._overlap_cycles += 1
            self._overlap_min = min(self._overlap_min, clearance)
        elif self._overlap_cycles:
            at = "" if math.isnan(t) else f" (t = {t:.4g} s)"
            self._log.warning("%s: overlap ended after %d cycle(s)%s (deepest clearance %.4g "
                              "m); clearance now %.4g m", self.name, self._overlap_cycles, at,
                              self._overlap_min, clearance)
            self._overlap_cycles = 0

    def cycle_errors(self, clearance: float, penetrating: int, fallback_normals: int
                     ) -> dict[str, float]:
        """The measures both tasks report: ``clearance`` (m), ``active_points``,
        ``penetrating``, ``fallback_normals``, ``dropped_constraints``,
        ``max_repulsive_speed`` (m/s) and ``floor_margin`` (m, the largest mᵢ of
        Eq. (4)) of the last cycle."""
        k, dropped, vmax = self._cycle
        return {
            "clearance": float(clearance),
            "active_points": float(k),
            "penetrating": float(penetrating),
            "fallback_normals": float(fallback_normals),
            "dropped_constraints": float(dropped),
            "max_repulsive_speed": vmax,
            "floor_margin": self._margin.last_max,
        }

