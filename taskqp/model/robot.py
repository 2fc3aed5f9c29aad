"""Robots: a pinocchio model plus limits, collision geometry and a kinematics cache.

``load_robot(spec, floating_base=False)`` builds a :class:`Robot` from a name
— taskqp's own ``"drill_boom"`` and ``"planar:N"``, or any robot of
example-robot-data's table (``"panda"``, ``"ur5"``, ``"ur10"``, ``"talos"``,
``"solo12"``, ...; the catalogue and its rules are in
:mod:`taskqp.model.catalog`, ``taskqp robots`` lists it) — a URDF file or a DH
table file (``robots/*.toml`` format, see :mod:`taskqp.model.dh`).

``floating_base=True`` puts a free-flyer root joint (pinocchio
``JointModelFreeFlyer``, named ``root_joint``) under the robot, for every
kind of spec (URDF, DH table, ``planar:N``): 7 more coordinates and 6 more
velocities (``nq == nv + 1`` when the other joints have one coordinate each,
:attr:`Robot.floating_base` is True). Its configuration is
``(x, y, z, qx, qy, qz, qw)`` (pinocchio's order; the base starts at the
origin, unrotated, unless the SRDF reference posture places it), its
velocity the base twist ``[v; ω]`` in the base frame (pinocchio's
convention), integrated on SE(3) by ``pin.integrate``. Its position limits
are ±inf on the translation and ±1 on the quaternion components (no bound:
:class:`~taskqp.limits.JointLimits` bounds only one-coordinate joints), its
velocity limits :data:`FLOATING_BASE_LINEAR_VELOCITY` (m/s) and
:data:`FLOATING_BASE_ANGULAR_VELOCITY` (rad/s).

Kinematics are computed once per control cycle: :meth:`Robot.update` runs
forward kinematics and all joint Jacobians for a configuration, and every query
for that same ``q`` reuses them. The frame placements (``data.oMf``) follow on
demand: reading :attr:`Robot.data` brings them all up to date first (once per
configuration), a frame task asks pinocchio for its own frame alone through
:attr:`Robot.kinematics`. Jacobians are
world-aligned (pinocchio ``LOCAL_WORLD_ALIGNED``): rows ``[linear; angular]``,
linear velocity of the frame origin in m/s (or per m/s of a prismatic joint),
angular velocity in rad/s, both in world axes.
"""

from __future__ import annotations

import importlib.resources
import logging
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from taskqp.errors import FrameError, InputError, RobotError
from taskqp.model import catalog
from taskqp.validation import MAX_EXTENT, as_vector

log = logging.getLogger(__name__)

#: taskqp's own robots shipped as DH tables in ``robots/`` (loadable by name).
SHIPPED_DH = ("drill_boom", "jumbo_twin_booms")

#: Velocity limit given to a revolute/continuous joint whose description has none (rad/s).
DEFAULT_VELOCITY = 1.0
#: ... and to a prismatic joint (m/s).
DEFAULT_PRISMATIC_VELOCITY = 0.5
#: Largest velocity limit taken from a description (rad/s or m/s); larger ones are "none".
MAX_VELOCITY = 1000.0
#: Velocity limit of a floating base's translation (m/s, each axis) ...
FLOATING_BASE_LINEAR_VELOCITY = 1.0
#: ... and of its rotation (rad/s, each axis).
FLOATING_BASE_ANGULAR_VELOCITY = 1.0

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_F64 = np.dtype(np.float64)
#: numpy's flags C_CONTIGUOUS | ALIGNED | WRITEABLE (``ndarray.flags.num``): an array the
#: compiled kernels take as it is
_KERNEL_READY = 0x1 | 0x100 | 0x400
_XYZQUAT_WXYZ = np.array([6, 3, 4, 5])  # SE3ToXYZQUAT gives (x, y, z, qx, qy, qz, qw)
#: Shared id arrays whose support masks point_jacobians_unchecked keeps: a distance query
#: keeps its row data for up to 32 orders of its pairs (distance.ROWS_KEPT), and so many
#: come back while an arm moves by obstacles (each mask is a few kB).
_MASKS_KEPT = 32

# p @ _SHIFT + _SHIFT0 is the row-major flattened (3, 6) block [I | −S(p)], S(p) w = p × w,
# −S(p) = [[0, z, −y], [−z, 0, x], [y, −x, 0]]: the block that maps the spatial velocity
# at the world origin [v; ω] to the velocity v + ω × p = v − S(p) ω of the point p
_SHIFT = np.zeros((3, 18))
_SHIFT[2, 4] = _SHIFT[0, 11] = _SHIFT[1, 15] = 1.0
_SHIFT[1, 5] = _SHIFT[2, 9] = _SHIFT[0, 16] = -1.0
_SHIFT0 = np.zeros(18)
_SHIFT0[[0, 7, 14]] = 1.0


