"""Compiled joint-limit bounds (numba, optional) and their numpy twin.

:func:`bounds_numpy` is the definition (the arithmetic :class:`~taskqp.limits.
joint_limits.JointLimits` has always done): for every joint with a position bound,
lower = clip(k (q_min + margin − q), −v_max, v_max) and upper = clip(k (q_max − margin
− q), −v_max, v_max), k = gain/dt (1/s). Over 7 joints its three ufunc calls cost more
than the arithmetic; :class:`Kernels` makes the same float operations one compiled
loop (``(l − q) · k``, then ``min(max(·, −v_max), v_max)`` as numpy's clip, NaN kept), so
the two agree bit for bit. Made once per process when the first ``JointLimits`` is
built (:func:`kernels`), never at import and never inside a cycle.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from taskqp.compiled import OPTIONS, build
from taskqp.ufuncs import clip as _clip

__all__ = ["Kernels", "bounds_numpy", "kernels", "pack"]


def pack(limits: np.ndarray, vmin: np.ndarray, vmax: np.ndarray) -> np.ndarray:
    """The kernel's constants (4, m) C-contiguous: rows q_min + margin, q_max − margin
    (rad or m), −v_max, v_max (rad/s or m/s) of the m bounded joints."""
    return np.ascontiguousarray(np.vstack([limits, vmin, vmax]), dtype=np.float64)


def bounds_numpy(limits: np.ndarray, vmin2: np.ndarray, vmax2: np.ndarray,
                 scale: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    """``out`` (2, m) = clip((limits − q) · scale, vmin2, vmax2): the definition
    (``limits`` (2, m), ``scale`` (2, m) holding k = gain/dt in every entry, ``vmin2``,
    ``vmax2`` (2, m) ∓v_max in both rows)."""
    np.subtract(limits, q, out)
    out *= scale
    _clip(out, vmin2, vmax2, out)


def _bounds(packed: Any, q: Any, k: float, out: Any) -> None:  # pragma: no cover - compiled
    """:func:`bounds_numpy` per entry: ``b = (l − q_i) k``; ``max(b, −v)`` then
    ``min(·, v)`` (numpy's clip: NaN stays NaN)."""
    m = q.shape[0]
    for r in range(2):
        for i in range(m):
            b = (packed[r, i] - q[i]) * k
            lo = packed[2, i]
            hi = packed[3, i]
            if b < lo:
                b = lo
            if b > hi:
                b = hi
            out[r, i] = b


class Kernels:
    """The compiled bounds: ``bounds(packed, q, k, out)`` (:func:`_bounds`), for q
    C-contiguous or not, writable or read-only, and out C-contiguous or not (a signature
    each, so every call is an exact match)."""

    def __init__(self, numba: Any) -> None:
        nt = numba.types
        f8 = nt.float64
        c2 = nt.Array(f8, 2, "C")
        qts = [nt.Array(f8, 1, lay, readonly=ro) for lay in ("C", "A") for ro in (False, True)]
        sigs = [nt.void(c2, qt, f8, ot) for qt in qts for ot in (c2, nt.Array(f8, 2, "A"))]
        self.bounds = numba.njit(sigs, **OPTIONS)(_bounds)


def kernels() -> Kernels | None:
    """The compiled bounds, or None for the numpy path (:func:`taskqp.compiled.build`)."""
    return build("joint limits", Kernels)
