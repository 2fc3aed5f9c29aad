"""Robots: a pinocchio model plus limits, collision geometry and a kinematics cache.

``load_robot(spec)`` builds a :class:`Robot` from a built-in name
(``"panda"``, ``"ur5"``, ``"drill_boom"``, ``"planar:N"``), a URDF file or a
DH table file (``robots/*.toml`` format, see :mod:`taskqp.model.dh`).

Kinematics are computed once per control cycle: :meth:`Robot.update` runs
forward kinematics, all joint Jacobians and the frame placements for a
configuration and every query for that same ``q`` reuses them. Jacobians are
world-aligned (pinocchio ``LOCAL_WORLD_ALIGNED``): rows ``[linear; angular]``,
linear velocity of the frame origin in m/s (or per m/s of a prismatic joint),
angular velocity in rad/s, both in world axes.
"""

from __future__ import annotations

import importlib.resources
import logging
import math
import site
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from taskqp.errors import FrameError, InputError, RobotError
from taskqp.validation import MAX_EXTENT, as_array, as_vector

log = logging.getLogger(__name__)

#: Velocity limit given to a revolute/continuous joint whose description has none (rad/s).
DEFAULT_VELOCITY = 1.0
#: ... and to a prismatic joint (m/s).
DEFAULT_PRISMATIC_VELOCITY = 0.5
#: Largest velocity limit taken from a description (rad/s or m/s); larger ones are "none".
MAX_VELOCITY = 1000.0

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_XYZQUAT_WXYZ = np.array([6, 3, 4, 5])  # SE3ToXYZQUAT gives (x, y, z, qx, qy, qz, qw)
# p @ _SKEW is the row-major flattened skew matrix S(p) = [[0, -z, y], [z, 0, -x], [-y, x, 0]]
_SKEW = np.zeros((3, 9))
_SKEW[2, 1] = _SKEW[0, 5] = _SKEW[1, 6] = -1.0
_SKEW[1, 2] = _SKEW[2, 3] = _SKEW[0, 7] = 1.0


def _erd_share() -> Path:
    """The ``share`` folder of example-robot-data (its URDFs and meshes)."""
    roots = [Path(sys.prefix), *map(Path, site.getsitepackages())]
    for root in roots:
        for cand in (
            root / "cmeel.prefix" / "share",
            *root.glob("lib/python*/site-packages/cmeel.prefix/share"),
        ):
            if (cand / "example-robot-data" / "robots").is_dir():
                return cand
    raise RobotError(
        "example-robot-data is not installed (pip install example-robot-data): "
        "the 'panda' and 'ur5' models come from it"
    )


