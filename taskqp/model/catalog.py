"""The catalogue of robots loadable by name: example-robot-data's robots plus taskqp's own.

Every robot of example-robot-data's robot table (the names of its Python
loaders, ``example_robot_data.load(name)``: ``"ur10"``, ``"talos"``,
``"solo12"``, ...) whose URDF the installed ``example-robot-data`` package
ships is loadable by that name through :func:`taskqp.load_robot`. The table
is kept here (the loaders are a separate package, ``example-robot-data-loaders``,
pinned to an older data release, and not needed: taskqp reads the URDF and
SRDF files itself). Names whose files the installed release lacks (the
Bravo 7 variants), or that come as SDF only (``cassie``), are listed as
unavailable, and loading them is a :class:`~taskqp.errors.RobotError`.

What each name gives (:func:`entry`, loaded by :mod:`taskqp.model.robot`):

* **model** — the URDF, with a fixed base (the root link is the world frame)
  or, with ``floating_base=True``, a free-flyer root joint;
* **end-effector frame** — the entry's own ``ee_frame`` for the well-known
  robots (Panda hand, UR ``tool0``, the right gripper of a humanoid, the
  front-left foot of a quadruped, ...), else the rule of
  :func:`default_ee_frame`: the last link of the longest kinematic chain;
* **neutral configuration** — the entry's preset (``panda``, ``ur*``), else
  the SRDF reference posture (``posture``, or the SRDF's first
  ``group_state``), else pinocchio's neutral; always clipped into the limits;
* **locked joints** — fixed at a value and removed from the model (the Panda's
  fingers; for ``talos_legs`` every joint but the legs', at the posture);
* **collision geometry** — the URDF's ``<collision>`` elements when their
  meshes load (else none: the kinematics still work).

DOF and the default frame are read from the URDF text (:func:`urdf_summary`,
no pinocchio model is built), so listing the catalogue is quick.
"""

from __future__ import annotations

import functools
import importlib.metadata
import site
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from taskqp.errors import RobotError

#: (nq, nv) of each URDF joint type as pinocchio builds it (continuous: cos, sin).
_JOINT_DOF: dict[str, tuple[int, int]] = {
    "revolute": (1, 1),
    "prismatic": (1, 1),
    "continuous": (2, 1),
    "floating": (7, 6),
    "planar": (4, 3),
    "fixed": (0, 0),
}
#: (nq, nv) a free-flyer root joint adds (position + unit quaternion; twist).
FREE_FLYER_DOF = (7, 6)

#: the ready posture of the Panda (7 arm joints, fingers locked) and of the UR arms
PANDA_READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
UR_READY = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
_PANDA_FINGERS = (("panda_finger_joint1", 0.0), ("panda_finger_joint2", 0.0))


@dataclass(frozen=True)
class Entry:
    """One robot of the catalogue.

    ``urdf``/``srdf`` are paths inside example-robot-data's ``robots/`` folder;
    ``sdf`` marks a robot example-robot-data describes in SDF only. ``mobile``:
    example-robot-data's own loader gives it a free-flyer root (legged,
    humanoid, flying, mobile-base robots); taskqp's default is a fixed base
    either way (``floating_base=True`` adds the free flyer).
    """

    name: str
    urdf: str | None
    description: str
    srdf: str | None = None
    posture: str | None = None
    ee_frame: str | None = None
    locked: tuple[tuple[str, float], ...] = ()
    #: name prefixes of the joints kept movable; the others are locked at the posture
    keep: tuple[str, ...] = ()
    neutral: tuple[float, ...] | None = None
    mobile: bool = False
    sdf: str | None = None


def _e(name: str, urdf: str | None, description: str, **kw: object) -> Entry:
    return Entry(name, urdf, description, **kw)  # type: ignore[arg-type]


def _unitree(name: str, label: str) -> Entry:
    """A Unitree quadruped: ``<name>_description/{urdf,srdf}/<name>.*``, standing,
    end effector the front-left foot."""
    return _e(name, f"{name}_description/urdf/{name}.urdf", f"Unitree {label} quadruped",
              srdf=f"{name}_description/srdf/{name}.srdf", posture="standing",
              ee_frame="FL_foot", mobile=True)


