"""The switch of taskqp's optional compiled kernels (numba, ``pip install 'taskqp[fast]'``).

Some hot paths have a numba kernel beside the numpy code that defines it (the point
clouds' passes, the solvers' small dense steps, the avoidance rows). Whether they are
used is decided once per process, at the first :func:`numba_module` call — made when
the first object that can use a kernel is built, never at ``import taskqp`` and never
inside a control cycle: numba importable and the environment variable
``TASKQP_NUMBA`` not ``"0"``. Without numba every caller takes the numpy path, which is
complete on its own; the tests compare both on the same inputs.

:func:`build` makes one family of kernels once per process (compiled for fixed
signatures with :data:`OPTIONS`, so loaded from numba's cache after the first time);
a family that fails to build is logged and its callers take the numpy path.
:func:`inline_helpers` makes the small loops a family's kernels call jitted functions
inlined into them, under their own module names, before those kernels are compiled.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, MutableMapping
from types import ModuleType
from typing import Any, TypeVar

__all__ = ["OPTIONS", "build", "built", "inline_helpers", "numba_module"]

log = logging.getLogger(__name__)

T = TypeVar("T")

#: njit options of every kernel: cached on disk, no GIL, no bounds checks
OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "boundscheck": False}

_NUMBA: dict[str, ModuleType | None] = {}
_BUILT: dict[str, Any] = {}


def numba_module() -> ModuleType | None:
    """numba, or None for the numpy path (decided at the first call of the process)."""
    if "numba" not in _NUMBA:
        mod: ModuleType | None = None
        if os.environ.get("TASKQP_NUMBA", "1").strip() != "0":
            try:
                import numba

                mod = numba
            except ImportError:
                mod = None
            except Exception as exc:  # a broken numba install: the numpy path serves
                log.warning("numba unavailable (%s: %s); using the numpy path",
                            type(exc).__name__, exc)
                mod = None
        _NUMBA["numba"] = mod
    return _NUMBA["numba"]


def build(name: str, make: Callable[[ModuleType], T]) -> T | None:
    """The kernels ``name``, made once per process by ``make(numba)``; None without
    numba, or when making them failed (logged once: the numpy path serves)."""
    if name in _BUILT:
        return _BUILT[name]
    nb = numba_module()
    made: T | None = None
    if nb is not None:
        try:
            made = make(nb)
        except Exception as exc:  # a kernel numba cannot compile here
            log.warning("numba kernels %r unavailable (%s: %s); using the numpy path",
                        name, type(exc).__name__, exc)
            made = None
    _BUILT[name] = made
    return made


def built(name: str) -> Any:
    """The kernels ``name`` if this process has made them (:func:`build`), else None:
    never makes them (for code that must not compile, such as a control cycle)."""
    return _BUILT.get(name)


def inline_helpers(numba: ModuleType, namespace: MutableMapping[str, Any], names: Iterable[str],
                   **options: Any) -> None:
    """Replace each helper ``names`` of a kernel module (its ``globals()``: ``namespace``)
    by a jitted function inlined into the kernels that call it (:data:`OPTIONS`, updated
    by ``options``), so the kernels compiled afterwards find it under its name. A helper
    already jitted (by an earlier build of the process) is kept."""
    from numba.extending import is_jitted

    opts = {**OPTIONS, **options}
    for name in names:
        fn = namespace[name]
        if not is_jitted(fn):
            namespace[name] = numba.njit(inline="always", **opts)(fn)