_erd_share = catalog.erd_share  # the name this module had for it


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
    them (URDF), else None — the visual one is read from its meshes at its first
    use (``visual_loader``: mesh files take seconds to read and a headless run
    never draws them); ``capsules`` lists the link capsules of DH robots.
    ``floating_base`` is True when the root joint is a free flyer (its 7
    coordinates and 6 velocities come first); ``srdf`` is the path of the SRDF
    the robot's reference posture came from ("" if none).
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
        srdf: str = "",
        visual_loader: Callable[[], pin.GeometryModel | None] | None = None,
    ) -> None:
        self.model = model
        #: pinocchio data: joint placements and Jacobians current after update(), frame
        #: placements only those asked for since (the data property brings them all up)
        self.kinematics = model.createData()
        self._frames_stale = False  # data.oMf lags the configuration of the last update
        self.name = name
        self.source = source
        self.srdf = srdf
        self.collision_model = collision_model
        self._visual_model = visual_model
        self._visual_loader = visual_loader if visual_model is None else None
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
        self._masks: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # id -> (ids, support rows)
        for jid in range(1, model.njoints):
            for anc in model.supports[jid]:
                if anc > 0:
                    j0 = model.joints[anc].idx_v
                    self._support[jid, j0 : j0 + model.joints[anc].nv] = 1.0
        self._q_shape = (self.nq,)
        self._neutral = None if neutral is None else self.check_configuration(neutral, "neutral")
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

    @property
    def data(self) -> Any:
        """The pinocchio data of the last :meth:`update`: joint and frame placements
        (``oMi``, ``oMf``) and joint Jacobians (``J``) for its configuration."""
        data = self.kinematics
        if self._frames_stale:
            pin.updateFramePlacements(self.model, data)
            self._frames_stale = False
        return data

    @data.setter
    def data(self, value: Any) -> None:
        self.kinematics = value
        self._frames_stale = False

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

    @property
    def visual_model(self) -> pin.GeometryModel | None:
        """The visual GeometryModel (None: the description has none or its meshes
        are missing), read at the first use."""
        loader = self._visual_loader
        if loader is not None:
            self._visual_loader = None
            self._visual_model = loader()
        return self._visual_model

    @visual_model.setter
    def visual_model(self, value: pin.GeometryModel | None) -> None:
        self._visual_loader = None
        self._visual_model = value

    @property
    def floating_base(self) -> bool:
        """Whether the root joint is a free flyer (``load_robot(..., floating_base=True)``)."""
        return bool(self.model.njoints > 1
                    and self.model.joints[1].shortname() == "JointModelFreeFlyer")

    def neutral(self) -> np.ndarray:
        """A valid configuration inside the joint limits (a preset or reference
        posture for catalogue robots, else pinocchio's neutral — a free flyer at
        the origin, unrotated — with each one-coordinate joint clipped to its
        limits and moved to mid-range when its neutral sits on a limit)."""
        if self._neutral is not None:
            return self._neutral.copy()
        return _clip_neutral(self.model, pin.neutral(self.model), self.lower, self.upper)

    def check_configuration(self, q: Any, name: str = "q") -> np.ndarray:
        """``q`` as a finite (nq,) float64 array, or InputError.

        A C-contiguous, writeable float64 array of the right shape is returned as it is
        (no copy); any other array of numbers — a column of a matrix, a read-only view —
        as a checked copy, so the cycle's compiled kernels always get the layout their
        signatures name.
        """
        if (
            q.__class__ is np.ndarray
            and q.dtype is _F64
            and q.shape == self._q_shape
            and q.flags.num & _KERNEL_READY == _KERNEL_READY
            # a Python sum of the floats (cheaper than ndarray.sum at these sizes); NaN/inf
            # and huge-but-finite values (the sum overflows) take the slow path
            and math.isfinite(sum(q.tolist()))
        ):
            return q
        return as_vector(name, q, self.nq)

    # -------------------------------------------------------------- kinematics
    def update(self, q: np.ndarray) -> None:
        """FK and all joint Jacobians for ``q`` (once per cycle); the frame placements
        follow when :attr:`data` is read (module docstring).

        Skipped when ``q`` is the configuration of the previous call. ``q``
        must already be a validated (nq,) float array.
        """
        key = q.tobytes()
        if key == self._q_key:
            return
        pin.computeJointJacobians(self.model, self.kinematics, q)
        self._frames_stale = True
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
        # this frame alone (a reference to data.oMf[fid], not a copy)
        return pin.updateFramePlacement(self.model, self.kinematics, fid)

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
        J: np.ndarray = pin.getFrameJacobian(self.model, self.kinematics, fid, _LWA)
        return J if J.ndim == 2 else J.reshape(6, self.nv)  # pinocchio gives (6,) when nv == 1

    def joint_placements(self, q: Any = None) -> Any:
        """World placements of all joints (pinocchio ``data.oMi``, index = joint id)."""
        self._ensure(q)
        return self.kinematics.oMi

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
        J = self.kinematics.J  # (6, nv), spatial velocity at the world origin, world axes
        if J.ndim == 1:  # pinocchio hands a one-joint model's (6, 1) as (6,)
            J = J.reshape(6, self.nv)
        k = points.shape[0]
        # [I | −S(p_i)] stacked (3k, 6), then one product with J: J_v − S(p_i) J_ω
        blocks = np.matmul(points, _SHIFT)
        blocks += _SHIFT0
        out: np.ndarray = (blocks.reshape(3 * k, 6) @ J).reshape(k, 3, self.nv)
        # a shared read-only id array seen before (each distance query hands the same one
        # while its pairs stay selected): its mask (k, 3, nv) is kept, a few arrays at a time
        kept = self._masks.get(id(joint_ids))
        if kept is not None and kept[0] is joint_ids:
            out *= kept[1]
        elif joint_ids.flags.writeable:
            out *= self._support[joint_ids][:, None, :]
        else:
            mask = np.repeat(self._support[joint_ids][:, None, :], 3, axis=1)
            if len(self._masks) >= _MASKS_KEPT:  # (the oldest made goes first)
                del self._masks[next(iter(self._masks))]
            self._masks[id(joint_ids)] = (joint_ids, mask)
            out *= mask
        return out

    def point_jacobian(self, q: Any, joint_id: int, point: Any) -> np.ndarray:
        """(3, nv) linear Jacobian of one point fixed on the body of ``joint_id``."""
        J: np.ndarray = self.point_jacobians(q, [joint_id], as_vector("point", point, 3))[0]
        return J

    def integrate(self, q: np.ndarray, qdot: np.ndarray, dt: float) -> np.ndarray:
        """q ⊕ q̇·dt on the configuration manifold (revolute and prismatic alike): ``q``
        (nq,), ``qdot`` (nv,), ``dt`` (s); a new array. Arguments pinocchio cannot take (a
        wrong shape, no numbers) raise :class:`~taskqp.errors.InputError`; NaN and inf are
        not checked (they flow into the result)."""
        try:
            q_next: np.ndarray = pin.integrate(self.model, q, qdot * dt)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputError(
                f"integrate: expected q of shape ({self.nq},), qdot of shape ({self.nv},) "
                f"and a time step in seconds; got q {_shape_of(q)}, qdot {_shape_of(qdot)}, "
                f"dt {dt!r} ({type(exc).__name__})") from None
        return q_next

    def difference(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """Tangent vector from q0 to q1 (nv,)."""
        v: np.ndarray = pin.difference(self.model, q0, q1)
        return v

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, ee_frame={self.ee_frame!r})"


