"""Objective rows in a stacked buffer, shared by both solvers.

An :class:`ObjectiveSlot` holds the rows ``[start, stop)`` of a buffer
``[A | b]`` (``A = √w J``, ``b = √w ẋ``, Eq. 3.14) that one
:class:`~taskqp.terms.Objective` fills each cycle: the QP plan's ``Jx``
(:mod:`taskqp.solvers.qp_plan`) and the reference solver's ``[J_G | ẋ_G]``
(:mod:`taskqp.solvers.reference`). :meth:`ObjectiveSlot.fill` answers False
when a cycle's term no longer fits (another class, priority, shape, or the
``Use`` this solver ignores): the caller then lays its buffer out again. A
constant Jacobian (read only and owning its data, as the posture task's
identity) is copied once.

Built with ``feed=True`` (the QP plan's slots, the reference solver's goal slots), a
slot offers its rows to a term that carries a :class:`~taskqp.terms.Feed`: after it
copied the term's values it sets
``feed.offer`` to an :class:`~taskqp.terms.Offer` of its views ``(A, b)`` of
``[√w J | √w ẋ]`` (``held``: the ``(J, w)`` whose ``√w J`` its rows hold, a constant J),
and a later term whose producer wrote its rows there (``feed.written`` is that offer) is
taken as it is, with nothing copied.
"""

from __future__ import annotations

import math
from threading import get_ident
from typing import Any

import numpy as np

from taskqp.terms import Objective, Offer, Term, Use
from taskqp.validation import as_float

__all__ = ["NO_OFFER", "ObjectiveSlot", "is_constant", "sqrt_weight"]


#: a slot's offer before its first (never a feed's ``written``); the QP plan's slots share it
NO_OFFER = Offer(0, -1, ())


def sqrt_weight(name: str, w: Any) -> float:
    """√w of an objective weight: NaN and inf pass (the solvers' safe stop); a negative or
    non-numeric weight is an :class:`~taskqp.errors.InputError` naming the term."""
    if isinstance(w, float) and not w < 0.0:
        return math.sqrt(w)
    return math.sqrt(as_float(f"{name}: weight", w, minimum=0.0))


def _nan_for_negative(name: str, w: Any) -> float:
    """√w, NaN for a negative weight (the reference solver's safe stop)."""
    w = w if isinstance(w, float) else as_float(f"{name}: weight", w)
    return math.sqrt(w) if w >= 0.0 else math.nan


def is_constant(J: np.ndarray) -> bool:
    """Whether nothing can change ``J`` in place: read-only and owning its data."""
    return J.base is None and not J.flags.writeable


