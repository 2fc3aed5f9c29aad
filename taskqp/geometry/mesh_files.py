"""Triangle mesh files: plain-Python readers of ``.stl`` (ASCII and binary)
and ``.obj`` (no assimp). Every failure is an :class:`~taskqp.errors.ObstacleError`
naming the file and, for text files, the line."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from taskqp.errors import ObstacleError
from taskqp.geometry.checks import checked
from taskqp.validation import MAX_EXTENT, as_float

__all__ = ["read_mesh_file"]


def read_mesh_file(path: str | Path, *, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and triangles (M, 3) of a ``.stl`` or ``.obj`` file.

    Plain-Python readers (no assimp): STL ASCII and binary, OBJ ``v``/``f``
    records (polygons fan-triangulated, ``v/vt/vn`` and negative indices
    accepted). STL vertices are merged by exact coordinates. Raises
    ObstacleError when the file does not exist, has another extension, or
    does not parse (the message names the file and, for text files, the line).
    """
    p = Path(path)
    s = checked("Mesh", as_float, "scale", scale)
    if not s > 0:
        raise ObstacleError(f"Mesh: scale must be > 0, got {s}")
    if not p.is_file():
        raise ObstacleError(f"mesh file {str(p)!r} does not exist")
    suffix = p.suffix.lower()
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ObstacleError(f"mesh file {str(p)!r} cannot be read: {exc}") from None
    if suffix == ".stl":
        V, T = _parse_stl(p, data)
    elif suffix == ".obj":
        V, T = _parse_obj(p, data)
    else:
        raise ObstacleError(f"mesh file {str(p)!r}: unsupported format {suffix!r} "
                            "(use .stl or .obj)")
    if V.shape[0] == 0 or T.shape[0] == 0:
        raise ObstacleError(f"mesh file {str(p)!r} holds no triangles")
    if not np.all(np.isfinite(V)):
        raise ObstacleError(f"mesh file {str(p)!r}: a vertex coordinate is NaN or inf")
    V = V * s
    if float(np.abs(V).max()) > MAX_EXTENT:
        raise ObstacleError(f"mesh file {str(p)!r}: a vertex lies beyond ±{MAX_EXTENT:g} m "
                            "(after scaling)")
    return V, T


def _parse_stl(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if len(data) == 84 + 50 * count:  # binary
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                                       ("a", "<u2")]), count=count, offset=84)
            return _merge_corners(rec["v"].astype(np.float64).reshape(-1, 3))
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise ObstacleError(f"mesh file {str(p)!r}: neither a binary STL (size does not match "
                            "its triangle count) nor ASCII text") from None
    if not text.lstrip().lower().startswith("solid"):
        raise ObstacleError(f"mesh file {str(p)!r}: not an STL file (no 'solid' header and "
                            "not a valid binary STL)")
    corners: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if tok and tok[0].lower() == "vertex":
            if len(tok) != 4:
                raise ObstacleError(f"mesh file {str(p)!r} line {lineno}: 'vertex' needs 3 "
                                    "coordinates")
            try:
                corners.append([float(t) for t in tok[1:]])
            except ValueError:
                raise ObstacleError(f"mesh file {str(p)!r} line {lineno}: bad number in "
                                    f"{line.strip()!r}") from None
    if len(corners) % 3 != 0:
        raise ObstacleError(f"mesh file {str(p)!r}: {len(corners)} vertices is not a multiple "
                            "of 3 (truncated facet?)")
    return _merge_corners(np.array(corners, dtype=float).reshape(-1, 3))


def _merge_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if corners.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    V, inverse = np.unique(corners, axis=0, return_inverse=True)
    return V, inverse.reshape(-1, 3).astype(np.int64)


def _parse_obj(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ObstacleError(f"mesh file {str(p)!r}: an OBJ file must be UTF-8 text") from None
    verts: list[list[float]] = []
    tris: list[list[int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split("#", 1)[0].split()
        if not tok:
            continue
        try:
            if tok[0] == "v":
                if len(tok) < 4:
                    raise ValueError("'v' needs 3 coordinates")
                verts.append([float(t) for t in tok[1:4]])
            elif tok[0] == "f":
                if len(tok) < 4:
                    raise ValueError("'f' needs at least 3 vertices")
                idx = []
                for t in tok[1:]:
                    i = int(t.split("/", 1)[0])
                    if i == 0:
                        raise ValueError("vertex index 0 (OBJ indices start at 1)")
                    i = i - 1 if i > 0 else len(verts) + i
                    if not 0 <= i < len(verts):
                        raise ValueError(f"vertex index {t!r} refers to no vertex defined so far")
                    idx.append(i)
                tris.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
        except ValueError as exc:
            raise ObstacleError(f"mesh file {str(p)!r} line {lineno}: {exc}") from None
    return np.array(verts, dtype=float).reshape(-1, 3), np.array(tris, dtype=np.int64).reshape(
        -1, 3)
