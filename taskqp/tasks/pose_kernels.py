"""The compiled pass of a :class:`~taskqp.tasks.pose.PoseTask` (numba, optional).

:meth:`PoseTask.terms <taskqp.tasks.pose.PoseTask.terms>`' float pass is the definition:
from the frame's pose ``(x, y, z, qx, qy, qz, qw)`` (pinocchio ``SE3ToXYZQUAT``, the
quaternion taken with ``qw ≥ 0``), e = [p_d − p; e_O] with e_O of Eq. 3.9
(:func:`taskqp.laws.quaternion_error_floats`), ẋ = [bound(kv e_p + ṗ_ff, v_max);
bound(kw e_O + ω_ff, w_max)] (Eqs 3.8/3.10, bounds 3.12/3.13 as
:func:`taskqp.laws.bound_floats`), J and ẋ written into the QP plan's rows. Over six
values Python's float work and the two row copies cost more than the arithmetic;
:func:`_pass` is the same float operations in the same order (no fastmath: no
contraction), so its e and ẋ are bit-equal to the float pass's. A position-only task's
pass is :func:`_pass_position` (the first three rows of each).

Constants ``par`` (15,): ``q_d`` (w, x, y, z), kv, kw (1/s), v_max (m/s), w_max (rad/s)
(−1: no bound), a feed-forward flag (1.0 or 0.0) and the feed-forward [ṗ_ff; ω_ff]
(6, m/s and rad/s). ``out`` (13,): e (6) then the frame's pose (x, y, z, w, qx, qy, qz).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from taskqp.compiled import OPTIONS, build, inline_helpers

__all__ = ["Kernels", "kernels", "pack"]


def pack(quaternion: np.ndarray | None, kv: float, kw: float, v_max: float | None,
         w_max: float | None, feedforward: np.ndarray | None) -> np.ndarray:
    """The kernel's constants ``par`` (15,) (module docstring; a position-only task: no
    quaternion (zeros) and a feed-forward of 3 values)."""
    par = np.zeros(15)
    if quaternion is not None:
        par[0:4] = quaternion
    par[4], par[5] = kv, kw
    par[6] = -1.0 if v_max is None else v_max
    par[7] = -1.0 if w_max is None else w_max
    if feedforward is not None:
        par[8] = 1.0
        par[9:9 + feedforward.shape[0]] = feedforward
    return par


def _bound3(a: float, b: float, c: float, top: float
            ) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Eqs 3.12/3.13 on three floats as :func:`taskqp.laws.bound_floats` does them: scaled
    by top / peak when the first largest |·| (Python's max) exceeds ``top``; ``top`` < 0:
    no bound; a NaN never bounds."""
    if top >= 0.0:
        peak = abs(a)
        if abs(b) > peak:
            peak = abs(b)
        if abs(c) > peak:
            peak = abs(c)
        if peak > top:
            s = top / peak
            return a * s, b * s, c * s
    return a, b, c