class ObjectiveSlot:
    """Objective rows ``[start, stop)`` of ``Jx``: views ``J`` (m, nv) and ``x`` (m,).

    ``ignored``: the :class:`~taskqp.terms.Use` of terms this buffer's solver does not
    take (they never fit). ``negative_weight``: ``"raise"`` (InputError) or ``"nan"``
    (the rows become NaN, so the solver's non-finite check stops safely).
    """

    __slots__ = ("J", "J_shape", "constant", "copied", "expect", "feeds", "ignored", "index",
                 "kind", "offer", "priority", "start", "stop", "weight_root", "x", "x_shape")

    def __init__(self, t: Objective, start: int, Jx: np.ndarray, *,
                 ignored: Use = Use.REFERENCE, negative_weight: str = "raise",
                 feed: bool = False) -> None:
        m, n = t.J.shape
        self.kind = type(t)
        self.priority = t.priority
        self.ignored = ignored
        self.weight_root = sqrt_weight if negative_weight == "raise" else _nan_for_negative
        self.start, self.stop = start, start + m
        self.J_shape, self.x_shape = (m, n), (m,)
        self.J, self.x = Jx[start : start + m, :n], Jx[start : start + m, n]
        #: (J, w) whose √w J the slot holds, when J is a constant (read-only, owns its data:
        #: nothing can change it in place), so an unchanged J is not copied again
        self.copied: tuple[np.ndarray, float] | None = None
        self.constant = is_constant(t.J)  # the task hands over a constant J (else: copy always)
        self.feeds = feed  # offer the rows to a term's Feed (module docstring)
        #: the offer a term's producer last saw (never a feed's ``written`` before one is made)
        self.offer = NO_OFFER
        #: a list the slot keeps its offer in, at ``index`` (the QP plan's, Plan.fill)
        self.expect: list[Offer] | None = None
        self.index = -1

    def fill(self, t: Term) -> bool:
        """Copy ``√w J``, ``√w ẋ`` (nothing when the term's producer wrote them into this
        slot's offer, module docstring); False when ``t`` does not fit the slot."""
        if type(t) is not self.kind or t.priority != self.priority or t.use is self.ignored:
            return False
        feed = t.feed
        if feed is not None and feed.written is self.offer:
            return True
        Jt, xt = t.J, t.xdot
        if Jt.shape != self.J_shape or xt.shape != self.x_shape:
            return False
        w = t.weight
        copied = self.copied
        same_J = copied is not None and copied[0] is Jt and copied[1] == w
        if w == 1.0:
            if not same_J:
                self.J[...] = Jt
                if self.constant:
                    self.copied = (Jt, w) if is_constant(Jt) else None
            self.x[...] = xt
        else:
            sw = math.sqrt(w) if w.__class__ is float and w > 0.0 else self.weight_root(t.name, w)
            if not same_J:
                np.multiply(Jt, sw, out=self.J)
                if self.constant:
                    self.copied = (Jt, w) if is_constant(Jt) else None
            np.multiply(xt, sw, out=self.x)
        if feed is not None and self.feeds:
            offer = self.offer
            tid = get_ident()
            if offer.thread != tid or offer.held is not self.copied:
                offer = self.offer = Offer(tid, self.priority, (self.J, self.x), self.copied)
                if self.expect is not None:
                    self.expect[self.index] = offer
            feed.offer = offer
        return True

    def accept(self, t: Term) -> tuple[np.ndarray, np.ndarray, float, int, int] | None:
        """:meth:`fill` for a caller that writes the rows itself (the reference solver's
        compiled kernel): its checks and bookkeeping, and ``(J, ẋ, √w, start, copy_J)``, the
        rows ``[start, stop)`` to be set to ``[√w J | √w ẋ]`` (``J`` only when ``copy_J`` is
        1), the values :meth:`fill` writes (``w = 1``: √w = 1.0, an exact product). A
        constant J (read-only) is copied here when it changes, as :meth:`fill` copies it
        (then ``J`` is the slot's own view, copy_J 0). None when ``t`` does not fit, and for
        a term with a :class:`~taskqp.terms.Feed` when the slot offers its rows
        (``feed=True``): :meth:`fill` takes that one (it offers)."""
        if type(t) is not self.kind or t.priority != self.priority or t.use is self.ignored:
            return None
        Jt, xt = t.J, t.xdot
        if (Jt.shape != self.J_shape or xt.shape != self.x_shape
                or (self.feeds and t.feed is not None)):
            return None
        w = t.weight
        if w == 1.0:
            sw = 1.0
        else:
            sw = math.sqrt(w) if w.__class__ is float and w > 0.0 else self.weight_root(t.name, w)
        if not self.constant:
            return Jt, xt, sw, self.start, 1
        copied = self.copied
        if copied is None or copied[0] is not Jt or copied[1] != w:
            if w == 1.0:
                self.J[...] = Jt
            else:
                np.multiply(Jt, sw, out=self.J)
            self.copied = (Jt, w) if is_constant(Jt) else None
        return self.J, xt, sw, self.start, 0

    def finite(self) -> bool:
        return bool(np.isfinite(self.J).all() and np.isfinite(self.x).all())
