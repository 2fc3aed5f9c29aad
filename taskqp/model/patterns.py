"""Drilling patterns: the holes a drill boom must reach, as data.

A :class:`DrillPattern` is a list of :class:`Hole` s, each a collar point
(where the drill bit touches the rock, world frame, m) and a drilling
direction (unit vector, the tool's z axis), optionally a full tool
orientation. ``orientation`` says what the holes ask of the tool:

- ``"direction"`` — position and drilling direction; the roll of the tool
  about the drilling axis is free (a 5-D requirement per hole);
- ``"full"`` — position and the full tool orientation (6-D), the rotation
  given per hole (a quaternion, or the direction plus a roll angle);
- ``"position"`` — the collar point only (3-D).

Tool convention (the drill boom's, ``robots/drill_boom.toml``): tool z is the
drilling direction (into the rock), tool x points "down" — world −z made
orthogonal to z — turned by the hole's ``roll`` about z, tool y = z × x.

Pattern files are TOML; the format is documented in the header of
``robots/patterns/tunnel_5x5.toml``. :func:`load_pattern` reads a path or
the name of a shipped pattern, :func:`write_pattern` writes one,
:func:`tunnel_pattern` generates the shipped tunnel-face patterns (cut,
stoping holes, contour holes with look-out, lifters).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeGuard

import numpy as np

from taskqp.errors import InputError
from taskqp.model.tomlwrite import toml_list, toml_preamble, toml_string, write_text
from taskqp.spatial import matrix_to_quaternion, quaternion_to_matrix
from taskqp.validation import (
    angle_unit_scale,
    as_array,
    as_float,
    as_members,
    as_name,
    as_vector,
    check_keys,
    field_number,
    field_numbers,
    field_quaternion,
    field_string,
    read_toml,
)

__all__ = [
    "ORIENTATIONS",
    "DrillPattern",
    "Hole",
    "hole_rotation",
    "load_pattern",
    "lookout_direction",
    "pattern_names",
    "patterns_dir",
    "tunnel_pattern",
    "write_pattern",
]

Orientation = Literal["direction", "full", "position"]
ORIENTATIONS: tuple[Orientation, ...] = ("direction", "full", "position")

_DOWN = np.array([0.0, 0.0, -1.0])


def is_orientation(value: object) -> TypeGuard[Orientation]:
    """Whether ``value`` is one of :data:`ORIENTATIONS`."""
    return value in ORIENTATIONS


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64)
    arr.setflags(write=False)
    return arr


def hole_rotation(direction: Any, roll: float = 0.0) -> np.ndarray:
    """The tool rotation (3x3, columns = tool x, y, z in world axes) for a hole.

    z = ``direction`` (normalised), x = world down made orthogonal to z and
    turned by ``roll`` (rad) about z, y = z × x. When the direction is
    (nearly) vertical, world +x takes the place of "down".
    """
    d = as_vector("direction", direction, 3)
    norm = float(np.linalg.norm(d))
    if norm < 1e-12:
        raise InputError("direction: must be a non-zero vector")
    z = d / norm
    ref = _DOWN if abs(float(z @ _DOWN)) < 1.0 - 1e-9 else np.array([1.0, 0.0, 0.0])
    x0 = ref - (ref @ z) * z
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    r = as_float("roll", roll)
    x = math.cos(r) * x0 + math.sin(r) * y0
    R: np.ndarray = np.column_stack([x, np.cross(z, x), z])
    return R


def hole_pose(position: Any, direction: Any, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(position (3,), quaternion (w, x, y, z))`` of the tool for a hole — the
    target of a ``PoseTask`` — with the tool axes of :func:`hole_rotation`."""
    return as_vector("position", position, 3), matrix_to_quaternion(hole_rotation(direction, roll))


def lookout_direction(yaw: float, pitch: float) -> np.ndarray:
    """Drilling direction with look-out angles (rad) from the tunnel axis +x.

    ``yaw`` turns it towards +y (left), ``pitch`` towards +z (up):
    direction ∝ (1, tan(yaw), tan(pitch)), normalised. Both must be within
    ±80° (a drilling direction has a forward component).
    """
    yaw = as_float("lookout yaw", yaw)
    pitch = as_float("lookout pitch", pitch)
    limit = math.radians(80.0)
    if abs(yaw) > limit or abs(pitch) > limit:
        raise InputError(f"lookout: angles must be within ±80 deg, got ({yaw}, {pitch}) rad")
    d = np.array([1.0, math.tan(yaw), math.tan(pitch)])
    direction: np.ndarray = d / np.linalg.norm(d)
    return direction


