"""Obstacles: coal collision geometry plus a world pose, cheap to move every cycle.

Every obstacle holds one coal geometry (``obstacle.geometry``) expressed in
its own local frame and the world pose of that frame as a coal
``Transform3s`` (``obstacle.transform``). Moving an obstacle between control
cycles (:meth:`Obstacle.set_pose`) only rewrites that transform; no coal
object is rebuilt. A point cloud's points may be replaced every cycle
(:meth:`PointCloud.set_points`): only its spatial index is rebuilt, lazily,
from the points that can matter (see :class:`PointCloud`).

Shapes (units: metres; quaternions scalar-first ``(w, x, y, z)``):

=====================================  ==============================================
``Sphere(center, radius)``             solid ball
``Box(center, size, quaternion)``      solid box, ``size`` = full edge lengths (3,)
``Capsule(p0, p1, radius)``            solid capsule around the segment p0–p1
``Cylinder(p0, p1, radius)``           solid cylinder, axis p0–p1, flat caps
``Plane(normal, offset)``              half-space obstacle: ``n·x > offset`` is solid,
                                       ``n·x <= offset`` is free (floor, tunnel wall)
``ConvexMesh(vertices)``               solid convex hull of the vertices
``Mesh(vertices, triangles)``          triangle *surface* (coal BVH), ``Mesh.from_file``
                                       reads ``.stl`` (ASCII/binary) and ``.obj``
``PointCloud(points, resolution)``     (N, 3) points, e.g. one depth-sensor frame
=====================================  ==============================================

Signed distance: solid shapes give negative distances when they overlap the
robot (penetration depth). A :class:`Mesh` is a surface: a robot part that
crossed it gets a negative distance, one entirely inside a closed mesh gets
the (positive) distance to the surface — use :class:`ConvexMesh` for a solid.

Bad input (NaN, wrong shapes, zero radius or size, coplanar hull vertices, a
missing or unreadable mesh file) raises :class:`taskqp.errors.ObstacleError`
naming the obstacle, the argument and the problem; nothing reaches coal that
could crash it (coal's own convex-hull code segfaults on coplanar points, so
hulls are computed with scipy's qhull wrapper, which raises).
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import coal
import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from taskqp.errors import InputError, ObstacleError
from taskqp.spatial import matrix_to_quaternion, quaternion_to_matrix, z_to_direction
from taskqp.validation import MAX_EXTENT, as_array, as_float, as_quaternion, as_vector

log = logging.getLogger("taskqp.geometry.obstacles")

__all__ = [
    "Box",
    "Capsule",
    "ConvexMesh",
    "Cylinder",
    "Mesh",
    "Obstacle",
    "Plane",
    "PointCloud",
    "Sphere",
]

_IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------- validation
def _checked(cls: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run a validation helper, re-raising its InputError as ObstacleError; a
    number beyond ±MAX_EXTENT in the result is an ObstacleError too."""
    try:
        out = fn(*args, **kwargs)
    except ObstacleError:
        raise
    except InputError as exc:
        raise ObstacleError(f"{cls}: {exc}") from None
    peak = abs(out) if isinstance(out, float) else float(np.abs(out).max(initial=0.0))
    if peak > MAX_EXTENT:
        raise ObstacleError(f"{cls}: {args[0]}: {peak:g} exceeds {MAX_EXTENT:g} m in magnitude "
                            "(coordinates and sizes must lie within a workspace)")
    return out


def _positive(cls: str, name: str, value: Any) -> float:
    x = _checked(cls, as_float, name, value)
    if not x > 0.0:
        raise ObstacleError(f"{cls}: {name} must be > 0 (a degenerate shape otherwise), got {x}")
    return x


