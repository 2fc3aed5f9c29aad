r"""The assembly plan of the QP mode: where each term's rows go, and the levels.

:func:`build_plan` validates one cycle's terms and lays their rows out in
stacked, preallocated buffers; every later cycle :meth:`Plan.fill` copies the
new values into them. The plan is rebuilt only when the structure of the
terms changes.

Layout
------
* ``Jxd`` holds the objective rows ``[A | b]``, level by level, each objective
  scaled by the square root of its weight (``A = √w J``, ``b = √w ẋ``), and
  below each level's rows ``nv`` damping rows ``[√d I | 0]``: one product of a
  level's block with itself gives ``AᵀA + dI``, ``Aᵀb`` and ``bᵀb`` at once
  (:class:`Level`).
* ``C``, ``l``, ``u`` hold the constraint rows: joint limits
  (:class:`~taskqp.terms.JointBounds`, which apply at every level) first, then
  the constraints by level (``l`` and ``u`` are the two rows of one (2, m)
  buffer ``lu``, so a joint-limit term's bounds are one (2, nv) block). Identity
  rows (``C is None``) are written as ``I`` once, at plan time.
* Objective, joint-limit and padded-constraint slots offer their rows to a term that
  carries a :class:`~taskqp.terms.Feed`, so its task writes them there itself and the
  fill copies nothing (:class:`ObjectiveSlot`, :class:`IdentitySlot`, :class:`RowsSlot`).
* A level with hard constraints but no objective is merged into the next
  level that has an objective (its constraints join that level's new rows);
  trailing constraint-only levels form a last level whose objective is the
  damping only (:class:`Level`).
* A constraint whose row count varies (obstacle avoidance points) is padded
  to its ``capacity`` with zero rows bounded by ±``BIG``, so a changing
  number of active points changes no size. A term that outgrows its capacity
  grows the reservation once (sticky, kept by the solver), then stays.
* A padded constraint may say what its rows stand for (:attr:`~taskqp.terms.Constraint.keys`,
  one int per row): :class:`RowKeys` holds the keys of every padded slot's last fill as one
  token, so a solver's kept active-set guess can tell whether its row indices still mean
  the same rows, and move them where their keys went when they do not
  (:mod:`taskqp.solvers.qp_cascade`).
* Each term has a typed slot (:class:`ObjectiveSlot`, :class:`RowsSlot`,
  :class:`IdentitySlot`, :class:`SkipSlot`) created at plan time, holding
  the views into the buffers its rows go to: a cycle's fill allocates nothing.

Does a cycle fit the plan?
--------------------------
:meth:`Plan.fill` answers it explicitly, term by term (:meth:`ObjectiveSlot.fill`
and the others): the same number of terms, and for each the same class,
priority and use (a term marked :attr:`~taskqp.terms.Use.REFERENCE` is
skipped), the same shapes (``J`` (m, nv) and ``xdot`` (m,) of an objective;
``lower``/``upper`` of a box or of joint limits), the same form of ``C``
(identity or a matrix), and for a padded constraint a row count within its
capacity. A term that does not fit makes ``fill`` return False and the solver
builds a new plan, which validates every term (:class:`~taskqp.errors.InputError`
naming the term and the field). Nothing is decided by catching exceptions:
values the plan cannot take (a negative weight) raise
:class:`~taskqp.errors.InputError` from the fill itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from itertools import repeat
from threading import get_ident
from typing import Any, cast

import numpy as np

from taskqp.compiled import numba_module
from taskqp.errors import InputError
from taskqp.solvers.objective_slot import NO_OFFER, ObjectiveSlot
from taskqp.solvers.qp_backends import BIG
from taskqp.solvers.qp_kernels import arena_size, arena_views
from taskqp.terms import Constraint, JointBounds, Objective, Offer, Term, Use
from taskqp.validation import as_float

__all__ = [
    "IdentitySlot",
    "Level",
    "ObjectiveSlot",
    "Plan",
    "RowKeys",
    "RowsSlot",
    "SkipSlot",
    "Slot",
    "build_plan",
]


class Level:
    """Row ranges of one level of the cascade inside the plan buffers, and the level's
    views of them (bound by :meth:`Plan.bind_levels`).

    ``Abd = [A b; √d I 0]`` is the level's block of the plan's ``Jxd``: its objective
    rows ``[o0, o1)`` and, below them, ``nv`` damping rows (written once per damping
    by :meth:`Plan.write_damping`). ``M`` is the buffer of ``Abdᵀ Abd = [[AᵀA + dI,
    Aᵀb], [bᵀA, bᵀb]]`` with its views ``K`` (= AᵀA + dI) and ``c`` (= Aᵀb); ``C``,
    ``l``, ``u`` are the rows ``[0, m1)`` of every hard row the level sees. :meth:`lift`
    gives the buffer of the map ``P = [Z −q̇*; 0 1]`` of a level below the locks
    (:mod:`taskqp.solvers.qp_cascade`).
    """

    __slots__ = ("A", "Abd", "AbdT", "C", "Cs", "K", "M", "c", "l", "lifts", "m1", "n0",
                 "names", "o0", "o1", "priority", "u")

    def __init__(self, o0: int, o1: int, n0: int, m1: int, priority: int, names: list[str]) -> None:
        self.o0, self.o1 = o0, o1  # objective rows [o0, o1) of Jxd (the damping rows follow)
        self.n0, self.m1 = n0, m1  # new constraint rows [n0, m1); all rows [0, m1)
        self.priority = priority
        self.names = names  # names of the constraints introduced here
        #: P buffers by the freedom n_z of the level: (P, its Z block, its −q̇* column)
        self.lifts: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def bind(self, plan: Plan) -> None:
        """Views of the plan's buffers (once, at plan time)."""
        n = plan.nv
        self.Abd = plan.Jxd[self.o0 : self.o1 + n]
        self.AbdT = self.Abd.T
        self.A = self.Abd[: self.o1 - self.o0, :n]
        # (the first level's M is the plan's, in its arena: the compiled kernel writes it)
        self.M = plan.M if self.o0 == 0 else np.empty((n + 1, n + 1))
        self.K, self.c = self.M[:n, :n], self.M[:n, n]
        self.C, self.l, self.u = plan.C[: self.m1], plan.l[: self.m1], plan.u[: self.m1]
        #: C for the shortcuts: None when the rows are exactly one identity block
        self.Cs: np.ndarray | None = self.C
        if (self.m1 == n and len(set(plan.row_owner[:n].tolist())) == 1
                and isinstance(plan.slots[int(plan.row_owner[0])], IdentitySlot)):
            self.Cs = None

    def lift(self, nz: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(P, P[:n, :n_z], P[:n, n_z])`` of shape (n + 1, n_z + 1), last row ``[0 … 0 1]``."""
        found = self.lifts.get(nz)
        if found is None:
            n = self.M.shape[0] - 1
            P = np.zeros((n + 1, nz + 1))
            P[n, nz] = 1.0
            found = self.lifts[nz] = (P, P[:n, :nz], P[:n, nz])
        return found


# ------------------------------------------------------------------ slots
_REFERENCE = Use.REFERENCE  # one global lookup per term in the fill


class _RowsBase:
    """Constraint rows ``[start, stop)`` of ``C``, ``l``, ``u`` (views)."""

    __slots__ = ("C", "lower", "priority", "start", "stop", "upper")

    def __init__(self, priority: int, start: int, rows: int, plan: Plan) -> None:
        self.priority = priority
        self.start, self.stop = start, start + rows
        self.lower, self.upper = plan.l[start : start + rows], plan.u[start : start + rows]
        self.C = plan.C[start : start + rows]

    def finite(self) -> bool:
        """Finite rows and bounds that are not NaN (±inf bounds are open sides)."""
        return bool(
            np.isfinite(self.C).all()
            and not np.isnan(self.lower).any()
            and not np.isnan(self.upper).any()
        )


class RowKeys:
    """What the rows of a plan's padded constraints stand for (their terms'
    :attr:`~taskqp.terms.Constraint.keys`): ``token`` is the tuple of each
    :class:`RowsSlot`'s keys of its last fill (None for rows without keys), made anew only
    when one of them changes (by identity: a task hands on the same read-only keys while
    its rows are the same pairs), so one identity test of a kept token says whether the
    row indices still mean what they meant then."""

    __slots__ = ("slots", "token")

    def __init__(self) -> None:
        self.slots: list[RowsSlot] = []
        self.token: tuple[np.ndarray | None, ...] = ()

    def changed(self) -> None:
        """A slot's keys changed: a new token."""
        slots = self.slots
        self.token = (slots[0].keys,) if len(slots) == 1 else tuple(s.keys for s in slots)

    def moves(self, token: tuple[np.ndarray | None, ...]
              ) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Each padded slot whose rows had keys in ``token`` (an older token of this plan)
        and have keys now, other ones: ``(start, rows filled now, old keys, new keys)``."""
        out = []
        for slot, old in zip(self.slots, token, strict=False):
            new = slot.keys
            if old is not None and new is not None and new is not old:
                out.append((slot.start, slot.last, old, new))
        return out


class RowsSlot(_RowsBase):
    """A :class:`~taskqp.terms.Constraint` with a matrix ``C``, padded to its capacity.

    It offers its rows to the term's :class:`~taskqp.terms.Feed`: an
    :class:`~taskqp.terms.Offer` of ``(C, lower, upper)``, the m rows it filled last (a
    new offer whenever m changes; the padding below them stays the slot's). A producer
    that wrote ``C`` and ``lower`` of a term of those m rows there sets ``written`` to the
    offer and hands the offered views themselves as the term's ``C``, ``lower`` and
    ``upper``; the fill then copies nothing. ``keys``: the term's
    :attr:`~taskqp.terms.Constraint.keys` of the last fill (the plan's :class:`RowKeys`
    told when they change)."""

    __slots__ = ("capacity", "expect", "fed_last", "feeds", "ids", "index", "keys", "kind",
                 "last", "nv", "offer", "vacated")

    def __init__(self, t: Constraint, start: int, capacity: int, plan: Plan) -> None:
        super().__init__(t.priority, start, capacity, plan)
        self.kind = type(t)
        self.capacity = capacity
        self.nv = plan.nv
        self.last = -1  # rows filled last cycle
        self.vacated = plan.vacated  # the plan's list of rows turned into padding
        self.keys: np.ndarray | None = None
        self.ids = plan.row_keys
        self.ids.slots.append(self)
        self.feeds = True
        self.offer = NO_OFFER
        #: the last fill found the producer's rows in the offer and copied nothing
        self.fed_last = False
        #: the plan's list of offers, at index (fill): this slot's offer, None without one
        self.expect: list[Offer | None] | None = None
        self.index = -1

    def fill(self, t: Term) -> bool:
        """Copy ``C``, ``lower``, ``upper`` and pad (nothing when the term's producer wrote
        its rows into this slot's offer); False when ``t`` does not fit."""
        if type(t) is not self.kind or t.priority != self.priority or t.use is _REFERENCE:
            return False
        keys = t.keys
        if keys is not self.keys:  # (new keys: of the kind build_plan checks, else a new plan,
            # whose check names what is wrong)
            if keys is not None and not (
                    keys.__class__ is np.ndarray and keys.ndim == 1 and keys.dtype.kind in "iu"
                    and t.lower.__class__ is np.ndarray and keys.shape == t.lower.shape):
                return False
            self.keys = keys
            self.ids.changed()
        Ct, lt, ut = t.C, t.lower, t.upper
        feed = t.feed
        if feed is not None and feed.written is self.offer:
            rows = self.offer.rows  # the producer's term holds the offered views themselves
            if Ct is rows[0] and lt is rows[1] and ut is rows[2]:
                self.fed_last = True
                return True
        self.fed_last = False
        if Ct is None:
            return False
        shape = lt.shape
        if len(shape) != 1 or ut.shape != shape:
            return False
        m = shape[0]
        if m > self.capacity or Ct.shape != (m, self.nv):
            return False
        if m == self.capacity:
            self.lower[...] = lt
            self.upper[...] = ut
            self.C[...] = Ct
        else:  # fewer rows than reserved: pad with zero rows, ±BIG bounds
            self.lower[:m] = lt
            self.upper[:m] = ut
            self.C[:m] = Ct
            if m != self.last:
                self._pad(m)
        self.last = m
        offer = self.offer
        if feed is not None:  # offered: the m rows just filled (their padding is the slot's)
            tid = get_ident()
            if offer.thread != tid or offer.rows[1].shape[0] != m:
                offer = self.offer = self._offer(tid, m)
            feed.offer = offer
            want: Offer | None = offer
        else:  # (rows filled without a feed: no offer stands, and none is expected)
            self.offer = NO_OFFER
            want = None
        expect = self.expect
        if expect is not None and expect[self.index] is not want:
            expect[self.index] = want
        return True

    def _offer(self, tid: int, m: int) -> Offer:
        """An offer of the first m rows (:class:`~taskqp.terms.Offer`), resizable."""
        return Offer(tid, self.priority, (self.C[:m], self.lower[:m], self.upper[:m]),
                     resize=self._resize)

    def _resize(self, k: int) -> Offer | None:
        """``Offer.resize``: the offer of the first k rows, made this slot's; rows beyond k
        padding, rows ``last..k`` open above (``upper = +inf``). None when k is not a row
        count within the capacity or no rows were filled yet."""
        last = self.last
        if isinstance(k, bool) or not isinstance(k, int | np.integer) \
                or not 0 <= k <= self.capacity or last < 0:
            return None
        k = int(k)
        if k == last:
            return self.offer
        if k > last:
            self.upper[last:k] = np.inf
        else:
            self._pad(k)
        self.last = k
        offer = self.offer = self._offer(self.offer.thread, k)
        expect = self.expect
        if expect is not None:
            expect[self.index] = offer
        return offer

    def _pad(self, m: int) -> None:
        """Rows ``m..capacity`` become padding (the solver clears their multipliers)."""
        if m < self.last:
            self.vacated.extend(range(self.start + m, self.start + self.last))
        self.lower[m:] = -BIG
        self.upper[m:] = BIG
        self.C[m:] = 0.0


class IdentitySlot(_RowsBase):
    """Identity rows ``lower ≤ q̇ ≤ upper``: :class:`~taskqp.terms.JointBounds` (binding
    every level, and clipped to) or a :class:`~taskqp.terms.Constraint` with ``C is None``
    (at its level).

    A JointBounds slot offers its rows to the term's :class:`~taskqp.terms.Feed`: an
    :class:`~taskqp.terms.Offer` of ``(LU, lower, upper)``, ``LU`` (2, nv) the block
    ``[lower; upper]`` of the plan's ``lu``: contiguous when the joint limits are the plan's
    only rows, strided beside other rows (offered then only with the compiled kernels on)."""

    __slots__ = ("LU", "expect", "feeds", "index", "kind", "offer", "shape")

    def __init__(self, t: Constraint | JointBounds, start: int, plan: Plan) -> None:
        super().__init__(t.priority, start, plan.nv, plan)
        self.kind = type(t)
        self.shape = (plan.nv,)
        self.C[...] = np.eye(plan.nv)
        self.LU = plan.lu[:, start : start + plan.nv]
        # offered as one contiguous block (the joint limits the plan's only rows), and as the
        # strided block of a longer plan when the compiled kernels are on: JointLimits' kernel
        # writes a strided block as fast as a contiguous one, where numpy's three ufuncs on
        # it cost more than the two copies they save
        self.feeds = issubclass(self.kind, JointBounds) and t.feed is not None and (
            bool(self.LU.flags.c_contiguous) or numba_module() is not None)
        self.offer = NO_OFFER
        self.expect: list[Offer] | None = None  # the plan's list of offers, at index (fill)
        self.index = -1

    @property
    def joint_limits(self) -> bool:
        return issubclass(self.kind, JointBounds)

    def fill(self, t: Term) -> bool:
        """Copy ``lower``, ``upper`` (nothing when the term's producer wrote them into this
        slot's offer); False when ``t`` does not fit."""
        if type(t) is not self.kind or t.priority != self.priority:
            return False
        if isinstance(t, Constraint):
            if t.C is not None or t.use is _REFERENCE:
                return False
            feed = None
        else:
            feed = t.feed if self.feeds else None
            if feed is not None and feed.written is self.offer:
                return True
        lt, ut = t.lower, t.upper
        if lt.shape != self.shape or ut.shape != self.shape:
            return False
        self.lower[...] = lt
        self.upper[...] = ut
        if feed is not None:
            tid = get_ident()
            if self.offer.thread != tid:
                self.offer = Offer(tid, self.priority, (self.LU, self.lower, self.upper))
                if self.expect is not None:
                    self.expect[self.index] = self.offer
            feed.offer = self.offer
        return True


class SkipSlot:
    """A term the QP does not honour (``use = Use.REFERENCE``): no rows."""

    __slots__ = ()

    def fill(self, t: Term) -> bool:
        return isinstance(t, Objective | Constraint) and t.use is Use.REFERENCE

    def finite(self) -> bool:
        return True


Slot = ObjectiveSlot | RowsSlot | IdentitySlot | SkipSlot
_SKIP = SkipSlot()
# C-level loops of Plan.fill's first test: each term's feed, then what it says was written
_FEED, _WRITTEN, _NONE = repeat("feed"), repeat("written"), repeat(None)


# ------------------------------------------------------------------- plan
class Plan:
    """Where each term's rows go in the stacked buffers, and the levels (module docstring).

    ``slots[i]`` is term i's slot. ``boxes`` are the (lower, upper) views of the
    joint-limit rows, which q̇ is finally clipped into; ``c_const`` says that
    ``C`` never changes between cycles (identity rows only), ``c_eye`` that it
    is exactly one identity block. ``Jxd`` stacks each level's block ``[A b; √d I 0]``
    (:class:`Level`). The remaining buffers are the one-level path's
    (:meth:`~taskqp.solvers.qp_cascade.Cascade.single`), level 0's: ``JxT = Jxdᵀ``,
    ``M = Jxdᵀ Jxd`` with its views ``AtA`` (= AᵀA + dI), ``neg_g = Aᵀb`` and
    ``M_last``; and ``H``, ``width = u − l`` (also the cascade's). ``Jxd``, ``M``, ``C``
    and ``lu`` are views of one float array ``arena`` (d in its first float, then the
    compiled kernel's answer and work space: :mod:`taskqp.solvers.qp_kernels`).
    """

    __slots__ = (
        "AtA",
        "C",
        "H",
        "JxT",
        "Jxd",
        "M",
        "M_last",
        "arena",
        "boxes",
        "c_const",
        "c_eye",
        "damp",
        "expect",
        "fed",
        "feeds",
        "filled_fed",
        "fills",
        "key0",
        "l",
        "levels",
        "lu",
        "n_terms",
        "names",
        "neg_g",
        "nv",
        "padded",
        "rest",
        "row_keys",
        "row_owner",
        "single",
        "slots",
        "u",
        "vacated",
        "version",
        "width",
    )

    def __init__(self, nv: int, mo: int, mc: int, version: int) -> None:
        # mo: rows of Jxd, every level's objective rows and its nv damping rows
        n = self.nv = nv
        self.version = version
        self.slots: list[Slot] = []
        self.fills: list[Callable[[Term], bool]] = []  # the slots' fill methods, bound once
        self.feeds = False  #: every slot feeds (Feed)
        #: some slot feeds: then ``expect`` holds each feeding slot's offer and None for
        #: the others (fill's first test), ``rest`` the (index, fill) of the others and of
        #: the padded-constraint slots
        self.fed = False
        #: the last fill found every feeding slot's rows written by their producers
        self.filled_fed = False
        self.expect: list[Offer | None] = []
        self.rest: list[tuple[int, Callable[[Term], bool]]] = []
        self.padded: set[int] = set()  # indices of the padded-constraint slots (RowsSlot)
        self.levels: list[Level] = []
        self.names: list[str] = []
        self.n_terms = 0
        self.vacated: list[int] = []  # rows turned into padding this cycle
        self.boxes: list[tuple[np.ndarray, np.ndarray]] = []  # joint-limit bounds
        self.single = False
        self.c_const = True
        self.c_eye = False  # C is exactly one identity block (one JointBounds, nothing else)
        self.row_owner = np.zeros(mc, dtype=int)
        self.row_keys = RowKeys()  # what the padded rows stand for (RowsSlot.keys)
        # per level [A | b] then n rows [√d I | 0] written once per damping, so that one
        # product Abdᵀ Abd gives AᵀA + dI, Aᵀb and bᵀb at once (Level)
        # Jxd, M, C and lu are views of one float arena (qp_kernels: the compiled kernel
        # takes it as one argument), with d in its first float
        self.arena = np.zeros(arena_size(n, mo, mc))
        self.Jxd, M, self.C, self.lu, _ = arena_views(self.arena, n, mo, mc)
        self.JxT = self.Jxd.T
        self.damp = -1.0  # the d the damping rows hold (-1: not written)
        # rows l and u (a joint-limit term's block: IdentitySlot)
        self.lu[0] = -BIG
        self.lu[1] = BIG
        self.l, self.u = self.lu[0], self.lu[1]
        self.M = M  # level 0's Abdᵀ Abd (bind_levels)
        self.AtA = self.M[:n, :n]
        self.neg_g = self.M[:n, n]  # Aᵀb = −g
        self.M_last = self.M[n]
        self.H = np.empty((n, n))
        self.width = np.empty(mc)  # u − l
        self.key0 = (0, n, mc)

    def bind_levels(self, levels: list[Level]) -> None:
        """Take the levels and bind their views; level 0's ``M`` is the plan's."""
        self.levels = levels
        for lev in levels:
            lev.bind(self)
        lev0 = levels[0]
        self.M = lev0.M
        self.AtA, self.neg_g, self.M_last = lev0.K, lev0.c, lev0.M[self.nv]

    def write_damping(self, d: float) -> None:
        """Every level's damping rows ``[√d I | 0]`` (when ``d`` changed)."""
        n, root = self.nv, math.sqrt(d)
        for lev in self.levels:
            np.fill_diagonal(lev.Abd[lev.o1 - lev.o0 :, :n], root)
        self.damp = self.arena[0] = d

    def fill(self, terms: Sequence[Term]) -> bool:
        """Copy this cycle's term values into the buffers; False when they do not fit.

        Objective rows are written scaled by √weight (``A = √w J``, ``b = √w ẋ``).
        After False the buffers are partly written: build a new plan.

        When every term of a feeding slot had its rows written into its slot's offer by
        its producer (:class:`~taskqp.terms.Feed`: the same class, use and priority, the
        rows written for the term's weight) and no other term wrote anywhere, one
        comparison of the offers answers for the fed slots: there is nothing to copy or
        check there, and only the slots that do not feed and the padded-constraint slots
        (:attr:`rest`; fed or copied by turns as the row count changes: their fill returns
        at once when fed) fill. A term written into another term's slot answers False
        (:meth:`_unaliased`).
        """
        if terms.__class__ is not list and not isinstance(terms, Sequence):
            return False  # build_plan says what is wrong
        if self.fed:
            # (every term of a feeding slot has a feed in steady state: getattr finds them;
            # a slot that does not feed expects None, what its term says it wrote)
            written = list(map(getattr, map(getattr, terms, _FEED, _NONE), _WRITTEN, _NONE))
            if written == self.expect or self._rows_copied(written):  # (identities: no
                # Offer.__eq__)
                for i, fill in self.rest:
                    if not fill(terms[i]):
                        return False
                self.filled_fed = True
                return True
            if not self._unaliased(terms):
                return False
        self.filled_fed = False
        if len(terms) != self.n_terms:
            return False
        for t, fill in zip(terms, self.fills, strict=False):  # noqa: SIM110 - lengths checked
            if not fill(t):
                return False
        return True

    def rest_fed(self) -> bool:
        """Whether the last fill of every slot in :attr:`rest` copied nothing: each is a
        padded constraint's slot that found its producer's rows in its offer
        (:attr:`RowsSlot.fed_last`)."""
        slots = self.slots
        return all(isinstance(slot := slots[i], RowsSlot) and slot.fed_last
                   for i, _ in self.rest)

    def _rows_copied(self, written: list[Offer | None]) -> bool:
        """Whether every term wrote what its slot expects but for padded-constraint terms
        that wrote nothing (the rows they bring are copied: their slots, in :attr:`rest`,
        fill either way) — the cycle a damper's row count changes, whose rows do not fit
        the offer of last cycle's count."""
        expect = self.expect
        if len(written) != len(expect):
            return False
        padded = self.padded
        for i, (w, e) in enumerate(zip(written, expect, strict=True)):
            if w is not e and not (w is None and i in padded):
                return False
        return True

    def _unaliased(self, terms: Sequence[Term]) -> bool:
        """False when a term's rows were written into the offer of another term's slot of
        this plan (the terms moved): its arrays are views of rows this fill would write
        over before they are read. A new plan (its own buffers) then copies them intact."""
        expect = self.expect
        n = len(expect)
        for i, t in enumerate(terms):
            if t.__class__ is Objective or t.__class__ is JointBounds \
                    or t.__class__ is Constraint:
                feed = t.feed
                if feed is not None:
                    w = feed.written
                    if w is not None and (i >= n or w is not expect[i]) and w in expect:
                        return False
        return True

    def nonfinite_terms(self) -> str:
        """Names of the terms whose rows hold NaN/inf (NaN bounds), for the fallback."""
        bad = [self.names[i] for i, slot in enumerate(self.slots) if not slot.finite()]
        return ", ".join(bad) or "?"

    def owners(self, rows: np.ndarray) -> str:
        """Names of the terms owning constraint ``rows``, in row order."""
        owners = dict.fromkeys(int(i) for i in self.row_owner[rows])
        return ", ".join(self.names[i] for i in owners)

    def in_boxes(self, rows: np.ndarray) -> np.ndarray:
        """Mask of the constraint ``rows`` that belong to joint limits."""
        mask = np.zeros(rows.shape, dtype=bool)
        for i in np.unique(self.row_owner[rows]):
            slot = self.slots[int(i)]
            if isinstance(slot, IdentitySlot) and slot.joint_limits:
                mask |= self.row_owner[rows] == i
        return mask


# ------------------------------------------------------------- validation
def _priority(t: Term) -> int:
    p = t.priority
    if isinstance(p, bool) or not isinstance(p, int | np.integer) or p < 0:
        raise InputError(f"{t.name}: priority: expected an int >= 0, got {p!r}")
    return int(p)


def _check_array(name: str, value: Any, shape: tuple[int | None, ...]) -> tuple[int, ...]:
    """The shape of ``value``, a real numpy array of ``shape`` (None: any size)."""
    dims = ", ".join("m" if s is None else str(s) for s in shape)
    want = f"({dims},)" if len(shape) == 1 else f"({dims})"
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        raise InputError(f"{name}: expected a real numpy array of shape {want}, got {value!r:.60}")
    got: tuple[int, ...] = value.shape
    if len(got) != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, got, strict=True)
    ):
        raise InputError(f"{name}: expected shape {want}, got {got}")
    return got