def _gained(k: float, a: float, b: float, c: float, par: Any, at: int
            ) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Eqs 3.8/3.10's P term on three errors: ``k·a + par[at]`` … with the feed-forward
    (``par[8]`` set; its three values from ``par[at]``), else ``k·a`` … (the float
    pass's operations)."""
    if par[8] != 0.0:
        return k * a + par[at], k * b + par[at + 1], k * c + par[at + 2]
    return k * a, k * b, k * c


def _linear(xq: Any, pd: Any, par: Any, out: Any, b: Any, J: Any, A: Any, rows: int
            ) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """The part both passes share: the frame's pose into ``out[6:]`` (its quaternion
    taken with qw >= 0), e_p = p_d − p into ``out[:3]``, ẋ_p = bound(kv e_p + ṗ_ff,
    v_max) into ``b[:3]`` and, when ``A`` has rows, its first ``rows`` rows = J's;
    returns the quaternion (w, x, y, z)."""
    x = xq[0]
    y = xq[1]
    z = xq[2]
    qx = xq[3]
    qy = xq[4]
    qz = xq[5]
    qw = xq[6]
    if qw < 0.0:
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    out[6] = x
    out[7] = y
    out[8] = z
    out[9] = qw
    out[10] = qx
    out[11] = qy
    out[12] = qz
    e0 = pd[0] - x
    e1 = pd[1] - y
    e2 = pd[2] - z
    v0, v1, v2 = _gained(par[4], e0, e1, e2, par, 9)
    v0, v1, v2 = _bound3(v0, v1, v2, par[6])
    out[0] = e0
    out[1] = e1
    out[2] = e2
    b[0] = v0
    b[1] = v1
    b[2] = v2
    if A.shape[0] != 0:
        for i in range(rows):
            for j in range(J.shape[1]):
                A[i, j] = J[i, j]
    return qw, qx, qy, qz


def _pass(xq: Any, pd: Any, par: Any, J: Any, A: Any, b: Any,
          out: Any) -> None:  # pragma: no cover - compiled
    """e, ẋ (into ``b``), the pose (into ``out``) and, when ``A`` has rows, ``A = J``."""
    qw, qx, qy, qz = _linear(xq, pd, par, out, b, J, A, 6)
    # Eq. 3.9 (quaternion_error_floats): the goal flipped to the short way
    wd = par[0]
    xd = par[1]
    yd = par[2]
    zd = par[3]
    if qw * wd + qx * xd + qy * yd + qz * zd < 0.0:
        wd, xd, yd, zd = -wd, -xd, -yd, -zd
    o0 = qw * xd - wd * qx - (yd * qz - zd * qy)
    o1 = qw * yd - wd * qy - (zd * qx - xd * qz)
    o2 = qw * zd - wd * qz - (xd * qy - yd * qx)
    w0, w1, w2 = _gained(par[5], o0, o1, o2, par, 12)
    w0, w1, w2 = _bound3(w0, w1, w2, par[7])
    out[3] = o0
    out[4] = o1
    out[5] = o2
    b[3] = w0
    b[4] = w1
    b[5] = w2


def _pass_position(xq: Any, pd: Any, par: Any, J: Any, A: Any, b: Any,
                   out: Any) -> None:  # pragma: no cover - compiled
    """:func:`_pass` of a position-only task: e = p_d − p (3, into ``out[:3]``), ẋ =
    bound(kv e + ṗ_ff, v_max) (3, into ``b``), the pose (into ``out[6:]``) and, when ``A``
    has rows, ``A = J[:3]``."""
    _linear(xq, pd, par, out, b, J, A, 3)


class Kernels:
    """``pass_(xq, pd, par, J, A, b, out)`` (:func:`_pass`; ``pass_position`` the same for
    a position-only task, :func:`_pass_position`): ``xq``, ``par``, ``out``
    C-contiguous, ``J`` pinocchio's (6, nv) Jacobian (row- or column-major), ``pd``
    contiguous or not, and either the QP plan's rows (``A``, ``b`` strided views) or no
    rows (``A`` (0, 0), ``b`` a fresh array): a signature each, every call an exact match."""

    def __init__(self, numba: Any) -> None:

        nt = numba.types
        f8 = nt.float64
        # the helpers the passes call (_linear calls _gained and _bound3: jitted first)
        inline_helpers(numba, globals(), ("_bound3", "_gained"))
        inline_helpers(numba, globals(), ("_linear",))
        c1, c2 = nt.Array(f8, 1, "C"), nt.Array(f8, 2, "C")
        rows = ((nt.Array(f8, 2, "A"), nt.Array(f8, 1, "A")), (c2, c1))
        sigs = [nt.void(c1, pd, c1, j2, a2, b1, c1)
                for pd in (c1, nt.Array(f8, 1, "A"))
                for j2 in (c2, nt.Array(f8, 2, "F"))
                for a2, b1 in rows]
        self.pass_ = numba.njit(sigs, **OPTIONS)(_pass)
        self.pass_position = numba.njit(sigs, **OPTIONS)(_pass_position)


def kernels() -> Kernels | None:
    """The compiled pass, or None for the float pass (:func:`taskqp.compiled.build`)."""
    return build("pose task", Kernels)
