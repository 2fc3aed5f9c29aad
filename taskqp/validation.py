"""Argument checks shared by the public API: shapes, finiteness, signs.

Each helper returns a clean float64 array (or float) or raises
:class:`taskqp.errors.InputError` naming the argument and the problem.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from taskqp.errors import InputError

#: Largest coordinate, size or distance (m) taskqp accepts in a robot or an
#: obstacle. Larger values are beyond any workspace (10,000 km) and their
#: squares, which kinematics and distance queries form, would lose the
#: millimetres that matter or overflow.
MAX_EXTENT = 1e7


def as_array(name: str, value: Any, shape: Sequence[int | None] | None = None) -> np.ndarray:
    """``value`` as a finite float64 array of the given shape (None = any size)."""
    if (
        isinstance(value, np.ndarray)
        and value.dtype == np.float64
        and shape is not None
        and value.ndim == len(shape)
        and all(s is None or s == d for s, d in zip(shape, value.shape, strict=False))
        and math.isfinite(value.sum())
    ):
        return value.copy()  # fast path for clean arrays (hot loop: targets set every cycle)
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: cannot be read as an array of numbers ({exc})") from None
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            s is None or s == d for s, d in zip(shape, arr.shape, strict=False)
        )
        if not ok:
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise InputError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf")
    return arr


def as_vector(name: str, value: Any, size: int | None = None) -> np.ndarray:
    """``value`` as a finite 1-D float64 array of length ``size``."""
    if (
        value.__class__ is np.ndarray
        and value.dtype == np.float64
        and value.ndim == 1
        and (size is None or value.shape[0] == size)
        and math.isfinite(value.sum())  # huge-but-finite values overflow: slow path decides
    ):
        return value.copy()  # fast path for clean arrays (targets set every cycle)
    return as_array(name, value, (size,))


def as_float(name: str, value: Any, *, minimum: float | None = None,
             strict: bool = False) -> float:
    """``value`` as a finite float, optionally ``>= minimum`` (``>`` when strict)."""
    if isinstance(value, bool):
        raise InputError(f"{name}: expected a number, got a bool")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {value!r}") from None
    if not np.isfinite(x):
        raise InputError(f"{name}: must be finite, got {x}")
    if minimum is not None and (x < minimum or (strict and x == minimum)):
        rel = ">" if strict else ">="
        raise InputError(f"{name}: must be {rel} {minimum}, got {x}")
    return x


def as_optional_float(name: str, value: Any, *, minimum: float | None = None,
                      strict: bool = False) -> float | None:
    return None if value is None else as_float(name, value, minimum=minimum, strict=strict)


def as_quaternion(name: str, value: Any) -> np.ndarray:
    """A scalar-first unit quaternion ``(w, x, y, z)``.

    A norm within 1e-6 of one is renormalised; anything further from unit
    norm (including zero) is rejected: silently normalising a wrong
    quaternion would hide a bug in the caller.
    """
    quat = as_vector(name, value, 4)
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 1e-6:
        raise InputError(
            f"{name}: quaternion (w, x, y, z) must have unit norm, got norm {norm:.6g}"
        )
    return quat / norm


def as_priority(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InputError(f"priority: expected an int >= 0 (0 = highest), got {value!r}")
    return int(value)