# --------------------------------------------------------------------- base
class Obstacle:
    """Base class: one coal geometry in a local frame plus its world pose.

    ``transform`` (coal ``Transform3s``) is the world pose of the local frame;
    ``position`` (3,) m and ``quaternion`` (w, x, y, z) read it back.
    ``version`` increases on every pose or shape change (caches key on it);
    ``geometry_version`` increases only when the coal geometry object itself
    is replaced (e.g. an octree rebuilt from new points), so a distance query
    knows when to rebuild the coal functors it keeps for this obstacle.
    ``enabled = False`` removes the obstacle from distance queries.
    """

    kind: ClassVar[str] = "obstacle"

    def __init__(
        self,
        geometry: coal.CollisionGeometry | None,
        position: Any,
        quaternion: Any,
        *,
        bound_center: np.ndarray,
        bound_radius: float,
        name: str | None,
    ) -> None:
        self._geometry = geometry
        self.name = name or self.kind
        self._p = np.zeros(3)
        self._R = np.eye(3)
        self.transform = coal.Transform3s(np.eye(3), np.zeros(3))
        self._bound_center = np.asarray(bound_center, dtype=float)
        self._bound_radius = float(bound_radius)
        self.version = 0
        self.geometry_version = 0
        self.enabled = True
        self.identity_pose = True
        self._apply_pose(
            _checked(self.kind, as_vector, "position", position, 3),
            None if quaternion is None else _checked(self.kind, as_quaternion, "quaternion",
                                                      quaternion),
        )

    # -------------------------------------------------------------- pose
    @property
    def geometry(self) -> coal.CollisionGeometry | None:
        """The coal geometry in the obstacle's local frame."""
        return self._geometry

    @property
    def position(self) -> np.ndarray:
        """World position of the local frame's origin (3,), m."""
        return self._p.copy()

    @property
    def rotation(self) -> np.ndarray:
        """World orientation of the local frame (3, 3)."""
        return self._R.copy()

    @property
    def quaternion(self) -> np.ndarray:
        """World orientation of the local frame, (w, x, y, z)."""
        return matrix_to_quaternion(self._R)

    def _apply_pose(self, position: np.ndarray, quaternion: np.ndarray | None) -> None:
        self._p = position
        if quaternion is not None:
            self._R = quaternion_to_matrix(quaternion)
            self.transform.setRotation(self._R)
        self.transform.setTranslation(self._p)
        self.identity_pose = bool(not self._p.any() and np.array_equal(self._R, np.eye(3)))
        self.version += 1

    def set_pose(self, position: Any, quaternion: Any = None) -> None:
        """Move the obstacle: its centre (or local origin) to ``position`` (3,) m
        and, when ``quaternion`` (w, x, y, z) is given, its orientation.

        ``quaternion=None`` keeps the current orientation. Only the coal
        transform is rewritten: cheap enough for every control cycle.
        """
        p = _checked(self.name, as_vector, "position", position, 3)
        quat = None if quaternion is None else _checked(self.name, as_quaternion, "quaternion",
                                                         quaternion)
        self._apply_pose(p, quat)

    # ------------------------------------------------------- broad phase
    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """World centre (3,) and radius (m) of a sphere enclosing the obstacle.

        ``radius = inf`` for unbounded obstacles (planes); an empty point
        cloud returns ``-inf`` (nothing to be near).
        """
        return self._R @ self._bound_center + self._p, self._bound_radius

    @property
    def is_empty(self) -> bool:
        return False

    def __repr__(self) -> str:
        p = np.array2string(self._p, precision=3)
        return f"{type(self).__name__}(name={self.name!r}, position={p})"


# ---------------------------------------------------------------- primitives
class Sphere(Obstacle):
    """A solid ball: ``center`` (3,) m, ``radius`` > 0 m."""

    kind = "sphere"

    def __init__(self, center: Any, radius: float, *, name: str | None = None) -> None:
        self.radius = _positive("Sphere", "radius", radius)
        super().__init__(coal.Sphere(self.radius), center, None, bound_center=np.zeros(3),
                         bound_radius=self.radius, name=name)

    @property
    def center(self) -> np.ndarray:
        return self.position


class Box(Obstacle):
    """A solid box: ``center`` (3,) m, ``size`` (3,) full edge lengths > 0 m,
    ``quaternion`` (w, x, y, z) orientation of its edges."""

    kind = "box"

    def __init__(
        self, center: Any, size: Any, quaternion: Any = _IDENTITY_QUAT, *, name: str | None = None
    ) -> None:
        s = _checked("Box", as_vector, "size", size, 3)
        if not np.all(s > 0):
            raise ObstacleError(f"Box: every edge length in size must be > 0 (zero size is "
                                f"degenerate), got {s.tolist()}")
        self.size = s
        super().__init__(coal.Box(*s.tolist()), center, quaternion, bound_center=np.zeros(3),
                         bound_radius=0.5 * float(np.linalg.norm(s)), name=name)


