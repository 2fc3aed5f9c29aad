"""Where the camera looks from, and the stage it looks at (background, floor, grid).

The scene under ``/taskqp`` is shifted so that the centre of the task
(robot, goals, obstacles, ghost path) sits at meshcat's origin, which is the
point the default camera orbits and looks at; the camera is placed to frame
that region in a 4:3 page. World coordinates are metres, z up; meshcat's
camera node is y up (``position`` (x, z, −y) relative to the orbit point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import meshcat.geometry as mg
import numpy as np

from taskqp.viz import style
from taskqp.viz.canvas import Canvas

__all__ = ["Camera", "View", "choose_view", "draw_stage"]

CAMERA_PATH = "/Cameras/default/rotated/<object>"
FOV = 40.0  # vertical field of view, degrees


@dataclass(frozen=True)
class Camera:
    """Where the viewer's camera looks from: ``eye`` and ``target`` (world, m),
    vertical field of view ``fov`` (degrees), up = world z."""

    eye: np.ndarray
    target: np.ndarray
    fov: float

    def project(self, points: Any, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (k, 2) (x right, y down) of world points (k, 3)
        in a ``width`` × ``height`` page; NaN behind the camera."""
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        f = self.target - self.eye
        f = f / np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        d = P - self.eye
        z = d @ f
        tan = math.tan(math.radians(self.fov) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_ndc = (d @ r) / (z * tan * width / height)
            y_ndc = (d @ u) / (z * tan)
        px = np.column_stack([(x_ndc + 1) * 0.5 * width, (1 - y_ndc) * 0.5 * height])
        px[z <= 0] = np.nan
        return px


@dataclass(frozen=True)
class View:
    """A framing of the scene: the camera, the centre (m) shifted to meshcat's
    origin, the radius (m) of the framed region (the scene's size, which sizes
    markers) and the lowest framed height (m)."""

    camera: Camera
    centre: np.ndarray
    radius: float
    zmin: float


def _segment_hits_sphere(a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float) -> bool:
    """Whether the segment a–b passes through the ball (c, r) (b itself outside it)."""
    d = b - a
    L2 = float(d @ d)
    if L2 <= 0.0 or float((b - c) @ (b - c)) <= r * r:
        return False
    s = min(1.0, max(0.0, float((c - a) @ d) / L2))
    foot = a + s * d
    return float((foot - c) @ (foot - c)) < r * r


def choose_view(pts: np.ndarray, base: np.ndarray, body: np.ndarray,
                blockers: Sequence[tuple[np.ndarray, float]]) -> View:
    """Frame the world points ``pts`` (k, 3).

    The camera looks at the task from beside the line from the robot's
    ``base`` to the centre (40° off it, or further round when the balls
    ``blockers`` would hide points of the robot's ``body`` from there), from
    high above for a flat scene (a planar arm).
    """
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = hi - lo
    margin = max(0.03, 0.05 * float(np.linalg.norm(extent)))
    radius = max(0.25, 0.5 * float(np.linalg.norm(extent)) + margin)
    centre = 0.5 * (lo + hi)
    u = centre[:2] - base[:2]
    forward = math.atan2(u[1], u[0]) if np.linalg.norm(u) > 1e-6 else 0.0
    flatness = float(extent[2]) / max(float(max(extent[0], extent[1])), 1e-9)
    s = min(1.0, max(0.0, (flatness - 0.3) / 0.5))
    el = math.radians(60.0 + s * (26.0 - 60.0))
    tan_v = math.tan(math.radians(FOV) / 2) * 0.85  # 15 % margin
    tan_h = tan_v * 4.0 / 3.0
    rel = np.vstack([pts - centre, margin * np.vstack([np.eye(3), -np.eye(3)])])
    best: tuple[int, np.ndarray, float] | None = None
    for off in (40, -40, 70, -70, 110, -110, 150, -150):
        az = forward + math.radians(off)
        direction = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el),
                              math.sin(el)])
        # the closest distance at which every point fits in a 4:3 view
        right = np.cross(-direction, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, -direction)
        need = (np.maximum(np.abs(rel @ right) / tan_h, np.abs(rel @ up) / tan_v)
                + rel @ direction)
        dist = max(float(need.max()), 2.0 * margin)
        eye = centre + dist * direction
        hidden = sum(_segment_hits_sphere(eye, p, c, r) for p in body for c, r in blockers)
        if best is None or hidden < best[0]:
            best = (hidden, direction, dist)
        if hidden == 0:
            break
    assert best is not None
    _, direction, dist = best
    camera = Camera(eye=centre + dist * direction, target=centre.copy(), fov=FOV)
    return View(camera=camera, centre=centre, radius=radius, zmin=float(lo[2]))


def _nice_step(extent: float) -> float:
    """A 1/2/5 × 10^k grid spacing giving about 10-20 cells over ``extent``."""
    raw = extent / 12.0
    k = 10.0 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * k:
            return m * k
    return 10 * k


def draw_stage(canvas: Canvas, view: View) -> None:
    """Send the camera, the background and a floor with a grid for ``view``, and
    shift the scene so that its centre is at meshcat's orbit point."""
    centre, radius = view.centre, view.radius
    camera = canvas.vis[CAMERA_PATH]
    off = view.camera.eye - centre
    dist = float(np.linalg.norm(off))
    # Camera and background first: a browser that connects later gets the
    # scene in this order, and these are what a screenshot needs soonest.
    camera.set_property("position", [float(off[0]), float(off[2]), float(-off[1])])
    camera.set_property("fov", view.camera.fov)
    camera.set_property("far", float(max(100.0, 20 * dist)))
    canvas.vis["/Grid"].set_property("visible", False)
    canvas.vis["/Axes"].set_property("visible", False)
    canvas.vis["/Background"].set_property("top_color", list(style.BACKGROUND_TOP))
    canvas.vis["/Background"].set_property("bottom_color", list(style.BACKGROUND_BOTTOM))
    canvas.set_transform(style.ROOT, style.homogeneous(np.eye(3), -centre))
    z = min(0.0, view.zmin) - 0.004 * radius
    step = _nice_step(2.0 * radius)
    half = math.ceil(2.5 * radius / step) * step
    cx, cy = round(centre[0] / step) * step, round(centre[1] / step) * step
    segs = []
    for s in np.arange(-half, half + 0.5 * step, step):
        segs += [[cx + s, cy - half, z], [cx + s, cy + half, z],
                 [cx - half, cy + s, z], [cx + half, cy + s, z]]
    grid = np.asarray(segs, dtype=np.float32).T
    canvas.set_object(f"{style.ROOT}/floor/grid",
                      mg.LineSegments(mg.PointsGeometry(grid),
                                      style.material(style.GRID_COLOR, kind="line")))
    zf = z - 0.001 * radius
    quad = np.array([[cx - half, cy - half, zf], [cx + half, cy - half, zf],
                     [cx + half, cy + half, zf], [cx - half, cy + half, zf]])
    canvas.set_object(f"{style.ROOT}/floor/plane", style.SceneObject(
        "Mesh", mg.TriangularMeshGeometry(quad, np.array([[0, 1, 2], [0, 2, 3]])),
        style.material(style.FLOOR_COLOR, kind="basic")))
    canvas.set_object(f"{style.ROOT}/axes", mg.triad(0.12 * radius))