@dataclass(frozen=True, eq=False)
class Hole:
    """One hole: collar ``position`` (3,) m in the world, unit ``direction`` (3,).

    ``rotation`` (3x3) is the full tool orientation asked for (its z column
    is ``direction``), or None when only the direction is given. ``kind`` is
    free text ("cut", "stoping", "contour", "lifter", ...).
    """

    name: str
    position: np.ndarray
    direction: np.ndarray
    rotation: np.ndarray | None = None
    kind: str = ""

    def __post_init__(self) -> None:
        name = as_name("hole", self.name)
        where = f"hole {name!r}"
        if not isinstance(self.kind, str):
            raise InputError(f"{where}: kind must be a string")
        object.__setattr__(
            self, "position", _frozen(as_vector(f"{where}: position", self.position, 3))
        )
        d = as_vector(f"{where}: direction", self.direction, 3)
        norm = float(np.linalg.norm(d))
        if norm < 1e-12:
            raise InputError(f"{where}: direction must be a non-zero vector")
        object.__setattr__(self, "direction", _frozen(d / norm))
        if self.rotation is not None:
            R = as_array(f"{where}: rotation", self.rotation, (3, 3))
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise InputError(f"{where}: rotation must be a proper rotation matrix")
            if float(R[:, 2] @ self.direction) < 1.0 - 1e-6:
                raise InputError(f"{where}: the rotation's z axis must be the drilling direction")
            U, _, Vt = np.linalg.svd(R)  # re-orthonormalise within the tolerance
            object.__setattr__(self, "rotation", _frozen(U @ Vt))


@dataclass(frozen=True, eq=False)
class DrillPattern:
    """A named list of holes and what they ask of the tool (``orientation``).

    ``profile`` (k, 2) is an optional polyline (y, z) in m of the tunnel
    contour on the face, used for plots only.
    """

    name: str
    holes: tuple[Hole, ...]
    orientation: Orientation = "direction"
    description: str = ""
    profile: np.ndarray | None = None

    def __post_init__(self) -> None:
        as_name("pattern", self.name)
        holes = as_members(f"pattern {self.name!r}", self.holes, Hole, "hole", "has no holes")
        object.__setattr__(self, "holes", holes)
        _checked_orientation(self.name, self.orientation)
        if self.orientation == "full":
            missing = [h.name for h in holes if h.rotation is None]
            if missing:
                raise InputError(
                    f"pattern {self.name!r}: orientation 'full' needs a rotation for every "
                    f"hole; missing for {missing[:5]}"
                )
        if self.profile is not None:
            prof = as_array(f"pattern {self.name!r}: profile", self.profile, (None, 2))
            object.__setattr__(self, "profile", _frozen(prof))

    def __len__(self) -> int:
        return len(self.holes)

    @property
    def positions(self) -> np.ndarray:
        """(H, 3) collar points, m."""
        return np.array([h.position for h in self.holes])

    @property
    def directions(self) -> np.ndarray:
        """(H, 3) unit drilling directions."""
        return np.array([h.direction for h in self.holes])

    @property
    def rotations(self) -> np.ndarray:
        """(H, 3, 3) tool rotations (``hole_rotation(direction)`` where none is given)."""
        return np.array(
            [h.rotation if h.rotation is not None else hole_rotation(h.direction)
             for h in self.holes]
        )

    def with_orientation(self, orientation: str) -> DrillPattern:
        """The same holes asking for ``orientation`` (missing rotations: roll 0)."""
        wanted = _checked_orientation(self.name, orientation)
        holes = _with_rotations(self.holes) if wanted == "full" else self.holes
        return DrillPattern(self.name, holes, wanted, self.description, self.profile)

    def translated(self, offset: Any) -> DrillPattern:
        """The pattern moved by ``offset`` (3,) m (e.g. a face further away)."""
        off = as_vector("offset", offset, 3)
        holes = tuple(
            Hole(h.name, h.position + off, h.direction, h.rotation, h.kind) for h in self.holes
        )
        prof = self.profile
        if prof is not None:
            prof = prof + off[1:]
        return DrillPattern(self.name, holes, self.orientation, self.description, prof)


