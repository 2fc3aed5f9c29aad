"""Checks of values, one implementation each: arguments and file fields.

Each helper returns the clean value or raises an exception naming the
argument (or the file field) and the problem:

- arrays: :func:`as_array`, :func:`as_vector` (finite float64 copies) and
  the views :func:`float_array`, :func:`vector_view`, :func:`matrix_view`
  (float64, no copy, contents not scanned: for callers run every control
  cycle that document NaN as the caller's, such as :mod:`taskqp.laws`);
- scalars and names: :func:`as_float`, :func:`as_optional_float`,
  :func:`as_priority`, :func:`as_name`, :func:`as_members`;
- quaternions ``(w, x, y, z)``: :func:`as_quaternion` (renormalised copy),
  :func:`quaternion_view` (unit norm checked, not renormalised);
- geometry inputs: :func:`check_extent`, :func:`as_points`, :func:`as_index_array`;
- attributes checked whenever they are assigned, after construction too:
  :class:`Checked` (a task's gain, weight, target, ...);
- TOML files and their fields: :func:`read_toml`, :func:`check_keys`,
  :func:`field_number`, :func:`field_numbers`, :func:`field_string`,
  :func:`field_quaternion`, :func:`angle_unit_scale`. A file reader raises
  ``error`` (the caller's exception class, :class:`InputError` by default;
  :class:`taskqp.errors.RobotError` for robot files).

Arguments raise :class:`taskqp.errors.InputError` unless a helper's
``error`` says otherwise.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Iterable, Sequence
from operator import attrgetter
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar, overload

import numpy as np

from taskqp.errors import InputError

#: Largest coordinate, size or distance (m) taskqp accepts in a robot or an
#: obstacle. Larger values are beyond any workspace (10,000 km) and their
#: squares, which kinematics and distance queries form, would lose the
#: millimetres that matter or overflow.
MAX_EXTENT = 1e7


#: How far from one the norm of a unit quaternion may be (renormalised within it).
UNIT_TOL = 1e-6


_T = TypeVar("_T")


class Checked(Generic[_T]):
    """An attribute checked whenever it is assigned: ``obj.attr = value`` stores
    ``check(obj, value)`` — the clean value, or an :class:`InputError` naming the attribute
    and nothing changed — in the constructor as after it.

    The value is kept in the instance under the private name ``_attr``, which code run
    every cycle reads (and a writer that has already checked a value, such as
    ``set_target``'s fast path, writes) directly: a read of ``obj.attr`` is a property's
    (a C getter, ~30 ns more than a plain read). The class attribute becomes that property
    when the class is made (``__set_name__``). (Not a descriptor that stores into
    ``obj.__dict__``: on CPython 3.11 making an instance's ``__dict__`` turns every
    attribute of it into a dict entry, ~3× slower to read and write.)
    """

    __slots__ = ("check",)

    def __init__(self, check: Callable[[Any, Any], _T]) -> None:
        self.check = check

    def __set_name__(self, owner: type, name: str) -> None:
        private, check = "_" + name, self.check

        def assign(obj: Any, value: Any) -> None:
            setattr(obj, private, check(obj, value))

        setattr(owner, name, property(attrgetter(private), assign,
                                      doc=f"{name}: checked when assigned ({private})"))

    if TYPE_CHECKING:  # what a read and an assignment are, for the type checker
        @overload
        def __get__(self, obj: None, owner: type) -> Checked[_T]: ...
        @overload
        def __get__(self, obj: object, owner: type) -> _T: ...
        def __get__(self, obj: object, owner: type) -> Any: ...
        def __set__(self, obj: object, value: Any) -> None: ...


# ----------------------------------------------------------------------------
# Arrays
# ----------------------------------------------------------------------------


def _shape_text(shape: Sequence[int | None]) -> str:
    """A shape as Python writes the tuple, a free size as N: ``(3,)``, ``(N, 2)``."""
    dims = ["N" if s is None else str(s) for s in shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def _has_shape(arr: np.ndarray, shape: Sequence[int | None]) -> bool:
    return arr.ndim == len(shape) and all(
        s is None or s == d for s, d in zip(shape, arr.shape, strict=False)
    )


def _unreadable(name: str, exc: Exception) -> InputError:
    return InputError(f"{name}: cannot be read as an array of numbers ({exc})")


def as_array(name: str, value: Any, shape: Sequence[int | None] | None = None) -> np.ndarray:
    """``value`` as a finite float64 array of the given shape (None = any size)."""
    if (
        isinstance(value, np.ndarray)
        and value.dtype == np.float64
        and shape is not None
        and _has_shape(value, shape)
        and math.isfinite(value.sum())
    ):
        return value.copy()  # fast path for clean arrays (hot loop: targets set every cycle)
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _unreadable(name, exc) from None
    if shape is not None and not _has_shape(arr, shape):
        raise InputError(f"{name}: expected shape {_shape_text(shape)}, got {arr.shape}")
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


def float_array(name: str, value: Any) -> np.ndarray:
    """``value`` as a float64 array, not copied when it already is one.

    The contents (NaN/inf) are not scanned: for per-cycle callers whose
    contract leaves them to the caller (:mod:`taskqp.laws`).
    """
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _unreadable(name, exc) from None


def vector_view(name: str, value: Any, size: int | None = None) -> np.ndarray:
    """:func:`float_array` of shape ``(size,)`` (None = any length); contents not scanned."""
    arr = float_array(name, value)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        raise InputError(f"{name}: expected shape {_shape_text((size,))}, got {arr.shape}")
    return arr


def matrix_view(name: str, value: Any, cols: int | None = None) -> np.ndarray:
    """:func:`float_array` of shape ``(m, cols)`` (None = any width); contents not scanned."""
    arr = float_array(name, value)
    if arr.ndim != 2:
        raise InputError(f"{name}: expected a 2-D (m, n) matrix, got shape {arr.shape}")
    if cols is not None and arr.shape[1] != cols:
        raise InputError(f"{name}: expected {cols} columns, got shape {arr.shape}")
    return arr


# ----------------------------------------------------------------------------
# Scalars and names
# ----------------------------------------------------------------------------


def as_float(name: str, value: Any, *, minimum: float | None = None,
             strict: bool = False, error: type[Exception] = InputError) -> float:
    """``value`` as a finite float, optionally ``>= minimum`` (``>`` when strict).

    Anything ``float()`` takes is a number here (not a bool); ``error`` is the
    exception class raised (a file or a model check raises its own).
    """
    if isinstance(value, bool):
        raise error(f"{name}: expected a number, got a bool")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise error(f"{name}: must be finite, got {x}")
    if minimum is not None and (x < minimum or (strict and x == minimum)):
        rel = ">" if strict else ">="
        raise error(f"{name}: must be {rel} {minimum}, got {x}")
    return x


def as_joint_names(name: str, value: Any) -> list[str]:
    """``value`` as a non-empty list of distinct joint names (resolved later, at bind)."""
    if isinstance(value, str) or not isinstance(value, Sequence) or not value:
        raise InputError(f"{name}: expected a non-empty sequence of joint names, got {value!r}")
    names = [str(j) for j in value]
    if len(set(names)) != len(names):
        raise InputError(f"{name}: repeated joint in {names}")
    return names


def as_optional_float(name: str, value: Any, *, minimum: float | None = None,
                      strict: bool = False) -> float | None:
    return None if value is None else as_float(name, value, minimum=minimum, strict=strict)


def as_priority(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InputError(f"priority: expected an int >= 0 (0 = highest), got {value!r}")
    return int(value)


def as_name(kind: str, value: Any, *, error: type[Exception] = InputError) -> str:
    """``value`` as the non-empty string naming a ``kind`` (robot, joint, pattern, ...)."""
    if not isinstance(value, str) or not value:
        raise error(f"{kind} name must be a non-empty string, got {value!r}")
    return value


class _Named(Protocol):
    @property
    def name(self) -> str: ...


_NamedT = TypeVar("_NamedT", bound=_Named)


def as_members(where: str, items: Iterable[Any], member: type[_NamedT], kind: str,
               empty: str, *, error: type[Exception] = InputError) -> tuple[_NamedT, ...]:
    """``items`` as a non-empty tuple of ``member`` instances with distinct names.

    ``kind`` names one in messages (``"joint"``), ``empty`` is the message
    for none; each problem is raised as ``error(f"{where}: ...")``.
    """
    members = tuple(items)
    if not members:
        raise error(f"{where}: {empty}")
    for m in members:
        if not isinstance(m, member):
            raise error(f"{where}: {kind}s must be {member.__name__}, got {m!r}")
    names = [m.name for m in members]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise error(f"{where}: duplicate {kind} names {dup}")
    return members


# ----------------------------------------------------------------------------
# Quaternions (w, x, y, z)
# ----------------------------------------------------------------------------


def _unit_norm(name: str, quat: np.ndarray, error: type[Exception]) -> float:
    """The norm of ``quat`` (4,), or ``error`` unless within :data:`UNIT_TOL` of one."""
    norm = math.sqrt(float(quat @ quat))
    if not abs(norm - 1.0) <= UNIT_TOL:  # also rejects NaN
        raise error(f"{name}: quaternion (w, x, y, z) must have unit norm, got norm {norm:.6g}")
    return norm


def as_quaternion(name: str, value: Any) -> np.ndarray:
    """A scalar-first unit quaternion ``(w, x, y, z)``.

    A norm within 1e-6 of one is renormalised; anything further from unit
    norm (including zero) is rejected: silently normalising a wrong
    quaternion would hide a bug in the caller.
    """
    quat = as_vector(name, value, 4)
    return quat / _unit_norm(name, quat, InputError)


def quaternion_view(name: str, value: Any) -> np.ndarray:
    """:func:`vector_view` of a unit quaternion (norm within 1e-6 of one), not renormalised."""
    quat = vector_view(name, value, 4)
    _unit_norm(name, quat, InputError)
    return quat


# ----------------------------------------------------------------------------
# Geometry: extents, point sets, index arrays
# ----------------------------------------------------------------------------


def check_extent(name: str, value: float | np.ndarray) -> None:
    """InputError when a coordinate or size in ``value`` exceeds ±MAX_EXTENT (m).

    ``value`` must already be finite (as the helpers above return it).
    """
    peak = abs(value) if isinstance(value, float) else float(np.abs(value).max(initial=0.0))
    if peak > MAX_EXTENT:
        raise InputError(f"{name}: {peak:g} exceeds {MAX_EXTENT:g} m in magnitude "
                         "(coordinates and sizes must lie within a workspace)")


def as_points(name: str, value: Any) -> np.ndarray:
    """``value`` as a private C-contiguous float64 copy of shape (N, 3), N >= 0.

    An empty input of any shape is (0, 3). NaN and inf are kept: the caller
    decides what a non-finite point means (drop it, or reject the input).
    """
    try:
        P = np.array(value, dtype=np.float64, order="C", copy=True)
    except (TypeError, ValueError):
        raise InputError(f"{name}: cannot be read as an (N, 3) array") from None
    if P.size == 0:
        P = P.reshape(0, 3)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{name}: must have shape (N, 3), got {P.shape}")
    return P


def as_index_array(name: str, value: Any, columns: int) -> np.ndarray:
    """``value`` as an int64 array (M, ``columns``) of indices, M >= 0.

    Integer arrays pass as they are; other numbers must be finite and
    integral (``1.0`` is index 1, ``0.5`` is an error). Range checks are the
    caller's (it knows what the indices refer to).
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: cannot be read as an integer array") from None
    if arr.ndim != 2 or arr.shape[1] != columns:
        raise InputError(f"{name}: must have shape (M, {columns}), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        not_integral = InputError(f"{name}: must hold integer indices")
        try:
            as_float_array = arr.astype(np.float64)
        except (TypeError, ValueError):
            raise not_integral from None
        if not np.all(np.isfinite(as_float_array)) or np.any(
                np.round(as_float_array) != as_float_array):
            raise not_integral
    return arr.astype(np.int64)


# ----------------------------------------------------------------------------
# TOML files and their fields
# ----------------------------------------------------------------------------


def read_toml(path: Path, what: str, *, error: type[Exception] = InputError) -> dict[str, Any]:
    """The top-level table of the TOML file ``path``.

    ``error`` names ``what`` (e.g. ``"DH table file"``) and the path when the
    file is missing or unreadable, not UTF-8 text or not TOML.
    """
    where = f"{what} {str(path)!r}"
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{where} does not exist") from None
    except OSError as exc:
        raise error(f"{where} cannot be read: {exc}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{where} is not UTF-8 text: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: TOML syntax error: {exc}") from None


def check_keys(where: str, data: Any, allowed: set[str], required: Sequence[str] = (), *,
               error: type[Exception] = InputError) -> None:
    """``data`` is a table whose keys are all in ``allowed`` and include ``required``."""
    if not isinstance(data, dict):
        raise error(f"{where}: expected a table")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise error(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = [k for k in required if k not in data]
    if missing:
        raise error(f"{where}: missing required key(s) {missing}")


def field_number(where: str, value: Any, *, error: type[Exception] = InputError) -> float:
    """A finite number written as a number (a TOML int or float; not a bool, not a string)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise error(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    return as_float(where, value, error=error)


def field_numbers(where: str, value: Any, size: int, *,
                  error: type[Exception] = InputError) -> np.ndarray:
    """A list of exactly ``size`` finite numbers (:func:`field_number`), as a float array."""
    if not isinstance(value, list) or len(value) != size:
        raise error(f"{where}: expected a list of {size} numbers, got {value!r}")
    return np.array([field_number(f"{where}[{k}]", v, error=error) for k, v in enumerate(value)])


def field_string(where: str, value: Any, *, error: type[Exception] = InputError) -> str:
    if not isinstance(value, str):
        raise error(f"{where}: expected a string, got {type(value).__name__} {value!r}")
    return value


def field_quaternion(where: str, value: Any, *,
                     error: type[Exception] = InputError) -> np.ndarray:
    """A list ``[w, x, y, z]`` of unit norm (within 1e-6), renormalised."""
    quat = field_numbers(where, value, 4, error=error)
    return quat / _unit_norm(where, quat, error)


def angle_unit_scale(data: dict[str, Any], *, error: type[Exception] = InputError) -> float:
    """Radians per angle of a file whose ``angle_unit`` is ``"rad"`` (the default) or ``"deg"``."""
    unit = field_string("angle_unit", data.get("angle_unit", "rad"), error=error)
    if unit not in ("rad", "deg"):
        raise error(f"angle_unit: must be 'rad' or 'deg', got {unit!r}")
    return math.pi / 180.0 if unit == "deg" else 1.0
