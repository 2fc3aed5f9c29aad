"""What a task hands to a solver each cycle: typed objective and constraint terms.

Both solvers consume the same terms. A task never talks to a solver directly
and a solver never reaches back into pinocchio or coal: kinematics and distance
queries happen inside the tasks, the solvers only see matrices.

Three term types, each with a fixed meaning — no string flags:

* :class:`Objective` — ``weight ‖J q̇ − ẋ‖²``, an ordinary task
  (:attr:`Role.TASK`) or obstacle avoidance points (:attr:`Role.AVOIDANCE`,
  Eq. 3.15, one block of rows per point);
* :class:`Constraint` — ``lower ≤ C q̇ ≤ upper``, an inequality or an
  equality (:class:`Sense`);
* :class:`JointBounds` — ``lower ≤ q̇ ≤ upper`` on every joint (the identity
  rows of joint limits), with the pure velocity limits the closed-form law
  scales against.

:class:`Use` says which solvers honour a term: a hard avoidance task gives the
QP a damper constraint (``Use.QP``) and the closed-form law its repulsion
objective in its place (``Use.REFERENCE``). A solver that meets a term it is
meant to honour but cannot (the closed-form law and an inequality) raises
:class:`~taskqp.errors.SolverError`; it never ignores one silently.

A term may carry a :class:`Feed`: the way a task writes its rows straight into the
buffer of the solver that reads them, instead of handing over arrays the solver copies.

All velocities are in the units of the task space: m/s for linear rows, rad/s
for angular rows, and the joint's own unit (rad/s or m/s) for joint rows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

__all__ = ["Constraint", "Feed", "JointBounds", "Objective", "Offer", "Role", "Sense",
           "SolveResult", "Term", "Use"]


class Role(Enum):
    """What an objective's rows are."""

    TASK = "task"  #: an ordinary task (pose, posture, ...): part of the goal or a lower level
    AVOIDANCE = "avoidance"  #: obstacle avoidance points, ``block`` rows each (Eqs 3.15/3.18)


class Use(Enum):
    """Which solvers honour a term."""

    BOTH = "both"
    REFERENCE = "reference"  #: the closed-form law only (stands in for a QP-only constraint)
    QP = "qp"  #: the QP only (the closed-form law gets a REFERENCE term in its place)


class Sense(Enum):
    """How a constraint's bounds bind."""

    INEQUALITY = "inequality"  #: lower ≤ C q̇ ≤ upper (±inf for an open side)
    EQUALITY = "equality"  #: C q̇ = lower (= upper): a hard task


class Offer:
    """Rows of a solver's buffer offered to a term's producer (:class:`Feed`).

    ``thread``: the id of the thread the solver runs in (``threading.get_ident()``);
    ``priority``: the priority of the rows; ``rows``: the views the values go to — for an
    objective ``(A, b)``, ``A = √w J`` (m, nv) and ``b = √w ẋ`` (m,); for joint bounds
    ``(LU, lower, upper)``, ``LU`` (2, nv) the block ``[lower; upper]`` and its two rows;
    for a padded constraint ``(C, lower, upper)``, the m rows the slot filled last (``C``
    (m, nv)): the producer writes ``C`` and ``lower`` there only for a term of m rows,
    and its term's ``C``, ``lower`` and ``upper`` are those views (the padding rows stay
    the slot's);
    ``held``: the ``(J, w)`` whose ``√w J`` the objective rows already hold (a constant J),
    or None; ``resize``: for a padded constraint, ``resize(k)`` gives (and makes the
    slot's) the offer of its first k rows, k within its capacity, for a producer whose
    row count changed — rows beyond k become padding, rows the slot padded get
    ``upper = +inf`` (the producer writes ``C`` and ``lower``, and ``upper`` where it is
    not +inf) — or None when k does not fit. Compared by identity only.
    """

    __slots__ = ("held", "priority", "resize", "rows", "thread")

    def __init__(self, thread: int, priority: int, rows: tuple[np.ndarray, ...],
                 held: tuple[np.ndarray, float] | None = None,
                 resize: Callable[[int], Offer | None] | None = None) -> None:
        self.thread, self.priority, self.rows, self.held = thread, priority, rows, held
        self.resize = resize


class Feed:
    """A term producer's channel to write the term's rows straight into a solver's buffer.

    The protocol, three steps a cycle:

    1. A solver slot that copied a term's values (:class:`~taskqp.solvers.objective_slot.
       ObjectiveSlot`, the QP plan's joint-limit rows and padded constraint rows) sets
       :attr:`offer` to an :class:`Offer` of its rows.
    2. The producer, in its next ``terms`` call, in the offer's thread, may write its rows
       into the offered views itself — only for a term of the class and use of the one
       the offer was made to, at the offer's priority, and for the weight of the term it
       returns — and set :attr:`written` to that offer; otherwise it sets :attr:`written`
       to None. The term's own arrays hold its values either way (they may be views of
       the buffer: valid until the producer's next cycle).
    3. The slot, filling from the term, finds ``written is`` its own offer and copies
       nothing; otherwise it copies and checks as usual and offers again.

    A slot only ever takes as written what was written into its own buffer, in its own
    thread; a task held by two solvers is fed by copies (each slot finds the other's
    offer written, or none).
    """

    __slots__ = ("offer", "written")

    def __init__(self) -> None:
        self.offer: Offer | None = None
        self.written: Offer | None = None