def _checked_orientation(pattern: str, value: object) -> Orientation:
    if not is_orientation(value):
        raise InputError(
            f"pattern {pattern!r}: orientation must be one of {ORIENTATIONS}, got {value!r}"
        )
    return value


def _with_rotations(holes: tuple[Hole, ...]) -> tuple[Hole, ...]:
    """``holes``, each without a rotation given the roll-0 one of :func:`hole_rotation`."""
    return tuple(
        h if h.rotation is not None
        else Hole(h.name, h.position, h.direction, hole_rotation(h.direction), h.kind)
        for h in holes
    )


# ----------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------

_TOP_KEYS = {"name", "description", "angle_unit", "orientation", "face", "holes"}
_FACE_KEYS = {"profile"}
_HOLE_KEYS = {"name", "kind", "position", "direction", "lookout", "roll", "quaternion"}


def patterns_dir() -> Path:
    """The folder of the drilling patterns shipped with taskqp (``robots/patterns``)."""
    from taskqp.model.robot import robots_dir

    return robots_dir() / "patterns"


def pattern_names() -> list[str]:
    """Names of the shipped patterns (file stems in :func:`patterns_dir`)."""
    folder = patterns_dir()
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def _read_hole(k: int, data: Any, scale: float) -> Hole:
    where = f"holes[{k}]"
    if isinstance(data, dict) and isinstance(data.get("name"), str):
        where = f"holes[{k}] ({data['name']!r})"
    check_keys(where, data, _HOLE_KEYS, ("position",))
    name = field_string(f"{where}.name", data.get("name", f"H{k + 1:02d}"))
    kind = field_string(f"{where}.kind", data.get("kind", ""))
    position = field_numbers(f"{where}.position", data["position"], 3)
    given = [key for key in ("direction", "lookout", "quaternion") if key in data]
    if len(given) != 1:
        raise InputError(
            f"{where}: give exactly one of direction, lookout or quaternion, got {given}"
        )
    rotation = None
    if "quaternion" in data:
        if "roll" in data:
            raise InputError(f"{where}: roll is implied by the quaternion; give one of them")
        rotation = quaternion_to_matrix(field_quaternion(f"{where}.quaternion", data["quaternion"]))
        direction = rotation[:, 2]
    elif "lookout" in data:
        yaw, pitch = field_numbers(f"{where}.lookout", data["lookout"], 2) * scale
        direction = lookout_direction(yaw, pitch)
    else:
        direction = field_numbers(f"{where}.direction", data["direction"], 3)
        if np.linalg.norm(direction) < 1e-12:
            raise InputError(f"{where}.direction: must be a non-zero vector")
    if "roll" in data:
        rotation = hole_rotation(direction, field_number(f"{where}.roll", data["roll"]) * scale)
    return Hole(name, position, direction, rotation, kind)


def _parse(data: dict[str, Any], default_name: str) -> DrillPattern:
    check_keys("top level", data, _TOP_KEYS, ("holes",))
    scale = angle_unit_scale(data)
    name = field_string("name", data.get("name", default_name))
    description = field_string("description", data.get("description", ""))
    orientation = field_string("orientation", data.get("orientation", "direction"))
    if not is_orientation(orientation):
        raise InputError(f"orientation: must be one of {ORIENTATIONS}, got {orientation!r}")
    profile = None
    if "face" in data:
        check_keys("face", data["face"], _FACE_KEYS)
        if "profile" in data["face"]:
            rows = data["face"]["profile"]
            if not isinstance(rows, list) or len(rows) < 2:
                raise InputError("face.profile: expected a list of at least two [y, z] points")
            profile = np.array(
                [field_numbers(f"face.profile[{i}]", r, 2) for i, r in enumerate(rows)]
            )
    rows = data["holes"]
    if not isinstance(rows, list) or not rows:
        raise InputError("holes: expected at least one [[holes]] table")
    holes = tuple(_read_hole(k, row, scale) for k, row in enumerate(rows))
    if orientation == "full":
        holes = _with_rotations(holes)
    return DrillPattern(name, holes, orientation, description, profile)


