"""The common stack's replayed cycle in one compiled call (numba, optional), in either mode.

On the common stack of the closed form — at most one 6-D :class:`~taskqp.tasks.pose.
PoseTask`, one :class:`~taskqp.tasks.posture.PostureTask` and one
:class:`~taskqp.limits.joint_limits.JointLimits` — a replayed cycle
(:mod:`taskqp.replay`) is three compiled passes and the solver's arena call, each its own
call from Python. :func:`_cycle` makes them one call: the pose task's pass
(:func:`taskqp.tasks.pose_kernels._pass`) into its rows of the arena's buffer, the
posture's rows (e = q_target − q, ẋ = gain e + ẋ_ff, √w ẋ: numpy's operations in numpy's
order), the joint limits' bounds (:func:`taskqp.limits.joint_limit_kernels._bounds`)
into the arena's bound rows, then Eq. 3.18 from the arena
(:func:`taskqp.solvers.reference_kernels._from_arena`). The same functions inlined, no
fastmath: the same floats as the separate calls.

The arena's layout is :mod:`taskqp.solvers.reference_kernels`' (:data:`~taskqp.solvers.
reference_kernels.HEAD`, the bounds' rows, 1/v, then the buffer Bᵀ of (n + 1) × (m + n));
a task's rows are columns of Bᵀ, given by their first column (−1: no such task).

In QP mode :func:`_qp_cycle` makes the same writes into the one-level plan's arena
(:mod:`taskqp.solvers.qp_kernels`, "Arena": a task's rows are rows of ``[A | b]``, given
by their first row; the joint limits' bounds are columns of ``lu``), then the one-level
path's shortcuts (:func:`taskqp.solvers.qp_kernels.single_shortcut`, inlined).
"""

from __future__ import annotations

from typing import Any

from taskqp.compiled import OPTIONS, build, built, inline_helpers
from taskqp.limits import joint_limit_kernels
from taskqp.limits.joint_limit_kernels import _bounds
from taskqp.solvers import qp_kernels, reference_kernels
from taskqp.solvers.reference_kernels import HEAD
from taskqp.tasks import pose_kernels
from taskqp.tasks.pose_kernels import _pass

__all__ = ["Kernels", "QPCycleKernels", "kernels", "qp_cycle_kernels"]

_from_arena = reference_kernels._from_arena  # (made the jitted helper by its kernels)


def _posture(q: Any, tq: Any, ff: Any, gain: float, root: Any, e: Any, xdot: Any,
             b: Any) -> None:  # pragma: no cover - compiled
    """The posture's fed rows (``PostureTask.terms``, numpy's operations in numpy's
    order): e = q_target − q into ``e``, ẋ = gain e + ẋ_ff (``ff`` empty: none) into
    ``xdot`` (empty: ẋ is e), √w ẋ into ``b``."""
    scaled = gain != 1.0
    fed = ff.shape[0] != 0
    keep = xdot.shape[0] != 0
    for i in range(q.shape[0]):
        d = tq[i] - q[i]
        e[i] = d
        if scaled:
            d = d * gain
        if fed:
            d = d + ff[i]
        if keep:
            xdot[i] = d
        b[i] = d * root[i]


def _cycle(W: Any, cols: Any, q: Any, xq: Any, J: Any, pd: Any, par: Any, tq: Any, ff: Any,
           gain: float, root: Any, packed: Any, klim: float, out: Any, e: Any, xdot: Any,
           qd: Any) -> tuple[int, float]:  # pragma: no cover - compiled
    """The fed writes of the tasks of ``cols`` (first columns in Bᵀ of the pose's and the
    posture's rows, 1 or −1 for the joint limits' bounds) and the arena's answer into
    ``qd``: (code, scale) of :func:`~taskqp.solvers.reference_kernels._eq318`.

    The pose: frame pose ``xq``, Jacobian ``J``, goal ``pd``, constants ``par``, e and the
    pose into ``out`` (13). The posture: target ``tq``, ``gain``, feed-forward ``ff`` (or
    none), √w in every row ``root``; e into ``e``, ẋ into ``xdot`` (none: ẋ is e). The
    joint limits: constants ``packed`` (4, m), k = gain/dt ``klim``."""
    n = q.shape[0]
    rows = int(W[1]) + n
    start = HEAD + 3 * n
    Bt = W[start : start + (n + 1) * rows].reshape((n + 1, rows))
    s = cols[0]
    if s >= 0:
        _pass(xq, pd, par, J, Bt[:n, s : s + 6].T, Bt[n, s : s + 6], out)
    s = cols[1]
    if s >= 0:
        _posture(q, tq, ff, gain, root, e, xdot, Bt[n, s : s + n])
    if cols[2] >= 0:
        _bounds(packed, q, klim, W[HEAD : HEAD + 2 * n].reshape((2, n)))
    none = W[0:0]
    return _from_arena(W, none.reshape((0, n)), none, none, qd)