def robots_dir() -> Path:
    """The folder of robot description files shipped with taskqp (``robots/``).

    Installed, it is the package ``taskqp.robots`` inside the wheel; run from
    a source checkout without installing, it is the repository's ``robots/``.
    """
    try:
        return Path(str(importlib.resources.files("taskqp.robots")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "robots"


class Robot:
    """A serial manipulator over a pinocchio model.

    Attributes follow ``shared/API.md``: ``model``, ``nq``, ``nv``,
    ``joint_names`` (length nv), ``lower``/``upper`` (nq, rad or m),
    ``velocity_limit`` (nv, rad/s or m/s), ``ee_frame``. ``collision_model``
    and ``visual_model`` are pinocchio GeometryModels when the description has
    them (URDF), else None; ``capsules`` lists the link capsules of DH robots.
    """

    def __init__(
        self,
        model: pin.Model,
        ee_frame: str,
        *,
        name: str = "robot",
        collision_model: pin.GeometryModel | None = None,
        visual_model: pin.GeometryModel | None = None,
        capsules: list[Any] | None = None,
        neutral: np.ndarray | None = None,
        source: str = "",
    ) -> None:
        self.model = model
        self.data = model.createData()
        self.name = name
        self.source = source
        self.collision_model = collision_model
        self.visual_model = visual_model
        self.capsules = list(capsules or [])
        self.nq = int(model.nq)
        self.nv = int(model.nv)
        if self.nv == 0:
            raise RobotError(f"{name}: the model has no joints (nv = 0): nothing to control")
        self._check_placements(model, name)
        names: list[str] = []
        for jid in range(1, model.njoints):
            names.extend([model.names[jid]] * model.joints[jid].nv)
        if len(names) != self.nv:
            raise RobotError(f"{name}: joint names do not match nv={self.nv}")
        self.joint_names = names
        self.lower = np.array(model.lowerPositionLimit, dtype=float)
        self.upper = np.array(model.upperPositionLimit, dtype=float)
        if np.any(self.lower > self.upper):
            raise RobotError(f"{name}: a lower joint limit is above its upper limit")
        # Joints whose type allows motion along a straight line (prismatic, m).
        self.prismatic = np.zeros(self.nv, dtype=bool)
        for jid in range(1, model.njoints):
            short = model.joints[jid].shortname()
            if "JointModelP" in short:
                j0 = model.joints[jid].idx_v
                self.prismatic[j0 : j0 + model.joints[jid].nv] = True
        self.velocity_limit = self._velocity_limits(model, name)
        #: held by a Controller while it evaluates a cycle (kinematics and tasks read and
        #: write ``data``): controllers sharing this robot in several threads take turns
        self.lock = threading.Lock()
        self._frame_ids: dict[str, int] = {}
        self.ee_frame = ee_frame
        self.frame_id(ee_frame)  # validates
        # support[j, k] is 1.0 when velocity k moves the body of joint j, else 0.0
        # (a float mask: point Jacobians multiply by it)
        self._support = np.zeros((model.njoints, self.nv))
        for jid in range(1, model.njoints):
            for anc in model.supports[jid]:
                if anc > 0:
                    j0 = model.joints[anc].idx_v
                    self._support[jid, j0 : j0 + model.joints[anc].nv] = 1.0
        self._neutral = None if neutral is None else self.check_configuration(neutral, "neutral")
        self._q = np.full(self.nq, np.nan)
        self._q_key = b""  # bytes of the configuration the cache holds ("" = none)

    def _velocity_limits(self, model: pin.Model, name: str) -> np.ndarray:
        """The model's joint velocity limits (nv,), every one finite and > 0.

        A description that leaves a limit out, or gives 0, a negative, NaN or
        infinite value (URDF ``velocity="0"`` is common for "unspecified"), gets
        :data:`DEFAULT_VELOCITY` (rad/s) or :data:`DEFAULT_PRISMATIC_VELOCITY`
        (m/s) for that joint, with a warning naming it: no joint is ever unbounded.
        """
        v = np.array(model.velocityLimit, dtype=float)
        bad = ~(np.isfinite(v) & (v > 0.0) & (v <= MAX_VELOCITY))
        if bad.any():
            v[bad] = np.where(self.prismatic[bad], DEFAULT_PRISMATIC_VELOCITY, DEFAULT_VELOCITY)
            joints = sorted(dict.fromkeys(self.joint_names[i] for i in np.flatnonzero(bad)))
            log.warning("%s: joint(s) %s have no usable velocity limit; using %g rad/s "
                        "(%g m/s prismatic): set robot.velocity_limit for the real ones", name,
                        ", ".join(joints[:8]) + (" ..." if len(joints) > 8 else ""),
                        DEFAULT_VELOCITY, DEFAULT_PRISMATIC_VELOCITY)
        return v

    @staticmethod
    def _check_placements(model: pin.Model, name: str) -> None:
        """RobotError for a joint or frame placement that is NaN/inf or beyond
        ±MAX_EXTENT m (a malformed file: kinematics would be NaN or meaningless)."""
        placed = [(str(model.names[j]), model.jointPlacements[j]) for j in range(model.njoints)]
        placed += [(str(f.name), f.placement) for f in model.frames]
        H = np.array([M.homogeneous for _, M in placed])
        bad = ~(np.abs(H) <= MAX_EXTENT).all(axis=(1, 2))  # NaN compares False
        if bad.any():
            which = placed[int(np.flatnonzero(bad)[0])][0]
            raise RobotError(f"{name}: the placement of {which!r} is NaN, inf or beyond "
                             f"±{MAX_EXTENT:g} m")

    # ------------------------------------------------------------------ set-up
    def frame_id(self, frame: str) -> int:
        """The pinocchio frame index of ``frame``; FrameError if unknown."""
        fid = self._frame_ids.get(frame) if isinstance(frame, str) else None
        if fid is not None:
            return fid
        if not isinstance(frame, str) or not self.model.existFrame(frame):
            known = sorted({f.name for f in self.model.frames})
            raise FrameError(
                f"frame {frame!r} is not in robot {self.name!r}; known frames: {', '.join(known)}"
            )
        fid = int(self.model.getFrameId(frame))
        self._frame_ids[frame] = fid
        return fid

    def joint_id(self, joint: str) -> int:
        """The pinocchio joint index of ``joint``; FrameError if unknown."""
        if not isinstance(joint, str) or not self.model.existJointName(joint):
            raise FrameError(f"joint {joint!r} is not in robot {self.name!r}")
        return int(self.model.getJointId(joint))

    @property
    def frame_names(self) -> list[str]:
        return [f.name for f in self.model.frames]

    def neutral(self) -> np.ndarray:
        """A valid configuration inside the joint limits (a preset posture for
        built-in robots, else pinocchio's neutral clipped to the limits and
        moved to mid-range for joints whose neutral sits on a limit)."""
        if self._neutral is not None:
            return self._neutral.copy()
        q = pin.neutral(self.model)
        mid = 0.5 * (self.lower + self.upper)
        finite = np.isfinite(mid)
        on_limit = (q <= self.lower) | (q >= self.upper)
        q = np.where(finite & on_limit, mid, q)
        clipped: np.ndarray = np.clip(q, self.lower, self.upper)
        return clipped

    def check_configuration(self, q: Any, name: str = "q") -> np.ndarray:
        """``q`` as a finite (nq,) float64 array, or InputError.

        A float64 array of the right shape is returned as it is (no copy).
        """
        if (
            isinstance(q, np.ndarray)
            and q.dtype == np.float64
            and q.shape == (self.nq,)
            and math.isfinite(q.sum())  # one reduction; huge-but-finite values take the slow path
        ):
            return q
        return as_vector(name, q, self.nq)

    # -------------------------------------------------------------- kinematics
    def update(self, q: np.ndarray) -> None:
        """FK, all joint Jacobians and frame placements for ``q`` (once per cycle).

        Skipped when ``q`` is the configuration of the previous call. ``q``
        must already be a validated (nq,) float array.
        """
        key = q.tobytes()
        if key == self._q_key:
            return
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        self._q = np.array(q, dtype=float)
        self._q_key = key

    def _ensure(self, q: Any) -> None:
        if q is None:
            if not self._q_key:
                raise InputError("q: no configuration given and none computed yet")
            return
        self.update(self.check_configuration(q))

    def frame_placement(self, q: Any, frame: str) -> pin.SE3:
        """World placement of ``frame`` at ``q`` (q=None: the cached cycle)."""
        fid = self.frame_id(frame)
        self._ensure(q)
        return self.data.oMf[fid]

    def frame_pose(self, q: Any, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """``(position (3,) m, quaternion (4,) scalar-first)`` of ``frame`` in the world."""
        xyzquat = pin.SE3ToXYZQUAT(self.frame_placement(q, frame))
        quat = xyzquat[_XYZQUAT_WXYZ]
        if quat[0] < 0:
            quat = -quat
        return xyzquat[:3], quat

    def frame_jacobian(self, q: Any, frame: str) -> np.ndarray:
        """(6, nv) world-aligned Jacobian of ``frame``: rows [linear; angular]."""
        fid = self.frame_id(frame)
        self._ensure(q)
        J: np.ndarray = pin.getFrameJacobian(self.model, self.data, fid, _LWA)
        return J if J.ndim == 2 else J.reshape(6, self.nv)  # pinocchio gives (6,) when nv == 1

    def joint_placements(self, q: Any = None) -> Any:
        """World placements of all joints (pinocchio ``data.oMi``, index = joint id)."""
        self._ensure(q)
        return self.data.oMi

    def point_jacobians(self, q: Any, joint_ids: Any, points: Any) -> np.ndarray:
        """(k, 3, nv) linear Jacobians of points rigidly attached to bodies.

        Point i is fixed on the body moved by pinocchio joint ``joint_ids[i]``
        and currently at ``points[i]`` (world, m). Its velocity is
        v_p = v_O − (p − O) × ω expressed through the world-frame spatial
        Jacobian ``data.J``: J_p = J_v − S(p) J_ω over the columns that move
        that body. One vectorised expression for all points: the skew
        matrices S(pᵢ) come from one (k, 3) @ (3, 9) product and S(pᵢ) J_ω
        from one (3k, 3) @ (3, nv) product (``np.cross`` costs ~5x more at
        these sizes).
        """
        self._ensure(q)
        ids = np.asarray(joint_ids, dtype=np.intp).reshape(-1)
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if ids.shape[0] != pts.shape[0]:
            raise InputError(
                f"point_jacobians: {ids.shape[0]} joint ids but {pts.shape[0]} points"
            )
        if ids.size:
            if ids.size <= 64:  # a few points: Python's min/max beat two numpy reductions
                listed = ids.tolist()
                lo, hi = min(listed), max(listed)
            else:
                lo, hi = int(ids.min()), int(ids.max())
            if lo < 0 or hi >= self.model.njoints:
                raise InputError("point_jacobians: joint id out of range")
        return self.point_jacobians_unchecked(ids, pts)

    def point_jacobians_unchecked(self, joint_ids: np.ndarray, points: np.ndarray) -> np.ndarray:
        """:meth:`point_jacobians` at the cached cycle without the argument checks:
        ``joint_ids`` (k,) valid integer ids, ``points`` (k, 3) float (for callers
        whose inputs come from taskqp itself, e.g. the distance query)."""
        J = self.data.J  # (6, nv), spatial velocity at the world origin, world axes
        k = points.shape[0]
        S = (points @ _SKEW).reshape(3 * k, 3)  # S(p_i) stacked (3k, 3), S(p) w = p x w
        out: np.ndarray = (S @ J[3:]).reshape(k, 3, self.nv)  # S(p_i) J_w, one matrix product
        np.subtract(J[:3], out, out=out)  # (k, 3, nv)
        out *= self._support[joint_ids][:, None, :]
        return out

    def point_jacobian(self, q: Any, joint_id: int, point: Any) -> np.ndarray:
        """(3, nv) linear Jacobian of one point fixed on the body of ``joint_id``."""
        J: np.ndarray = self.point_jacobians(q, [joint_id], as_vector("point", point, 3))[0]
        return J

    def integrate(self, q: np.ndarray, qdot: np.ndarray, dt: float) -> np.ndarray:
        """q ⊕ q̇·dt on the configuration manifold (revolute and prismatic alike)."""
        q_next: np.ndarray = pin.integrate(self.model, q, qdot * dt)
        return q_next

    def difference(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """Tangent vector from q0 to q1 (nv,)."""
        v: np.ndarray = pin.difference(self.model, q0, q1)
        return v

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, ee_frame={self.ee_frame!r})"


# ---------------------------------------------------------------------- loading
# What pinocchio's C++ parsers raise through boost.python: std::invalid_argument as
# ValueError (an invalid URDF model, a mesh not found), other std::exceptions as RuntimeError.
_PINOCCHIO_ERRORS = (ValueError, RuntimeError)

_PANDA_READY = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
_UR5_READY = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


def load_urdf(
    path: str | Path,
    ee_frame: str | None = None,
    *,
    package_dirs: list[str] | None = None,
    locked_joints: dict[str, float] | None = None,
    name: str | None = None,
    neutral: np.ndarray | None = None,
) -> Robot:
    """A Robot from a URDF file (collision and visual geometry loaded when present).

    ``locked_joints`` maps joint names to fixed values (e.g. gripper fingers);
    ``ee_frame`` defaults to the last frame of the tree.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotError(f"URDF file {str(path)!r} does not exist")
    dirs = [str(d) for d in (package_dirs or [])]
    try:
        model = pin.buildModelFromUrdf(str(path))
    except _PINOCCHIO_ERRORS as exc:  # not a valid URDF model
        raise RobotError(f"URDF file {str(path)!r} could not be parsed: {exc}") from None
    geoms: list[pin.GeometryModel | None] = []
    for kind in (pin.GeometryType.COLLISION, pin.GeometryType.VISUAL):
        try:
            geoms.append(pin.buildGeomFromUrdf(model, str(path), kind, package_dirs=dirs))
        except _PINOCCHIO_ERRORS:  # missing meshes: kinematics still usable
            geoms.append(None)
    collision, visual = geoms
    if collision is not None:
        _check_collision_elements(path, model, collision)
    if locked_joints:
        q_ref = pin.neutral(model)
        lock_ids = []
        for jname, value in locked_joints.items():
            if not model.existJointName(jname):
                raise FrameError(f"locked joint {jname!r} is not in {str(path)!r}")
            jid = model.getJointId(jname)
            q_ref[model.joints[jid].idx_q] = value
            lock_ids.append(jid)
        present = [g for g in geoms if g is not None]
        if present:
            model, reduced = pin.buildReducedModel(model, present, lock_ids, q_ref)
            it = iter(reduced)
            collision = next(it) if collision is not None else None
            visual = next(it) if visual is not None else None
        else:
            model = pin.buildReducedModel(model, lock_ids, q_ref)
    if ee_frame is None:
        ee_frame = model.frames[len(model.frames) - 1].name
    return Robot(
        model,
        ee_frame,
        name=name or path.stem,
        collision_model=collision,
        visual_model=visual,
        neutral=neutral,
        source=str(path),
    )


def _check_collision_elements(path: Path, model: pin.Model, collision: pin.GeometryModel) -> None:
    """RobotError when a link has fewer collision objects than ``<collision>``
    elements in the file: urdfdom skips an element it cannot parse (a NaN in its
    origin, say) with a message on stderr, which would leave that part of the
    robot invisible to obstacle avoidance."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise RobotError(f"URDF file {str(path)!r} could not be parsed: {exc}") from None
    have: dict[str, int] = {}
    for go in collision.geometryObjects:
        parent = str(model.frames[go.parentFrame].name)
        have[parent] = have.get(parent, 0) + 1
    for link in root.iter("link"):
        name = link.get("name", "")
        want = len(link.findall("collision"))
        if have.get(name, 0) < want:
            raise RobotError(f"URDF file {str(path)!r}: link {name!r} has {want} collision "
                             f"element(s) but only {have.get(name, 0)} could be read")


def load_dh(path_or_table: Any, name: str | None = None) -> Robot:
    """A Robot from a DH table file (``robots/*.toml`` format) or a DHTable."""
    from taskqp.model import dh

    table = path_or_table
    if not isinstance(path_or_table, dh.DHTable):
        table = dh.load_dh_table(path_or_table)
    model, capsules = dh.build_model(table)
    return Robot(
        model,
        table.ee_frame,
        name=name or table.name,
        capsules=capsules,
        source=str(path_or_table) if not isinstance(path_or_table, dh.DHTable) else table.name,
    )


def load_robot(spec: str | Path) -> Robot:
    """Load a robot by name or file.

    ``"panda"`` (Franka Panda, 7 arm joints, fingers locked, ee ``panda_hand``),
    ``"ur5"`` (ee ``tool0``), ``"drill_boom"`` (8-DOF rock-drilling boom, DH
    table ``robots/drill_boom.toml``), ``"planar:N"`` (N revolute links in the
    x–y plane), a ``.urdf`` path, or a ``.toml`` DH table path.
    """
    if not isinstance(spec, str | Path):
        raise RobotError(f"robot spec must be a name or a path, got {type(spec).__name__}")
    text = str(spec)
    if text == "panda":
        share = _erd_share()
        urdf = share / "example-robot-data/robots/panda_description/urdf/panda_collision.urdf"
        return load_urdf(
            urdf,
            "panda_hand",
            package_dirs=[str(share)],
            locked_joints={"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0},
            name="panda",
            neutral=_PANDA_READY,
        )
    if text == "ur5":
        share = _erd_share()
        urdf = share / "example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
        return load_urdf(urdf, "tool0", package_dirs=[str(share)], name="ur5", neutral=_UR5_READY)
    if text == "drill_boom":
        return load_dh(robots_dir() / "drill_boom.toml", name="drill_boom")
    if text.startswith("planar:"):
        from taskqp.model import dh

        try:
            n = int(text.split(":", 1)[1])
        except ValueError:
            raise RobotError(
                f"robot spec {text!r}: expected 'planar:N' with N an integer"
            ) from None
        if n < 1 or n > 500:
            raise RobotError(f"robot spec {text!r}: N must be between 1 and 500")
        return load_dh(dh.planar_table(n), name=f"planar{n}")
    path = Path(text)
    if path.suffix.lower() == ".urdf":
        return load_urdf(path)
    if path.suffix.lower() == ".toml":
        if not path.is_file():
            raise RobotError(f"DH table file {text!r} does not exist")
        return load_dh(path)
    raise RobotError(
        f"unknown robot {text!r}: use 'panda', 'ur5', 'drill_boom', 'planar:N', "
        "or a path to a .urdf or .toml (DH table) file"
    )


def as_configuration(robot: Robot, q: Any) -> np.ndarray:
    """Validate ``q`` for ``robot`` (finite, shape (nq,))."""
    return as_array("q", q, (robot.nq,))