def load_pattern(spec: str | Path) -> DrillPattern:
    """Read a drilling pattern: a TOML file path, or the name of a shipped pattern.

    Raises :class:`InputError` naming the file and the problem (missing file,
    TOML syntax, unknown or missing keys, wrong types, zero directions, no
    holes, duplicate hole names).
    """
    if not isinstance(spec, str | Path):
        raise InputError(f"pattern: expected a name or a path, got {type(spec).__name__}")
    path = Path(spec)
    if not path.suffix and not path.exists():
        shipped = patterns_dir() / f"{spec}.toml"
        if not shipped.is_file():
            raise InputError(
                f"pattern {str(spec)!r}: no such file and no shipped pattern of that name "
                f"(shipped: {', '.join(pattern_names()) or 'none'})"
            )
        path = shipped
    data = read_toml(path, "pattern file")
    try:
        return _parse(data, path.stem)
    except InputError as exc:  # a problem in the file's contents: name the file
        raise InputError(f"pattern file {str(path)!r}: {exc}") from None


def write_pattern(
    pattern: DrillPattern,
    path: str | Path,
    *,
    header: str = "",
    lookout: bool = False,
    digits: int | None = None,
) -> Path:
    """Write ``pattern`` as a TOML file :func:`load_pattern` reads back.

    Holes with a full rotation are written as quaternions (w, x, y, z);
    the others as ``direction`` vectors, or with ``lookout=True`` as look-out
    angles in degrees (holes drilling forward, direction x > 0).
    ``digits`` rounds positions (m) and look-out angles (deg) to that many
    decimals (None: full precision). ``header`` is written as comment lines
    at the top. Returns the path.
    """
    if not isinstance(pattern, DrillPattern):
        raise InputError(f"write_pattern expects a DrillPattern, got {type(pattern).__name__}")
    lines = toml_preamble(header, pattern.name, pattern.description)
    if lookout:
        lines.append('angle_unit = "deg"')
    lines += [f'orientation = "{pattern.orientation}"', ""]
    if pattern.profile is not None:
        pts = ", ".join(toml_list(p, 4 if digits is None else digits) for p in pattern.profile)
        lines += ["[face]", f"profile = [{pts}]", ""]
    for h in pattern.holes:
        lines += ["[[holes]]", f"name = {toml_string(h.name)}", f"kind = {toml_string(h.kind)}",
                  f"position = {toml_list(h.position, digits)}"]
        if h.rotation is not None:
            lines.append(f"quaternion = {toml_list(matrix_to_quaternion(h.rotation))}")
        elif lookout:
            d = h.direction
            if d[0] <= 0.0:
                raise InputError(f"hole {h.name!r}: look-out angles need a forward direction")
            angles = np.degrees([math.atan2(d[1], d[0]), math.atan2(d[2], d[0])])
            lines.append(f"lookout = {toml_list(angles, digits)}")
        else:
            lines.append(f"direction = {toml_list(h.direction)}")
        lines.append("")
    return write_text(path, "\n".join(lines))


# ----------------------------------------------------------------------------
# A generated tunnel face
# ----------------------------------------------------------------------------


def tunnel_profile(width: float, wall_height: float, height: float,
                   n_arc: int = 24) -> np.ndarray:
    """(k, 2) polyline (y, z) of a D-shaped tunnel contour, m, floor at z = 0.

    Vertical walls at y = ±width/2 up to ``wall_height``, a circular roof arch
    through the wall tops and the crown at ``height``.
    """
    half = width / 2.0
    zc = (half * half + wall_height * wall_height - height * height) / (2 * (wall_height - height))
    radius = height - zc
    phi_top = math.atan2(half, wall_height - zc)
    phis = np.linspace(phi_top, -phi_top, n_arc)
    arch = np.column_stack([radius * np.sin(phis), zc + radius * np.cos(phis)])
    return np.vstack([[[half, 0.0]], arch, [[-half, 0.0]]])


