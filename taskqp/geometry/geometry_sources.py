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
  capsules — becomes one capsule. Triangle meshes are used as they are
  (``meshes="exact"``, the default) or, with ``meshes="hull"``, as their
  convex hulls: a hull encloses its link, so its distance to anything is at
  most the mesh's (conservative: an obstacle kept off the hull is off the
  link, but one inside a concavity of the link counts as touching), and coal's
  GJK on a hull of a few hundred vertices takes ~5 µs where the BVH mesh
  distance takes 100–200 µs (UR5 links against a box). The hulls are fatter
  than concave links (the UR5's upper arm between its joint housings), so a
  scene tuned on the meshes may need its ρ₀ or ρ_s revisited.
* :func:`dh_parts`: the link capsules of a DH table (``robot.capsules``).
* :func:`fitted_parts`: one capsule per link enclosing that link's
  collision (or visual) geometry (:func:`~taskqp.geometry.robot_shapes.fit_capsule`);
  links without geometry get a capsule of ``radius`` from their joint's
  origin to the next joint's origin (``fit="joints"`` does this for every link).

Missing geometry is an error: when a URDF robot's collision (or visual)
GeometryModel could not be read — pinocchio gives none at all when one mesh
file is missing — :func:`unread_geometry` compares the file's elements with
what was loaded and :func:`check_geometry_loaded` raises a RobotError naming
the link and the mesh file. Fitting capsules between joint origins instead
(5 cm by default, whatever the real links are) is the caller's explicit choice
(``RobotGeometry(robot, missing="fit")``).
"""

from __future__ import annotations

import logging
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import coal
import numpy as np
import pinocchio as pin

from taskqp.errors import InputError, ObstacleError, RobotError
from taskqp.geometry.meshes import convex_hull_geometry
from taskqp.geometry.robot_shapes import fit_capsule, resolve_frame, shape_kind, surface_samples
from taskqp.model.robot import Robot

log = logging.getLogger("taskqp.geometry.robot_geometry")

__all__ = ["GeometryPart", "MeshMode", "Missing", "Part", "SegmentPart", "check_geometry_loaded",
           "dh_parts", "fitted_parts", "unread_geometry", "urdf_parts"]

#: What to do when a URDF's collision geometry could not be read: "raise" a
#: RobotError (default) or "fit" capsules between joint origins (with a warning).
Missing = Literal["raise", "fit"]
#: How a URDF's triangle-mesh collision elements are used: "exact" (the triangles,
#: default) or their convex "hull" (conservative, ~30x cheaper distances).
MeshMode = Literal["hull", "exact"]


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


def urdf_parts(robot: Robot, gm: pin.GeometryModel, merge: bool, padding: float,
               meshes: MeshMode = "exact") -> list[Part]:
    """The collision elements of ``gm``; ``merge``: cylinder + two end spheres
    as one capsule. ``padding`` (m) grows the spheres and capsules kept as they
    are (merged capsules are padded as every segment part is). ``meshes``: a
    triangle mesh as its convex hull (``"hull"``, module docstring; a flat mesh,
    which has none, stays a mesh) or as it is (``"exact"``)."""
    if meshes not in ("hull", "exact"):
        raise InputError(f"RobotGeometry: meshes must be 'hull' or 'exact', got {meshes!r}")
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
        elif meshes == "hull" and isinstance(g, coal.BVHModelBase):
            g = _hull_of(go.name, g)
        parts.append(GeometryPart(go.name, link, int(go.parentJoint), g, M))
    return parts


def _hull_of(name: str, mesh: Any) -> Any:
    """The convex hull of a coal triangle mesh (its vertices are already scaled by the
    URDF's ``scale``), or the mesh itself when it has no volume (logged)."""
    V = np.asarray(mesh.vertices(), dtype=float).reshape(-1, 3)
    try:
        return convex_hull_geometry(V, f"collision mesh {name!r}")
    except ObstacleError as exc:
        log.info("RobotGeometry: %s; the triangle mesh is used as it is", exc)
        return mesh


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


# ------------------------------------------------------------ missing geometry
def _package_dirs() -> list[Path]:
    """The folders the loader resolves mesh paths against: example-robot-data's
    share folder (catalogue robots) and ``ROS_PACKAGE_PATH``."""
    roots: list[Path] = []
    try:
        from taskqp.model import catalog

        roots.append(catalog.erd_share())
    except (ImportError, RobotError):  # example-robot-data not installed
        pass
    roots += [Path(d) for d in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if d]
    return roots


def _mesh_candidates(filename: str) -> list[Path]:
    """Where pinocchio looks for the mesh ``filename`` (``package://PKG/REST``:
    DIR/PKG/REST; a relative path: DIR/PATH; for each DIR of :func:`_package_dirs`)."""
    if filename.startswith(("package://", "model://")):
        rest = filename.split("://", 1)[1]
        return [root / rest for root in _package_dirs()]
    if filename.startswith("file://"):
        return [Path(filename[len("file://"):])]
    path = Path(filename)
    if path.is_absolute():
        return [path]
    return [root / path for root in _package_dirs()]


def unread_geometry(robot: Robot, kind: Literal["collision", "visual"] = "collision"
                    ) -> list[tuple[str, str]]:
    """``(link, what)`` for the ``<collision>`` (or ``<visual>``) meshes of the
    robot's URDF that its GeometryModel lacks because that model could not be
    read (pinocchio loads none of it when one mesh file is missing): ``what``
    names each mesh file that cannot be found (else each mesh, or the elements,
    that could not be read). Empty when the model was read, the robot has no
    URDF (DH tables, robots built in code) or the URDF has no such element."""
    gm = robot.collision_model if kind == "collision" else robot.visual_model
    source = Path(robot.source) if robot.source else None
    if gm is not None or source is None or source.suffix.lower() != ".urdf" \
            or not source.is_file():
        return []
    try:
        root = ET.parse(source).getroot()
    except (ET.ParseError, OSError):  # the loader parsed it: nothing we can add
        return []
    missing: list[tuple[str, str]] = []
    unread: list[tuple[str, str]] = []
    first: str | None = None
    for link in root.iter("link"):
        name = link.get("name", "?")
        for element in link.findall(kind):
            first = first or name
            mesh = element.find("geometry/mesh")
            filename = None if mesh is None else mesh.get("filename")
            if filename is None:
                continue
            if any(c.is_file() for c in _mesh_candidates(filename)):
                unread.append((name, f"mesh file {filename!r} could not be read"))
                continue
            what = f"mesh file {filename!r} is missing"
            beside = source.parent / filename
            if not Path(filename).is_absolute() and "://" not in filename and beside.is_file():
                what += (f" (there is one beside the URDF, {str(beside)!r}, but relative mesh "
                         "paths are resolved against the package folders, not the URDF's "
                         "folder: write the path as an absolute one or package://)")
            missing.append((name, what))
    if missing or unread:
        return missing or unread
    return [] if first is None else [(first, f"its <{kind}> elements could not be read")]


def check_geometry_loaded(robot: Robot, kind: Literal["collision", "visual"],
                          missing: Missing) -> bool:
    """RobotError when the robot's URDF has ``kind`` geometry that was not read
    (:func:`unread_geometry`), unless ``missing == "fit"``: then a warning, and
    True (the caller fits capsules between joint origins). False when nothing is missing."""
    if missing not in ("raise", "fit"):
        raise InputError(f"RobotGeometry: missing must be 'raise' or 'fit', got {missing!r}")
    lost = unread_geometry(robot, kind)
    if not lost:
        return False
    listed = "; ".join(f"link {link!r}: {what}" for link, what in lost[:4])
    more = f" (and {len(lost) - 4} more)" if len(lost) > 4 else ""
    text = (f"robot {robot.name!r} (URDF {robot.source!r}): the {kind} geometry could not be "
            f"loaded — {listed}{more}")
    if missing == "raise":
        raise RobotError(f"{text}. Obstacle avoidance would not see the real links: provide "
                         "the mesh files, or pass missing='fit' (RobotGeometry(robot, "
                         "missing='fit'), ObstacleAvoidance(..., geometry={'missing': 'fit'})) "
                         "to use capsules fitted between the joint origins instead")
    log.warning("%s; missing='fit': capsules between the joint origins stand in for every "
                "link (they do not enclose the real links)", text)
    return True
