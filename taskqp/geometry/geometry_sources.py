"""Where a robot's collision shapes come from: URDF collision elements, DH
capsules, or capsules fitted to the links.

Each source returns the parts to attach, in order, as :class:`SegmentPart`
(a capsule, or a sphere when ``p0 == p1``, around a segment given in a frame
of the carrying joint) or :class:`GeometryPart` (any coal geometry at a
placement in the joint frame); :class:`~taskqp.geometry.robot_geometry.RobotGeometry`
turns them into shapes (padding, unique names, the fixed-base rule):

* :func:`urdf_parts`: the URDF collision elements (a pinocchio
  GeometryModel). With ``merge=True`` a cylinder whose two flat ends carry
  spheres of its radius — how Franka's ``panda_collision.urdf`` writes
  capsules — becomes one capsule.
* :func:`dh_parts`: the link capsules of a DH table (``robot.capsules``).
* :func:`fitted_parts`: one capsule per link enclosing that link's
  collision (or visual) geometry (:func:`~taskqp.geometry.robot_shapes.fit_capsule`);
  links without geometry get a capsule of ``radius`` from their joint's
  origin to the next joint's origin (``fit="joints"`` does this for every link).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import coal
import numpy as np
import pinocchio as pin

from taskqp.errors import InputError
from taskqp.geometry.robot_shapes import fit_capsule, resolve_frame, shape_kind, surface_samples
from taskqp.model.robot import Robot

__all__ = ["GeometryPart", "Part", "SegmentPart", "dh_parts", "fitted_parts", "urdf_parts"]


@dataclass(frozen=True, eq=False)
class SegmentPart:
    """A capsule around ``p0``–``p1`` (a sphere when they coincide), radius
    ``radius`` (m, before padding), given in a frame placed at ``frame`` (4, 4)
    in the frame of joint ``joint_id``."""

    name: str
    link: str
    joint_id: int
    frame: np.ndarray
    p0: np.ndarray
    p1: np.ndarray
    radius: float


@dataclass(frozen=True, eq=False)
class GeometryPart:
    """A coal geometry at ``placement`` (4, 4) in the frame of joint ``joint_id``."""

    name: str
    link: str
    joint_id: int
    geometry: Any
    placement: np.ndarray


Part = SegmentPart | GeometryPart


def dh_parts(robot: Robot) -> list[Part]:
    """The link capsules of a DH robot (capsules of radius 0 are left out)."""
    if not robot.capsules:
        raise InputError(f"RobotGeometry: robot {robot.name!r} has no DH capsules "
                         "(source='dh')")
    parts: list[Part] = []
    for spec in robot.capsules:
        jid, M, link = resolve_frame(robot.model, robot.name, spec.joint)
        if float(spec.radius) <= 0:
            continue
        parts.append(SegmentPart(f"{link}_capsule", link, jid, M, np.asarray(spec.p0, float),
                                 np.asarray(spec.p1, float), float(spec.radius)))
    return parts


def _base_name(name: str) -> str:
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() and head else name


def _end_sphere(objs: list[Any], i: int, end: np.ndarray, r: float, tol: float,
                taken: list[bool], found: list[int]) -> int | None:
    """The sphere of radius ``r`` on the body of cylinder ``objs[i]`` centred
    within ``tol`` of ``end`` and not used yet, or None."""
    go = objs[i]
    for j, other in enumerate(objs):
        og = other.geometry
        if (j != i and not taken[j] and j not in found
                and isinstance(og, coal.Sphere)
                and other.parentJoint == go.parentJoint
                and other.parentFrame == go.parentFrame
                and abs(float(og.radius) - r) <= 1e-9 * max(r, 1.0)
                and np.linalg.norm(np.array(other.placement.translation) - end) <= tol):
            return j
    return None


def urdf_parts(robot: Robot, gm: pin.GeometryModel, merge: bool, padding: float) -> list[Part]:
    """The collision elements of ``gm``; ``merge``: cylinder + two end spheres
    as one capsule. ``padding`` (m) grows the spheres and capsules kept as they
    are (merged capsules are padded as every segment part is)."""
    model = robot.model
    objs = list(gm.geometryObjects)
    used = [False] * len(objs)
    parts: list[Part] = []
    if merge:
        for i, go in enumerate(objs):
            g = go.geometry
            if not isinstance(g, coal.Cylinder) or used[i]:
                continue
            M = np.array(go.placement.homogeneous)
            axis, c = M[:3, 2], M[:3, 3]
            r, h = float(g.radius), float(g.halfLength)
            # URDF rpy rounding tilts some axes by ~1e-3 rad: match the
            # end spheres within 2 % of the capsule's size
            tol = max(1e-6, 0.02 * (h + r))
            found: list[int] = []
            for end in (c - h * axis, c + h * axis):
                j = _end_sphere(objs, i, end, r, tol, used, found)
                if j is not None:
                    found.append(j)
            if len(found) == 2:
                used[i] = used[found[0]] = used[found[1]] = True
                link = str(model.frames[go.parentFrame].name)
                # the segment joins the sphere centres (they are what the URDF's capsule is made of)
                a = np.array(objs[found[0]].placement.translation)
                b = np.array(objs[found[1]].placement.translation)
                parts.append(SegmentPart(_base_name(go.name), link, int(go.parentJoint),
                                         np.eye(4), a, b, r))
    for i, go in enumerate(objs):
        if used[i]:
            continue
        link = str(model.frames[go.parentFrame].name)
        g = go.geometry
        M = np.array(go.placement.homogeneous)
        if padding > 0 and isinstance(g, coal.Sphere):
            g = coal.Sphere(float(g.radius) + padding)
        elif padding > 0 and isinstance(g, coal.Capsule):
            g = coal.Capsule(float(g.radius) + padding, 2 * float(g.halfLength))
        parts.append(GeometryPart(go.name, link, int(go.parentJoint), g, M))
    return parts


def fitted_parts(robot: Robot, fit: str, radius: float) -> list[Part]:
    """One capsule per link around its ``fit`` ("collision" or "visual")
    geometry; capsules of ``radius`` (m) between joint origins for the links
    without any (every link with ``fit="joints"``)."""
    model = robot.model
    gm = None
    if fit == "collision":
        gm = robot.collision_model
    elif fit == "visual":
        gm = robot.visual_model
    elif fit != "joints":
        raise InputError(f"fit: expected 'collision', 'visual' or 'joints', got {fit!r}")
    per_link: dict[tuple[int, str], list[np.ndarray]] = {}
    if gm is not None:
        for go in gm.geometryObjects:
            g = go.geometry
            pts = surface_samples(g, shape_kind(g))
            M = np.array(go.placement.homogeneous)
            link = str(model.frames[go.parentFrame].name)
            key = (int(go.parentJoint), link)
            per_link.setdefault(key, []).append(pts @ M[:3, :3].T + M[:3, 3])
    parts: list[Part] = []
    covered = {jid for jid, _ in per_link}
    for (jid, link), chunks in per_link.items():
        p0, p1, r = fit_capsule(np.vstack(chunks))
        parts.append(SegmentPart(f"{link}_fitted", link, jid, np.eye(4), p0, p1, r))
    # links without geometry: joint origin -> child joint origins
    for jid in range(1, model.njoints):
        if jid in covered:
            continue
        children = [c for c in range(1, model.njoints) if model.parents[c] == jid]
        ends = [np.array(model.jointPlacements[c].translation) for c in children]
        if not ends:
            ends = [np.array(f.placement.translation) for f in model.frames
                    if f.parentJoint == jid and f.type != pin.FrameType.JOINT]
        # no offset to any child (e.g. intersecting wrist axes): a sphere
        far = max(ends, key=lambda e: float(np.linalg.norm(e)), default=np.zeros(3))
        name = str(model.names[jid])
        parts.append(SegmentPart(f"{name}_fitted", name, jid, np.eye(4), np.zeros(3), far,
                                 radius))
    return parts