def _shape_of(x: Any) -> str:
    """``x``'s shape for a message (its type when it has none)."""
    shape = getattr(x, "shape", None)
    return str(tuple(shape)) if shape is not None else type(x).__name__


def one_coordinate(model: pin.Model) -> np.ndarray:
    """Mask (nq,) of the coordinates of joints with one coordinate (revolute, prismatic)."""
    mask = np.zeros(model.nq, dtype=bool)
    for joint in model.joints[1:]:
        if joint.nq == 1:
            mask[joint.idx_q] = True
    return mask


def _clip_neutral(model: pin.Model, q: np.ndarray, lower: np.ndarray,
                  upper: np.ndarray) -> np.ndarray:
    """``q`` with each one-coordinate joint clipped into its limits (moved to
    mid-range when it sits on one); the other joints' coordinates (free flyer,
    continuous: a unit quaternion, cos/sin) normalised by pinocchio."""
    one = one_coordinate(model)
    with np.errstate(invalid="ignore"):  # -inf + inf (a free flyer's translation)
        mid = 0.5 * (lower + upper)
    on_limit = (q <= lower) | (q >= upper)
    q = np.where(one & np.isfinite(mid) & on_limit, mid, q)
    q = np.where(one, np.clip(q, lower, upper), q)
    out: np.ndarray = pin.normalize(model, q)
    return out
