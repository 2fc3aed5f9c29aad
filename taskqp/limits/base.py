"""The limit contract: a pure constraint on q̇, no objective of its own.

A limit turns the state into :class:`~taskqp.terms.JointBounds` or
:class:`~taskqp.terms.Constraint` terms each cycle. Limits are hard in QP mode
at their ``priority`` (joint bounds bind every level); the closed-form law
honours joint bounds by scaling and clipping q̇ after Eq. 3.18 and raises for
a general inequality it cannot honour.
"""

from __future__ import annotations

from taskqp.stack import StackItem

__all__ = ["Limit"]


class Limit(StackItem):
    """Base class of limits (joint limits, and other pure constraints)."""
