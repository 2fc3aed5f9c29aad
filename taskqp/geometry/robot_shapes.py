"""Robot collision shapes: one coal geometry rigidly attached to a robot body.

:class:`RobotShape` is the record :class:`~taskqp.geometry.robot_geometry.RobotGeometry`
keeps per shape; :func:`make_shape` checks a coal geometry and its placement
and measures its bounds; :func:`fit_capsule` encloses a point set in a
capsule; :func:`resolve_frame` turns a frame name or joint id into the
carrying joint and the frame's placement in it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from taskqp.errors import FrameError, InputError
from taskqp.validation import MAX_EXTENT

__all__ = [
    "RobotShape",
    "fit_capsule",
    "homogeneous",
    "local_bounds",
    "make_shape",
    "resolve_frame",
    "shape_kind",
    "surface_samples",
]

# coal classes and their kind names, in the order they are tested
_KINDS = ((coal.Capsule, "capsule"), (coal.Sphere, "sphere"), (coal.Cylinder, "cylinder"),
          (coal.Box, "box"), (coal.ConvexBase, "convex"), (coal.BVHModelBase, "mesh"),
          (coal.Halfspace, "halfspace"))


def shape_kind(geometry: coal.CollisionGeometry) -> str:
    """``"capsule"``, ``"sphere"``, ``"cylinder"``, ``"box"``, ``"convex"``,
    ``"mesh"``, ``"halfspace"`` or ``"other"`` for a coal geometry."""
    for cls, kind in _KINDS:
        if isinstance(geometry, cls):
            return kind
    return "other"


@dataclass(eq=False)
class RobotShape:
    """One collision shape rigidly attached to a robot body.

    ``placement`` (4, 4) is the pose of the coal geometry's local frame in the
    frame of pinocchio joint ``joint_id``. For capsules and spheres ``p0``,
    ``p1`` (3,) are the segment ends in the joint frame and ``radius`` (m)
    its radius (a sphere has ``p0 == p1``); :mod:`taskqp.geometry.distance` uses them
    for exact point-cloud queries. ``bound_center`` (joint frame) and
    ``bound_radius`` (m) describe an enclosing sphere; ``aabb`` the coal
    geometry's local bounding box (lo, hi).
    """

    name: str
    link: str
    joint_id: int
    joint_name: str
    geometry: coal.CollisionGeometry
    placement: np.ndarray
    kind: str
    radius: float = 0.0
    p0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    p1: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bound_center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bound_radius: float = 0.0
    aabb: tuple[np.ndarray, np.ndarray] = field(
        default_factory=lambda: (np.zeros(3), np.zeros(3)))
    enabled: bool = True

    @property
    def segment_like(self) -> bool:
        """True for capsules and spheres (exact point-cloud path)."""
        return self.kind in ("capsule", "sphere")


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


def local_bounds(geometry: coal.CollisionGeometry) -> tuple[np.ndarray, float, np.ndarray,
                                                               np.ndarray]:
    """(centre, radius) of an enclosing sphere and (lo, hi) of the local AABB."""
    geometry.computeLocalAABB()
    box = geometry.aabb_local
    lo, hi = np.array(box.min_), np.array(box.max_)
    c = 0.5 * (lo + hi)
    r = float(geometry.aabb_radius)
    return c, r, lo, hi


def surface_samples(geometry: coal.CollisionGeometry, kind: str) -> np.ndarray:
    """Points on (or enclosing-tight around) a shape, in its local frame."""
    if kind == "mesh":
        return np.asarray(geometry.vertices(), dtype=float).reshape(-1, 3)
    if kind == "convex":
        return np.asarray(geometry.points(), dtype=float).reshape(-1, 3)
    if kind == "sphere":
        r = float(geometry.radius)
        return np.vstack([np.eye(3) * r, -np.eye(3) * r])
    if kind in ("capsule", "cylinder"):
        r, h = float(geometry.radius), float(geometry.halfLength)
        ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        ring = np.c_[r * np.cos(ang), r * np.sin(ang), np.zeros(16)]
        up = np.array([0.0, 0.0, h])
        if kind == "capsule":
            tips = np.array([[0.0, 0.0, h + r], [0.0, 0.0, -h - r]])
            return np.vstack([ring + up, ring - up, tips])
        return np.vstack([ring + up, ring - up])
    if kind == "box":
        hs = np.asarray(geometry.halfSide, dtype=float)
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        corners: np.ndarray = signs * hs
        return corners
    _, _, lo, hi = local_bounds(geometry)
    signs = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    box: np.ndarray = lo + signs * (hi - lo)
    return box


def fit_capsule(points: np.ndarray, min_radius: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """The capsule (p0, p1, radius) along the principal axis of ``points``
    (k, 3) that encloses all of them, radius >= ``min_radius`` (m).

    Axis: the principal direction through the centroid. Radius: the largest
    distance of a point from that axis. Ends: the shortest segment on the
    axis whose capsule still contains every point (point i needs the segment
    to reach within ``sqrt(r² − ρᵢ²)`` of its projection). A short cluster
    becomes a sphere around the middle, its radius re-measured to enclose.
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    if P.shape[0] == 0:
        raise InputError("fit_capsule: no points")
    c = P.mean(axis=0)
    X = P - c
    if P.shape[0] >= 2 and float(np.abs(X).max()) > 0:
        _, _, Vt = np.linalg.svd(X, full_matrices=False)
        u = Vt[0]
    else:
        u = np.array([0.0, 0.0, 1.0])
    t = X @ u
    perp = X - t[:, None] * u
    rho = np.linalg.norm(perp, axis=1)
    r = max(float(rho.max()), min_radius)
    slack = np.sqrt(np.maximum(r * r - rho * rho, 0.0))
    a = float(np.min(t + slack))
    b = float(np.max(t - slack))
    if a > b:
        a = b = 0.5 * (a + b)
    p0, p1 = c + a * u, c + b * u
    # re-measure (covers the sphere case and rounding)
    ab = p1 - p0
    L2 = float(ab @ ab)
    s = np.clip(((P - p0) @ ab) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(P.shape[0])
    d = np.linalg.norm(P - (p0 + s[:, None] * ab), axis=1)
    return p0, p1, max(r, float(d.max()), min_radius)


def _sizes(geometry: coal.CollisionGeometry) -> list[tuple[str, np.ndarray]]:
    """The size parameters of a primitive (radius, half length, half sides)."""
    out = []
    if isinstance(geometry, coal.Sphere | coal.Capsule | coal.Cylinder | coal.Cone):
        out.append(("radius", np.asarray(geometry.radius, dtype=float)))
    if isinstance(geometry, coal.Capsule | coal.Cylinder | coal.Cone):
        out.append(("halfLength", np.asarray(geometry.halfLength, dtype=float)))
    if isinstance(geometry, coal.Box):
        out.append(("halfSide", np.asarray(geometry.halfSide, dtype=float)))
    return out


def make_shape(name: str, link: str, joint_id: int, joint_name: str,
               geometry: coal.CollisionGeometry, placement: np.ndarray,
               p0: np.ndarray | None = None, p1: np.ndarray | None = None,
               radius: float = 0.0) -> RobotShape:
    """A checked :class:`RobotShape`: ``geometry`` at ``placement`` (4, 4) in the
    frame of joint ``joint_id``; a capsule or sphere without ``p0``/``p1`` gets
    its segment from its placement. InputError for a half-space, a placement
    or a size that is NaN, inf or beyond ±MAX_EXTENT, or a negative size."""
    kind = shape_kind(geometry)
    if kind == "halfspace":
        raise InputError(f"shape {name!r}: a half-space cannot be a robot part")
    if not (np.abs(placement) <= MAX_EXTENT).all():  # NaN compares False
        raise InputError(f"shape {name!r} on {link!r}: its placement is NaN, inf or beyond "
                         f"±{MAX_EXTENT:g} m")
    for attr, size in _sizes(geometry):
        if not ((size >= 0.0) & (size <= MAX_EXTENT)).all():
            raise InputError(f"shape {name!r} on {link!r}: {attr} {size} is negative, "
                             "NaN or out of range")
    c, r, lo, hi = local_bounds(geometry)
    R, t = placement[:3, :3], placement[:3, 3]
    if kind in ("capsule", "sphere") and p0 is None:
        h = float(geometry.halfLength) if kind == "capsule" else 0.0
        p0 = t - h * R[:, 2]
        p1 = t + h * R[:, 2]
        radius = float(geometry.radius)
    return RobotShape(
        name=name, link=link, joint_id=joint_id, joint_name=joint_name, geometry=geometry,
        placement=np.array(placement, dtype=float), kind=kind, radius=float(radius),
        p0=np.zeros(3) if p0 is None else np.array(p0, dtype=float),
        p1=np.zeros(3) if p1 is None else np.array(p1, dtype=float),
        bound_center=R @ c + t, bound_radius=r, aabb=(lo, hi),
    )


def resolve_frame(model: pin.Model, robot_name: str, frame: str | int
                  ) -> tuple[int, np.ndarray, str]:
    """(joint id, placement (4, 4) of ``frame`` in that joint's frame, link name)
    of a frame or joint name, or of a joint id; FrameError if it is not in the model."""
    if isinstance(frame, int | np.integer) and not isinstance(frame, bool):
        jid = int(frame)
        if not 0 <= jid < model.njoints:
            raise FrameError(f"joint id {jid} is not in robot {robot_name!r} "
                             f"(0..{model.njoints - 1})")
        return jid, np.eye(4), str(model.names[jid])
    if not isinstance(frame, str):
        raise InputError(f"frame: expected a frame/joint name or a joint id, got {frame!r}")
    if model.existFrame(frame):
        f = model.frames[model.getFrameId(frame)]
        return int(f.parentJoint), np.array(f.placement.homogeneous), frame
    if model.existJointName(frame):
        return int(model.getJointId(frame)), np.eye(4), frame
    raise FrameError(f"frame {frame!r} is not in robot {robot_name!r}; known frames: "
                     + ", ".join(sorted({f.name for f in model.frames})))
