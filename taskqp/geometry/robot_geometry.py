"""The robot's collision geometry: which shapes ride on which links.

A :class:`RobotGeometry` is a list of :class:`RobotShape` — one coal geometry
each, rigidly attached to the body of one pinocchio joint at a fixed
placement (:mod:`taskqp.geometry.robot_shapes`) — built from one of three
sources (:mod:`taskqp.geometry.geometry_sources`):

* ``"urdf"``: the URDF collision elements (``robot.collision_model``, a
  pinocchio GeometryModel). With ``merge_capsules=True`` (default) a
  cylinder whose two flat ends carry spheres of its radius — how Franka's
  ``panda_collision.urdf`` writes capsules — becomes one coal Capsule.
* ``"dh"``: the link capsules of a DH table (``robot.capsules``).
* ``"fitted"``: one capsule per link enclosing that link's collision (or
  visual) geometry: axis = principal axis of the link's vertices, radius =
  largest distance from it, ends the shortest that still enclose every
  vertex. Links without geometry get a capsule of ``radius`` from their
  joint's origin to the next joint's origin (``fit="joints"`` does this for
  every link).

``source="auto"`` takes ``"dh"`` when the robot has DH capsules, else
``"urdf"`` when it has collision elements, else ``"fitted"`` from joints.

Missing geometry is an error: a URDF whose collision elements could not be
read (a mesh file missing: pinocchio then loads no collision model at all)
raises a RobotError naming the link and the file, for ``"auto"``, ``"urdf"``
and ``"fitted"`` (``fit="collision"``/``"visual"``) — instead of silently
standing 5 cm capsules between the joint origins in for the real links.
``missing="fit"`` opts in to those capsules, with a warning.

The user can then :meth:`~RobotGeometry.add_capsule` / ``add_sphere`` /
``add_box`` / ``add_cylinder`` / :meth:`~RobotGeometry.add` any coal geometry,
:meth:`~RobotGeometry.remove` a shape, :meth:`~RobotGeometry.override` all
shapes of a link, and :meth:`~RobotGeometry.exclude` (or ``include``) links.
Shapes are positioned in the frame named by ``frame`` (any pinocchio frame —
a link, a joint, the tool — or a joint id); they move with that frame's
parent joint.

Shapes on the fixed base (pinocchio joint 0, "universe") cannot move away
from anything: they are dropped unless ``include_fixed=True``, and even then
:mod:`taskqp.geometry.distance` uses them only for the clearance, never as obstacle
avoidance points.

Per cycle, :meth:`RobotGeometry.update` (after ``robot.update(q)``) reads the
world placement of each joint carrying a shape once (a loop over those joints,
not over shapes, through cached element proxies of ``data.oMi``) and computes
every shape's origin, capsule segment ends and bounding sphere centre in one
batched product; rotations and coal transforms are formed lazily, only when
something reads them (:mod:`taskqp.geometry.distance` hands the robot's placements to
pinocchio directly and needs neither for its primitive and mesh pairs).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, Literal

import coal
import numpy as np
import pinocchio as pin

from taskqp.errors import FrameError, InputError
from taskqp.geometry.geometry_sources import (
    MeshMode,
    Missing,
    SegmentPart,
    check_geometry_loaded,
    dh_parts,
    fitted_parts,
    urdf_parts,
)
from taskqp.geometry.robot_shapes import (
    RobotShape,
    fit_capsule,
    homogeneous,
    make_shape,
    resolve_frame,
    shape_kind,
)
from taskqp.model.robot import Robot
from taskqp.spatial import quaternion_to_matrix, z_to_direction
from taskqp.validation import as_float, as_quaternion, as_vector

log = logging.getLogger("taskqp.geometry.robot_geometry")

__all__ = ["RobotGeometry", "RobotShape", "fit_capsule", "shape_kind"]

Source = Literal["auto", "urdf", "dh", "fitted", "none"]


class RobotGeometry:
    """The robot's collision shapes and their world poses (see the module docstring).

    Parameters
    ----------
    robot : Robot
    source : "auto" | "urdf" | "dh" | "fitted" | "none"
        Where the shapes come from; ``"none"`` starts empty (add your own).
    merge_capsules : bool
        URDF: merge cylinder + two end spheres into one capsule.
    fit : "collision" | "visual" | "joints"
        For ``source="fitted"``: the geometry whose vertices are enclosed, or
        capsules between consecutive joint origins.
    radius : float
        Radius (m) of capsules fitted between joint origins.
    padding : float
        Added to every capsule/sphere radius (m), e.g. a safety margin.
    exclude : iterable of str
        Links (or shape or joint names) to leave out from the start.
    include_fixed : bool
        Keep shapes on the fixed base (joint 0) for the clearance.
    missing : "raise" | "fit"
        When the URDF's collision (or, for ``fit="visual"``, visual) geometry
        could not be read (a mesh file missing): ``"raise"`` (default) a
        RobotError naming the link and the file; ``"fit"`` capsules of
        ``radius`` between joint origins instead, with a warning.
    meshes : "hull" | "exact"
        URDF triangle-mesh collision elements: the triangles themselves
        (default) or their convex hulls (conservative distances, ~30× cheaper;
        see :mod:`taskqp.geometry.geometry_sources`), e.g.
        ``ObstacleAvoidance(..., geometry={"meshes": "hull"})``.
    """

    def __init__(
        self,
        robot: Robot,
        source: Source = "auto",
        *,
        merge_capsules: bool = True,
        fit: Literal["collision", "visual", "joints"] = "collision",
        radius: float = 0.05,
        padding: float = 0.0,
        exclude: Iterable[str] = (),
        include_fixed: bool = False,
        missing: Missing = "raise",
        meshes: MeshMode = "exact",
    ) -> None:
        self.robot = robot
        self.model = robot.model
        self.padding = as_float("padding", padding, minimum=0.0)
        self.include_fixed = bool(include_fixed)
        self._shapes: list[RobotShape] = []
        self.version = 0
        self._built_version = -1
        self._stamp = 0
        rad = as_float("radius", radius, minimum=0.0, strict=True)
        if meshes not in ("hull", "exact"):
            raise InputError(f"RobotGeometry: meshes must be 'hull' or 'exact', got {meshes!r}")
        if source == "auto":
            if robot.capsules:
                source = "dh"
            elif robot.collision_model is not None and robot.collision_model.ngeoms > 0:
                source = "urdf"
            else:
                check_geometry_loaded(robot, "collision", missing)
                source = "fitted"
                fit = "joints"
        elif source == "urdf" and check_geometry_loaded(robot, "collision", missing):
            source, fit = "fitted", "joints"
        elif source == "fitted" and fit in ("collision", "visual") and check_geometry_loaded(
                robot, "visual" if fit == "visual" else "collision", missing):
            fit = "joints"
        elif missing not in ("raise", "fit"):
            raise InputError(f"RobotGeometry: missing must be 'raise' or 'fit', got {missing!r}")
        if source == "dh":
            parts = dh_parts(robot)
        elif source == "urdf":
            if robot.collision_model is None:
                raise InputError(f"RobotGeometry: robot {robot.name!r} has no URDF collision "
                                 "elements (source='urdf')")
            parts = urdf_parts(robot, robot.collision_model, merge_capsules, self.padding,
                               meshes)
        elif source == "fitted":
            parts = fitted_parts(robot, fit, rad)
        elif source == "none":
            parts = []
        else:
            raise InputError(f"RobotGeometry: source must be 'auto', 'urdf', 'dh', 'fitted' or "
                             f"'none', got {source!r}")
        for part in parts:
            if isinstance(part, SegmentPart):
                self._capsule(part.name, part.link, part.joint_id, part.frame, part.p0, part.p1,
                              part.radius)
            else:
                self._append(part.name, part.link, part.joint_id, part.geometry, part.placement)
        self.source = source
        for item in exclude:
            self.exclude(item)

    # ---------------------------------------------------------- building
    def _resolve(self, frame: str | int) -> tuple[int, np.ndarray, str]:
        """(joint id, frame placement in the joint frame (4, 4), link name)."""
        return resolve_frame(self.model, self.robot.name, frame)

    def _unique_name(self, name: str) -> str:
        names = {s.name for s in self._shapes}
        if name not in names:
            return name
        k = 1
        while f"{name}_{k}" in names:
            k += 1
        return f"{name}_{k}"

    def _append(self, name: str, link: str, jid: int, geometry: coal.CollisionGeometry,
                placement: np.ndarray, p0: np.ndarray | None = None,
                p1: np.ndarray | None = None, radius: float = 0.0) -> RobotShape | None:
        if jid == 0 and not self.include_fixed:
            log.info("RobotGeometry: shape %r is on the fixed base; left out", name)
            return None
        shape = make_shape(name, link, jid, str(self.model.names[jid]), geometry, placement, p0,
                           p1, radius)
        shape.name = self._unique_name(name)
        self._shapes.append(shape)
        self.version += 1
        return shape

    def _capsule(self, name: str, link: str, jid: int, frame_M: np.ndarray, p0: np.ndarray,
                 p1: np.ndarray, radius: float) -> RobotShape | None:
        """A capsule (sphere when p0 == p1) given in a frame at ``frame_M`` in the joint frame."""
        R_f, t_f = frame_M[:3, :3], frame_M[:3, 3]
        a, b = R_f @ p0 + t_f, R_f @ p1 + t_f
        r = radius + self.padding
        L = float(np.linalg.norm(b - a))
        if L > 1e-12:
            geom = coal.Capsule(r, L)
            M = homogeneous(z_to_direction(b - a), 0.5 * (a + b))
        else:
            geom = coal.Sphere(r)
            M = homogeneous(np.eye(3), a)
        return self._append(name, link, jid, geom, M, a, b, r)

    # --------------------------------------------------------------- API
    def add(self, name: str, frame: str | int, geometry: coal.CollisionGeometry,
            placement: Any = None, *, link: str | None = None) -> RobotShape | None:
        """Attach any coal geometry at ``placement`` (4×4 or pin.SE3, default
        identity) in ``frame``; returns the new shape (None if it is on the
        fixed base and ``include_fixed`` is False)."""
        if not isinstance(geometry, coal.CollisionGeometry):
            raise InputError(f"shape {name!r}: geometry must be a coal CollisionGeometry, got "
                             f"{type(geometry).__name__}")
        jid, M_f, lk = self._resolve(frame)
        if placement is None:
            P = np.eye(4)
        elif isinstance(placement, pin.SE3):
            P = np.array(placement.homogeneous)
        else:
            P = np.asarray(placement, dtype=float)
            if P.shape != (4, 4) or not np.all(np.isfinite(P)):
                raise InputError(f"shape {name!r}: placement must be a finite 4x4 matrix")
        return self._append(name, link or lk, jid, geometry, M_f @ P)

    def add_capsule(self, frame: str | int, p0: Any, p1: Any, radius: float, *,
                    name: str | None = None, link: str | None = None) -> RobotShape | None:
        """A capsule around the segment ``p0``–``p1`` (m, in ``frame``), radius > 0 (m)."""
        a = as_vector("p0", p0, 3)
        b = as_vector("p1", p1, 3)
        r = as_float("radius", radius, minimum=0.0, strict=True)
        jid, M, lk = self._resolve(frame)
        return self._capsule(name or f"{lk}_capsule", link or lk, jid, M, a, b, r)

    def add_sphere(self, frame: str | int, center: Any, radius: float, *,
                   name: str | None = None, link: str | None = None) -> RobotShape | None:
        """A sphere at ``center`` (m, in ``frame``), radius > 0 (m)."""
        c = as_vector("center", center, 3)
        r = as_float("radius", radius, minimum=0.0, strict=True)
        jid, M, lk = self._resolve(frame)
        return self._capsule(name or f"{lk}_sphere", link or lk, jid, M, c, c, r)

    def add_box(self, frame: str | int, center: Any, size: Any,
                quaternion: Any = (1.0, 0.0, 0.0, 0.0), *, name: str | None = None,
                link: str | None = None) -> RobotShape | None:
        """A box of full edge lengths ``size`` (3,) m at ``center``/``quaternion`` in ``frame``."""
        c = as_vector("center", center, 3)
        s = as_vector("size", size, 3)
        if not np.all(s > 0):
            raise InputError(f"size: every edge length must be > 0, got {s.tolist()}")
        R = quaternion_to_matrix(as_quaternion("quaternion", quaternion))
        return self.add(name or f"{frame}_box", frame, coal.Box(*s.tolist()), homogeneous(R, c),
                        link=link)

    def add_cylinder(self, frame: str | int, p0: Any, p1: Any, radius: float, *,
                     name: str | None = None, link: str | None = None) -> RobotShape | None:
        """A flat-ended cylinder with axis ``p0``–``p1`` (m, in ``frame``), radius > 0 (m)."""
        a = as_vector("p0", p0, 3)
        b = as_vector("p1", p1, 3)
        r = as_float("radius", radius, minimum=0.0, strict=True)
        L = float(np.linalg.norm(b - a))
        if L <= 1e-12:
            raise InputError("add_cylinder: p0 and p1 coincide (zero length)")
        M = homogeneous(z_to_direction(b - a), 0.5 * (a + b))
        return self.add(name or f"{frame}_cylinder", frame, coal.Cylinder(r, L), M, link=link)

    def _matching(self, key: str) -> list[RobotShape]:
        return [s for s in self._shapes if key in (s.name, s.link, s.joint_name)]

    def remove(self, name: str) -> None:
        """Remove the shape called ``name`` (or every shape of the link ``name``)."""
        hit = self._matching(name)
        if not hit:
            raise FrameError(f"RobotGeometry: no shape or link called {name!r}; shapes: "
                             + ", ".join(self.names))
        self._shapes = [s for s in self._shapes if s not in hit]
        self.version += 1

    def override(self, link: str, kind: Literal["capsule", "sphere", "box", "cylinder"],
                 **params: Any) -> RobotShape | None:
        """Replace every shape of ``link`` by one new shape given in that link's
        frame, e.g. ``override("panda_link5", "capsule", p0=..., p1=..., radius=...)``."""
        adders: dict[str, Callable[..., RobotShape | None]] = {
            "capsule": self.add_capsule, "sphere": self.add_sphere, "box": self.add_box,
            "cylinder": self.add_cylinder}
        if kind not in adders:
            raise InputError(f"override: kind must be one of {sorted(adders)}, got {kind!r}")
        self._resolve(link)
        self._shapes = [s for s in self._shapes if s.link != link]
        self.version += 1
        return adders[kind](link, link=link, **params)

    def exclude(self, *names: str) -> None:
        """Leave links (or shapes, or all shapes of a joint) out of distance queries."""
        self._set_enabled(names, False)

    def include(self, *names: str) -> None:
        """Undo :meth:`exclude`."""
        self._set_enabled(names, True)

    def _set_enabled(self, names: Sequence[str], value: bool) -> None:
        for n in names:
            hit = self._matching(n)
            if not hit:
                raise FrameError(f"RobotGeometry: no shape, link or joint called {n!r}; links: "
                                 + ", ".join(self.links))
            for s in hit:
                s.enabled = value
        self.version += 1

    @property
    def shapes(self) -> list[RobotShape]:
        """A copy of the shape list."""
        return list(self._shapes)

    @property
    def shapes_view(self) -> list[RobotShape]:
        """The shape list itself (do not modify; use add/remove/override)."""
        return self._shapes

    @property
    def names(self) -> list[str]:
        return [s.name for s in self._shapes]

    @property
    def links(self) -> list[str]:
        """Link names, in order of first appearance."""
        return list(dict.fromkeys(s.link for s in self._shapes))

    def __len__(self) -> int:
        return len(self._shapes)

    def __iter__(self) -> Iterator[RobotShape]:
        return iter(self._shapes)

    def __getitem__(self, i: int) -> RobotShape:
        return self._shapes[i]

    def __repr__(self) -> str:
        return (f"RobotGeometry({self.robot.name!r}, source={self.source!r}, "
                f"{len(self._shapes)} shapes on {len(self.links)} links)")

    # ----------------------------------------------------------- per cycle
    def _build(self) -> None:
        """Pack the shape tables into arrays (after any add/remove/exclude)."""
        sh = self._shapes
        n = len(sh)
        self._jid = np.array([s.joint_id for s in sh], dtype=np.int64)
        self._joints = sorted(set(self._jid.tolist()))
        slot = {j: k for k, j in enumerate(self._joints)}
        # row of each shape's joint in the stacked joint placements _H
        self._slot = np.array([slot[j] for j in self._jid.tolist()], dtype=np.intp)
        self._Rl = np.array([s.placement[:3, :3] for s in sh]).reshape(n, 3, 3)
        # local points per shape, homogeneous (n, 4, 4): [origin of the coal
        # frame, p0, p1, bound centre], each row (x, y, z, 1)
        self._loc_h = np.ones((n, 4, 4))
        self._loc_h[:, :, :3] = np.array([[s.placement[:3, 3], s.p0, s.p1, s.bound_center]
                                          for s in sh]).reshape(n, 4, 3)
        self.radius = np.array([s.radius for s in sh], dtype=float)
        self.bound_radius = np.array([s.bound_radius for s in sh], dtype=float)
        self.enabled = np.array([s.enabled for s in sh], dtype=bool)
        self.segment_like = np.array([s.segment_like for s in sh], dtype=bool)
        links = self.links
        index = {lk: i for i, lk in enumerate(links)}
        self.link_index = np.array([index[s.link] for s in sh], dtype=np.int64)
        self.joint_ids = self._jid
        self._H = np.zeros((len(self._joints), 4, 4))  # world placements of those joints
        self._H[:, 3, 3] = 1.0
        self._oMi: tuple[Any, list[Any]] | None = None  # (data, [oMi[j] for j in _joints])
        self._tf = [coal.Transform3s() for _ in sh]
        self._tf_stamp = [-1] * n
        self._R = np.zeros((n, 3, 3))
        self._R_stamp = -1
        self._world_h = np.zeros((n, 4, 4))
        self._t = self._world_h[:, 0, :3]
        self._A = self._world_h[:, 1, :3]
        self._B = self._world_h[:, 2, :3]
        self._centers = self._world_h[:, 3, :3]
        self._pending: Any = None  # pinocchio data whose placements update() has not read yet
        self._built_version = self.version

    def ensure_built(self) -> None:
        if self._built_version != self.version:
            self._build()

    def update(self, robot: Robot | None = None) -> None:
        """Mark the world poses of every shape for this cycle (``robot.update(q)``
        must have run). They are read from ``robot.kinematics.oMi`` on first access,
        so a cycle that needs none of them (primitive pairs only, whose narrow
        phase pinocchio places itself) costs nothing: translations ``t`` (n, 3),
        segment ends ``A``, ``B`` (n, 3) (capsules/spheres; m), bounding sphere
        centres ``centers`` (n, 3) and rotations ``R`` (n, 3, 3). Read them
        before the robot moves to another configuration."""
        if self._built_version != self.version:  # (ensure_built, inlined: every cycle)
            self._build()
        self._pending = (robot or self.robot).kinematics  # oMi alone (no frames)
        self._stamp += 1

    def _read_placements(self) -> None:
        data, self._pending = self._pending, None
        src = self._oMi
        if src is None or src[0] is not data:
            # element proxies of data.oMi: they read the current placement on
            # access (and keep data alive), ~5x cheaper than indexing oMi each cycle
            oMi = data.oMi
            src = self._oMi = (data, [oMi[j] for j in self._joints])
        H = self._H
        for k, M in enumerate(src[1]):  # one read per joint that carries shapes
            H[k] = M.homogeneous
        # all four local points of every shape in one batched product:
        # (n, 4, 4) @ (n, 4, 4), rows x_h -> (H x_h)^T
        np.matmul(self._loc_h, H[self._slot].transpose(0, 2, 1), out=self._world_h)

    def _world(self, view: np.ndarray) -> np.ndarray:
        if self._pending is not None:
            self._read_placements()
        return view

    @property
    def t(self) -> np.ndarray:
        """World origins (n, 3) of the shapes' coal frames (m)."""
        return self._world(self._t)

    @property
    def A(self) -> np.ndarray:
        """World segment start (n, 3) of capsules/spheres (m)."""
        return self._world(self._A)

    @property
    def B(self) -> np.ndarray:
        """World segment end (n, 3) of capsules/spheres (m)."""
        return self._world(self._B)

    @property
    def centers(self) -> np.ndarray:
        """World bounding-sphere centres (n, 3) (m)."""
        return self._world(self._centers)

    @property
    def R(self) -> np.ndarray:
        """World rotations (n, 3, 3) of the shapes' coal frames for the current cycle."""
        if self._pending is not None:
            self._read_placements()
        if self._R_stamp != self._stamp:
            np.matmul(self._H[self._slot, :3, :3], self._Rl, out=self._R)
            self._R_stamp = self._stamp
        return self._R

    def transform(self, i: int) -> coal.Transform3s:
        """The coal world transform of shape ``i`` for the current cycle (written lazily)."""
        tf = self._tf[i]
        if self._tf_stamp[i] != self._stamp:
            tf.setRotation(self.R[i])
            tf.setTranslation(self.t[i])
            self._tf_stamp[i] = self._stamp
        return tf

    def world_aabb(self, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box (lo, hi) of the (masked) shapes' bounding spheres, m."""
        c, r = self.centers, self.bound_radius
        if mask is not None:
            c, r = c[mask], r[mask]
        if c.shape[0] == 0:
            return np.full(3, math.inf), np.full(3, -math.inf)
        return (c - r[:, None]).min(axis=0), (c + r[:, None]).max(axis=0)