class _Axial(Obstacle):
    """Shared code of capsules and cylinders (coal axis = local z)."""

    def _init_axis(self, cls: str, p0: Any, p1: Any, radius: float,
                   allow_zero_length: bool) -> tuple[np.ndarray, np.ndarray, float]:
        a = _checked(cls, as_vector, "p0", p0, 3)
        b = _checked(cls, as_vector, "p1", p1, 3)
        r = _positive(cls, "radius", radius)
        length = float(np.linalg.norm(b - a))
        if length <= 1e-12 and not allow_zero_length:
            raise ObstacleError(f"{cls}: p0 and p1 coincide (zero length is degenerate)")
        R = z_to_direction(b - a) if length > 1e-12 else np.eye(3)
        self.radius = r
        self.length = length
        return 0.5 * (a + b), R, length

    @property
    def p0(self) -> np.ndarray:
        """World position of the first axis end (3,), m."""
        return self._p - 0.5 * self.length * self._R[:, 2]

    @property
    def p1(self) -> np.ndarray:
        """World position of the second axis end (3,), m."""
        return self._p + 0.5 * self.length * self._R[:, 2]

    def set_segment(self, p0: Any, p1: Any) -> None:
        """Move the axis ends to ``p0``, ``p1`` (m); the length must not change
        by more than 1e-9 m (coal's shape is not rebuilt)."""
        a = _checked(self.name, as_vector, "p0", p0, 3)
        b = _checked(self.name, as_vector, "p1", p1, 3)
        length = float(np.linalg.norm(b - a))
        if abs(length - self.length) > 1e-9:
            raise ObstacleError(
                f"{self.name}: set_segment keeps the length {self.length:g} m, got {length:g} m"
            )
        R = z_to_direction(b - a) if length > 1e-12 else self._R
        self.set_pose(0.5 * (a + b), matrix_to_quaternion(R))


class Capsule(_Axial):
    """A solid capsule: points within ``radius`` > 0 (m) of the segment p0–p1.

    ``p0 == p1`` is allowed and is a sphere. ``set_pose(position, quaternion)``
    moves the segment's midpoint; the quaternion orients the local frame whose
    z axis is the segment direction.
    """

    kind = "capsule"

    def __init__(self, p0: Any, p1: Any, radius: float, *, name: str | None = None) -> None:
        c, R, length = self._init_axis("Capsule", p0, p1, radius, allow_zero_length=True)
        super().__init__(coal.Capsule(self.radius, length), c, matrix_to_quaternion(R),
                         bound_center=np.zeros(3), bound_radius=0.5 * length + self.radius,
                         name=name)


class Cylinder(_Axial):
    """A solid cylinder with flat caps: axis from ``p0`` to ``p1`` (m, distinct),
    ``radius`` > 0 (m). Pose as for :class:`Capsule`."""

    kind = "cylinder"

    def __init__(self, p0: Any, p1: Any, radius: float, *, name: str | None = None) -> None:
        c, R, length = self._init_axis("Cylinder", p0, p1, radius, allow_zero_length=False)
        super().__init__(coal.Cylinder(self.radius, length), c, matrix_to_quaternion(R),
                         bound_center=np.zeros(3),
                         bound_radius=math.hypot(0.5 * length, self.radius), name=name)