def _check_objective(t: Objective, n: int) -> int:
    """Rows of a valid objective."""
    m = _check_array(f"{t.name}: J", t.J, (None, n))[0]
    _check_array(f"{t.name}: xdot", t.xdot, (m,))
    as_float(f"{t.name}: weight", t.weight, minimum=0.0)
    return m


def _check_rows(t: Constraint | JointBounds, n: int) -> int:
    """Rows of a valid constraint or joint-limit term (``lower``'s length)."""
    lower = t.lower
    if not isinstance(lower, np.ndarray) or lower.ndim != 1:
        got = lower.shape if isinstance(lower, np.ndarray) else type(lower).__name__
        raise InputError(f"{t.name}: lower: expected a 1-D array, got {got}")
    m = _check_array(f"{t.name}: lower", lower, (None,))[0]
    _check_array(f"{t.name}: upper", t.upper, (m,))
    C = t.C if isinstance(t, Constraint) else None
    if C is None:
        if m != n:
            raise InputError(
                f"{t.name}: identity bounds (C is None) but lower has {m} rows, expected nv={n}"
            )
    else:
        _check_array(f"{t.name}: C", C, (m, n))
    keys = t.keys if isinstance(t, Constraint) else None
    if keys is not None:
        if not isinstance(keys, np.ndarray) or keys.dtype.kind not in "iu" or keys.ndim != 1:
            raise InputError(f"{t.name}: keys: expected a 1-D integer numpy array or None, "
                             f"got {keys!r:.60}")
        if keys.shape[0] != m:
            raise InputError(f"{t.name}: keys: expected {m} keys (one per row), "
                             f"got {keys.shape[0]}")
    return m