@dataclass(slots=True)
class Objective:
    """A least-squares term ``weight · ‖J q̇ − ẋ‖²``.

    ``role`` is :attr:`Role.TASK` for an ordinary task, :attr:`Role.AVOIDANCE`
    for obstacle avoidance points: rows in consecutive blocks of ``block`` rows,
    one block per point (3 for the point form J_Oi, 1 along the collision
    line). The reference solver applies a separate damped pseudo-inverse to
    each block (Eq. 3.18); the QP treats the stacked rows as one term.
    """

    name: str
    J: np.ndarray  # (m, nv)
    xdot: np.ndarray  # (m,)
    weight: float = 1.0
    priority: int = 0
    role: Role = Role.TASK
    block: int = 0  # rows per avoidance point; 0 = not split
    use: Use = Use.BOTH
    feed: Feed | None = None  # the producer writes its rows into the solver's buffer (Feed)

    @property
    def rows(self) -> int:
        return int(self.xdot.shape[0])


@dataclass(slots=True)
class Constraint:
    """Linear rows ``lower ≤ C q̇ ≤ upper`` on the joint velocity, at ``priority``
    and binding every level below it.

    ``C is None`` means the identity (a box on q̇ itself). ``capacity`` is the
    number of rows the QP reserves (a term whose row count varies between
    cycles, like obstacle avoidance points, pads to it so the QP is not
    rebuilt when the count changes). ``feed``: the producer may write ``C`` and ``lower``
    straight into the solver's rows (:class:`Feed`; the QP plan offers a padded
    constraint's rows). ``keys``: what each row stands for, one distinct int per row
    (an obstacle point's or a link pair's key), or None. Rows with keys let the QP carry
    the rows that bound last cycle over to a cycle whose rows moved (a pair entered and
    the rows behind it shifted), so its active-set shortcut still starts from them
    (:mod:`taskqp.solvers.qp_shortcut`); keys only steer that first guess, never the
    answer, which the shortcut accepts only by the QP's optimality conditions.
    """

    name: str
    C: np.ndarray | None  # (m, nv) or None for the identity
    lower: np.ndarray  # (m,)
    upper: np.ndarray  # (m,)
    priority: int = 0
    sense: Sense = Sense.INEQUALITY
    capacity: int = 0
    use: Use = Use.BOTH
    feed: Feed | None = None  # the producer writes its rows into the solver's buffer (Feed)
    keys: np.ndarray | None = None  # (m,) int, distinct: what each row stands for

    @property
    def rows(self) -> int:
        return int(self.lower.shape[0])


@dataclass(slots=True)
class JointBounds:
    """Bounds on every joint velocity, ``lower ≤ q̇ ≤ upper`` (nv,), always hard.

    ``velocity`` (nv,) are the pure |q̇| limits (rad/s or m/s, inf = none): the
    closed-form law scales q̇ uniformly under them before it clips to
    ``lower``/``upper`` (which also hold the position-derived bounds).
    """

    name: str
    lower: np.ndarray  # (nv,)
    upper: np.ndarray  # (nv,)
    velocity: np.ndarray | None = None  # (nv,)
    priority: int = 0
    feed: Feed | None = None  # the producer writes its bounds into the solver's rows (Feed)

    @property
    def rows(self) -> int:
        return int(self.lower.shape[0])


Term = Objective | Constraint | JointBounds


#: What :class:`SolveResult` builds its ``info`` from on first read: a callable and its
#: arguments, ``(make, arg, ...)`` with ``make(arg, ...)`` → the dict.
InfoSource = tuple[Any, ...]


class SolveResult:
    """What a solver returns each cycle.

    ``status`` is ``"ok"`` (``"ok:saturated"`` when the closed-form law was
    scaled under the joint limits) or ``"fallback:<reason>"`` when a documented
    fallback was taken (relaxed level, safe stop, ...); ``info`` carries solver
    details for the cycle log (iterations, levels, scaling). ``qdot`` is
    always finite.

    A solver may hand ``info_src`` (:data:`InfoSource`) instead of ``info``: the
    dict is then made on the first read of ``info`` (most cycles nobody reads it)
    and is an ordinary dict from then on (kept, writable; assigning ``info``
    replaces it). Equality and ``repr`` are those of a dataclass of
    ``(qdot, status, info)``.
    """

    __slots__ = ("_info", "_info_src", "qdot", "status")

    def __init__(self, qdot: np.ndarray, status: str = "ok",
                 info: dict[str, float | int | str] | None = None,
                 info_src: InfoSource | None = None) -> None:
        self.qdot = qdot
        self.status = status
        self._info = info
        self._info_src = info_src

    @property
    def info(self) -> dict[str, float | int | str] | None:
        src = self._info_src
        if src is not None:
            self._info_src = None
            self._info = src[0](*src[1:])
        return self._info

    @info.setter
    def info(self, value: dict[str, float | int | str] | None) -> None:
        self._info_src = None
        self._info = value

    def __eq__(self, other: object) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        assert isinstance(other, SolveResult)
        return (self.qdot, self.status, self.info) == (other.qdot, other.status, other.info)

    __hash__ = None  # type: ignore[assignment]  # (mutable, as the dataclass was)

    def __repr__(self) -> str:
        return f"SolveResult(qdot={self.qdot!r}, status={self.status!r}, info={self.info!r})"

    def __reduce__(self) -> tuple[type[SolveResult], tuple[Any, ...]]:
        """Pickled and copied with ``info`` made (its source holds the solver's back-end)."""
        return (SolveResult, (self.qdot, self.status, self.info))
