"""Obstacles in the scene: their shapes, their motion, and the points the camera frames.

Every obstacle of a task's ``obstacles`` list is drawn under
``/taskqp/obstacles/<i>_<name>`` in ``obstacle.color`` ((r, g, b[, a]),
default red, translucent): spheres, boxes, capsules, cylinders, planes (a
square round the scene's centre), convex and triangle meshes, point clouds
(per-point ``colors`` (N, 3), else shaded by height). A node follows the
obstacle's pose (``position`` m, ``rotation`` (3, 3)); a point cloud whose
points are replaced is sent again, and recorded as a series of snapshots.
Obstacles are read by duck typing, so any object with these attributes is
drawn; one of a shape this module does not know is skipped with a warning.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import meshcat.geometry as mg
import numpy as np

from taskqp.spatial import z_to_direction
from taskqp.viz import style
from taskqp.viz.canvas import Canvas
from taskqp.viz.shapes import capsule_profile, cylinder_z, revolve

__all__ = ["ObstacleView", "blockers", "obstacle_points"]

MAX_SNAPSHOTS = 60  # point-cloud snapshots kept in a recording (the last one is replaced)

_AXES = np.vstack([np.eye(3), -np.eye(3)])


@dataclass
class _Item:
    obs: Any
    path: str
    kind: str
    rgb: tuple[float, float, float]
    version: Any = None
    points_base: Any = None
    snapshots: int = 0


class ObstacleView:
    """The obstacles ``obstacles`` in the scene (built at construction)."""

    def __init__(self, canvas: Canvas, obstacles: Sequence[Any]) -> None:
        self.canvas = canvas
        self.items: list[_Item] = []
        for i, obs in enumerate(obstacles):
            path = f"{style.ROOT}/obstacles/{i}_{style.safe_name(getattr(obs, 'name', 'obstacle'))}"
            rgba = style.rgba(getattr(obs, "color", None), style.OBSTACLE_COLOR)
            item = _Item(obs, path, type(obs).__name__, rgba[:3])
            shape = self._shape(item, rgba)
            if shape is False:
                warnings.warn(f"taskqp.viz: obstacle {obs!r} of type {item.kind} is not drawn",
                              RuntimeWarning, stacklevel=3)
                continue
            if shape is not None:
                canvas.set_object(f"{path}/shape", shape)
            self.items.append(item)

    def _shape(self, item: _Item, rgba: tuple[float, float, float, float]) -> Any:
        """The object of an obstacle's shape (local frame), None for a point cloud
        (drawn per snapshot), False for a shape that cannot be drawn."""
        obs, kind = item.obs, item.kind
        opacity = rgba[3] if rgba[3] < 1.0 else style.OBSTACLE_OPACITY
        order = style.ORDER["translucent"]
        if kind == "Sphere":
            return style.solid(mg.Sphere(float(obs.radius)), rgba, opacity, order,
                               transparent=True)
        if kind == "Box":
            return style.solid(mg.Box([float(s) for s in obs.size]), rgba, opacity, order,
                               transparent=True)
        if kind in ("Capsule", "Cylinder"):
            L, r = float(obs.length), float(obs.radius)
            V, F = (revolve(capsule_profile(L, r), 32) if kind == "Capsule"
                    else cylinder_z(L, r, 32))
            return style.mesh(V - [0.0, 0.0, L / 2], F, rgba, opacity)
        if kind == "Plane":
            h = 1.2 * self.canvas.scale
            quad = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
            return style.mesh(quad, np.array([[0, 1, 2], [0, 2, 3]]), rgba,
                              rgba[3] if rgba[3] < 1.0 else style.PLANE_OPACITY)
        if hasattr(obs, "vertices") and hasattr(obs, "triangles"):
            return style.mesh(np.asarray(obs.vertices), np.asarray(obs.triangles), rgba, opacity)
        if kind == "PointCloud" or hasattr(obs, "points"):
            item.kind = "PointCloud"
            return None
        return False

    def frame(self) -> None:
        for item in self.items:
            self._frame(item)

    def _frame(self, item: _Item) -> None:
        canvas, obs = self.canvas, item.obs
        version = getattr(obs, "version", None)
        if version is not None and version == item.version and not canvas.drawing:
            return
        item.version = version
        if item.kind == "Plane":
            n = np.asarray(obs.normal, dtype=float)
            c = canvas.centre
            p0 = c - (float(n @ c) - float(obs.offset)) * n
            p0 = p0 + 0.0015 * canvas.scale * n  # just inside the solid side, off the floor
            canvas.place(item.path, style.homogeneous(z_to_direction(n), p0))
            return
        canvas.place(item.path, style.homogeneous(np.asarray(obs.rotation, dtype=float),
                                                  np.asarray(obs.position, dtype=float)))
        if item.kind == "PointCloud":
            self._cloud_frame(item)

    def _cloud_frame(self, item: _Item) -> None:
        canvas, pts = self.canvas, item.obs.points
        base = pts.base if getattr(pts, "base", None) is not None else pts
        if base is item.points_base:
            return
        item.points_base = base
        n = item.snapshots
        limit = MAX_SNAPSHOTS if canvas.recording else 1
        if n >= limit:
            n -= 1  # beyond the limit the last snapshot is replaced
        else:
            item.snapshots = n + 1
            if n:
                canvas.place(f"{item.path}/cloud_{n - 1}", style.hidden(np.zeros(3)), force=True)
        path = f"{item.path}/cloud_{n}"
        canvas.set_object(path, self._cloud_object(item.obs, item.rgb))
        canvas.place(path, np.eye(4), force=True)

    def _cloud_object(self, obs: Any, rgb: tuple[float, float, float]) -> style.SceneObject:
        P = np.asarray(obs.points, dtype=np.float32).reshape(-1, 3)
        C: np.ndarray | None = None
        colors = getattr(obs, "colors", None)
        if colors is not None:
            C = np.asarray(colors, dtype=np.float32).reshape(-1, 3)
            if C.shape[0] != P.shape[0]:
                C = None
            elif C.size and C.max() > 1.0:
                C = C / 255.0
        if C is None:  # shaded by height
            if P.shape[0] and np.ptp(P[:, 2]) > 1e-9:
                s = (P[:, 2] - P[:, 2].min()) / np.ptp(P[:, 2])
            else:
                s = np.zeros(P.shape[0], dtype=np.float32)
            lo, hi = np.asarray(rgb) * 0.55, np.minimum(1.0, np.asarray(rgb) * 1.15 + 0.1)
            C = (lo[None, :] + s[:, None] * (hi - lo)[None, :]).astype(np.float32)
        scale = self.canvas.scale
        size = float(getattr(obs, "resolution", 0.0) or 0.0)
        size = min(max(size * 0.6, 0.006 * scale), 0.03 * scale)
        return style.SceneObject("Points", mg.PointsGeometry(P.T, C.T.astype(np.float32)),
                                 mg.PointsMaterial(size=size))


def _bounding_sphere(obs: Any) -> tuple[np.ndarray, float] | None:
    """An obstacle's finite, non-empty bounding sphere (centre, radius m), else None."""
    method = getattr(obs, "bounding_sphere", None)
    if not callable(method):
        return None
    c, r = method()
    if not (np.isfinite(r) and r > 0):
        return None
    return np.asarray(c, dtype=float), float(r)


