"""Point-cloud pairs: exact capsule/sphere distances to the points through a
KD-tree (:class:`~taskqp.geometry.point_cloud.PointCloud` with
``method="kdtree"``), and the box of the cloud a query needs (the index is
rebuilt from the points inside it).

The method (two rounds of KD-tree searches around samples of each capsule
axis) is described in :mod:`taskqp.geometry.distance`, *Point clouds*.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from taskqp.geometry.narrow_phase import Batch, Entry, NormalRule, Witness
from taskqp.geometry.point_cloud import PointCloud
from taskqp.geometry.robot_geometry import RobotGeometry

__all__ = ["CloudBatch", "SamplingPlan", "cloud_box", "cloud_segments", "first_of_runs",
           "segment_points_distance"]

EPS_AXIS = 1e-12  # m: a cloud point this close to a capsule axis has no direction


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
    """Axis samples of the capsule/sphere shapes for the point-cloud KD query.

    Fixed per geometry version: every shape is rigid, so its length, radius,
    sample count and search radii never change between cycles.
    """

    def __init__(self, geometry: RobotGeometry, horizon: float, spacing: float | None) -> None:
        idx = np.flatnonzero(geometry.enabled & geometry.segment_like)
        shapes = geometry.shapes_view
        p0 = np.array([shapes[i].p0 for i in idx.tolist()]).reshape(-1, 3)
        p1 = np.array([shapes[i].p1 for i in idx.tolist()]).reshape(-1, 3)
        L = np.linalg.norm(p1 - p0, axis=1)
        r = geometry.radius[idx]
        reach = r + horizon
        sp = 0.4 * reach if spacing is None else np.full(idx.size, spacing)
        # m intervals and m + 1 samples including both ends (a point whose
        # closest axis point is an end is then exactly that far from a sample)
        with np.errstate(invalid="ignore", divide="ignore"):
            m = np.where(L > 0, np.maximum(1, np.ceil(L / sp)), 0)
        m = np.where(np.isfinite(m), m, 1).astype(np.int64)
        s = np.where(m > 0, L / np.maximum(m, 1), 0.0)
        cnt = m + 1
        rep = np.repeat(np.arange(idx.size), cnt)
        start = np.repeat(np.cumsum(cnt) - cnt, cnt)
        self.idx = idx
        self.radius = r
        self.rep = rep
        self.starts = np.cumsum(cnt) - cnt
        self.frac = (np.arange(rep.size) - start) / np.maximum(m, 1)[rep]
        self.half_s2 = (0.25 * s * s)[rep]
        self.s_pos = (s > 0)[rep]
        self.Rq = np.sqrt(reach[rep] ** 2 + self.half_s2)
        self.Rq_max = float(self.Rq.max()) * (1.0 + 1e-12) if rep.size else 0.0
        self.Rq_shape = self.Rq[self.starts] if rep.size else np.zeros(0)
        L2 = L * L
        self.inv_L2 = np.where(L2 > 0, 1.0 / np.where(L2 > 0, L2, 1.0), 0.0)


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
    """Exact capsule/sphere distances to the points of cloud ``j`` (KD-tree,
    two rounds; see :mod:`taskqp.geometry.distance`) and the bound of the
    shapes with no point within ``horizon``; ``gkey``/``n_o`` group the rows."""
    hz = horizon
    A = geom.A[plan.idx]
    B = geom.B[plan.idx]
    moved = not cloud.identity_pose
    if moved:  # work in the cloud frame
        Rc, tc = cloud.rotation, cloud.position
        A = (A - tc) @ Rc
        B = (B - tc) @ Rc
    D = B - A
    rep = plan.rep
    S = A[rep] + plan.frac[:, None] * D[rep]
    Rmax = plan.Rq_max
    # one box per shape: its samples grown by their search radius
    st, Rs = plan.starts, plan.Rq_shape[:, None]
    tree, P = cloud.kdtree((np.minimum.reduceat(S, st, axis=0) - Rs,
                            np.maximum.reduceat(S, st, axis=0) + Rs))
    if tree is None:
        return None, hz
    e, nn = tree.query(S, k=1, distance_upper_bound=Rmax)
    hit = e <= plan.Rq
    hs = np.flatnonzero(hit)
    if hs.size == 0:
        return None, hz
    # round 1: exact axis distance of each sample's nearest point -> U per shape
    own = rep[hs]
    X = P[nn[hs]]
    t = np.einsum("ij,ij->i", X - A[own], D[own]) * plan.inv_L2[own]
    np.clip(t, 0.0, 1.0, out=t)
    W = X - (A[own] + t[:, None] * D[own])
    delta1 = np.sqrt(np.einsum("ij,ij->i", W, W))
    per_sample = np.full(rep.size, math.inf)
    per_sample[hs] = delta1
    U = np.minimum.reduceat(per_sample, plan.starts)  # samples are grouped by shape
    # round 2: every point with axis distance <= U lies within sqrt(U^2 + s^2/4)
    # of a sample whose own nearest point is at most that far
    R2 = np.sqrt(U[rep] ** 2 + plan.half_s2)
    ex = np.flatnonzero(hit & plan.s_pos & (e <= R2))
    sph = hs[~plan.s_pos[hs]]  # spheres: the nearest point is the answer
    if ex.size:
        lists = tree.query_ball_point(S[ex], R2[ex], return_sorted=False)
        lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=ex.size)
        found = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64,
                            count=int(lens.sum()))
        owners = np.concatenate((rep[sph], np.repeat(rep[ex], lens)))
        cands = np.concatenate((nn[sph], found))
    else:
        owners, cands = rep[sph], nn[sph]
    X = P[cands]
    t = np.einsum("ij,ij->i", X - A[owners], D[owners]) * plan.inv_L2[owners]
    np.clip(t, 0.0, 1.0, out=t)
    F = A[owners] + t[:, None] * D[owners]
    W = F - X
    delta = np.sqrt(np.einsum("ij,ij->i", W, W))
    order = np.lexsort((delta, owners))
    so = owners[order]
    first = order[first_of_runs(so)]
    sel = owners[first]
    dl = delta[first]
    n = W[first]
    ok = dl > EPS_AXIS
    n[ok] /= dl[ok, None]
    n[~ok] = np.nan
    p_obs = X[first]
    foot = F[first]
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
