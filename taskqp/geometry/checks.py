"""Argument checks of the obstacle constructors: :mod:`taskqp.validation`'s
helpers, their :class:`~taskqp.errors.InputError` re-raised as an
:class:`~taskqp.errors.ObstacleError` that names the obstacle."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from taskqp.errors import InputError, ObstacleError
from taskqp.validation import as_float, check_extent

__all__ = ["checked", "positive", "translated"]

_Value = TypeVar("_Value", float, np.ndarray)
_T = TypeVar("_T")


def translated(label: str, read: Callable[..., _T], name: str, *args: Any, **kwargs: Any) -> _T:
    """``read(name, *args, **kwargs)``, its InputError re-raised as ObstacleError
    prefixed by ``label`` (no range check: e.g. vertex indices, raw points)."""
    try:
        return read(name, *args, **kwargs)
    except InputError as exc:
        raise ObstacleError(f"{label}: {exc}") from None


def checked(label: str, read: Callable[..., _Value], name: str, *args: Any,
            **kwargs: Any) -> _Value:
    """``read(name, *args, **kwargs)`` (a :mod:`taskqp.validation` helper),
    its InputError re-raised as ObstacleError prefixed by ``label``; a number
    beyond ±MAX_EXTENT in the result is an ObstacleError too."""
    try:
        out = read(name, *args, **kwargs)
        check_extent(name, out)
    except InputError as exc:
        raise ObstacleError(f"{label}: {exc}") from None
    return out


def positive(label: str, name: str, value: Any) -> float:
    """A finite number > 0 (a size: zero is a degenerate shape)."""
    x = checked(label, as_float, name, value)
    if not x > 0.0:
        raise ObstacleError(f"{label}: {name} must be > 0 (a degenerate shape otherwise), "
                            f"got {x}")
    return x