_UR = "ur_description/urdf/"
_TALOS = "talos_data/robots/"
_TALOS_SRDF = "talos_data/srdf/talos.srdf"

#: example-robot-data's robot table (its loaders' names), with taskqp's choices.
ENTRIES: dict[str, Entry] = {e.name: e for e in (
    # ---- arms
    _e("panda", "panda_description/urdf/panda_collision.urdf",
       "Franka Panda, 7 arm joints, fingers locked (taskqp's built-in)",
       ee_frame="panda_hand", locked=_PANDA_FINGERS, neutral=PANDA_READY),
    _e("panda_collision", "panda_description/urdf/panda_collision.urdf",
       "Franka Panda with its two finger joints, primitive collision shapes",
       srdf="panda_description/srdf/panda.srdf", ee_frame="panda_hand"),
    _e("ur3", _UR + "ur3_robot.urdf", "Universal Robots UR3", ee_frame="tool0",
       neutral=UR_READY),
    _e("ur3_gripper", _UR + "ur3_gripper.urdf", "UR3 with a gripper",
       srdf="ur_description/srdf/ur3_gripper.srdf", ee_frame="tool0", neutral=UR_READY),
    _e("ur3_limited", _UR + "ur3_joint_limited_robot.urdf", "UR3, joint range ±π",
       ee_frame="tool0", neutral=UR_READY),
    _e("ur5", _UR + "ur5_robot.urdf", "Universal Robots UR5 (taskqp's built-in)",
       ee_frame="tool0", neutral=UR_READY),
    _e("ur5_gripper", _UR + "ur5_gripper.urdf", "UR5 with a gripper",
       srdf="ur_description/srdf/ur5_gripper.srdf", ee_frame="tool0", neutral=UR_READY),
    _e("ur5_limited", _UR + "ur5_joint_limited_robot.urdf", "UR5, joint range ±π",
       ee_frame="tool0", neutral=UR_READY),
    _e("ur10", _UR + "ur10_robot.urdf", "Universal Robots UR10", ee_frame="tool0",
       neutral=UR_READY),
    _e("ur10_limited", _UR + "ur10_joint_limited_robot.urdf", "UR10, joint range ±π",
       ee_frame="tool0", neutral=UR_READY),
    _e("kinova", "kinova_description/robots/kinova.urdf", "Kinova Jaco 2, 6 DOF",
       srdf="kinova_description/srdf/kinova.srdf", posture="arm_up",
       ee_frame="j2s6s200_end_effector"),
    _e("xarm7", "xarm_description/urdf/xarm7.urdf", "UFactory xArm 7",
       srdf="xarm_description/srdf/xarm7.srdf", posture="home"),
    _e("z1", "z1_description/urdf/z1.urdf", "Unitree Z1 arm",
       srdf="z1_description/srdf/z1.srdf", posture="arm_up"),
    _e("so100", "so_arm_description/urdf/so100.urdf", "SO-100 low-cost arm"),
    _e("so101", "so_arm_description/urdf/so101.urdf", "SO-101 low-cost arm"),
    _e("talos_arm", _TALOS + "talos_left_arm.urdf", "TALOS left arm",
       srdf=_TALOS_SRDF, ee_frame="gripper_left_base_link"),
    _e("bravo7_gripper", "bravo7_description/urdf/bravo7_gripper.urdf",
       "Reach Bravo 7 with gripper", srdf="bravo7_description/srdf/bravo7_gripper.srdf"),
    _e("bravo7_no_ee", "bravo7_description/urdf/bravo7_no_ee.urdf",
       "Reach Bravo 7, no end effector", srdf="bravo7_description/srdf/bravo7_no_ee.srdf"),
    _e("baxter", "baxter_description/urdf/baxter.urdf", "Rethink Baxter, two arms",
       srdf="baxter_description/srdf/baxter_manipulation.srdf", posture="neutral",
       ee_frame="right_gripper"),
    _e("finger_edu", "finger_edu_description/robots/finger_edu.urdf",
       "TriFinger educational finger", srdf="finger_edu_description/srdf/finger_edu.srdf",
       posture="hanging"),
    _e("asr_twodof", "asr_twodof_description/urdf/TwoDofs.urdf", "two-DOF planar arm"),
    _e("double_pendulum", "double_pendulum_description/urdf/double_pendulum.urdf",
       "double pendulum"),
    _e("double_pendulum_continuous",
       "double_pendulum_description/urdf/double_pendulum_continuous.urdf",
       "double pendulum, continuous joints"),
    _e("double_pendulum_simple", "double_pendulum_description/urdf/double_pendulum_simple.urdf",
       "double pendulum, simple geometry"),
    _e("allegro_right_hand", "allegro_hand_description/urdf/allegro_right_hand.urdf",
       "Allegro right hand, 16 DOF"),
    _e("allegro_left_hand", "allegro_hand_description/urdf/allegro_left_hand.urdf",
       "Allegro left hand, 16 DOF"),
    # ---- humanoids
    _e("talos", _TALOS + "talos_reduced.urdf", "PAL TALOS humanoid (reduced)",
       srdf=_TALOS_SRDF, ee_frame="gripper_right_base_link", mobile=True),
    _e("talos_box", _TALOS + "talos_reduced_box.urdf", "TALOS, box collision shapes",
       srdf=_TALOS_SRDF, ee_frame="gripper_right_base_link", mobile=True),
    _e("talos_full", _TALOS + "talos_full_v2.urdf", "TALOS with its gripper joints",
       srdf=_TALOS_SRDF, ee_frame="gripper_right_base_link", mobile=True),
    _e("talos_full_box", _TALOS + "talos_full_v2_box.urdf", "TALOS full, box shapes",
       srdf=_TALOS_SRDF, ee_frame="gripper_right_base_link", mobile=True),
    _e("talos_legs", _TALOS + "talos_reduced.urdf",
       "TALOS legs (upper body locked at the half-sitting posture)",
       srdf=_TALOS_SRDF, ee_frame="right_sole_link", keep=("leg_",), mobile=True),
    _e("icub", "icub_description/robots/icub.urdf", "iCub humanoid",
       srdf="icub_description/srdf/icub.srdf", ee_frame="r_hand", mobile=True),
    _e("icub_reduced", "icub_description/robots/icub_reduced.urdf", "iCub, reduced",
       srdf="icub_description/srdf/icub.srdf", ee_frame="r_hand", mobile=True),
    _e("romeo", "romeo_description/urdf/romeo.urdf", "Aldebaran Romeo humanoid",
       srdf="romeo_description/srdf/romeo.srdf", ee_frame="r_wrist", mobile=True),
    _e("g1", "g1_description/urdf/g1_29dof_rev_1_0.urdf", "Unitree G1 humanoid, 29 DOF",
       ee_frame="right_rubber_hand", mobile=True),
    _e("g1_with_hands", "g1_description/urdf/g1_29dof_with_hand_rev_1_0.urdf",
       "Unitree G1 with hands", ee_frame="right_hand_palm_link", mobile=True),
    _e("simple_humanoid", "simple_humanoid_description/urdf/simple_humanoid.urdf",
       "simple humanoid", srdf="simple_humanoid_description/srdf/simple_humanoid.srdf",
       ee_frame="r_wrist", mobile=True),
    _e("simple_humanoid_classical",
       "simple_humanoid_description/urdf/simple_humanoid_classical.urdf",
       "simple humanoid, classical joint order",
       srdf="simple_humanoid_description/srdf/simple_humanoid_classical.srdf",
       ee_frame="r_wrist", mobile=True),
    _e("alexander", "alexander_description/urdf/alexander_v1.lowerBodyOnly.urdf",
       "Alexander humanoid, lower body", srdf="alexander_description/srdf/alexander.srdf",
       mobile=True),
    _e("alex_nub_hands", "alex_description/urdf/alex_nub_hands.urdf",
       "Alex upper body, nub hands", srdf="alex_description/srdf/alex_nub_hands.srdf",
       ee_frame="rightNub"),
    _e("alex_psyonic_hands", "alex_description/urdf/alex_psyonic_hands.urdf",
       "Alex upper body, Psyonic hands", srdf="alex_description/srdf/alex_psyonic_hands.srdf"),
    _e("alex_sake_hands", "alex_description/urdf/alex_sake_hands.urdf",
       "Alex upper body, Sake hands", srdf="alex_description/srdf/alex_sake_hands.srdf"),
    _e("human", "human_description/robots/human.urdf", "human body model", ee_frame="right_hand",
       mobile=True),
    _e("cassie", None, "Agility Cassie biped", sdf="cassie_description/robots/cassie.sdf",
       mobile=True),
    # ---- legged
    _e("solo8", "solo_description/robots/solo.urdf", "Solo 8 quadruped",
       srdf="solo_description/srdf/solo.srdf", posture="standing", ee_frame="FL_FOOT",
       mobile=True),
    _e("solo12", "solo_description/robots/solo12.urdf", "Solo 12 quadruped",
       srdf="solo_description/srdf/solo.srdf", posture="standing", ee_frame="FL_FOOT",
       mobile=True),
    _e("bolt", "bolt_description/robots/bolt.urdf", "Bolt biped",
       srdf="bolt_description/srdf/bolt.srdf", posture="standing", mobile=True),
    _e("anymal", "anymal_b_simple_description/robots/anymal.urdf", "ANYmal B quadruped",
       srdf="anymal_b_simple_description/srdf/anymal.srdf", posture="standing",
       ee_frame="LF_FOOT", mobile=True),
    _e("anymal_c", "anymal_c_simple_description/urdf/anymal.urdf", "ANYmal C quadruped",
       srdf="anymal_c_simple_description/srdf/anymal.srdf", posture="standing",
       ee_frame="LF_FOOT", mobile=True),
    _e("anymal_kinova", "anymal_b_simple_description/robots/anymal-kinova.urdf",
       "ANYmal B with a Kinova arm", srdf="anymal_b_simple_description/srdf/anymal-kinova.srdf",
       posture="standing_with_arm_up", ee_frame="j2s6s200_end_effector", mobile=True),
    _e("hyq", "hyq_description/robots/hyq_no_sensors.urdf", "IIT HyQ quadruped",
       srdf="hyq_description/srdf/hyq.srdf", posture="standing", ee_frame="lf_foot",
       mobile=True),
    *(_unitree(n, label) for n, label in (("a1", "A1"), ("go1", "Go1"), ("go2", "Go2"),
                                          ("b1", "B1"))),
    _e("b1_z1", "b1_description/urdf/b1-z1.urdf", "Unitree B1 with a Z1 arm",
       srdf="b1_description/srdf/b1-z1.srdf", posture="standing_with_arm_home", mobile=True),
    _e("laikago", "laikago_description/urdf/laikago.urdf", "Unitree Laikago quadruped",
       mobile=True),
    _e("quadruped", "quadruped_description/urdf/quadruped.urdf", "generic quadruped",
       mobile=True),
    _e("centauro", "centauro_description/urdf/centauro.urdf", "IIT Centauro",
       srdf="centauro_description/srdf/centauro.srdf", posture="homing_balanced",
       mobile=True),
    # ---- mobile manipulators
    _e("tiago", "tiago_description/robots/tiago.urdf", "PAL TIAGo", ee_frame="arm_tool_link",
       mobile=True),
    _e("tiago_dual", "tiago_description/robots/tiago_dual.urdf", "PAL TIAGo, two arms",
       ee_frame="arm_right_tool_link", mobile=True),
    _e("tiago_no_hand", "tiago_description/robots/tiago_no_hand.urdf", "PAL TIAGo, no hand",
       ee_frame="arm_tool_link", mobile=True),
    _e("tiago_pro", "tiago_pro_description/robots/tiago_pro.urdf", "PAL TIAGo Pro",
       ee_frame="arm_left_tool_link", mobile=True),
    _e("pr2", "pr2_description/urdf/pr2.urdf", "Willow Garage PR2",
       srdf="pr2_description/srdf/pr2.srdf", posture="tuck_left_arm",
       ee_frame="r_gripper_tool_frame", mobile=True),
    # ---- flying (no joints: floating_base=True only), flying arms
    _e("hector", "hector_description/robots/quadrotor_base.urdf", "Hector quadrotor",
       mobile=True),
    _e("iris", "iris_description/robots/iris_simple.urdf", "3DR Iris quadrotor", mobile=True),
    _e("hextilt", "hextilt_description/urdf/hextilt_flying_arm_5.urdf",
       "tilted hexarotor with a 5-DOF arm",
       srdf="hextilt_description/srdf/hextilt_flying_arm_5.srdf", posture="home", mobile=True),
    _e("borinot", "borinot_description/urdf/borinot_flying_arm_2.urdf",
       "Borinot flying arm", srdf="borinot_description/srdf/borinot_flying_arm_2.srdf",
       posture="home", mobile=True),
    _e("falcon_bravo7_no_ee", "falcon_description/urdf/falcon_bravo7_no_ee.urdf",
       "Falcon ROV with a Bravo 7", srdf="falcon_description/srdf/falcon_bravo7_no_ee.srdf",
       mobile=True),
    _e("falcon_bravo7_gripper", "falcon_description/urdf/falcon_bravo7_gripper.urdf",
       "Falcon ROV with a Bravo 7 and gripper",
       srdf="falcon_description/srdf/falcon_bravo7_gripper.srdf", mobile=True),
    _e("bluevolta_bravo7_no_ee", "bluevolta_description/urdf/bluevolta_bravo7_no_ee.urdf",
       "BlueVolta with a Bravo 7",
       srdf="bluevolta_description/srdf/bluevolta_bravo7_no_ee.srdf", mobile=True),
    _e("bluevolta_bravo7_gripper",
       "bluevolta_description/urdf/bluevolta_bravo7_gripper.urdf",
       "BlueVolta with a Bravo 7 and gripper",
       srdf="bluevolta_description/srdf/bluevolta_bravo7_gripper.srdf", mobile=True),
)}