class _Groups:
    """The valid terms to lay out: (term index, rows) by kind and priority."""

    __slots__ = ("cons", "limits", "objs")

    def __init__(self) -> None:
        self.objs: dict[int, list[tuple[int, int]]] = {}  # priority -> [(term index, rows)]
        self.cons: dict[int, list[tuple[int, int]]] = {}
        self.limits: list[tuple[int, int]] = []


def _classify(terms: Sequence[Term], n: int, caps: dict[tuple[int, str], int]) -> _Groups:
    """Validate the terms and group those the QP honours; grows ``caps`` (sticky)."""
    if not isinstance(terms, Sequence):
        raise InputError(
            f"terms: expected a list of Objective/Constraint, got {type(terms).__name__}"
        )
    groups = _Groups()
    for i, t in enumerate(terms):
        if isinstance(t, Objective):
            if t.use is not Use.REFERENCE:
                m = _check_objective(t, n)
                groups.objs.setdefault(_priority(t), []).append((i, m))
        elif isinstance(t, JointBounds):
            groups.limits.append((i, _check_rows(t, n)))
        elif isinstance(t, Constraint):
            if t.use is not Use.REFERENCE:
                m = _check_rows(t, n)
                if t.C is not None:
                    key = (i, t.name)
                    m = caps[key] = max(int(t.capacity or 0), m, caps.get(key, 0))
                groups.cons.setdefault(_priority(t), []).append((i, m))
        else:
            raise InputError(
                f"terms[{i}]: expected an Objective or a Constraint, got {type(t).__name__}"
            )
    return groups