def tunnel_pattern(
    face_x: float = 7.0,
    *,
    width: float = 5.0,
    wall_height: float = 3.5,
    height: float = 5.0,
    lookout: float = math.radians(3.0),
    cut_center: tuple[float, float] = (0.0, 1.8),
    name: str | None = None,
) -> DrillPattern:
    """A drilling pattern for a D-shaped tunnel face (the shipped patterns).

    The face is the plane x = ``face_x`` (m), ``width`` × ``height`` (m),
    vertical walls up to ``wall_height``. Holes, collared on the face:

    - a parallel-hole cut at ``cut_center`` (y, z): one empty relief hole and
      three sections of four charged holes at 0.15, 0.3√2 and 0.6 m from it,
      all parallel to the tunnel axis +x;
    - stoping (helper) holes on a 0.9 m grid, parallel to the axis;
    - contour holes 0.15 m inside the walls and roof at about 0.6 m spacing,
      looking out by ``lookout`` (rad) along the contour's outward normal;
    - lifters 0.25 m above the floor looking down by ``lookout`` (the two
      corner lifters also sideways).
    """
    face_x = as_float("face_x", face_x)
    half = width / 2.0
    inset = 0.15
    cy, cz = cut_center
    holes: list[Hole] = []

    def add(kind: str, prefix: str, y: float, z: float, direction: np.ndarray) -> None:
        count = sum(1 for h in holes if h.kind == kind) + 1
        holes.append(Hole(f"{prefix}{count:02d}", np.array([face_x, y, z]), direction, None,
                          kind))

    axis = np.array([1.0, 0.0, 0.0])
    # cut
    add("relief", "R", cy, cz, axis)
    for r, angles in ((0.15, (0, 90, 180, 270)), (0.3 * math.sqrt(2), (45, 135, 225, 315)),
                      (0.6, (0, 90, 180, 270))):
        for a in angles:
            t = math.radians(a)
            add("cut", "C", cy + r * math.cos(t), cz + r * math.sin(t), axis)
    # contour: walls then roof arch (offset inwards by the inset)
    zc = (half * half + wall_height * wall_height - height * height) / (2 * (wall_height - height))
    radius = height - zc
    for side in (1.0, -1.0):
        for z in (1.0, 1.65, 2.3, 2.95):
            n = np.array([0.0, side, 0.0])
            add("contour", "K", side * (half - inset), z,
                math.cos(lookout) * axis + math.sin(lookout) * n)
    phi_top = math.atan2(half, wall_height - zc)
    n_roof = max(3, round((radius - inset) * 2 * phi_top / 0.6) + 1)
    for phi in np.linspace(phi_top, -phi_top, n_roof):
        n = np.array([0.0, math.sin(phi), math.cos(phi)])
        y = (radius - inset) * math.sin(phi)
        z = zc + (radius - inset) * math.cos(phi)
        add("contour", "K", y, z, math.cos(lookout) * axis + math.sin(lookout) * n)
    # lifters
    n_lift = 6
    for k, y in enumerate(np.linspace(-(half - inset), half - inset, n_lift)):
        side = 0.0 if 0 < k < n_lift - 1 else math.copysign(1.0, y)
        d = lookout_direction(lookout * side, -lookout)
        add("lifter", "L", float(y), 0.25, d)
    # stoping holes on a grid, clear of the cut, the contour and the lifters
    contour_pts = [h.position[1:] for h in holes if h.kind in ("contour", "lifter")]
    for z in np.arange(1.0, height, 0.9):
        for y in 0.9 * np.arange(-math.floor(half / 0.9), math.floor(half / 0.9) + 1):
            p = np.array([y, z])
            if math.hypot(y - cy, z - cz) < 1.0:
                continue
            inside = (z <= wall_height and abs(y) <= half - 0.7) or (
                z > wall_height and math.hypot(y, z - zc) <= radius - 0.7
            )
            if not inside or min(np.linalg.norm(p - c) for c in contour_pts) < 0.55:
                continue
            add("stoping", "S", float(y), float(z), axis)
    profile = tunnel_profile(width, wall_height, height)
    return DrillPattern(
        name or f"tunnel_{width:g}x{height:g}",
        tuple(holes),
        "direction",
        f"D-shaped tunnel face {width:g} m x {height:g} m at x = {face_x:g} m: parallel-hole "
        f"cut, stoping holes, contour holes and lifters with {math.degrees(lookout):g} deg "
        "look-out",
        profile,
    )
