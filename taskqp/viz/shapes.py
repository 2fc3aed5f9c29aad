"""Triangle meshes of the shapes meshcat 0.3.2 has no primitive for.

meshcat's three.js primitives are boxes, spheres and y-axis cylinders; the
viewer draws capsules (robot links, obstacles), closed cylinders and cones
along their own axis, and tubes round a polyline (paths: WebGL draws lines
one pixel wide whatever their ``linewidth``). Every solid of revolution here
is built about the local z axis, so :func:`taskqp.spatial.z_to_direction`
places it. Vertices (N, 3) are float64 metres, triangles (M, 3) uint32,
counter-clockwise seen from outside.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from taskqp.spatial import z_to_direction

__all__ = ["capsule_mesh", "capsule_profile", "cone_z", "cylinder_z", "revolve", "tube_mesh"]


def revolve(profile: Sequence[tuple[float, float]], n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about the local z axis.

    ``profile`` lists (z, radius) from one end to the other; radius 0 is a
    pole. Repeating a profile point gives a sharp edge (separate normals).
    """
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([np.cos(phi), np.sin(phi)])
    verts: list[np.ndarray] = []
    rows: list[tuple[int, int]] = []  # (start index, count) of each profile entry
    count = 0
    for z, r in profile:
        if r <= 0.0:
            verts.append(np.array([[0.0, 0.0, z]]))
            rows.append((count, 1))
            count += 1
        else:
            verts.append(np.column_stack([r * ring, np.full(n, z)]))
            rows.append((count, n))
            count += n
    faces: list[np.ndarray] = []
    j = np.arange(n)
    jn = (j + 1) % n
    for (a, na), (b, nb) in itertools.pairwise(rows):
        if na == 1 and nb == 1:
            continue
        if na == 1:
            faces.append(np.column_stack([np.full(n, a), b + jn, b + j]))
        elif nb == 1:
            faces.append(np.column_stack([a + j, a + jn, np.full(n, b)]))
        else:
            faces.append(np.column_stack([a + j, a + jn, b + jn]))
            faces.append(np.column_stack([a + j, b + jn, b + j]))
    return np.vstack(verts), np.vstack(faces).astype(np.uint32)


def capsule_profile(length: float, radius: float, k: int = 7) -> list[tuple[float, float]]:
    """Profile of a capsule along z from 0 to ``length`` (hemispheres beyond)."""
    prof = []
    for a in np.linspace(-np.pi / 2, 0.0, k):
        prof.append((radius * np.sin(a), radius * np.cos(a)))
    for a in np.linspace(0.0, np.pi / 2, k):
        prof.append((length + radius * np.sin(a), radius * np.cos(a)))
    prof[0] = (-radius, 0.0)
    prof[-1] = (length + radius, 0.0)
    return prof


def capsule_mesh(p0: Any, p1: Any, radius: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and triangles (M, 3) of a capsule around the segment p0–p1."""
    a, b = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    L = float(np.linalg.norm(b - a))
    V, F = revolve(capsule_profile(L, radius), n)
    R = z_to_direction(b - a) if L > 1e-12 else np.eye(3)
    return V @ R.T + a, F


def cylinder_z(length: float, radius: float, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along z from 0 to ``length``."""
    return revolve([(0.0, 0.0), (0.0, radius), (0.0, radius), (length, radius),
                    (length, radius), (length, 0.0)], n)


def cone_z(length: float, radius: float, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A closed cone along z, base (``radius``) at 0, tip at ``length``."""
    return revolve([(0.0, 0.0), (0.0, radius), (0.0, radius), (length, 0.0)], n)


def tube_mesh(points: np.ndarray, radius: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A tube (open ends) of ``radius`` around a short polyline (k, 3), k >= 2.

    The rings are oriented by one reference axis per polyline (the world axis
    least aligned with it), which is twist-free for the short chunks drawn here.
    """
    P = np.asarray(points, dtype=float)
    k = P.shape[0]
    T = np.gradient(P, axis=0)
    norms = np.linalg.norm(T, axis=1)
    T = np.where(norms[:, None] > 1e-12, T / np.maximum(norms, 1e-300)[:, None],
                 np.array([1.0, 0.0, 0.0]))
    ref = np.eye(3)[int(np.argmin(np.abs(T.sum(axis=0))))]
    N = ref - (T @ ref)[:, None] * T
    nn = np.linalg.norm(N, axis=1)
    bad = nn < 1e-6
    if np.any(bad):  # a tangent along the reference: use another axis there
        alt = np.eye(3)[(int(np.argmax(ref)) + 1) % 3]
        N[bad] = alt - (T[bad] @ alt)[:, None] * T[bad]
        nn[bad] = np.linalg.norm(N[bad], axis=1)
    N /= nn[:, None]
    B = np.cross(T, N)
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.cos(phi)[None, :, None] * N[:, None, :] + np.sin(phi)[None, :, None] * B[:, None, :]
    V = P[:, None, :] + radius * ring
    a = (np.arange(k - 1)[:, None] * n + np.arange(n)[None, :]).reshape(-1)
    b = (np.arange(k - 1)[:, None] * n + (np.arange(n)[None, :] + 1) % n).reshape(-1)
    F = np.concatenate([np.column_stack([a, b, b + n]), np.column_stack([a, b + n, a + n])])
    return V.reshape(-1, 3), F.astype(np.uint32)