def blockers(obstacles: Sequence[Any]) -> list[tuple[np.ndarray, float]]:
    """Balls (centre, radius m) round the obstacles that can hide the robot from the camera."""
    return [b for b in map(_bounding_sphere, obstacles) if b is not None]


def obstacle_points(obs: Any) -> list[np.ndarray]:
    """World points on an obstacle's surface, for framing the camera (none for planes)."""
    kind = type(obs).__name__
    R = np.asarray(getattr(obs, "rotation", np.eye(3)), dtype=float)
    p = np.asarray(getattr(obs, "position", np.zeros(3)), dtype=float)
    if kind == "Sphere":
        return list(p + float(obs.radius) * _AXES)
    if kind == "Box":
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        return list((0.5 * corners * np.asarray(obs.size)) @ R.T + p)
    if kind in ("Capsule", "Cylinder"):
        ends = [np.asarray(obs.p0, dtype=float), np.asarray(obs.p1, dtype=float)]
        return [e + float(obs.radius) * a for e in ends for a in _AXES]
    if hasattr(obs, "vertices"):
        V = np.asarray(obs.vertices, dtype=float)[:: max(1, len(obs.vertices) // 500)]
        return list(V @ R.T + p)
    if kind == "PointCloud" or hasattr(obs, "world_points"):
        P = np.asarray(obs.world_points(), dtype=float)
        return list(P[:: max(1, P.shape[0] // 2000)])
    ball = _bounding_sphere(obs)
    return [] if ball is None else list(ball[0] + ball[1] * _AXES)