class Plane(Obstacle):
    """A half-space obstacle (floor, tunnel wall): ``n·x <= offset`` is free,
    ``n·x > offset`` is solid (``normal`` (3,), any non-zero length, is
    normalised together with ``offset``, m).

    Distances are signed: a robot part beyond the plane has a negative
    distance equal to its depth. The collision-line direction is always
    ``free_direction = −n`` (from the solid into the free side). Held as
    ``coal.Halfspace(−n, −offset)`` (coal's half-space ``n·x <= d`` is its
    *solid* side). ``set_pose`` applies a rigid
    motion to the plane as built (its local frame starts at the world frame);
    :meth:`set_plane` sets normal and offset directly.
    """

    kind = "plane"

    def __init__(self, normal: Any, offset: float, *, name: str | None = None) -> None:
        n, d = self._normalised(normal, offset)
        super().__init__(coal.Halfspace(-n, -d), np.zeros(3), _IDENTITY_QUAT,
                         bound_center=np.zeros(3), bound_radius=math.inf, name=name)
        self._n_local, self._d_local = n, d

    @staticmethod
    def _normalised(normal: Any, offset: Any) -> tuple[np.ndarray, float]:
        n = _checked("Plane", as_vector, "normal", normal, 3)
        d = _checked("Plane", as_float, "offset", offset)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            raise ObstacleError("Plane: normal must be non-zero (a zero normal is degenerate)")
        return n / norm, d / norm

    def set_plane(self, normal: Any, offset: float) -> None:
        """New plane ``n·x <= offset`` free (world frame); resets the pose to identity."""
        n, d = self._normalised(normal, offset)
        geom = self._geometry
        assert isinstance(geom, coal.Halfspace)
        geom.n = -n
        geom.d = -d
        self._n_local, self._d_local = n, d
        self._R = np.eye(3)
        self.transform.setRotation(self._R)
        self._apply_pose(np.zeros(3), None)

    @property
    def normal(self) -> np.ndarray:
        """World unit normal n (3,) of ``n·x <= offset`` (free); it points into the solid."""
        return self._R @ self._n_local

    @property
    def free_direction(self) -> np.ndarray:
        """World unit vector from the solid side into the free side (``−normal``)."""
        return -(self._R @ self._n_local)

    @property
    def offset(self) -> float:
        """World offset (m): the free side is ``normal·x <= offset``."""
        return float(self._d_local + self.normal @ self._p)

    def signed_distance(self, points: Any) -> np.ndarray:
        """``offset − n·x`` for world points (k, 3): > 0 on the free side, m."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        return self.offset - pts @ self.normal


# ------------------------------------------------------------------- meshes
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
        quaternion: Any = _IDENTITY_QUAT,
        name: str | None = None,
    ) -> None:
        V = _checked("ConvexMesh", as_array, "vertices", vertices, (None, 3))
        verts, tris = _convex_hull("ConvexMesh", V)
        self.vertices = verts
        self.triangles = tris
        c, r = _bounds(verts)
        super().__init__(coal.Convex(_vertex_vector(verts), _triangle_vector(tris)), position,
                         quaternion, bound_center=c, bound_radius=r, name=name)

    @classmethod
    def from_file(cls, path: str | Path, *, scale: float = 1.0, position: Any = (0.0, 0.0, 0.0),
                  quaternion: Any = _IDENTITY_QUAT, name: str | None = None) -> ConvexMesh:
        """The convex hull of the vertices of a ``.stl`` or ``.obj`` file."""
        V, _ = read_mesh_file(path, scale=scale)
        return cls(V, position=position, quaternion=quaternion, name=name or Path(path).stem)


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
        quaternion: Any = _IDENTITY_QUAT,
        name: str | None = None,
    ) -> None:
        label = f"Mesh {name!r}" if name else "Mesh"
        V = _checked(label, as_array, "vertices", vertices, (None, 3))
        try:
            T = np.asarray(triangles)
        except (TypeError, ValueError):
            raise ObstacleError(f"{label}: triangles cannot be read as an integer array") from None
        if T.ndim != 2 or T.shape[1] != 3 or T.shape[0] == 0:
            raise ObstacleError(f"{label}: triangles must have shape (M, 3) with M >= 1, "
                                f"got {T.shape}")
        if not np.issubdtype(T.dtype, np.integer):
            bad_index = ObstacleError(f"{label}: triangles must hold integer vertex indices")
            try:
                Tf = T.astype(np.float64)
            except (TypeError, ValueError):
                raise bad_index from None
            if not np.all(np.isfinite(Tf)) or np.any(np.round(Tf) != Tf):
                raise bad_index
        T = T.astype(np.int64)
        if T.min() < 0 or T.max() >= V.shape[0]:
            raise ObstacleError(f"{label}: a triangle index is out of range 0..{V.shape[0] - 1}")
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
                  quaternion: Any = _IDENTITY_QUAT, name: str | None = None) -> Mesh:
        """Load a ``.stl`` (ASCII or binary) or ``.obj`` triangle mesh; ``scale``
        multiplies the file's coordinates (e.g. 0.001 for millimetres)."""
        V, T = read_mesh_file(path, scale=scale)
        return cls(V, T, position=position, quaternion=quaternion, name=name or Path(path).stem)


