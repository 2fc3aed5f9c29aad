"""Serial robots described by standard Denavit-Hartenberg tables.

Convention (standard DH, "distal"): DH frame ``i`` is obtained from frame
``i-1`` by ::

    T_i = T_{i-1} · Rot_z(θ_i) · Trans_z(d_i) · Trans_x(a_i) · Rot_x(α_i)

Joint ``i`` acts about (revolute) or along (prismatic) the axis ``z_{i-1}``.
The table holds the constants ``theta, d, a, alpha``; the joint's own variable
is the constant plus the joint position ``q_i``: ``θ_i = theta + q_i`` for a
revolute joint, ``d_i = d + q_i`` for a prismatic joint. Frame 0 is placed in
the world by the table's ``base`` transform, the tool frame is DH frame ``n``
times the table's ``tool`` transform.

Units: metres and radians (velocities in m/s and rad/s). A table file may
write its angles in degrees (``angle_unit = "deg"``); everything is converted
to radians on loading, so a :class:`DHTable` is always in radians.

Pinocchio model (see :func:`build_model`): joint ``i`` is a ``JointModelRZ``
(revolute) or ``JointModelPZ`` (prismatic) placed in its parent joint frame at

    M_i = P_{i-1} · Rot_z(theta_i) · Trans_z(d_i),
    P_k = Trans_x(a_k) · Rot_x(α_k),  P_0 = base.

Rotations and translations about the same z axis commute, so
``Rot_z(theta + q) Trans_z(d) = Rot_z(theta) Trans_z(d) Rot_z(q)`` and
``Rot_z(theta) Trans_z(d + q) = Rot_z(theta) Trans_z(d) Trans_z(q)``: the joint
motion is the last factor and the constant offset folds into the placement.
The frame of pinocchio joint ``i`` (after its motion) is therefore
``T_{i-1} Rot_z(θ_i) Trans_z(d_i)`` and DH frame ``i`` is that frame times
``P_i``.

Frames added to the model (``OP_FRAME``): ``"base"`` (DH frame 0, on the
universe), ``"link_1" .. "link_n"`` (DH frame ``i``, on joint ``i``) and the
tool frame (``DHTable.ee_frame``, default ``"tool"``, on joint ``n``). Every
joint also gets a ``JOINT`` frame with its own name.

Several chains on one base (a twin-boom jumbo: two booms on one carrier)
--------------------------------------------------------------------------
A table may carry further serial chains (``DHTable.chains``, each a DHTable
of its own without chains), all mounted on the world — the fixed carrier —
in ONE pinocchio model: the table's own joints first (pinocchio joints
``1..n``), then each chain's joints in order, each chain's first joint a
child of the universe. A chain named ``c`` adds the frames ``"c_base"``,
``"c_link_1"`` .. ``"c_link_m"`` and its own tool frame (its ``ee_frame``);
the table's own frames keep their names, and the robot's default
end-effector frame is the table's ``ee_frame``. Joint names are unique over
all chains, and no frame name clashes with another or with a joint name.
The limits (:attr:`DHTable.lower`, ``upper``, ``velocity``) run over every
joint in model order (:attr:`DHTable.dof` of them); :attr:`DHTable.n`,
:meth:`DHTable.dh_frames` and :meth:`DHTable.forward` are the table's own
chain (a chain's are its own DHTable's).

Table files are TOML; ``robots/drill_boom.toml`` documents every key in its
header, ``robots/jumbo_twin_booms.toml`` the ``[[chains]]`` of a second chain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeGuard

import numpy as np
import pinocchio as pin

from taskqp.errors import InputError, RobotError
from taskqp.validation import (
    as_float,
    as_members,
    as_name,
    vector_view,
)

__all__ = [
    "CapsuleSpec",
    "DHJoint",
    "DHTable",
    "build_model",
    "dh_transform",
    "planar_table",
]

JointType = Literal["revolute", "prismatic"]
_JOINT_TYPES: tuple[JointType, ...] = ("revolute", "prismatic")

# Placeholder inertia of every body. Pinocchio needs a body per joint; taskqp
# only uses kinematics, so masses do not matter beyond being positive.
_BODY_MASS = 1.0  # kg
_BODY_INERTIA = 1e-2  # kg m^2, isotropic


def is_joint_type(value: object) -> TypeGuard[JointType]:
    return value in _JOINT_TYPES


def _frozen_array(value: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        raise RobotError(f"expected an array of shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


# ----------------------------------------------------------------------------
# Homogeneous transforms
# ----------------------------------------------------------------------------


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """The 4x4 standard DH transform ``Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha)``.

    ``theta`` and ``alpha`` in radians, ``d`` and ``a`` in metres. It maps
    coordinates in DH frame ``i`` to coordinates in frame ``i-1``.
    """
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _rot_z_trans_z(theta: float, d: float) -> np.ndarray:
    """``Rot_z(theta) Trans_z(d)`` as a 4x4 matrix."""
    return dh_transform(theta, d, 0.0, 0.0)


def _trans_x_rot_x(a: float, alpha: float) -> np.ndarray:
    """``Trans_x(a) Rot_x(alpha)`` as a 4x4 matrix."""
    return dh_transform(0.0, 0.0, a, alpha)


def _se3(T: np.ndarray) -> pin.SE3:
    return pin.SE3(np.array(T[:3, :3]), np.array(T[:3, 3]))


def _transform_point(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    point: np.ndarray = T[:3, :3] @ p + T[:3, 3]
    return point


# ----------------------------------------------------------------------------
# Data classes
# ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CapsuleSpec:
    """A link capsule, expressed in the frame of the pinocchio joint carrying the link.

    ``joint`` is the joint name; ``p0`` and ``p1`` (3,) are the ends of the
    capsule's segment in that joint's frame (m); ``radius`` in metres.
    A capsule with ``p0 == p1`` is a sphere.
    """

    joint: str
    p0: np.ndarray
    p1: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _frozen_array(self.p0, (3,)))
        object.__setattr__(self, "p1", _frozen_array(self.p1, (3,)))
        object.__setattr__(self, "radius", float(self.radius))


@dataclass(frozen=True)
class DHJoint:
    """One row of a standard DH table (metres, radians).

    ``theta, d, a, alpha`` are the DH constants of link ``i``. For the joint's
    own variable the constant is an offset added to the joint position:
    revolute ``θ_i = theta + q_i``, prismatic ``d_i = d + q_i``.
    ``lower``/``upper`` bound ``q_i`` (rad or m), ``velocity`` bounds ``|q̇_i|``
    (rad/s or m/s). ``radius`` is the radius of the link's collision capsule
    (m, 0 = no capsule). ``capsule`` optionally gives the segment ends
    ``(p0, p1)`` explicitly, in DH frame ``i`` (rigidly attached to the link,
    metres); without it the segment runs from the origin of DH frame ``i-1``
    (for a prismatic joint: where it is when ``q_i = 0``, so the segment
    slides with the joint) to the origin of DH frame ``i``.

    Construction checks every field and raises :class:`RobotError`.
    """

    name: str
    type: JointType
    theta: float
    d: float
    a: float
    alpha: float
    lower: float
    upper: float
    velocity: float
    radius: float = 0.0
    capsule: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def __post_init__(self) -> None:
        name = as_name("joint", self.name, error=RobotError)
        where = f"joint {name!r}"
        if not is_joint_type(self.type):
            raise RobotError(f"{where}: type must be 'revolute' or 'prismatic', got {self.type!r}")
        for key in ("theta", "d", "a", "alpha", "lower", "upper", "velocity", "radius"):
            if isinstance(getattr(self, key), str):
                raise RobotError(f"{where}: {key}: expected a number, got a string")
            value = as_float(f"{where}: {key}", getattr(self, key), error=RobotError)
            object.__setattr__(self, key, value)
        if self.lower > self.upper:
            raise RobotError(
                f"{where}: lower limit {self.lower} is greater than upper limit {self.upper}"
            )
        if self.velocity <= 0.0:
            raise RobotError(f"{where}: velocity limit must be > 0, got {self.velocity}")
        if self.radius < 0.0:
            raise RobotError(f"{where}: radius must be >= 0, got {self.radius}")
        if self.capsule is not None:
            try:
                ends = np.array(self.capsule, dtype=np.float64)
            except (TypeError, ValueError):
                raise RobotError(
                    f"{where}: capsule must be two points [[x, y, z], [x, y, z]]"
                ) from None
            if ends.shape != (2, 3):
                raise RobotError(
                    f"{where}: capsule must be two points of 3 coordinates, got shape {ends.shape}"
                )
            if not np.all(np.isfinite(ends)):
                raise RobotError(f"{where}: capsule contains NaN or inf")
            object.__setattr__(
                self, "capsule", (tuple(map(float, ends[0])), tuple(map(float, ends[1])))
            )

    @property
    def is_revolute(self) -> bool:
        return self.type == "revolute"

    def transform(self, q: float) -> np.ndarray:
        """``T_{i-1 -> i}`` (4x4) at joint position ``q`` (rad or m)."""
        if self.is_revolute:
            return dh_transform(self.theta + q, self.d, self.a, self.alpha)
        return dh_transform(self.theta, self.d + q, self.a, self.alpha)


@dataclass(frozen=True, eq=False)
class DHTable:
    """A serial robot as a standard DH table (metres, radians).

    ``base`` (4x4) places DH frame 0 in the world (world <- frame 0);
    ``tool`` (4x4) places the tool frame in DH frame ``n`` (frame n <- tool).
    ``ee_frame`` names the tool frame in the pinocchio model. ``chains`` are
    further serial chains mounted on the world in the same model (each a
    DHTable without chains; its ``name`` prefixes its frames, see the module
    docstring).
    """

    name: str
    description: str
    joints: tuple[DHJoint, ...]
    base: np.ndarray = field(default_factory=lambda: np.eye(4))
    tool: np.ndarray = field(default_factory=lambda: np.eye(4))
    ee_frame: str = "tool"
    chains: tuple[DHTable, ...] = ()

    def __post_init__(self) -> None:
        as_name("robot", self.name, error=RobotError)
        if not isinstance(self.description, str):
            raise RobotError("description must be a string")
        joints = as_members(f"robot {self.name!r}", self.joints, DHJoint, "joint",
                            "needs at least one joint", error=RobotError)
        object.__setattr__(self, "joints", joints)
        names = [j.name for j in joints]
        if not isinstance(self.ee_frame, str) or not self.ee_frame:
            raise RobotError(f"robot {self.name!r}: ee_frame must be a non-empty string")
        frames = ["base", *(f"link_{i + 1}" for i in range(len(joints)))]
        if self.ee_frame in frames:
            raise RobotError(
                f"robot {self.name!r}: ee_frame {self.ee_frame!r} clashes with a frame "
                "that build_model adds (base, link_1..link_n)"
            )
        clash = sorted(set(names) & {*frames, self.ee_frame})
        if clash:
            raise RobotError(
                f"robot {self.name!r}: joint names {clash} clash with frame names "
                "(base, link_1..link_n, ee_frame)"
            )
        for key in ("base", "tool"):
            T = np.array(getattr(self, key), dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise RobotError(f"robot {self.name!r}: {key} must be a finite 4x4 matrix")
            R = T[:3, :3]
            if (
                not np.allclose(R.T @ R, np.eye(3), atol=1e-9)
                or np.linalg.det(R) < 0
                or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0])
            ):
                raise RobotError(
                    f"robot {self.name!r}: {key} must be a rigid homogeneous transform"
                )
            T.setflags(write=False)
            object.__setattr__(self, key, T)
        self._check_chains()

    def _check_chains(self) -> None:
        """The chains: DHTables without chains of their own, distinct names, joint and
        frame names unique over the whole model."""
        if isinstance(self.chains, DHTable) or not isinstance(self.chains, tuple | list):
            raise RobotError(f"robot {self.name!r}: chains must be a sequence of DHTables")
        if not self.chains:
            object.__setattr__(self, "chains", ())
            return
        chains = as_members(f"robot {self.name!r}", self.chains, DHTable, "chain", "",
                            error=RobotError)
        object.__setattr__(self, "chains", chains)
        for c in chains:
            if c.chains:
                raise RobotError(f"robot {self.name!r}: chain {c.name!r} has chains of its own "
                                 "(every chain is mounted on the world)")
        joints = [j.name for j in self.all_joints]
        dup = sorted({n for n in joints if joints.count(n) > 1})
        if dup:
            raise RobotError(f"robot {self.name!r}: duplicate joint names {dup} across chains")
        frames = [f for _, names in self.frame_names() for f in names]
        dup = sorted({n for n in frames if frames.count(n) > 1} | (set(frames) & set(joints)))
        if dup:
            raise RobotError(f"robot {self.name!r}: frame names {dup} clash across chains "
                             "(<chain>_base, <chain>_link_k, the ee_frames, joint names)")

    def frame_names(self) -> list[tuple[DHTable, list[str]]]:
        """Each chain (the table itself first) with the frames build_model adds for it:
        its base, its DH frames 1..n and its tool frame."""
        out = [(self, ["base", *(f"link_{i + 1}" for i in range(self.n)), self.ee_frame])]
        for c in self.chains:
            out.append((c, [f"{c.name}_base", *(f"{c.name}_link_{i + 1}" for i in range(c.n)),
                            c.ee_frame]))
        return out

    @property
    def n(self) -> int:
        """Number of joints of the table's own chain (all of them without ``chains``)."""
        return len(self.joints)

    @property
    def all_joints(self) -> tuple[DHJoint, ...]:
        """Every joint of the model: the table's own, then each chain's (model order)."""
        out = self.joints
        for c in self.chains:
            out = out + c.joints
        return out

    @property
    def dof(self) -> int:
        """Number of joints of the model (the table's own and every chain's)."""
        return len(self.all_joints)

    @property
    def lower(self) -> np.ndarray:
        """Lower limits of every joint, model order (:attr:`all_joints`)."""
        return np.array([j.lower for j in self.all_joints])

    @property
    def upper(self) -> np.ndarray:
        """Upper limits of every joint, model order (:attr:`all_joints`)."""
        return np.array([j.upper for j in self.all_joints])

    @property
    def velocity(self) -> np.ndarray:
        """Velocity limits of every joint, model order (:attr:`all_joints`)."""
        return np.array([j.velocity for j in self.all_joints])

    def dh_frames(self, q: Sequence[float] | np.ndarray) -> list[np.ndarray]:
        """World poses (4x4) of DH frames ``0..n`` at ``q`` (a plain matrix product)."""
        q = vector_view("q", q, self.n)
        T = self.base.copy()
        out = [T]
        for joint, qi in zip(self.joints, q, strict=True):
            T = T @ joint.transform(float(qi))
            out.append(T)
        return out

    def forward(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """World pose (4x4) of the tool frame at ``q``."""
        T: np.ndarray = self.dh_frames(q)[-1] @ self.tool
        return T


# ----------------------------------------------------------------------------
# Planar arms
# ----------------------------------------------------------------------------


def planar_table(
    n: int,
    link_length: float | None = None,
    radius: float = 0.03,
    *,
    limit: float = 2.9,
    velocity: float = 2.0,
) -> DHTable:
    """An arm of ``n`` revolute links in the world x-y plane (all ``alpha = 0``).

    Every joint turns about the world z axis; ``link_length`` (m, default
    ``1/n`` so the total reach is 1 m) is each link's ``a``. Limits are
    ``±limit`` rad, velocity limits ``velocity`` rad/s, capsule radius
    ``radius`` m (0 = no capsules). Joints are named ``joint_1..joint_n``; the
    tool frame ``"tool"`` sits at the end of the last link, its x axis along it.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise InputError(f"n: number of links must be an int >= 1, got {n!r}")
    n = int(n)
    length = (
        1.0 / n
        if link_length is None
        else as_float("link_length", link_length, minimum=0.0, strict=True)
    )
    radius = as_float("radius", radius, minimum=0.0)
    limit = as_float("limit", limit, minimum=0.0, strict=True)
    velocity = as_float("velocity", velocity, minimum=0.0, strict=True)
    joints = tuple(
        DHJoint(
            name=f"joint_{i + 1}",
            type="revolute",
            theta=0.0,
            d=0.0,
            a=length,
            alpha=0.0,
            lower=-limit,
            upper=limit,
            velocity=velocity,
            radius=radius,
        )
        for i in range(n)
    )
    return DHTable(
        name=f"planar_{n}",
        description=f"planar arm of {n} revolute links of {length:g} m (reach {n * length:g} m)",
        joints=joints,
    )


# ----------------------------------------------------------------------------
# Pinocchio model
# ----------------------------------------------------------------------------


def _link_segment(joint: DHJoint) -> tuple[np.ndarray, np.ndarray]:
    """The capsule segment of ``joint``'s link in the pinocchio joint frame."""
    P = _trans_x_rot_x(joint.a, joint.alpha)  # joint frame <- DH frame i
    if joint.capsule is not None:
        p0, p1 = (np.array(p, dtype=np.float64) for p in joint.capsule)
        return _transform_point(P, p0), _transform_point(P, p1)
    # origin of DH frame i-1 (at q = 0 for a prismatic joint) -> origin of frame i
    return np.array([0.0, 0.0, -joint.d]), P[:3, 3].copy()


def _add_chain(model: pin.Model, chain: DHTable, frames: list[str],
               capsules: list[CapsuleSpec]) -> None:
    """Append ``chain``'s joints to ``model``, mounted on the universe, with the
    frames ``frames`` (base, DH frames 1..n, tool); its link capsules go to ``capsules``."""
    model.addFrame(pin.Frame(frames[0], 0, 0, _se3(chain.base), pin.FrameType.OP_FRAME))
    parent = 0
    P_prev = chain.base
    for i, joint in enumerate(chain.joints):
        jm = pin.JointModelRZ() if joint.is_revolute else pin.JointModelPZ()
        M = P_prev @ _rot_z_trans_z(joint.theta, joint.d)
        jid = model.addJoint(parent, jm, _se3(M), joint.name)
        P = _trans_x_rot_x(joint.a, joint.alpha)
        p0, p1 = _link_segment(joint)
        inertia = pin.Inertia(_BODY_MASS, 0.5 * (p0 + p1), _BODY_INERTIA * np.eye(3))
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        joint_frame = model.addJointFrame(jid)
        model.addFrame(pin.Frame(frames[i + 1], jid, joint_frame, _se3(P),
                                 pin.FrameType.OP_FRAME))
        if joint.radius > 0.0:
            capsules.append(CapsuleSpec(joint.name, p0, p1, joint.radius))
        parent = jid
        P_prev = P
    last_frame = model.getFrameId(frames[chain.n])
    model.addFrame(pin.Frame(frames[-1], parent, last_frame, _se3(P_prev @ chain.tool),
                             pin.FrameType.OP_FRAME))


def build_model(table: DHTable) -> tuple[pin.Model, list[CapsuleSpec]]:
    """A pinocchio model of ``table`` and the capsules of its links.

    Joint ``i`` (``JointModelRZ``/``JointModelPZ``, named as in the table) is
    placed at ``M_i = P_{i-1} Rot_z(theta_i) Trans_z(d_i)`` in joint ``i-1``'s
    frame (see the module docstring). Position and velocity limits come from
    the table. Frames: ``"base"``, ``"link_1".."link_n"`` (DH frames) and the
    tool frame ``table.ee_frame``, plus a ``JOINT`` frame per joint; then the
    same for each chain of ``table.chains`` (prefixed by its name, mounted on
    the universe, see the module docstring). Capsules
    (only links with ``radius > 0``; a zero-length segment is a sphere) are
    expressed in the frame of the joint carrying the link. Bodies get a
    placeholder inertia (1 kg at the capsule's midpoint): enough for
    pinocchio, not meant for dynamics.
    """
    if not isinstance(table, DHTable):
        raise RobotError(f"build_model expects a DHTable, got {type(table).__name__}")
    model = pin.Model()
    model.name = table.name
    capsules: list[CapsuleSpec] = []
    for chain, frames in table.frame_names():
        _add_chain(model, chain, frames, capsules)
    model.lowerPositionLimit = table.lower
    model.upperPositionLimit = table.upper
    # Same convention as pinocchio's URDF parser: both hold the magnitude.
    model.velocityLimit = table.velocity
    model.lowerVelocityLimit = table.velocity
    return model, capsules