# ----------------------------------------------------------------- layout
class _Layout:
    """Row ranges of the terms (``place[i] = (start, rows)``) and the levels."""

    __slots__ = ("levels", "mc", "mo", "place", "row_owner")

    def __init__(self) -> None:
        self.place: dict[int, tuple[int, int]] = {}
        self.levels: list[Level] = []
        self.row_owner: list[int] = []
        self.mc = self.mo = 0  # constraint rows, objective rows

    def constraint(self, i: int, rows: int) -> None:
        self.place[i] = (self.mc, rows)
        self.row_owner.extend([i] * rows)
        self.mc += rows

    def objective(self, i: int, rows: int) -> None:
        self.place[i] = (self.mo, rows)
        self.mo += rows


def _lay_out(terms: Sequence[Term], groups: _Groups, nv: int) -> _Layout:
    """Joint limits first, then level by level (constraint-only levels merged down); in
    ``Jxd`` each level's objective rows are followed by its ``nv`` damping rows."""
    lay = _Layout()
    for i, rows in groups.limits:
        lay.constraint(i, rows)
    pending_from = lay.mc
    pending_names: list[str] = []
    for p in sorted(set(groups.objs) | set(groups.cons)):
        for i, rows in groups.cons.get(p, []):
            lay.constraint(i, rows)
            pending_names.append(terms[i].name)
        if p in groups.objs:
            o0 = lay.mo
            for i, rows in groups.objs[p]:
                lay.objective(i, rows)
            lay.levels.append(Level(o0, lay.mo, pending_from, lay.mc, p, pending_names))
            lay.mo += nv  # the level's damping rows
            pending_from, pending_names = lay.mc, []
    if pending_names or not lay.levels:
        p = max(groups.cons) if groups.cons else 0
        lay.levels.append(Level(lay.mo, lay.mo, pending_from, lay.mc, p, pending_names))
        lay.mo += nv
    return lay