def read_mesh_file(path: str | Path, *, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and triangles (M, 3) of a ``.stl`` or ``.obj`` file.

    Plain-Python readers (no assimp): STL ASCII and binary, OBJ ``v``/``f``
    records (polygons fan-triangulated, ``v/vt/vn`` and negative indices
    accepted). STL vertices are merged by exact coordinates. Raises
    ObstacleError when the file does not exist, has another extension, or
    does not parse (the message names the file and, for text files, the line).
    """
    p = Path(path)
    s = _checked("Mesh", as_float, "scale", scale)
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
            corners = rec["v"].astype(np.float64).reshape(-1, 3)
            return _merge_corners(corners)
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


# --------------------------------------------------------------- point cloud
CloudMethod = Literal["kdtree", "octree"]
Region = tuple[np.ndarray, np.ndarray]  # (lo, hi): (3,) each, or (m, 3) for m boxes


def _inside(cols: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mask of the points inside the box [lo, hi]; ``cols`` (3, N) holds the
    coordinates column by column (contiguous: ~4x faster than testing the
    strided columns of an (N, 3) array)."""
    x, y, z = cols
    m = x >= lo[0]
    m &= x <= hi[0]
    m &= y >= lo[1]
    m &= y <= hi[1]
    m &= z >= lo[2]
    m &= z <= hi[2]
    return m


class PointCloud(Obstacle):
    """A point cloud obstacle, e.g. one depth-sensor frame: ``points`` (N, 3), m,
    in the cloud's frame (``position``/``quaternion`` place that frame; default
    the world frame).

    Distance method (``method``):

    * ``"kdtree"`` (default): a scipy ``cKDTree`` over the points. Capsule and
      sphere robot parts are queried *exactly* against the points themselves
      (distance to a point minus the part's radius) by
      :mod:`taskqp.geometry.distance`; other robot shapes (boxes, cylinders, meshes) use
      a coal octree of the same points, built on first need.
    * ``"octree"``: a coal ``OcTree`` with cells of ``resolution`` (m); every
      robot shape is queried through coal. Points become occupied cubes, so
      distances are to cube faces: up to ``resolution·√3`` less than to the
      points themselves.

    Replacing the points every cycle (:meth:`set_points`) only marks the
    index stale. It is rebuilt lazily at the next distance query and, after a
    ``set_points``, only from the points inside the box the query needs (the
    union of one box per robot capsule, grown by the query horizon and by
    ``crop_margin``, m, see :mod:`taskqp.geometry.distance`); a later query whose box is not covered
    rebuilds it from all points (a cloud that stays put pays that once).
    Moving the cloud (:meth:`set_pose`) rebuilds nothing.
    ``index_info`` reports the index kind, build count and the last build's
    time (``last_build_ms``, of which ``last_crop_ms`` selecting the points)
    and size.

    Invalid input: ``on_invalid="raise"`` (default) raises ObstacleError for
    NaN/inf points or an empty cloud; ``on_invalid="drop"`` drops non-finite
    rows and accepts an empty cloud, which then contributes no avoidance point
    and an infinite clearance (a warning is logged whenever points are dropped
    or the cloud becomes empty, and ``dropped``/``is_empty`` report it).
    """

    kind = "point_cloud"

    def __init__(
        self,
        points: Any,
        resolution: float = 0.05,
        *,
        position: Any = (0.0, 0.0, 0.0),
        quaternion: Any = _IDENTITY_QUAT,
        method: CloudMethod = "kdtree",
        on_invalid: Literal["raise", "drop"] = "raise",
        leafsize: int = 16,
        crop_margin: float = 0.3,
        name: str | None = None,
    ) -> None:
        if method not in ("kdtree", "octree"):
            raise ObstacleError(f"PointCloud: method must be 'kdtree' or 'octree', got {method!r}")
        if on_invalid not in ("raise", "drop"):
            raise ObstacleError(
                f"PointCloud: on_invalid must be 'raise' or 'drop', got {on_invalid!r}")
        self.resolution = _positive("PointCloud", "resolution", resolution)
        self.method: CloudMethod = method
        self.on_invalid = on_invalid
        self.leafsize = int(leafsize)
        self.dropped = 0
        self._points = np.zeros((0, 3))
        self.crop_margin = _checked("PointCloud", as_float, "crop_margin", crop_margin, minimum=0.0)
        self._tree: cKDTree | None = None
        self._tree_valid = False
        self._octree_valid = False
        self._tree_points = np.zeros((0, 3))
        self._tree_box: Region | None = None
        self._octree: Any = None
        self._octree_box: Region | None = None
        self._replaced = False
        self.builds = 0
        self.last_build_ms = 0.0  # crop + build, ms
        self.last_crop_ms = 0.0
        self.last_build_points = 0
        self._was_empty = False
        super().__init__(None, position, quaternion, bound_center=np.zeros(3),
                         bound_radius=-math.inf, name=name)
        self.points_version = 0
        self._store(points, "points")
        self._replaced = False

    # ------------------------------------------------------------ points
    def _store(self, points: Any, arg: str) -> None:
        try:
            # a private copy: the KD-tree indexes this array without copying it
            P = np.array(points, dtype=np.float64, order="C", copy=True)
        except (TypeError, ValueError):
            raise ObstacleError(f"{self.name}: {arg} cannot be read as an (N, 3) array") from None
        if P.size == 0:
            P = P.reshape(0, 3)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ObstacleError(f"{self.name}: {arg} must have shape (N, 3), got {P.shape}")
        bad = 0
        lo = hi = np.zeros(3)
        if P.shape[0]:
            # per-column reductions (a reduction over axis 0 of an (N, 3) array
            # is ~10x slower); NaN propagates, so one test covers NaN, inf and range
            lo = np.array([P[:, 0].min(), P[:, 1].min(), P[:, 2].min()])
            hi = np.array([P[:, 0].max(), P[:, 1].max(), P[:, 2].max()])
            if not (lo.min() >= -MAX_EXTENT and hi.max() <= MAX_EXTENT):
                valid = (np.abs(P) <= MAX_EXTENT).all(axis=1)  # False for NaN
                bad = int(P.shape[0] - np.count_nonzero(valid))
        if bad:
            if self.on_invalid == "raise":
                raise ObstacleError(
                    f"{self.name}: {arg} has {bad} point(s) with NaN, inf or out-of-range "
                    f"(beyond ±{MAX_EXTENT:g} m) coordinates (pass on_invalid='drop' to drop "
                    "them)")
            log.warning("%s: dropped %d point(s) with NaN/inf/out-of-range coordinates of %d",
                        self.name, bad, P.shape[0])
            P = np.ascontiguousarray(P[valid])
            if P.shape[0]:
                lo = np.array([P[:, 0].min(), P[:, 1].min(), P[:, 2].min()])
                hi = np.array([P[:, 0].max(), P[:, 1].max(), P[:, 2].max()])
        self.dropped = bad
        if P.shape[0] == 0:
            if self.on_invalid == "raise":
                raise ObstacleError(f"{self.name}: {arg} is empty (0 points); pass "
                                    "on_invalid='drop' to accept empty clouds")
            if not self._was_empty:
                log.warning("%s: the point cloud is empty; it contributes no avoidance point",
                            self.name)
            self._was_empty = True
        else:
            self._was_empty = False
        self._points = P
        if P.shape[0]:  # the sphere around the box encloses every point
            c, r = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
        else:
            c, r = np.zeros(3), -math.inf
        self._bound_center, self._bound_radius = c, r
        self._tree = None
        self._tree_box = None
        self._tree_valid = False
        self._octree = None
        self._octree_box = None
        self._octree_valid = False
        self._geometry = None
        self._replaced = True
        self.geometry_version += 1
        self.version += 1
        self.points_version += 1  # counts set_points calls (ObstacleAvoidance's max_age)

    def set_points(self, points: Any) -> None:
        """Replace the points (N, 3), m, in the cloud's frame.

        Costs one finiteness check and a bounding box (O(N)); the spatial index
        is rebuilt lazily at the next query, from the needed region only.
        """
        self._store(points, "points")

    @property
    def points(self) -> np.ndarray:
        """The points (N, 3) in the cloud's frame (read-only view)."""
        v = self._points.view()
        v.flags.writeable = False
        return v

    @property
    def size(self) -> int:
        return int(self._points.shape[0])

    @property
    def is_empty(self) -> bool:
        return self._points.shape[0] == 0

    def world_points(self) -> np.ndarray:
        """The points in the world frame (N, 3), m (a new array)."""
        return self._points @ self._R.T + self._p

    @property
    def index_info(self) -> dict[str, Any]:
        """Which spatial index is in use and what building it cost."""
        return {
            "method": self.method,
            "index": "scipy cKDTree (exact point distances)" if self.method == "kdtree"
            else f"coal OcTree (cells {self.resolution:g} m)",
            "builds": self.builds,
            "last_build_ms": self.last_build_ms,
            "last_crop_ms": self.last_crop_ms,
            "last_build_points": self.last_build_points,
            "cropped": (self._tree_box if self.method == "kdtree" else self._octree_box)
            is not None,
        }

    # ------------------------------------------------------------ indices
    def _crop(self, region: Region | None) -> tuple[np.ndarray, Region | None]:
        """Points inside any box of ``region`` (cloud frame, grown by
        ``crop_margin``) when the cloud was just replaced; else all points."""
        P = self._points
        if region is None or not self._replaced:
            return P, None
        lo = np.atleast_2d(region[0]) - self.crop_margin
        hi = np.atleast_2d(region[1]) + self.crop_margin
        cols = np.ascontiguousarray(P.T)
        idx = np.flatnonzero(_inside(cols, lo.min(axis=0), hi.max(axis=0)))  # union box
        if lo.shape[0] > 1 and idx.size:
            sub = cols.take(idx, axis=1)  # contiguous (3, n)
            keep = _inside(sub, lo[0], hi[0])
            for k in range(1, lo.shape[0]):
                keep |= _inside(sub, lo[k], hi[k])
            idx = idx[keep]
        return P.take(idx, axis=0), (lo, hi)

    @staticmethod
    def _covers(have: Region | None, need: Region | None) -> bool:
        """True when every box of ``need`` lies inside the matching box of ``have``."""
        if have is None:
            return True
        if need is None:
            return False
        nlo, nhi = np.atleast_2d(need[0]), np.atleast_2d(need[1])
        hlo, hhi = have
        if nlo.shape != hlo.shape:
            return False
        return bool(np.all(nlo >= hlo) and np.all(nhi <= hhi))

    def kdtree(self, box: Region | None = None) -> tuple[cKDTree | None, np.ndarray]:
        """The KD-tree covering ``box`` and the points it indexes; ``(None,
        empty)`` when no point lies in the region.

        ``box`` is ``(lo, hi)`` in the cloud frame, each (3,) for one box or
        (m, 3) for a union of m boxes (one per robot capsule); None = all points.
        """
        if self._tree_valid and self._covers(self._tree_box, box):
            return self._tree, self._tree_points
        if self._tree_valid:  # a cropped tree no longer covers the need: use all points
            self._replaced = False
        t0 = time.perf_counter()
        P, tree_box = self._crop(box)
        self.last_crop_ms = (time.perf_counter() - t0) * 1e3
        self._tree_points = P
        self._tree = cKDTree(P, leafsize=self.leafsize, balanced_tree=False,
                             compact_nodes=False, copy_data=False) if P.shape[0] else None
        self._tree_box = tree_box
        self._tree_valid = True
        self._note_build(t0, P.shape[0])
        return self._tree, self._tree_points

    def octree(self, box: Region | None = None) -> Any:
        """The coal OcTree (cells of ``resolution``) covering ``box`` (cloud
        frame; None = all points), or None when no point lies in the region."""
        if self._octree_valid and self._covers(self._octree_box, box):
            return self._octree
        if self._octree_valid:
            self._replaced = False
        t0 = time.perf_counter()
        P, oct_box = self._crop(box)
        self.last_crop_ms = (time.perf_counter() - t0) * 1e3
        self._octree = coal.makeOctree(P, self.resolution) if P.shape[0] else None
        self._octree_box = oct_box
        self._octree_valid = True
        self._geometry = self._octree
        self.geometry_version += 1
        self._note_build(t0, P.shape[0])
        return self._octree

    def _note_build(self, t0: float, n: int) -> None:
        self.builds += 1
        self.last_build_ms = (time.perf_counter() - t0) * 1e3
        self.last_build_points = int(n)


ObstacleLike = Obstacle | Sequence[Obstacle]
