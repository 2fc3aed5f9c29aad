"""Loading robots: by name (the catalogue, taskqp's DH tables, ``planar:N``), URDF or DH file.

:func:`load_robot` is the entry point; :func:`load_urdf`, :func:`load_dh` and
:func:`load_catalog_robot` build a :class:`~taskqp.model.robot.Robot` from each
kind of description, with an optional free-flyer root (``floating_base``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from taskqp.errors import FrameError, InputError, RobotError
from taskqp.model import catalog
from taskqp.model.robot import (
    FLOATING_BASE_ANGULAR_VELOCITY,
    FLOATING_BASE_LINEAR_VELOCITY,
    SHIPPED_DH,
    Robot,
    one_coordinate,
    robots_dir,
)
from taskqp.validation import as_array

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------- loading
# What pinocchio's C++ parsers raise through boost.python: std::invalid_argument as
# ValueError (an invalid URDF model, a mesh not found), other std::exceptions as RuntimeError.
_PINOCCHIO_ERRORS = (ValueError, RuntimeError)

_PANDA_READY = np.array(catalog.PANDA_READY)
_UR5_READY = np.array(catalog.UR_READY)


def _set_free_flyer_limits(model: pin.Model) -> None:
    """The free flyer's limits (module docstring): position ±inf (translation) and ±1
    (quaternion), velocity FLOATING_BASE_LINEAR_VELOCITY / FLOATING_BASE_ANGULAR_VELOCITY."""
    joint = model.joints[1]
    lo, hi = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
    q0 = joint.idx_q
    lo[q0 : q0 + 3], hi[q0 : q0 + 3] = -np.inf, np.inf
    lo[q0 + 3 : q0 + 7], hi[q0 + 3 : q0 + 7] = -1.0, 1.0
    model.lowerPositionLimit, model.upperPositionLimit = lo, hi
    v = np.array(model.velocityLimit)
    v0 = joint.idx_v
    v[v0 : v0 + 3] = FLOATING_BASE_LINEAR_VELOCITY
    v[v0 + 3 : v0 + 6] = FLOATING_BASE_ANGULAR_VELOCITY
    model.velocityLimit = v
    if hasattr(model, "lowerVelocityLimit"):  # pinocchio >= 3.4 keeps both (magnitudes)
        lv = np.array(model.lowerVelocityLimit)
        lv[v0 : v0 + 6] = v[v0 : v0 + 6]
        model.lowerVelocityLimit = lv


def _with_free_flyer(model: pin.Model) -> pin.Model:
    """``model`` (fixed base, e.g. a DH table's) mounted on a free-flyer root joint."""
    base = pin.Model()
    jid = base.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
    base.addJointFrame(jid)
    out = pin.appendModel(base, model, base.getFrameId("root_joint"), pin.SE3.Identity())
    out.name = model.name
    _set_free_flyer_limits(out)
    return out


def _reference_posture(model: pin.Model, srdf: Path, posture: str | None,
                       name: str) -> np.ndarray | None:
    """The SRDF's ``posture`` (or its first ``group_state``) as a (nq,) configuration
    of ``model`` (joints it does not name at pinocchio's neutral); None if it has none."""
    chosen = catalog.srdf_posture_name(srdf, posture)
    if chosen is None:
        return None
    try:
        pin.loadReferenceConfigurations(model, str(srdf), False)
    except _PINOCCHIO_ERRORS as exc:
        raise RobotError(f"{name}: SRDF file {str(srdf)!r} could not be read: {exc}") from None
    if chosen not in model.referenceConfigurations:
        return None
    return np.array(model.referenceConfigurations[chosen], dtype=float)


def _configuration_by_joint(full: pin.Model, q_full: np.ndarray, reduced: pin.Model) -> np.ndarray:
    """``q_full`` (a configuration of ``full``) restricted to the joints of ``reduced``."""
    q: np.ndarray = pin.neutral(reduced)
    for jid in range(1, reduced.njoints):
        joint = reduced.joints[jid]
        src = full.joints[full.getJointId(reduced.names[jid])]
        q[joint.idx_q : joint.idx_q + joint.nq] = q_full[src.idx_q : src.idx_q + src.nq]
    return q


def load_urdf(
    path: str | Path,
    ee_frame: str | None = None,
    *,
    package_dirs: list[str] | None = None,
    locked_joints: dict[str, float] | None = None,
    name: str | None = None,
    neutral: np.ndarray | None = None,
    floating_base: bool = False,
    srdf: str | Path | None = None,
    posture: str | None = None,
) -> Robot:
    """A Robot from a URDF file (collision and visual geometry loaded when present).

    ``locked_joints`` maps joint names to fixed values (e.g. gripper fingers);
    ``ee_frame`` defaults to the last frame of the tree. ``floating_base``: a
    free-flyer root joint (module docstring). ``srdf``/``posture``: the neutral
    configuration is that SRDF reference posture (``posture`` or the file's
    first ``group_state``), clipped into the limits. ``neutral`` (a preset,
    (nq,) — or the joints' part alone for a floating base) wins over both.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotError(f"URDF file {str(path)!r} does not exist")
    dirs = [str(d) for d in (package_dirs or [])]
    try:
        if floating_base:
            model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
        else:
            model = pin.buildModelFromUrdf(str(path))
    except _PINOCCHIO_ERRORS as exc:  # not a valid URDF model
        raise RobotError(f"URDF file {str(path)!r} could not be parsed: {exc}") from None
    label = name or path.stem
    if model.nv == 0:
        raise RobotError(f"{label}: the model has no joints (nv = 0): load it with "
                         "floating_base=True to move it as a free body")
    collision = _geometry(model, path, pin.GeometryType.COLLISION, dirs)
    if collision is not None:
        _check_collision_elements(path, model, collision)
    srdf_file = None if srdf is None else Path(srdf)
    if srdf_file is not None and not srdf_file.is_file():
        raise RobotError(f"{label}: SRDF file {str(srdf_file)!r} does not exist")
    q_posture = None
    if srdf_file is not None and neutral is None:
        q_posture = _reference_posture(model, srdf_file, posture, label)
    full = model
    lock_ids: list[int] = []
    q_ref = pin.neutral(model) if q_posture is None else q_posture.copy()
    if locked_joints:
        for jname, value in locked_joints.items():
            if not model.existJointName(jname):
                raise FrameError(f"locked joint {jname!r} is not in {str(path)!r}")
            jid = model.getJointId(jname)
            q_ref[model.joints[jid].idx_q] = value
            lock_ids.append(jid)
        if collision is not None:
            model, (collision,) = pin.buildReducedModel(model, [collision], lock_ids, q_ref)
        else:
            model = pin.buildReducedModel(model, lock_ids, q_ref)
        if q_posture is not None:
            q_posture = _configuration_by_joint(full, q_posture, model)

    def visual() -> pin.GeometryModel | None:  # read at its first use (Robot.visual_model)
        gm = _geometry(full, path, pin.GeometryType.VISUAL, dirs)
        if gm is None or not lock_ids:
            return gm
        reduced: pin.GeometryModel = pin.buildReducedModel(full, [gm], lock_ids, q_ref)[1][0]
        return reduced
    if ee_frame is None:
        ee_frame = model.frames[len(model.frames) - 1].name
    if floating_base:
        _set_free_flyer_limits(model)
    q0 = None
    if neutral is not None:
        q0 = np.asarray(neutral, dtype=float)
        if floating_base and q0.shape == (model.nq - 7,):
            q0 = np.concatenate([pin.neutral(model)[:7], q0])
    elif q_posture is not None:
        lo, hi = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
        one = one_coordinate(model)
        q0 = pin.normalize(model, np.where(one, np.clip(q_posture, lo, hi), q_posture))
    return Robot(
        model,
        ee_frame,
        name=label,
        collision_model=collision,
        neutral=q0,
        source=str(path),
        srdf="" if srdf_file is None else str(srdf_file),
        visual_loader=visual,
    )


def _geometry(model: pin.Model, path: Path, kind: Any, dirs: list[str]) -> pin.GeometryModel | None:
    """The URDF's collision or visual GeometryModel; None when its meshes cannot be
    read (missing files: the kinematics are still usable)."""
    try:
        gm: pin.GeometryModel = pin.buildGeomFromUrdf(model, str(path), kind, package_dirs=dirs)
    except _PINOCCHIO_ERRORS:
        return None
    return gm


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


def load_dh(path_or_table: Any, name: str | None = None, *,
            floating_base: bool = False) -> Robot:
    """A Robot from a DH table file (``robots/*.toml`` format) or a DHTable;
    ``floating_base``: on a free-flyer root joint (its base frame ``"base"``)."""
    from taskqp.model import dh, dh_file

    table = path_or_table
    if not isinstance(path_or_table, dh.DHTable):
        table = dh_file.load_dh_table(path_or_table)
    model, capsules = dh.build_model(table)
    if floating_base:
        model = _with_free_flyer(model)
    return Robot(
        model,
        table.ee_frame,
        name=name or table.name,
        capsules=capsules,
        source=str(path_or_table) if not isinstance(path_or_table, dh.DHTable) else table.name,
    )


def load_catalog_robot(entry: catalog.Entry, *, floating_base: bool = False) -> Robot:
    """A robot of the catalogue (:mod:`taskqp.model.catalog`) from example-robot-data's
    files: its end-effector frame, locked joints, neutral configuration and collision
    geometry by the catalogue's rules; RobotError when it cannot be loaded here."""
    urdf = catalog.urdf_path(entry)
    locked = catalog.locked_joints(entry)
    ee = entry.ee_frame or catalog.urdf_summary(urdf, locked).ee_frame
    return load_urdf(
        urdf,
        ee,
        package_dirs=[str(catalog.erd_share())],
        locked_joints=locked or None,
        name=entry.name,
        neutral=None if entry.neutral is None else np.array(entry.neutral),
        floating_base=floating_base,
        srdf=catalog.srdf_path(entry),
        posture=entry.posture,
    )


def load_robot(name_or_path: str | Path, floating_base: bool = False) -> Robot:
    """Load a robot by name or file.

    Names: ``"panda"`` (Franka Panda, 7 arm joints, fingers locked, ee
    ``panda_hand``), ``"ur5"`` (ee ``tool0``), every other robot of
    example-robot-data's table (``"ur10"``, ``"talos"``, ``"solo12"``, ...:
    :mod:`taskqp.model.catalog`, ``taskqp robots``), ``"drill_boom"`` (8-DOF
    rock-drilling boom, DH table ``robots/drill_boom.toml``), ``"planar:N"``
    (N revolute links in the x–y plane). Files: a ``.urdf`` path, or a
    ``.toml`` DH table path. ``floating_base=True`` mounts any of them on a
    free-flyer root joint (module docstring).
    """
    if not isinstance(name_or_path, str | Path):
        raise RobotError(f"robot: expected a name or a path, got {type(name_or_path).__name__}")
    if not isinstance(floating_base, bool | np.bool_):
        raise InputError(f"floating_base: expected True or False, got {floating_base!r}")
    floating = bool(floating_base)
    text = str(name_or_path)
    known = catalog.entry(text) if isinstance(name_or_path, str) else None
    if known is not None:
        return load_catalog_robot(known, floating_base=floating)
    if text in SHIPPED_DH:
        return load_dh(robots_dir() / f"{text}.toml", name=text, floating_base=floating)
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
        return load_dh(dh.planar_table(n), name=f"planar{n}", floating_base=floating)
    path = Path(text)
    if path.suffix.lower() == ".urdf":
        return load_urdf(path, floating_base=floating)
    if path.suffix.lower() == ".toml":
        if not path.is_file():
            raise RobotError(f"DH table file {text!r} does not exist")
        return load_dh(path, floating_base=floating)
    raise RobotError(
        f"unknown robot {text!r}: use {', '.join(repr(n) for n in SHIPPED_DH)}, 'planar:N', "
        "a robot of the installed "
        f"example-robot-data {catalog.erd_version()} ({', '.join(catalog.names())}; "
        "`taskqp robots` lists them), or a path to a .urdf or .toml (DH table) file"
    )


def as_configuration(robot: Robot, q: Any) -> np.ndarray:
    """Validate ``q`` for ``robot`` (finite, shape (nq,))."""
    return as_array("q", q, (robot.nq,))
