"""Point-cloud pairs: exact capsule/sphere distances to the points
(:class:`~taskqp.geometry.point_cloud.PointCloud` with ``method="kdtree"``,
through the voxel grid of :mod:`taskqp.geometry.cloud_grid`), and the box of
the cloud an octree query needs (the octree is rebuilt from the points inside
it).

Per cycle and cloud: the capsule axes (cloud frame) and their reach (radius +
horizon) mark the grid cells near the robot; the cloud returns the points in
those cells (every point within reach of an axis is among them), each with the
segments its cell was marked for; one distance per such (point, axis) pair (or,
for a dense wall, matrix products over all of them) gives the nearest point of
each axis. The result is the exact minimum over the points of ``|p − axis| − r``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from taskqp.geometry.cloud_kdtree import AxisSamples
from taskqp.geometry.narrow_phase import Batch, Entry, NormalRule, Witness
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry

__all__ = ["CELL_FACTOR", "CloudBatch", "SamplingPlan", "cloud_box", "cloud_segments",
           "first_of_runs", "segment_points_distance"]

EPS_AXIS = 1e-12  # m: a cloud point this close to a capsule axis has no direction
#: Grid cell size as a fraction of the median reach (radius + horizon) of the robot shapes
#: (finer cells: fewer candidate pairs per cycle, more cells to mark when the robot moves).
CELL_FACTOR = 0.25


def segment_points_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Distances (k,) of points (k, 3) to segments a–b ((k, 3) or (3,)) and the
    closest points on the segments (k, 3), m."""
    d = b - a
    L2 = np.einsum("...i,...i->...", d, d)
    w = points - a
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(L2 > 0, np.einsum("...i,...i->...", w, d) / np.where(L2 > 0, L2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    foot = a + t[..., None] * d
    diff = points - foot
    return np.sqrt(np.einsum("ij,ij->i", diff, diff)), foot


def first_of_runs(sorted_keys: np.ndarray) -> np.ndarray:
    """Boolean mask of the first element of each run of equal keys."""
    first = np.empty(sorted_keys.size, dtype=bool)
    if sorted_keys.size:
        first[0] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    return first


class SamplingPlan:
    """The capsule/sphere shapes of the exact point-cloud query and their reach.

    Fixed per geometry version: every shape is rigid. ``reach`` (m) is each
    shape's radius plus the query horizon (a point farther from the shape's
    axis is beyond the horizon); ``cell`` (m) the grid's cell size,
    ``spacing`` when given, else :data:`CELL_FACTOR` times the median reach.
    (The name is historical: the KD-tree query it planned sampled the axes.)
    """

    def __init__(self, geometry: RobotGeometry, horizon: float, spacing: float | None) -> None:
        idx = np.flatnonzero(geometry.enabled & geometry.segment_like)
        self.idx = idx
        self.radius = geometry.radius[idx]
        self.reach = self.radius + horizon
        finite = self.reach[np.isfinite(self.reach)]
        if spacing is not None:
            self.cell = float(spacing)
        elif finite.size:
            self.cell = CELL_FACTOR * float(np.median(finite))
        else:
            self.cell = 1.0  # every point is a candidate: the cell size does not matter
        shapes = geometry.shapes_view
        p0 = np.array([shapes[i].p0 for i in idx.tolist()]).reshape(-1, 3)
        p1 = np.array([shapes[i].p1 for i in idx.tolist()]).reshape(-1, 3)
        self.samples = AxisSamples(np.linalg.norm(p1 - p0, axis=1), self.reach)


class CloudBatch(Batch):
    """Exact point-cloud rows (KD-tree path), as arrays over the shapes found."""

    __slots__ = ("foot", "n", "p_obs", "radius")

    def __init__(self, dl: list[float], best: dict[int, Entry], pairs: int, foot: np.ndarray,
                 p_obs: np.ndarray, n: np.ndarray, radius: np.ndarray) -> None:
        super().__init__(dl, best)
        self.pairs = pairs
        self.foot, self.p_obs, self.n, self.radius = foot, p_obs, n, radius

    def witness(self, payloads: list[Any], d: list[float], b: list[int],
                normals: NormalRule) -> Witness:
        return (self.foot[payloads], self.p_obs[payloads], self.n[payloads],
                self.radius[payloads], 0)


def cloud_box(geom: RobotGeometry, cloud: PointCloud, idx: np.ndarray, horizon: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Box (cloud frame) holding every point within ``horizon`` of shapes ``idx``."""
    c, r = geom.centers[idx], geom.bound_radius[idx] + horizon
    lo, hi = (c - r[:, None]).min(axis=0), (c + r[:, None]).max(axis=0)
    if cloud.identity_pose:
        return lo, hi
    corners = np.array([[lo[0] if a else hi[0], lo[1] if b else hi[1], lo[2] if e else hi[2]]
                        for a in (0, 1) for b in (0, 1) for e in (0, 1)])
    local = (corners - cloud.position) @ cloud.rotation
    return local.min(axis=0), local.max(axis=0)


def cloud_segments(geom: RobotGeometry, plan: SamplingPlan, j: int, cloud: PointCloud,
                   horizon: float, rho0: float, gkey: list[int], n_o: int
                   ) -> tuple[CloudBatch | None, float]:
    """Exact capsule/sphere distances to the points of cloud ``j`` (voxel grid,
    :mod:`taskqp.geometry.cloud_grid`) and the bound of the shapes with no point
    within ``horizon``; ``gkey``/``n_o`` group the rows."""
    hz = horizon
    A = geom.A[plan.idx]
    B = geom.B[plan.idx]
    moved = not cloud.identity_pose
    if moved:  # work in the cloud frame
        Rc, tc = cloud.rotation, cloud.position
        A = (A - tc) @ Rc
        B = (B - tc) @ Rc
    sel, p_obs, dl, foot = cloud.nearest(A, B, plan.reach, plan.cell, plan.samples)
    if sel.size == 0:
        return None, hz
    n = foot - p_obs
    ok = dl > EPS_AXIS
    if ok.all():
        n /= dl[:, None]
    else:
        n[ok] /= dl[ok, None]
        n[~ok] = np.nan
    if moved:
        n = n @ Rc.T
        p_obs = p_obs @ Rc.T + tc
        foot = foot @ Rc.T + tc
    rr = plan.radius[sel]
    shapes = plan.idx[sel]
    # shapes with no point within the horizon contribute the bound H
    lb = hz if sel.size < plan.idx.size else math.inf
    # robot point = foot - r n, formed in the selection after any fallback
    d = (dl - rr).tolist()
    best = Batch.group(d, shapes.tolist(), [j] * len(d), gkey, n_o, rho0)
    return CloudBatch(d, best, plan.idx.size, foot, p_obs, n, rr), lb
