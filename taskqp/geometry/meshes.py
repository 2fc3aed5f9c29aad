"""Mesh obstacles: a solid convex hull (:class:`ConvexMesh`) and a triangle
surface (:class:`Mesh`), built from arrays or read from ``.stl``/``.obj``
files (:mod:`taskqp.geometry.mesh_files`).

A :class:`Mesh` is a surface: a robot part that crossed it gets a negative
distance, one entirely inside a closed mesh gets the (positive) distance to
the surface — use :class:`ConvexMesh` for a solid. Hulls are computed with
scipy's qhull wrapper, which raises on coplanar input (coal's own
convex-hull code segfaults there).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import coal
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from taskqp.errors import ObstacleError
from taskqp.geometry.checks import checked, translated
from taskqp.geometry.mesh_files import read_mesh_file
from taskqp.geometry.shapes import IDENTITY_QUATERNION, Obstacle
from taskqp.validation import as_array, as_index_array

log = logging.getLogger("taskqp.geometry.obstacles")

__all__ = ["ConvexMesh", "Mesh", "convex_hull_geometry"]


def _vertex_vector(V: np.ndarray) -> coal.StdVec_Vec3s:
    out = coal.StdVec_Vec3s()
    for v in V:
        out.append(np.ascontiguousarray(v, dtype=float))
    return out


def _triangle_vector(T: np.ndarray) -> coal.StdVec_Triangle:
    out = coal.StdVec_Triangle()
    for a, b, c in T.tolist():
        out.append(coal.Triangle(int(a), int(b), int(c)))
    return out


def _bounds(V: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = V.min(axis=0), V.max(axis=0)
    c = 0.5 * (lo + hi)
    return c, float(np.sqrt(((V - c) ** 2).sum(axis=1).max()))


def _convex_hull(cls: str, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hull vertices and outward-oriented triangles, or ObstacleError."""
    if V.shape[0] < 4:
        raise ObstacleError(f"{cls}: a convex hull needs at least 4 non-coplanar vertices, "
                            f"got {V.shape[0]}")
    extent = float(np.ptp(V, axis=0).max())
    if extent <= 1e-12:
        raise ObstacleError(f"{cls}: all vertices coincide (zero size is degenerate)")
    # flatness test on the centred vertices: the smallest singular value
    # relative to the largest (qhull would fail with a precision error)
    s = np.linalg.svd(V - V.mean(axis=0), compute_uv=False)
    if s[-1] <= 1e-9 * s[0]:
        raise ObstacleError(f"{cls}: vertices are coplanar or collinear (zero volume is "
                            "degenerate); use a Box with a small thickness instead")
    try:
        hull = ConvexHull(V)
    except (QhullError, ValueError) as exc:
        raise ObstacleError(f"{cls}: convex hull failed ({str(exc).splitlines()[0]})") from None
    keep = hull.vertices
    remap = -np.ones(V.shape[0], dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    verts = V[keep]
    tris = remap[hull.simplices]
    # orient each triangle so that its normal points outwards (qhull's
    # facet equations give the outward normal)
    e1 = verts[tris[:, 1]] - verts[tris[:, 0]]
    e2 = verts[tris[:, 2]] - verts[tris[:, 0]]
    flip = np.einsum("ij,ij->i", np.cross(e1, e2), hull.equations[:, :3]) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return verts, tris


def convex_hull_geometry(V: np.ndarray, label: str = "convex hull") -> coal.Convex:
    """The convex hull of the vertices ``V`` (n, 3) as a coal ``Convex`` (qhull, outward
    triangles), or ObstacleError naming ``label`` when it has no volume (fewer than 4
    vertices, coplanar or coincident ones)."""
    verts, tris = _convex_hull(label, np.asarray(V, dtype=float).reshape(-1, 3))
    return coal.Convex(_vertex_vector(verts), _triangle_vector(tris))


def _triangle_indices(label: str, triangles: Any, n: int) -> np.ndarray:
    """``triangles`` as an int64 (M, 3) array, M >= 1, of indices in 0..n-1, or
    ObstacleError: an index beyond int64 (2**70, 1e30) is out of range, not an
    OverflowError or a wrapped value."""
    out_of_range = ObstacleError(f"{label}: triangles: an index is out of range 0..{n - 1}")
    try:
        raw = np.asarray(triangles)
    except (TypeError, ValueError, OverflowError):
        raw = None  # as_index_array says why
    if raw is not None and raw.ndim == 2 and raw.shape[1:] == (3,) and raw.size \
            and not np.issubdtype(raw.dtype, np.integer):
        try:  # Python ints beyond int64 arrive as objects, huge floats as floats
            with np.errstate(over="ignore", invalid="ignore"):
                as_float = raw.astype(np.float64)
        except OverflowError:  # an int beyond the float range
            raise out_of_range from None
        except (TypeError, ValueError):
            as_float = None  # not numbers: as_index_array says so
        if as_float is not None and np.all(np.isfinite(as_float)) and (
                as_float.min() < 0 or as_float.max() >= n):
            raise out_of_range
    T = translated(label, as_index_array, "triangles", triangles, 3)
    if T.shape[0] == 0:
        raise ObstacleError(f"{label}: triangles must have shape (M, 3) with M >= 1, "
                            f"got {T.shape}")
    if T.min() < 0 or T.max() >= n:
        raise out_of_range
    return T


def _mesh_path(cls: str, path: Any) -> Path:
    """``path`` (str or os.PathLike) as a Path, or ObstacleError naming the argument."""
    if isinstance(path, bytes):
        path = os.fsdecode(path)
    if not isinstance(path, str | os.PathLike) or not str(path):
        raise ObstacleError(f"{cls}.from_file: path must be a mesh file path (str or "
                            f"os.PathLike), got {path!r}")
    return Path(path)


class ConvexMesh(Obstacle):
    """A solid convex polytope: the convex hull of ``vertices`` (N, 3), m, in
    its local frame (``position``/``quaternion`` place that frame).

    The hull is computed with scipy's qhull (coal's own hull code crashes on
    coplanar input); fewer than 4 vertices, coincident, collinear or coplanar
    vertices raise ObstacleError. Penetration depth is signed (coal's EPA).
    """

    kind = "convex"

    def __init__(
        self,
        vertices: Any,
        *,
        position: Any = (0.0, 0.0, 0.0),
        quaternion: Any = IDENTITY_QUATERNION,
        name: str | None = None,
    ) -> None:
        V = checked("ConvexMesh", as_array, "vertices", vertices, (None, 3))
        verts, tris = _convex_hull("ConvexMesh", V)
        self.vertices = verts
        self.triangles = tris
        c, r = _bounds(verts)
        super().__init__(coal.Convex(_vertex_vector(verts), _triangle_vector(tris)), position,
                         quaternion, bound_center=c, bound_radius=r, name=name)

    @classmethod
    def from_file(cls, path: str | Path, *, scale: float = 1.0, position: Any = (0.0, 0.0, 0.0),
                  quaternion: Any = IDENTITY_QUATERNION, name: str | None = None) -> ConvexMesh:
        """The convex hull of the vertices of a ``.stl`` or ``.obj`` file."""
        file = _mesh_path("ConvexMesh", path)
        V, _ = read_mesh_file(file, scale=scale)
        return cls(V, position=position, quaternion=quaternion, name=name or file.stem)


class Mesh(Obstacle):
    """A triangle mesh surface (coal BVH of OBBRSS): ``vertices`` (N, 3) m and
    ``triangles`` (M, 3) vertex indices, in the local frame.

    Zero-area triangles are dropped (logged); a mesh with none left, indices
    out of range or non-finite vertices raises ObstacleError. The mesh is a
    surface, not a solid (see the module docstring).
    """

    kind = "mesh"

    def __init__(
        self,
        vertices: Any,
        triangles: Any,
        *,
        position: Any = (0.0, 0.0, 0.0),
        quaternion: Any = IDENTITY_QUATERNION,
        name: str | None = None,
    ) -> None:
        label = f"Mesh {name!r}" if name else "Mesh"
        V = checked(label, as_array, "vertices", vertices, (None, 3))
        T = _triangle_indices(label, triangles, V.shape[0])
        area2 = np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
        scale = max(float(np.ptp(V, axis=0).max()), 1e-300)
        good = area2 > 1e-12 * scale * scale
        if not np.any(good):
            raise ObstacleError(f"{label}: every triangle has zero area (degenerate mesh)")
        if not np.all(good):
            log.warning("%s: dropped %d zero-area triangles of %d", label, int((~good).sum()),
                        T.shape[0])
            T = T[good]
        used = np.unique(T)
        remap = -np.ones(V.shape[0], dtype=np.int64)
        remap[used] = np.arange(used.size)
        V, T = V[used], remap[T]
        self.vertices = V
        self.triangles = T
        bvh = coal.BVHModelOBBRSS()
        bvh.beginModel(T.shape[0], V.shape[0])
        bvh.addVertices(np.ascontiguousarray(V))
        bvh.addTriangles(np.ascontiguousarray(T))
        bvh.endModel()
        c, r = _bounds(V)
        super().__init__(bvh, position, quaternion, bound_center=c, bound_radius=r, name=name)

    @classmethod
    def from_file(cls, path: str | Path, *, scale: float = 1.0, position: Any = (0.0, 0.0, 0.0),
                  quaternion: Any = IDENTITY_QUATERNION, name: str | None = None) -> Mesh:
        """Load a ``.stl`` (ASCII or binary) or ``.obj`` triangle mesh; ``scale``
        multiplies the file's coordinates (e.g. 0.001 for millimetres)."""
        file = _mesh_path("Mesh", path)
        V, T = read_mesh_file(file, scale=scale)
        return cls(V, T, position=position, quaternion=quaternion, name=name or file.stem)