def _slot(t: Term, place: tuple[int, int] | None, plan: Plan) -> Slot:
    if place is None:
        return _SKIP
    start, rows = place
    if isinstance(t, Objective):
        return ObjectiveSlot(t, start, plan.Jxd, feed=t.feed is not None)  # (a term's producer
        # with no Feed never writes an offer: expecting one would fail Plan.fill's first test)
    if isinstance(t, JointBounds) or t.C is None:
        slot = IdentitySlot(t, start, plan)
        if slot.joint_limits:
            plan.boxes.append((slot.lower, slot.upper))
        return slot
    plan.c_const = False
    return RowsSlot(t, start, rows, plan)


def build_plan(
    terms: Sequence[Term],
    nv: int,
    caps: dict[tuple[int, str], int],
    version: int,
    single_ok: bool,
) -> Plan:
    """Validate the terms and lay out their rows (on a change of structure).

    ``caps`` holds the sticky row reservations of padded constraints (grown
    here); ``single_ok``: the back-end can take the one-level path.
    Raises :class:`~taskqp.errors.InputError` for terms of the wrong type or shape.
    """
    groups = _classify(terms, nv, caps)
    lay = _lay_out(terms, groups, nv)
    plan = Plan(nv, lay.mo, lay.mc, version)
    plan.n_terms = len(terms)
    plan.names = [getattr(t, "name", "?") for t in terms]
    plan.row_owner = np.asarray(lay.row_owner, dtype=int)
    plan.slots = [_slot(t, lay.place.get(i), plan) for i, t in enumerate(terms)]
    plan.bind_levels(lay.levels)
    plan.fills = [slot.fill for slot in plan.slots]
    plan.expect = [NO_OFFER] * len(plan.slots)
    plan.feeds = bool(plan.slots)
    # (the slots write only their own entry, an Offer: the list is theirs as list[Offer])
    offers = cast(list[Offer], plan.expect)
    for i, slot in enumerate(plan.slots):
        if isinstance(slot, RowsSlot):  # fed or copied by turns: always filled (cheap when
            # fed), None expected until it offers
            slot.expect, slot.index = plan.expect, i
            plan.fed = True
            plan.expect[i] = None
            plan.rest.append((i, plan.fills[i]))
            plan.padded.add(i)
        elif isinstance(slot, ObjectiveSlot | IdentitySlot) and slot.feeds:
            slot.expect, slot.index = offers, i
            plan.fed = True
        else:
            plan.feeds = False
            plan.expect[i] = None
            plan.rest.append((i, plan.fills[i]))
    plan.single = len(lay.levels) == 1 and single_ok
    plan.c_eye = plan.c_const and lay.mc == nv
    return plan
