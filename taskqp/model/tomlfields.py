"""Field readers for the TOML files taskqp reads (DH tables, drilling patterns).

Each reader returns the clean value or raises ``error`` (the caller's
exception class) with a message naming the field (``where``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def number(where: str, value: Any, *, error: type[Exception]) -> float:
    """A finite number (int or float, not bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise error(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise error(f"{where}: must be finite, got {x}")
    return x


def numbers(where: str, value: Any, size: int, *, error: type[Exception]) -> np.ndarray:
    """A list of exactly ``size`` finite numbers, as a float array."""
    if not isinstance(value, list) or len(value) != size:
        raise error(f"{where}: expected a list of {size} numbers, got {value!r}")
    return np.array([number(f"{where}[{k}]", v, error=error) for k, v in enumerate(value)])


def string(where: str, value: Any, *, error: type[Exception]) -> str:
    if not isinstance(value, str):
        raise error(f"{where}: expected a string, got {type(value).__name__} {value!r}")
    return value


def check_keys(where: str, data: Any, allowed: set[str], required: Sequence[str] = (), *,
               error: type[Exception]) -> None:
    """``data`` is a table whose keys are all in ``allowed`` and include ``required``."""
    if not isinstance(data, dict):
        raise error(f"{where}: expected a table")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise error(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = [k for k in required if k not in data]
    if missing:
        raise error(f"{where}: missing required key(s) {missing}")