#: taskqp's own robots, not URDFs: (name, description)
BUILTIN: tuple[tuple[str, str], ...] = (
    ("drill_boom", "8-DOF rock-drilling boom (DH table robots/drill_boom.toml)"),
    ("jumbo_twin_booms", "two drill booms on one carrier, 16 DOF (robots/jumbo_twin_booms.toml)"),
    ("planar:N", "N revolute links in the x-y plane (DH, N = 1..500)"),
)


# ------------------------------------------------------------------ the data
@functools.cache
def erd_share() -> Path:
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


def erd_robots() -> Path:
    """example-robot-data's ``robots/`` folder."""
    return erd_share() / "example-robot-data" / "robots"


@functools.cache
def erd_version() -> str:
    """The installed example-robot-data release ("?" if unknown)."""
    try:
        return importlib.metadata.version("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        return "?"


def entry(name: str) -> Entry | None:
    """The catalogue entry of ``name`` (None: not an example-robot-data name)."""
    return ENTRIES.get(name)


def unavailable_reason(e: Entry) -> str | None:
    """Why ``e`` cannot be loaded from the installed data (None: it can)."""
    if e.urdf is None:
        return (f"example-robot-data describes {e.name!r} in SDF only ({e.sdf}); "
                "taskqp loads URDF")
    if not (erd_robots() / e.urdf).is_file():
        return (f"the installed example-robot-data {erd_version()} does not ship "
                f"{e.urdf}")
    return None


def urdf_path(e: Entry) -> Path:
    """The URDF of ``e``; RobotError when the installed data lacks it."""
    why = unavailable_reason(e)
    if why is not None:
        raise RobotError(f"robot {e.name!r} cannot be loaded: {why}")
    assert e.urdf is not None
    return erd_robots() / e.urdf


def srdf_path(e: Entry) -> Path | None:
    """The SRDF of ``e`` if it has one and it is installed."""
    if e.srdf is None:
        return None
    path = erd_robots() / e.srdf
    return path if path.is_file() else None


# ------------------------------------------------------------- URDF metadata
@dataclass(frozen=True)
class UrdfSummary:
    """What the URDF text says without building a model: DOF, movable joints,
    the default end-effector frame of :func:`default_ee_frame`."""

    nq: int
    nv: int
    joints: tuple[str, ...]
    ee_frame: str
    links: tuple[str, ...] = field(repr=False)


def _parse(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise RobotError(f"URDF file {str(path)!r} could not be parsed: {exc}") from None


def default_ee_frame(root: ET.Element, locked: Iterable[str] = ()) -> str:
    """The default end-effector frame of a URDF: the last link of its longest chain.

    The rule: the link with the most movable joints between it and the root
    (joints not ``fixed`` and not locked); among those, the one with the most
    joints of any kind (so a tool frame fixed after the last link wins over
    that link); among those, the first in the file. A URDF without a movable
    joint gives its root link.
    """
    locked = set(locked)
    links = [ln.get("name", "") for ln in root.iter("link")]
    children: dict[str, list[tuple[str, bool]]] = {}
    has_parent: set[str] = set()
    for joint in root.iter("joint"):
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            continue
        p, c = parent.get("link", ""), child.get("link", "")
        movable = joint.get("type", "fixed") != "fixed" and joint.get("name") not in locked
        children.setdefault(p, []).append((c, movable))
        has_parent.add(c)
    roots = [ln for ln in links if ln not in has_parent]
    if not roots:
        raise RobotError("URDF has no root link (its joints form a cycle)")
    depth: dict[str, tuple[int, int]] = {roots[0]: (0, 0)}
    stack = [roots[0]]
    while stack:
        link = stack.pop()
        moving, total = depth[link]
        for below, movable in children.get(link, []):
            if below not in depth:
                depth[below] = (moving + int(movable), total + 1)
                stack.append(below)
    order = {ln: i for i, ln in enumerate(links)}
    return max(depth, key=lambda ln: (*depth[ln], -order.get(ln, len(links))))


def urdf_summary(path: Path, locked: Iterable[str] = ()) -> UrdfSummary:
    """DOF (fixed base), movable joints and default end-effector frame of a URDF."""
    root = _parse(path)
    locked = set(locked)
    nq = nv = 0
    joints = []
    for joint in root.iter("joint"):
        kind = joint.get("type", "fixed")
        if kind not in _JOINT_DOF:
            raise RobotError(f"URDF file {str(path)!r}: joint {joint.get('name')!r} has "
                             f"unknown type {kind!r}")
        if kind == "fixed" or joint.get("name") in locked:
            continue
        dq, dv = _JOINT_DOF[kind]
        nq, nv = nq + dq, nv + dv
        joints.append(joint.get("name", ""))
    links = tuple(ln.get("name", "") for ln in root.iter("link"))
    return UrdfSummary(nq, nv, tuple(joints), default_ee_frame(root, locked), links)


def srdf_posture(path: Path, posture: str | None) -> dict[str, float]:
    """Joint values (rad or m) of an SRDF ``group_state`` (``posture``, or the first),
    one-value joints only; {} when the file has none."""
    root = _parse(path)
    states = list(root.iter("group_state"))
    chosen = next((s for s in states if s.get("name") == posture), states[0] if states else None)
    if chosen is None:
        return {}
    out: dict[str, float] = {}
    for joint in chosen.iter("joint"):
        values = (joint.get("value") or "").split()
        if len(values) == 1:
            try:
                out[joint.get("name", "")] = float(values[0])
            except ValueError:
                continue
    return out


def srdf_posture_name(path: Path, posture: str | None) -> str | None:
    """``posture`` if the SRDF has that ``group_state``, else its first one (None: none)."""
    names = [s.get("name", "") for s in _parse(path).iter("group_state")]
    if posture in names:
        return posture
    return names[0] if names else None


def locked_joints(e: Entry) -> dict[str, float]:
    """The joints ``e`` locks and their values (rad or m)."""
    out = dict(e.locked)
    if e.keep:
        summary = urdf_summary(urdf_path(e))
        srdf = srdf_path(e)
        values = {} if srdf is None else srdf_posture(srdf, e.posture)
        for joint in summary.joints:
            if not joint.startswith(e.keep) and joint not in out:
                out[joint] = values.get(joint, 0.0)
    return out


# ------------------------------------------------------------------- listing
@dataclass(frozen=True)
class RobotInfo:
    """One row of ``taskqp robots``: DOF with a fixed base (``nq``, ``nv``) and with
    ``floating_base=True`` (``nq_floating``, ``nv_floating``), the default
    end-effector frame, where the model comes from, and ``status``: ``"ok"``,
    ``"floating base only"`` (no joints of its own) or ``"unavailable: <why>"``."""

    name: str
    nq: int | None
    nv: int | None
    nq_floating: int | None
    nv_floating: int | None
    ee_frame: str | None
    source: str
    status: str
    mobile: bool
    description: str

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name, "nq": self.nq, "nv": self.nv,
            "nq_floating": self.nq_floating, "nv_floating": self.nv_floating,
            "ee_frame": self.ee_frame, "source": self.source, "status": self.status,
            "mobile": self.mobile, "description": self.description,
        }


def info(e: Entry) -> RobotInfo:
    """The listing row of an example-robot-data entry, from its URDF text alone."""
    source = f"example-robot-data {erd_version()}: {e.urdf or e.sdf}"
    why = unavailable_reason(e)
    if why is not None:
        return RobotInfo(e.name, None, None, None, None, e.ee_frame, source,
                         f"unavailable: {why}", e.mobile, e.description)
    try:
        locked = locked_joints(e)
        summary = urdf_summary(urdf_path(e), locked)
    except RobotError as exc:
        return RobotInfo(e.name, None, None, None, None, e.ee_frame, source,
                         f"unavailable: {exc}", e.mobile, e.description)
    status = "ok" if summary.nv > 0 else "floating base only"
    return RobotInfo(e.name, summary.nq, summary.nv, summary.nq + FREE_FLYER_DOF[0],
                     summary.nv + FREE_FLYER_DOF[1], e.ee_frame or summary.ee_frame, source,
                     status, e.mobile, e.description)


def builtin_info(robots_folder: Path) -> list[RobotInfo]:
    """The rows of taskqp's own robots (``drill_boom``, ``planar:N``)."""
    from taskqp.model import dh, dh_file

    rows = []
    for name, description in BUILTIN:
        if name == "planar:N":
            planar = dh.planar_table(1)
            rows.append(RobotInfo(name, None, None, None, None, planar.ee_frame,
                                  "taskqp: DH table built in code", "ok", False, description))
            continue
        path = robots_folder / f"{name}.toml"
        try:
            table = dh_file.load_dh_table(path)
            n: int | None = table.dof
            ee: str | None = table.ee_frame
            status = "ok"
        except RobotError as exc:
            n, ee, status = None, None, f"unavailable: {exc}"
        rows.append(RobotInfo(name, n, n, None if n is None else n + 7,
                              None if n is None else n + 6, ee, f"taskqp: {path.name}", status,
                              False, description))
    return rows


def list_robots(robots_folder: Path, *, include_unavailable: bool = False) -> list[RobotInfo]:
    """Every robot loadable by name (taskqp's own first, then example-robot-data's,
    sorted by name); ``include_unavailable`` adds the names that cannot be loaded here."""
    rows = builtin_info(robots_folder)
    erd = sorted((info(e) for e in ENTRIES.values()), key=lambda r: r.name)
    rows += [r for r in erd if include_unavailable or not r.status.startswith("unavailable")]
    return rows


def names(mapping: Mapping[str, Entry] | None = None) -> list[str]:
    """The names of the entries that can be loaded from the installed data."""
    table = ENTRIES if mapping is None else mapping
    return sorted(n for n, e in table.items() if unavailable_reason(e) is None)