_single_shortcut = qp_kernels.single_shortcut  # (made a jitted helper by Kernels)


def _qp_cycle(f: Any, iw: Any, rows: Any, q: Any, xq: Any, J: Any, pd: Any, par: Any,
              tq: Any, ff: Any, gain: float, root: Any, packed: Any, klim: float, out: Any,
              e: Any, xdot: Any) -> tuple[int, int]:  # pragma: no cover - compiled
    """:func:`_cycle`'s writes into a one-level QP plan's arena ``f`` (int arena ``iw``
    of :func:`~taskqp.solvers.qp_kernels.single_shortcut`): the pose's rows of ``[A | b]``
    from row ``rows[0]``, the posture's √w ẋ from row ``rows[1]`` (its √w I held there),
    the joint limits' bounds into columns ``rows[2]`` on of ``lu`` (−1: no such task);
    then the one-level path's shortcuts: (route, k) of ``single_shortcut``."""
    n = q.shape[0]
    mo, m = iw[1], iw[2]
    Abd = f[1:1 + mo * (n + 1)].reshape((mo, n + 1))
    r = rows[0]
    if r >= 0:
        _pass(xq, pd, par, J, Abd[r:r + 6, :n], Abd[r:r + 6, n], out)
    r = rows[1]
    if r >= 0:
        _posture(q, tq, ff, gain, root, e, xdot, Abd[r:r + n, n])
    c = rows[2]
    if c >= 0:
        o = 1 + mo * (n + 1) + (n + 1) * (n + 1) + m * n
        lu = f[o:o + 2 * m].reshape((2, m))
        _bounds(packed, q, klim, lu[:, c:c + n])
    return _single_shortcut(f, iw)


def _prepared(numba: Any) -> tuple[Any, Any, Any, Any, Any]:
    """The shared helpers jitted (inlined into the kernels), and the types of their
    signatures: (numba.types, float64, C arrays of 1 and 2 dimensions, int64 C array).

    Every array is C-contiguous and writable, as set_target, the constructors and the
    controller's check make them: one signature that each call matches exactly (a layout
    it does not name would cost a conversion search a call, ~3 µs); another array raises
    numba's TypeError, and the items' own replays take over."""
    inline_helpers(numba, globals(), ("_pass", "_bounds", "_posture"))
    nt = numba.types
    f8 = nt.float64
    return nt, f8, nt.Array(f8, 1, "C"), nt.Array(f8, 2, "C"), nt.Array(nt.int64, 1, "C")


class Kernels:
    """``cycle(...)`` (:func:`_cycle`) for C-contiguous writable arrays (pinocchio's
    Jacobian and frame pose included)."""

    def __init__(self, numba: Any) -> None:
        # the kernels whose helpers _cycle inlines, made first (their helpers jitted)
        if (pose_kernels.kernels() is None or joint_limit_kernels.kernels() is None
                or reference_kernels.kernels() is None):
            raise RuntimeError("the pose, joint-limit or reference kernels are unavailable")
        globals()["_from_arena"] = reference_kernels._from_arena
        nt, f8, c1, c2, i1 = _prepared(numba)
        sig = nt.Tuple((nt.int64, f8))(c1, i1, c1, c1, c2, c1, c1, c1, c1, f8, c1, c2, f8,
                                       c1, c1, c1, c1)
        self.cycle = numba.njit([sig], **OPTIONS)(_cycle)


class QPCycleKernels:
    """``qp_cycle(...)`` (:func:`_qp_cycle`), the same arrays as :class:`Kernels`'."""

    def __init__(self, numba: Any) -> None:
        kern = qp_kernels.kernels()
        if (pose_kernels.kernels() is None or joint_limit_kernels.kernels() is None
                or kern is None):
            raise RuntimeError("the pose, joint-limit or QP kernels are unavailable")
        # the QP kernels' own compiled function, called, not inlined (inlining its helpers
        # made this kernel's first compile take ~40 s, against ~6 s)
        globals()["_single_shortcut"] = kern.single_shortcut
        nt, f8, c1, c2, i1 = _prepared(numba)
        sig = nt.Tuple((nt.int64, nt.int64))(c1, i1, i1, c1, c1, c2, c1, c1, c1, c1, f8, c1,
                                             c2, f8, c1, c1, c1)
        self.qp_cycle = numba.njit([sig], **OPTIONS)(_qp_cycle)


def kernels() -> Kernels | None:
    """The compiled cycle, or None (:func:`taskqp.compiled.build`)."""
    return build("replayed cycle", Kernels)


def qp_cycle_kernels(make: bool = True) -> QPCycleKernels | None:
    """The compiled QP cycle, or None (:func:`taskqp.compiled.build`); ``make=False``:
    only if this process has made it already (a cycle never compiles)."""
    return build("replayed QP cycle", QPCycleKernels) if make else built("replayed QP cycle")

