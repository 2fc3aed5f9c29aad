"""Task-based optimisation of a manipulator's structure (the seed's P-I and P-II).

Given a DH robot, the structure parameters left free (with bounds) and a
drilling pattern, find the structure and one joint configuration per hole
that reach every hole within the joint limits. One bounded nonlinear least
squares problem over all unknowns at once:

    x = [p (structure, n_p); q_1; ...; q_H (one configuration per hole)]

Structure parameters are named ``"<joint>.theta"``, ``"<joint>.d"``,
``"<joint>.a"``, ``"<joint>.alpha"`` (the DH constants of a row of the table;
for a joint's own variable the constant is its offset), ``"base.x"``,
``"base.y"``, ``"base.z"`` (m) and ``"base.roll"``, ``"base.pitch"``,
``"base.yaw"`` (rad, URDF convention R = Rz(yaw) Ry(pitch) Rx(roll), the
table's ``[base]``), and ``"tool.x"``, ``"tool.y"``, ``"tool.z"`` (m, the
``[tool]`` translation in DH frame n). ``fnmatch`` patterns select several
(``"*.a"``).

Residuals (each weighted by a :class:`Weights` entry; cost = ½ Σ r²):

- per hole, position: ``w_position · (p_tool − p_hole)`` (3 rows, m);
- per hole, orientation (by the pattern's ``orientation``):
  ``"direction"`` (roll free): ``w_orientation · [e₁·z, e₂·z]`` with z the
  tool z axis and e₁, e₂ an orthonormal basis orthogonal to the drilling
  direction (2 rows; ≈ the direction error in rad near the solution);
  ``"full"``: ``w_orientation · log₃(R_holeᵀ R_tool)`` (3 rows, rad);
  ``"position"``: none;
- per hole, distance from the joint limits: ``w_joint_margin · (q − q_mid) /
  (½ range)`` for every joint (0 at mid-range, ±1 at a limit);
- per hole, manipulability: ``w_manipulability / μ`` with μ = √det(J_v J_vᵀ)
  of the tool point's 3×n linear Jacobian (Yoshikawa, m³ for an arm of
  revolute joints; degenerate for planar arms — leave it at 0 there);
- structure, link length (mass proxy): ``w_link_length · L`` for every free
  ``a``/``d`` parameter (m) — minimises Σ L² of the free lengths;
- structure, change: ``w_structure_change · (p − p_initial)`` (m or rad).

Bounds for the constraints, residuals for the goals: the joint limits (of
every hole's configuration) and the parameter bounds are hard box
constraints of scipy's ``least_squares(method="trf")``, a trust-region
reflective method that keeps every iterate strictly inside the box and
behaves like Levenberg–Marquardt (Gauss–Newton steps in a trust region
scaled by the Jacobian) in the interior. So a result never violates a joint
limit or a design bound however the weights are chosen, and no penalty has
to be tuned "hard enough". The holes themselves are weighted residuals (the
hole weights 1/m, 1/rad are two orders above the regularising terms by
default); whether each hole is reached is judged afterwards, with the
structure fixed, against ``position_tolerance``/``angle_tolerance``.
scipy's ``method="lm"`` (MINPACK) takes neither bounds nor sparse Jacobians:
it would need the limits as penalty terms (never exactly met) and dense
factorisations of the (m × n) Jacobian with n in the hundreds. ``"trf"``
takes the scipy.sparse Jacobian with ``tr_solver="lsmr"``: on the 51-hole,
20-parameter benchmark (428 unknowns) it is an order of magnitude faster
than the dense exact trust region and than finite differences grouped by
``jac_sparsity`` (``comparisons/bench_design.py --compare``).

Jacobians are analytic (no finite differences): the columns of the joint
configuration come from pinocchio's frame Jacobian of the tool
(``LOCAL_WORLD_ALIGNED``). A structure parameter is a fixed screw motion at a
known place in the chain, ``T = T_{i-1} Rz(θ) Tz(d) Tx(a) Rx(α) ...``, so the
tool's velocity for a unit change of it is a twist fixed by the DH frames at
the current configuration (world axes, tool point):

- θ_i: rotation about z_{i-1} through o_{i-1}: ``[z × (p − o); z]``;
- d_i: translation along z_{i-1}: ``[z; 0]``;
- a_i: translation along x_i: ``[x; 0]``;
- α_i: rotation about x_i through o_i: ``[x × (p − o); x]``;
- base x/y/z: world axes; base yaw/pitch/roll: rotations through the base
  origin about z, Rz(yaw) y and Rz(yaw) Ry(pitch) x;
- tool x/y/z: translations along the axes of DH frame n.

The residual rows are then ``v`` (position), ``(z × e_k)ᵀ ω`` (direction),
``Jlog₃(E) R_toolᵀ ω`` (full orientation). The manipulability derivative uses
the kinematic Hessian written with the same twists: a motion ζ = (w, ω_ζ)
(tool-point velocity, angular velocity) at chain position r changes the
linear Jacobian column u_j of joint j by ``ω_ζ × u_j`` if ζ acts before joint
j (it carries the joint's axis along) and by ``ω_j × w`` otherwise.

Sparsity: the rows of hole h depend only on q_h and p, so the Jacobian is
block-arrow shaped; it is returned as a ``scipy.sparse.csr_matrix`` with a
fixed pattern (:meth:`DesignProblem.sparsity`).

Entry points: :func:`optimize_structure` (three stages: configurations of
the original structure by :func:`solve_configurations` — the "before"
report and the start —, the joint optimisation, the result checked with its
structure fixed — the "after" report), :func:`write_dh_table` (robots/-format
TOML that :func:`taskqp.load_robot` loads), :func:`plot_design` and
:func:`design_main` (the ``taskqp design`` command).
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import math
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import scipy.sparse as sp
from scipy.optimize import least_squares

from taskqp.errors import InputError, RobotError, SolverError, TaskqpError
from taskqp.jsonable import jsonable
from taskqp.model import dh
from taskqp.model.patterns import DrillPattern, Hole, load_pattern
from taskqp.validation import as_array, as_float

__all__ = [
    "DesignProblem",
    "DesignResult",
    "FreeParameter",
    "HoleReport",
    "Weights",
    "design_main",
    "dh_table_text",
    "free_parameters",
    "load_table",
    "optimize_structure",
    "plot_design",
    "solve_configurations",
    "structure_parameters",
    "write_dh_table",
]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_JOINT_FIELDS = ("theta", "d", "a", "alpha")
_BASE_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")
_TOOL_FIELDS = ("x", "y", "z")
_ANGLE_FIELDS = {"theta", "alpha", "roll", "pitch", "yaw"}


# ----------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FreeParameter:
    """A structure parameter left free: ``name`` and bounds ``lower <= p <= upper``.

    Bounds are absolute values in m (lengths) or rad (angles); ``lower <
    upper`` strictly (a parameter with equal bounds is not free).
    """

    name: str
    lower: float
    upper: float

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"free parameter name must be a non-empty string, got {self.name!r}")
        lo = as_float(f"free parameter {self.name!r}: lower", self.lower)
        hi = as_float(f"free parameter {self.name!r}: upper", self.upper)
        if not lo < hi:
            raise InputError(
                f"free parameter {self.name!r}: lower bound {lo} must be below upper bound {hi}"
            )
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)


@dataclass(frozen=True)
class Weights:
    """Weights of the objective terms (module docstring); 0 switches a term off.

    The defaults ask for the holes (1 per m, 1 per rad), then — two orders
    of magnitude softer — configurations away from the joint limits and the
    smallest change of the structure. The holes are soft targets (weighted
    residuals) while joint limits and parameter bounds are hard; keep the
    regularising weights well below the hole weights, and judge the result
    by the reached flags of :class:`HoleReport` (checked with the structure
    fixed).

    ``position`` per m, ``orientation`` per rad, ``joint_margin`` per unit of
    normalised joint offset from mid-range, ``link_length`` per m of a free
    length, ``manipulability`` per 1/μ, ``structure_change`` per m or rad.
    """

    position: float = 1.0
    orientation: float = 1.0
    joint_margin: float = 0.01
    link_length: float = 0.0
    manipulability: float = 0.0
    structure_change: float = 0.1

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(
                self, f.name, as_float(f"weights.{f.name}", getattr(self, f.name), minimum=0.0)
            )
        if self.position == 0.0:
            raise InputError("weights.position: must be > 0 (the holes must be reached)")

    @classmethod
    def parse(cls, text: str | Iterable[str], base: Weights | None = None) -> Weights:
        """Weights from ``"key=value,key=value"`` strings (unknown keys: InputError)."""
        items = [text] if isinstance(text, str) else list(text)
        values = dataclasses.asdict(base or cls())
        for item in items:
            for part in item.split(","):
                part = part.strip()
                if not part:
                    continue
                key, sep, val = part.partition("=")
                key = key.strip()
                if not sep or key not in values:
                    raise InputError(
                        f"weights: expected key=value with key in {sorted(values)}, got {part!r}"
                    )
                try:
                    values[key] = float(val)
                except ValueError:
                    raise InputError(f"weights: {key}: not a number: {val!r}") from None
        return cls(**values)


@dataclass(frozen=True)
class _Param:
    name: str
    group: str  # "joint" | "base" | "tool"
    field: str
    joint: int  # 1-based joint index for "joint"; 0 for base; n + 1 for tool

    @property
    def is_angle(self) -> bool:
        return self.field in _ANGLE_FIELDS

    @property
    def is_length(self) -> bool:
        return self.group == "joint" and self.field in ("a", "d")


def _base_rpy(table: dh.DHTable) -> np.ndarray:
    return np.array(pin.rpy.matrixToRpy(np.array(table.base[:3, :3])))


def structure_parameters(table: dh.DHTable) -> dict[str, float]:
    """Every structure parameter of ``table`` that can be freed, with its value (m, rad)."""
    out: dict[str, float] = {}
    for j in table.joints:
        for f in _JOINT_FIELDS:
            out[f"{j.name}.{f}"] = float(getattr(j, f))
    rpy = _base_rpy(table)
    for k, f in enumerate(_BASE_FIELDS):
        out[f"base.{f}"] = float(table.base[k, 3]) if k < 3 else float(rpy[k - 3])
    for k, f in enumerate(_TOOL_FIELDS):
        out[f"tool.{f}"] = float(table.tool[k, 3])
    return out


def _describe(table: dh.DHTable, name: str) -> _Param:
    group, _, fld = name.rpartition(".")
    if group in ("base", "tool") and fld in (_BASE_FIELDS if group == "base" else _TOOL_FIELDS):
        return _Param(name, group, fld, 0 if group == "base" else table.n + 1)
    for i, j in enumerate(table.joints):
        if j.name == group and fld in _JOINT_FIELDS:
            return _Param(name, "joint", fld, i + 1)
    raise InputError(f"unknown structure parameter {name!r}")


def _default_bounds(name: str, value: float) -> tuple[float, float]:
    if name.rpartition(".")[2] in _ANGLE_FIELDS:
        return value - math.pi / 6, value + math.pi / 6
    span = max(0.5, 0.5 * abs(value))
    return value - span, value + span


def free_parameters(
    table: dh.DHTable,
    spec: Iterable[str | FreeParameter | tuple[str, float, float]],
) -> list[FreeParameter]:
    """Resolve a free-parameter specification against ``table``.

    Items: a :class:`FreeParameter`; a tuple ``(name, lower, upper)`` (m,
    rad); a string ``"NAME"`` (default bounds: lengths ±max(0.5 m, 50 %),
    angles ±30°), ``"NAME=LO:HI"`` (absolute bounds; angles in DEGREES) or
    ``"NAME=+-D"`` (value ± D; angles in degrees). NAME may be an fnmatch
    pattern (``"*.a"``). Unknown names, patterns matching nothing, duplicates
    and inverted bounds raise :class:`InputError`; so does a starting value
    outside its bounds.
    """
    values = structure_parameters(table)
    out: dict[str, FreeParameter] = {}

    def add(fp: FreeParameter) -> None:
        if fp.name not in values:
            raise InputError(
                f"unknown structure parameter {fp.name!r}; names are <joint>.theta|d|a|alpha "
                f"(joints: {', '.join(j.name for j in table.joints)}), "
                "base.x|y|z|roll|pitch|yaw, tool.x|y|z"
            )
        if fp.name in out:
            raise InputError(f"structure parameter {fp.name!r} is freed twice")
        v = values[fp.name]
        if not fp.lower <= v <= fp.upper:
            raise InputError(
                f"structure parameter {fp.name!r}: its value {v:.6g} is outside the bounds "
                f"[{fp.lower:.6g}, {fp.upper:.6g}]"
            )
        out[fp.name] = fp

    if isinstance(spec, str | FreeParameter):
        spec = [spec]
    for item in spec:
        if isinstance(item, FreeParameter):
            add(item)
            continue
        if isinstance(item, tuple):
            if len(item) != 3:
                raise InputError(f"free parameter: expected (name, lower, upper), got {item!r}")
            add(FreeParameter(str(item[0]), item[1], item[2]))
            continue
        if not isinstance(item, str):
            raise InputError(f"free parameter: expected a string, got {item!r}")
        for part in item.split(","):
            part = part.strip()
            if not part:
                continue
            pat, sep, bounds = part.partition("=")
            pat = pat.strip()
            names = [n for n in values if fnmatch.fnmatchcase(n, pat)]
            if not names:
                if any(c in pat for c in "*?["):
                    raise InputError(f"free parameter pattern {pat!r} matches no parameter")
                names = [pat]  # add() names the unknown parameter
            for name in names:
                v = values.get(name, 0.0)
                if not sep:
                    lo, hi = _default_bounds(name, v)
                else:
                    scale = math.pi / 180 if name.rpartition(".")[2] in _ANGLE_FIELDS else 1.0
                    b = bounds.strip()
                    try:
                        if b.startswith("+-") or b.startswith("±"):
                            delta = float(b.lstrip("+-±")) * scale
                            lo, hi = v - delta, v + delta
                        else:
                            lo_s, colon, hi_s = b.partition(":")
                            if not colon:
                                raise ValueError
                            lo, hi = float(lo_s) * scale, float(hi_s) * scale
                    except ValueError:
                        raise InputError(
                            f"free parameter {part!r}: bounds must be LO:HI or +-D"
                        ) from None
                add(FreeParameter(name, lo, hi))
    return list(out.values())


def _table_with(table: dh.DHTable, params: Sequence[_Param], p: np.ndarray,
                name: str | None = None, description: str | None = None) -> dh.DHTable:
    """``table`` with the parameters ``params`` set to ``p``."""
    joints = list(table.joints)
    base = np.array(table.base)
    tool = np.array(table.tool)
    rpy = None
    changes: dict[int, dict[str, float]] = {}
    for prm, v in zip(params, p, strict=True):
        if prm.group == "joint":
            changes.setdefault(prm.joint - 1, {})[prm.field] = float(v)
        elif prm.group == "tool":
            tool[_TOOL_FIELDS.index(prm.field), 3] = v
        elif prm.field in ("x", "y", "z"):
            base[_BASE_FIELDS.index(prm.field), 3] = v
        else:
            if rpy is None:
                rpy = _base_rpy(table)
            rpy[_BASE_FIELDS.index(prm.field) - 3] = v
    if rpy is not None:
        base[:3, :3] = pin.rpy.rpyToMatrix(*rpy)
    for i, kw in changes.items():
        joints[i] = dataclasses.replace(joints[i], **kw)
    return dh.DHTable(
        name=name or table.name,
        description=table.description if description is None else description,
        joints=tuple(joints),
        base=base,
        tool=tool,
        ee_frame=table.ee_frame,
    )


def load_table(robot: Any) -> dh.DHTable:
    """A DH table from a DHTable, ``"drill_boom"``, ``"planar:N"``, a ``.toml`` path,
    or a :class:`taskqp.Robot` loaded from a DH table file."""
    from taskqp.model.robot import Robot, robots_dir

    if isinstance(robot, dh.DHTable):
        return robot
    if isinstance(robot, Robot):
        if robot.source.endswith(".toml"):
            return dh.load_dh_table(robot.source)
        raise RobotError(
            f"robot {robot.name!r}: structure optimisation needs a DH table robot "
            "(a robots/*.toml file or planar:N); pass the table or its path"
        )
    if not isinstance(robot, str | Path):
        raise RobotError(f"robot: expected a DHTable, a name or a path, got {type(robot).__name__}")
    text = str(robot)
    if text.startswith("planar:"):
        try:
            n = int(text.split(":", 1)[1])
        except ValueError:
            raise RobotError(f"robot spec {text!r}: expected 'planar:N'") from None
        return dh.planar_table(n)
    path = Path(text)
    if path.suffix.lower() == ".toml":
        return dh.load_dh_table(path)
    shipped = robots_dir() / f"{text}.toml"
    if shipped.is_file():
        return dh.load_dh_table(shipped)
    raise RobotError(
        f"robot {text!r}: not a DH table robot (use a robots/ name such as 'drill_boom', "
        "'planar:N' or a .toml path)"
    )


# ----------------------------------------------------------------------------
# The least-squares problem
# ----------------------------------------------------------------------------


@dataclass
class _Kin:
    """Kinematics of every hole at one structure: arrays over holes (H first)."""

    P: np.ndarray  # (H, 3) tool positions
    R: np.ndarray  # (H, 3, 3) tool rotations
    J: np.ndarray  # (H, 6, n) LWA tool Jacobians (all joints)
    S: np.ndarray  # (H, 6, n_p) LWA twists of the structure parameters


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along axis -2 of stacked column vectors (..., 3, k)."""
    return np.cross(a, b, axis=-2)


class DesignProblem:
    """The bounded least-squares problem of one structure design (module docstring).

    ``table``: the starting structure; ``pattern``: the holes; ``free``: the
    free parameters (from :func:`free_parameters`; empty = configurations
    only, i.e. inverse kinematics of every hole); ``weights``;
    ``orientation``: ``None`` takes the pattern's. Unknowns ``x = [p; q_1 ..
    q_H]`` (a joint with equal lower and upper limits is held fixed and not
    an unknown).
    """

    def __init__(
        self,
        table: dh.DHTable,
        pattern: DrillPattern,
        free: Sequence[FreeParameter] = (),
        weights: Weights | None = None,
        orientation: str | None = None,
        p_initial: np.ndarray | None = None,
    ) -> None:
        if not isinstance(table, dh.DHTable):
            raise InputError(f"table: expected a DHTable, got {type(table).__name__}")
        if not isinstance(pattern, DrillPattern):
            raise InputError(f"pattern: expected a DrillPattern, got {type(pattern).__name__}")
        if orientation is not None and orientation != pattern.orientation:
            pattern = pattern.with_orientation(orientation)
        self.table = table
        self.pattern = pattern
        self.orientation = pattern.orientation
        self.weights = weights or Weights()
        self.free = list(free)
        names = [f.name for f in self.free]
        if len(set(names)) != len(names):
            raise InputError(f"free parameters: duplicate names in {names}")
        self.params = [_describe(table, f.name) for f in self.free]
        values = structure_parameters(table)
        self.p0 = np.array([values[f.name] for f in self.free], dtype=float)
        self.p_initial = self.p0.copy() if p_initial is None else np.asarray(p_initial, float)
        self.p_lower = np.array([f.lower for f in self.free], dtype=float)
        self.p_upper = np.array([f.upper for f in self.free], dtype=float)
        n = table.n
        self.n = n
        self.H = len(pattern)
        self.lower = table.lower
        self.upper = table.upper
        self.movable = np.flatnonzero(self.upper > self.lower)
        self.mid = 0.5 * (self.lower + self.upper)
        self.half = 0.5 * (self.upper - self.lower)
        self.nm = len(self.movable)
        self.n_p = len(self.free)
        self.targets = pattern.positions
        self.directions = pattern.directions
        self.rotations = pattern.rotations
        # orthonormal basis orthogonal to each drilling direction
        e1 = np.cross(self.directions, [0.0, 0.0, 1.0])
        bad = np.linalg.norm(e1, axis=1) < 1e-6
        e1[bad] = np.cross(self.directions[bad], [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        self.e = np.stack([e1, np.cross(self.directions, e1)], axis=1)  # (H, 2, 3)
        self.n_ori = {"direction": 2, "full": 3, "position": 0}[self.orientation]
        w = self.weights
        self.n_manip = 1 if w.manipulability > 0 else 0
        self.n_margin = self.nm if w.joint_margin > 0 else 0
        self.n_dense = 3 + self.n_ori + self.n_manip  # rows of a hole over [q_h, p]
        self.length_idx = np.array(
            [k for k, prm in enumerate(self.params) if prm.is_length], dtype=int
        )
        self.n_length = len(self.length_idx) if w.link_length > 0 else 0
        self.n_change = self.n_p if w.structure_change > 0 else 0
        self.rows_hole = self.n_dense + self.n_margin
        self.m = self.H * self.rows_hole + self.n_length + self.n_change
        self.n_unknowns = self.n_p + self.H * self.nm
        self._ranks = np.concatenate(
            [self.movable + 1, np.array([prm.joint for prm in self.params], dtype=int)]
        )
        self._build_pattern()
        self._model_key: bytes | None = None
        self._kin_key: bytes | None = None
        self._kin: _Kin | None = None

    # ------------------------------------------------------------ layout
    def _build_pattern(self) -> None:
        H, nm, npar, nd = self.H, self.nm, self.n_p, self.n_dense
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        hole_rows = np.arange(H)[:, None] * self.rows_hole
        qcols = npar + np.arange(H)[:, None] * nm + np.arange(nm)[None, :]  # (H, nm)
        allcols = np.concatenate([qcols, np.broadcast_to(np.arange(npar), (H, npar))], axis=1)
        r_dense = hole_rows[:, :, None] + np.arange(nd)[None, :, None]  # (H, nd, 1)
        rows.append(np.broadcast_to(r_dense, (H, nd, nm + npar)).ravel())
        cols.append(np.broadcast_to(allcols[:, None, :], (H, nd, nm + npar)).ravel())
        if self.n_margin:
            rows.append((hole_rows + nd + np.arange(nm)[None, :]).ravel())
            cols.append(qcols.ravel())
        g0 = H * self.rows_hole
        if self.n_length:
            rows.append(g0 + np.arange(self.n_length))
            cols.append(self.length_idx.copy())
        if self.n_change:
            rows.append(g0 + self.n_length + np.arange(npar))
            cols.append(np.arange(npar))
        self._rows = np.concatenate(rows).astype(np.int64)
        self._cols = np.concatenate(cols).astype(np.int64)
        # CSR conversion order, computed once
        coo = sp.coo_matrix(
            (np.arange(1, len(self._rows) + 1, dtype=float), (self._rows, self._cols)),
            shape=(self.m, self.n_unknowns),
        ).tocsr()
        self._csr_indptr = coo.indptr
        self._csr_indices = coo.indices
        self._csr_order = (coo.data - 1).astype(np.int64)

    def sparsity(self) -> sp.csr_matrix:
        """The (m, n) 0/1 pattern of the Jacobian."""
        data = np.ones(len(self._rows))
        return sp.csr_matrix((data, self._csr_indices.copy(), self._csr_indptr.copy()),
                             shape=(self.m, self.n_unknowns))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of x: parameter bounds, then joint limits per hole."""
        lo = np.concatenate([self.p_lower, np.tile(self.lower[self.movable], self.H)])
        hi = np.concatenate([self.p_upper, np.tile(self.upper[self.movable], self.H)])
        return lo, hi

    def pack(self, p: np.ndarray | None, Q: np.ndarray) -> np.ndarray:
        """x from structure values ``p`` (n_p,) (None: the start) and configurations (H, n)."""
        p = self.p0 if p is None else np.asarray(p, dtype=float)
        Q = as_array("configurations", Q, (self.H, self.n))
        return np.concatenate([p, Q[:, self.movable].ravel()])

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p (n_p,), Q (H, n)) from x; fixed joints at their (single) limit value."""
        p = x[: self.n_p]
        Q = np.tile(self.lower, (self.H, 1))
        Q[:, self.movable] = x[self.n_p :].reshape(self.H, self.nm)
        return p, Q

    def structure(self, p: np.ndarray, name: str | None = None,
                  description: str | None = None) -> dh.DHTable:
        """The DH table with the free parameters at ``p``."""
        return _table_with(self.table, self.params, np.asarray(p, float), name, description)

    # ------------------------------------------------------------ kinematics
    def _model_for(self, p: np.ndarray) -> None:
        key = p.tobytes()
        if key == self._model_key:
            return
        table = self.structure(p) if self.n_p else self.table
        self._current_table = table
        self._model, _ = dh.build_model(table)
        self._data = self._model.createData()
        self._tool = self._model.getFrameId(table.ee_frame)
        self._links = [self._model.getFrameId(f"link_{i + 1}") for i in range(self.n)]
        self._model_key = key

    def kinematics(self, x: np.ndarray) -> _Kin:
        """Tool poses, tool Jacobians and structure twists of every hole at x (cached)."""
        x = np.asarray(x, dtype=float)
        key = x.tobytes()
        if key == self._kin_key and self._kin is not None:
            return self._kin
        p, Q = self.unpack(x)
        self._model_for(p)
        model, data, tool, links = self._model, self._data, self._tool, self._links
        H, n = self.H, self.n
        P = np.empty((H, 3))
        R = np.empty((H, 3, 3))
        J = np.empty((H, 6, n))
        F = np.empty((H, n + 1, 3, 4))  # DH frames 0..n: rotation | origin
        base = self._current_table.base
        F[:, 0, :, :3] = base[:3, :3]
        F[:, 0, :, 3] = base[:3, 3]
        for h in range(H):
            pin.computeJointJacobians(model, data, Q[h])
            pin.updateFramePlacements(model, data)
            M = data.oMf[tool]
            P[h] = M.translation
            R[h] = M.rotation
            J[h] = pin.getFrameJacobian(model, data, tool, _LWA).reshape(6, n)
            if self.n_p:
                for i, fid in enumerate(links):
                    Mi = data.oMf[fid]
                    F[h, i + 1, :, :3] = Mi.rotation
                    F[h, i + 1, :, 3] = Mi.translation
        S = np.zeros((H, 6, self.n_p))
        if self.n_p:
            rpy = _base_rpy(self._current_table)
            for k, prm in enumerate(self.params):
                if prm.group == "joint":
                    i = prm.joint
                    if prm.field in ("theta", "d"):
                        axis, origin = F[:, i - 1, :, 2], F[:, i - 1, :, 3]
                    else:
                        axis, origin = F[:, i, :, 0], F[:, i, :, 3]
                    rotation = prm.field in ("theta", "alpha")
                elif prm.group == "tool":
                    axis = F[:, n, :, _TOOL_FIELDS.index(prm.field)]
                    origin, rotation = None, False
                else:
                    origin = F[:, 0, :, 3]
                    rotation = prm.field in ("roll", "pitch", "yaw")
                    if prm.field == "yaw":
                        a = np.array([0.0, 0.0, 1.0])
                    elif prm.field == "pitch":
                        a = pin.rpy.rpyToMatrix(0.0, 0.0, rpy[2])[:, 1]
                    elif prm.field == "roll":
                        a = pin.rpy.rpyToMatrix(0.0, rpy[1], rpy[2])[:, 0]
                    else:
                        a = np.eye(3)[_BASE_FIELDS.index(prm.field)]
                    axis = np.broadcast_to(a, (H, 3))
                if rotation:
                    S[:, :3, k] = np.cross(axis, P - origin)
                    S[:, 3:, k] = axis
                else:
                    S[:, :3, k] = axis
        self._kin = _Kin(P, R, J, S)
        self._kin_key = key
        return self._kin

    # ------------------------------------------------------------ residuals
    def _orientation_residual(self, kin: _Kin) -> np.ndarray:
        if self.orientation == "direction":
            z = kin.R[:, :, 2]
            return np.einsum("hkc,hc->hk", self.e, z)
        if self.orientation == "full":
            return np.array(
                [pin.log3(Rd.T @ R) for Rd, R in zip(self.rotations, kin.R, strict=True)]
            ).reshape(self.H, 3)
        return np.zeros((self.H, 0))

    def _manipulability(self, kin: _Kin) -> np.ndarray:
        Jv = kin.J[:, :3, :]
        A = Jv @ Jv.transpose(0, 2, 1)
        return np.sqrt(np.clip(np.linalg.det(A), 0.0, None))

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """The weighted residual vector r(x) (m,), layout in :meth:`row_names`."""
        kin = self.kinematics(x)
        p, Q = self.unpack(np.asarray(x, float))
        w = self.weights
        blocks = [w.position * (kin.P - self.targets)]
        if self.n_ori:
            blocks.append(w.orientation * self._orientation_residual(kin))
        if self.n_manip:
            mu = self._manipulability(kin)
            blocks.append((w.manipulability / np.maximum(mu, 1e-12))[:, None])
        if self.n_margin:
            mv = self.movable
            blocks.append(w.joint_margin * (Q[:, mv] - self.mid[mv]) / self.half[mv])
        out = [np.concatenate(blocks, axis=1).ravel()]
        if self.n_length:
            out.append(w.link_length * p[self.length_idx])
        if self.n_change:
            out.append(w.structure_change * (p - self.p_initial))
        return np.concatenate(out)

    def row_names(self) -> list[str]:
        """A label for every residual row."""
        labels = ["px", "py", "pz"] + (["dir1", "dir2"] if self.orientation == "direction"
                                        else ["rx", "ry", "rz"] if self.orientation == "full"
                                        else [])
        labels += ["manipulability"] * self.n_manip
        labels += [f"margin:{self.table.joints[j].name}" for j in self.movable][: self.n_margin]
        out = [f"{h.name}:{lab}" for h in self.pattern.holes for lab in labels]
        out += [f"length:{self.params[k].name}" for k in self.length_idx][: self.n_length]
        out += [f"change:{prm.name}" for prm in self.params][: self.n_change]
        return out

    def hole_blocks(self, x: np.ndarray) -> np.ndarray:
        """The dense Jacobian rows of every hole over [q_h, p]: (H, n_dense, nm + n_p).

        Rows: position (3), orientation (0/2/3), manipulability (0/1); the
        joint-margin rows are diagonal (``w_joint_margin / (½ range)``).
        """
        kin = self.kinematics(x)
        w = self.weights
        H = self.H
        # LWA columns of every unknown of a hole: its own joints, then the structure
        C = np.concatenate([kin.J[:, :, self.movable], kin.S], axis=2)  # (H, 6, nm + np)
        dense = [w.position * C[:, :3, :]]
        if self.orientation == "direction":
            z = kin.R[:, :, 2]
            zxe = np.cross(z[:, None, :], self.e)  # (H, 2, 3)
            dense.append(w.orientation * np.einsum("hkc,hcv->hkv", zxe, C[:, 3:, :]))
        elif self.orientation == "full":
            L = np.empty((H, 3, 3))
            for h in range(H):
                E = self.rotations[h].T @ kin.R[h]
                L[h] = pin.Jlog3(E) @ kin.R[h].T
            dense.append(w.orientation * (L @ C[:, 3:, :]))
        if self.n_manip:
            dense.append(self._manipulability_rows(kin, C))
        return np.concatenate(dense, axis=1)

    def jacobian(self, x: np.ndarray) -> sp.csr_matrix:
        """The analytic Jacobian dr/dx (m, n) as a scipy.sparse CSR matrix."""
        w = self.weights
        H = self.H
        data = [self.hole_blocks(x).ravel()]
        if self.n_margin:
            mv = self.movable
            data.append(np.broadcast_to(w.joint_margin / self.half[mv], (H, self.nm)).ravel())
        if self.n_length:
            data.append(np.full(self.n_length, w.link_length))
        if self.n_change:
            data.append(np.full(self.n_p, w.structure_change))
        vals = np.concatenate(data)[self._csr_order]
        return sp.csr_matrix((vals, self._csr_indices, self._csr_indptr),
                             shape=(self.m, self.n_unknowns))

    def _manipulability_rows(self, kin: _Kin, C: np.ndarray) -> np.ndarray:
        """d(w_m / μ)/dx over [q_h, p] for every hole: (H, 1, nm + np)."""
        Jv, Jw = kin.J[:, :3, :], kin.J[:, 3:, :]
        A = Jv @ Jv.transpose(0, 2, 1)
        mu = np.sqrt(np.clip(np.linalg.det(A), 1e-300, None))
        G = np.linalg.solve(A, Jv)  # (H, 3, n): d log μ = Σ G ⊙ dJ_v
        a = _cross(Jv, G)  # u_j × G_j
        b = _cross(G, Jw)  # G_j × ω_j
        zeros = np.zeros((self.H, 3, 1))
        # ranks r = 0 (base) .. n + 1 (tool); joints j = 1 .. n (array index j - 1)
        # suffix[r] = Σ_{j > r} a_j,  prefix[r] = Σ_{j <= r} b_j
        suffix = np.concatenate([np.cumsum(a[:, :, ::-1], axis=2)[:, :, ::-1], zeros, zeros],
                                axis=2)
        cum_b = np.cumsum(b, axis=2)
        prefix = np.concatenate([zeros, cum_b, cum_b[:, :, -1:]], axis=2)
        r = self._ranks
        s = np.einsum("hcv,hcv->hv", C[:, 3:, :], suffix[:, :, r]) + np.einsum(
            "hcv,hcv->hv", C[:, :3, :], prefix[:, :, r]
        )
        return (-self.weights.manipulability / mu)[:, None, None] * s[:, None, :]

    # ------------------------------------------------------------ reports
    def hole_errors(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per hole: position error (m) and orientation error (rad) at x.

        Orientation error: the angle between tool z and the drilling direction
        (``"direction"``), the rotation angle of R_holeᵀ R_tool (``"full"``),
        0 (``"position"``).
        """
        kin = self.kinematics(x)
        pos = np.linalg.norm(kin.P - self.targets, axis=1)
        if self.orientation == "direction":
            c = np.clip(np.einsum("hc,hc->h", kin.R[:, :, 2], self.directions), -1.0, 1.0)
            ang = np.arccos(c)
        elif self.orientation == "full":
            ang = np.linalg.norm(self._orientation_residual(kin), axis=1)
        else:
            ang = np.zeros(self.H)
        return pos, ang

    def report(self, x: np.ndarray, position_tolerance: float,
               angle_tolerance: float) -> HoleReport:
        pos, ang = self.hole_errors(x)
        _, Q = self.unpack(np.asarray(x, float))
        mv = self.movable
        rng = (self.upper - self.lower)[mv]
        margin = np.minimum(Q[:, mv] - self.lower[mv], self.upper[mv] - Q[:, mv]) / rng
        worst = np.argmin(margin, axis=1) if self.nm else np.zeros(self.H, dtype=int)
        kin = self.kinematics(x)
        return HoleReport(
            names=[h.name for h in self.pattern.holes],
            position_error=pos,
            angle_error=ang,
            reached=(pos <= position_tolerance) & (ang <= angle_tolerance),
            joint_margin=margin.min(axis=1) if self.nm else np.full(self.H, np.inf),
            worst_joint=[self.table.joints[mv[k]].name for k in worst] if self.nm else [],
            manipulability=self._manipulability(kin),
            q=Q.copy(),
        )


@dataclass
class HoleReport:
    """Per-hole figures of one structure: errors (m, rad), reached flags,
    the smallest joint-limit margin (fraction of the joint's range: 0 at a
    limit, 0.5 at mid-range) and the joint it belongs to, manipulability μ,
    the configurations (H, n)."""

    names: list[str]
    position_error: np.ndarray
    angle_error: np.ndarray
    reached: np.ndarray
    joint_margin: np.ndarray
    worst_joint: list[str]
    manipulability: np.ndarray
    q: np.ndarray

    @property
    def n_reached(self) -> int:
        return int(np.count_nonzero(self.reached))

    def summary(self) -> dict[str, Any]:
        return {
            "holes": len(self.names),
            "reached": self.n_reached,
            "unreached": [n for n, ok in zip(self.names, self.reached, strict=True) if not ok],
            "max_position_error": float(self.position_error.max()),
            "rms_position_error": float(np.sqrt(np.mean(self.position_error**2))),
            "max_angle_error": float(self.angle_error.max()),
            "min_joint_margin": float(self.joint_margin.min()),
            "min_joint_margin_joint": (self.worst_joint[int(np.argmin(self.joint_margin))]
                                       if self.worst_joint else None),
            "mean_joint_margin": float(self.joint_margin.mean()),
            "min_manipulability": float(self.manipulability.min()),
        }


@dataclass
class DesignResult:
    """What :func:`optimize_structure` found.

    ``table_before``/``table_after``: the structures; ``parameters``: name →
    (before, after) of the free parameters (m, rad); ``before``/``after``:
    :class:`HoleReport` of each structure (each checked with the structure
    fixed); ``solver``: figures of the joint optimisation (time_s, nfev,
    njev = iterations, status, message, cost, unknowns, residuals, nnz).
    """

    table_before: dh.DHTable
    table_after: dh.DHTable
    pattern: DrillPattern
    free: list[FreeParameter]
    parameters: dict[str, tuple[float, float]]
    before: HoleReport
    after: HoleReport
    solver: dict[str, Any]
    weights: Weights
    orientation: str
    tolerances: tuple[float, float]
    files: dict[str, str] = field(default_factory=dict)

    @property
    def all_reached(self) -> bool:
        return bool(np.all(self.after.reached))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary."""
        return {
            "robot": self.table_before.name,
            "pattern": self.pattern.name,
            "holes": len(self.pattern),
            "orientation": self.orientation,
            "tolerances": {"position_m": self.tolerances[0], "angle_rad": self.tolerances[1]},
            "weights": dataclasses.asdict(self.weights),
            "free": {f.name: [f.lower, f.upper] for f in self.free},
            "parameters": {k: {"before": v[0], "after": v[1]} for k, v in
                           self.parameters.items()},
            "link_lengths": _link_lengths(self.table_before, self.table_after),
            "before": self.before.summary(),
            "after": self.after.summary(),
            "all_reached": self.all_reached,
            "solver": self.solver,
            "files": self.files,
        }

    def summary(self) -> str:
        """A readable before/after table."""
        b, a = self.before.summary(), self.after.summary()
        reached_b = f"{b['reached']}/{b['holes']}"
        reached_a = f"{a['reached']}/{a['holes']}"
        lines = [
            f"{self.table_before.name}: structure for pattern {self.pattern.name!r} "
            f"({len(self.pattern)} holes, orientation {self.orientation})",
            "",
            f"{'':28s}{'before':>18s}{'after':>18s}",
            f"{'holes reached':28s}{reached_b:>18s}{reached_a:>18s}",
            f"{'max position error (mm)':28s}{1e3 * b['max_position_error']:>18.3f}"
            f"{1e3 * a['max_position_error']:>18.3f}",
            f"{'rms position error (mm)':28s}{1e3 * b['rms_position_error']:>18.3f}"
            f"{1e3 * a['rms_position_error']:>18.3f}",
            f"{'max angle error (mrad)':28s}{1e3 * b['max_angle_error']:>18.3f}"
            f"{1e3 * a['max_angle_error']:>18.3f}",
            f"{'min joint-limit margin':28s}{b['min_joint_margin']:>18.3f}"
            f"{a['min_joint_margin']:>18.3f}",
            f"{'  at joint':28s}{b['min_joint_margin_joint'] or '-':>18s}"
            f"{a['min_joint_margin_joint'] or '-':>18s}",
            f"{'mean joint-limit margin':28s}{b['mean_joint_margin']:>18.3f}"
            f"{a['mean_joint_margin']:>18.3f}",
            f"{'min manipulability':28s}{b['min_manipulability']:>18.4g}"
            f"{a['min_manipulability']:>18.4g}",
        ]
        if b["unreached"]:
            shown = ", ".join(b["unreached"][:12]) + (" ..." if len(b["unreached"]) > 12 else "")
            lines.append(f"unreached before: {shown}")
        if a["unreached"]:
            lines.append(f"unreached after:  {', '.join(a['unreached'])}")
        lines += ["", f"{'free parameter':28s}{'before':>18s}{'after':>18s}{'bounds':>22s}"]
        for fp in self.free:
            v0, v1 = self.parameters[fp.name]
            ang = fp.name.rpartition(".")[2] in _ANGLE_FIELDS
            s = 180 / math.pi if ang else 1.0
            unit = "deg" if ang else "m"
            lines.append(
                f"{fp.name + ' (' + unit + ')':28s}{v0 * s:>18.4f}{v1 * s:>18.4f}"
                f"{f'[{fp.lower * s:.3f}, {fp.upper * s:.3f}]':>22s}"
            )
        lines += ["", f"{'link lengths (m)':28s}{'before':>18s}{'after':>18s}"]
        for key, v in _link_lengths(self.table_before, self.table_after).items():
            lines.append(f"{key:28s}{v['before']:>18.4f}{v['after']:>18.4f}")
        s = self.solver
        lines += [
            "",
            f"solver: least_squares(trf, sparse lsmr) {s['unknowns']} unknowns, "
            f"{s['residuals']} residuals, {s['nnz']} Jacobian non-zeros; "
            f"{s['njev']} iterations, {s['nfev']} evaluations, {s['time_s']:.2f} s "
            f"(total with checks {s['total_time_s']:.2f} s); status {s['status']}: "
            f"{s['message']}",
        ]
        for k, v in self.files.items():
            lines.append(f"wrote {k}: {v}")
        return "\n".join(lines)


def _link_lengths(before: dh.DHTable, after: dh.DHTable) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for jb, ja in zip(before.joints, after.joints, strict=True):
        for f in ("a", "d"):
            vb, va = float(getattr(jb, f)), float(getattr(ja, f))
            if vb != 0.0 or va != 0.0:
                out[f"{jb.name}.{f}"] = {"before": vb, "after": va}
    tb = float(sum(abs(j.a) + abs(j.d) for j in before.joints))
    ta = float(sum(abs(j.a) + abs(j.d) for j in after.joints))
    out["total |a| + |d|"] = {"before": tb, "after": ta}
    return out


# ----------------------------------------------------------------------------
# Solving
# ----------------------------------------------------------------------------


def _solve(problem: DesignProblem, x0: np.ndarray, max_nfev: int | None,
           tol: float) -> Any:
    """``least_squares(method="trf")`` with the box of :meth:`DesignProblem.bounds`.

    Sparse Jacobian and ``tr_solver="lsmr"``; a problem of a few unknowns
    (one hole) uses the dense exact trust-region solver instead.
    """
    lo, hi = problem.bounds()
    x0 = np.clip(x0, lo, hi)
    if problem.n_unknowns <= 32:
        solver: dict[str, Any] = {
            "jac": lambda x: problem.jacobian(x).toarray(),
            "tr_solver": "exact",
        }
    else:
        solver = {
            "jac": problem.jacobian,
            "tr_solver": "lsmr",
            # lsmr's own regularisation of the trust-region step slows the
            # convergence on these rank-deficient problems (redundant joints
            # and parameters) 2-3x here; the trust region bounds the step.
            "tr_options": {"regularize": False},
        }
    return least_squares(
        problem.residuals,
        x0,
        bounds=(lo, hi),
        method="trf",
        x_scale="jac",
        ftol=tol,
        xtol=tol,
        gtol=tol,
        max_nfev=max_nfev,
        **solver,
    )


def solve_configurations(
    table: dh.DHTable,
    pattern: DrillPattern,
    q_start: np.ndarray | None = None,
    *,
    weights: Weights | None = None,
    orientation: str | None = None,
    restarts: int = 3,
    position_tolerance: float = 1e-3,
    angle_tolerance: float = 1e-3,
    seed: int = 0,
    max_nfev: int = 100,
) -> tuple[np.ndarray, HoleReport]:
    """One configuration per hole for a fixed structure (bounded inverse kinematics).

    The same residuals as the design problem with no free parameter. All
    holes at once by a vectorised projected Levenberg–Marquardt from
    ``q_start`` ((H, n) or (n,); default mid-range); each hole not reached
    then gets its own ``least_squares(trf)`` with the joint limits as bounds,
    from that result and from ``restarts`` random configurations inside the
    limits, keeping its best. Returns (Q (H, n), report).
    """
    weights = weights or Weights()
    H, n = len(pattern), table.n
    mid = 0.5 * (table.lower + table.upper)
    Q = np.tile(mid, (H, 1)) if q_start is None else np.array(
        np.broadcast_to(np.asarray(q_start, float), (H, n)))
    problem = DesignProblem(table, pattern, (), weights, orientation)
    Q = _batched_ik(problem, np.clip(Q, table.lower, table.upper), 100)
    rep = problem.report(problem.pack(None, Q), position_tolerance, angle_tolerance)
    rng = np.random.default_rng(seed)
    lo, hi = table.lower, table.upper
    for k in np.flatnonzero(~rep.reached):
        single = DrillPattern(pattern.name, (problem.pattern.holes[k],),
                              problem.orientation)  # type: ignore[arg-type]
        one = DesignProblem(table, single, (), weights)
        best_q = Q[k]
        best = rep.position_error[k] + rep.angle_error[k]
        starts = [Q[k]] + [lo + (hi - lo) * rng.uniform(0.1, 0.9, n) for _ in range(restarts)]
        for q0 in starts:
            r = _solve(one, one.pack(None, q0[None, :]), max_nfev, 1e-10)
            pos, ang = one.hole_errors(r.x)
            if pos[0] + ang[0] < best:
                best, best_q = float(pos[0] + ang[0]), one.unpack(r.x)[1][0]
            if pos[0] <= position_tolerance and ang[0] <= angle_tolerance:
                break
        Q[k] = best_q
    rep = problem.report(problem.pack(None, Q), position_tolerance, angle_tolerance)
    return Q, rep


def _batched_ik(problem: DesignProblem, Q: np.ndarray, iters: int) -> np.ndarray:
    """Configurations for many holes at a fixed structure, all at once.

    Levenberg–Marquardt with a damping per hole, steps projected onto the
    joint limits: each hole's unknowns are independent, so one vectorised
    update serves all (hundreds of holes in well under a second, where one
    trust region over all of them would crawl). Stops after ``iters``
    iterations or when no hole's step changes its cost any more.
    """
    if problem.n_p:
        raise InputError("_batched_ik: the structure must be fixed")
    H, nm, mv = problem.H, problem.nm, problem.movable
    lo, hi = problem.lower[mv], problem.upper[mv]
    diag = (problem.weights.joint_margin / problem.half[mv]) if problem.n_margin else None
    x = problem.pack(None, Q)
    lam = np.full(H, 1e-2)

    def cost(xv: np.ndarray) -> np.ndarray:
        return (problem.residuals(xv).reshape(H, problem.rows_hole) ** 2).sum(axis=1)

    c = cost(x)
    eye = np.eye(nm)
    for _ in range(iters):
        r = problem.residuals(x).reshape(H, problem.rows_hole)
        B = problem.hole_blocks(x)[:, :, :nm]
        A = B.transpose(0, 2, 1) @ B
        g = np.einsum("hrv,hr->hv", B, r[:, : problem.n_dense])
        if diag is not None:
            A = A + np.diag(diag**2)
            g = g + diag * r[:, problem.n_dense:]
        scale = np.einsum("hii->hi", A).mean(axis=1) + 1e-12
        step = np.linalg.solve(A + (lam * scale)[:, None, None] * eye, -g[:, :, None])[:, :, 0]
        qs = x[problem.n_p:].reshape(H, nm)
        x_new = np.concatenate([x[: problem.n_p], np.clip(qs + step, lo, hi).ravel()])
        c_new = cost(x_new)
        better = c_new < c
        qn = np.where(better[:, None], x_new[problem.n_p:].reshape(H, nm), qs)
        x = np.concatenate([x[: problem.n_p], qn.ravel()])
        c = np.where(better, c_new, c)
        lam = np.clip(np.where(better, lam / 3.0, lam * 4.0), 1e-9, 1e6)
        if np.all(np.abs(step) < 1e-12) or np.all(~better & (lam >= 1e6)):
            break
    return problem.unpack(x)[1]


def optimize_structure(
    robot: Any,
    pattern: DrillPattern | str | Path,
    free: Iterable[str | FreeParameter | tuple[str, float, float]],
    weights: Weights | None = None,
    *,
    orientation: str | None = None,
    position_tolerance: float = 1e-3,
    angle_tolerance: float = 1e-3,
    max_nfev: int | None = 500,
    tol: float = 1e-8,
    restarts: int = 3,
    name: str | None = None,
) -> DesignResult:
    """Optimise the free structure parameters of ``robot`` for ``pattern``.

    ``robot``: anything :func:`load_table` takes; ``pattern``: a
    :class:`DrillPattern`, a pattern file or a shipped pattern name;
    ``free``: see :func:`free_parameters`; ``orientation``: override the
    pattern's (``"direction"``, ``"full"``, ``"position"``). A hole counts as
    reached within ``position_tolerance`` (m) and ``angle_tolerance`` (rad).

    Stages: (1) configurations of the original structure by
    :func:`solve_configurations` (every hole at once, then each hole not
    reached on its own with random restarts) — the "before" report and the
    start; (2) the joint problem over structure and configurations
    (least_squares trf, sparse analytic Jacobian); (3) the optimised
    structure checked the same way with its parameters fixed, from stage 2's
    configurations — the "after" report. The checks keep the hole weights
    and at most 1e-3 of joint-margin weight (to pick one of the redundant
    configurations).
    """
    t_start = time.perf_counter()
    table = load_table(robot)
    if not isinstance(pattern, DrillPattern):
        pattern = load_pattern(pattern)
    if orientation is not None:
        pattern = pattern.with_orientation(orientation)
    weights = weights or Weights()
    free_list = free_parameters(table, free)
    if not free_list:
        raise InputError("free: at least one structure parameter must be free")
    tols = (as_float("position_tolerance", position_tolerance, minimum=0.0, strict=True),
            as_float("angle_tolerance", angle_tolerance, minimum=0.0, strict=True))
    # the checks keep only a whisper of the margin term: enough to pick one
    # configuration among the redundant ones, too little to cost accuracy
    check = Weights(position=weights.position, orientation=weights.orientation,
                    joint_margin=min(weights.joint_margin, 1e-3))
    kw = {"weights": check, "restarts": restarts, "position_tolerance": tols[0],
          "angle_tolerance": tols[1]}
    Q0, before = solve_configurations(table, pattern, **kw)  # type: ignore[arg-type]
    problem = DesignProblem(table, pattern, free_list, weights)
    x0 = problem.pack(None, Q0)
    t0 = time.perf_counter()
    res = _solve(problem, x0, max_nfev, tol)
    t_solve = time.perf_counter() - t0
    if not np.all(np.isfinite(res.x)):
        raise SolverError("structure optimisation diverged (non-finite unknowns)")
    p, Q1 = problem.unpack(res.x)
    desc = (f"{table.description} — structure optimised by taskqp design for pattern "
            f"{pattern.name!r}").strip(" —")
    after_table = problem.structure(p, name=name or f"{table.name}_opt", description=desc)
    _, after = solve_configurations(after_table, pattern, Q1, **kw)  # type: ignore[arg-type]
    solver = {
        "method": "trf",
        "tr_solver": "lsmr",
        "unknowns": problem.n_unknowns,
        "structure_unknowns": problem.n_p,
        "configuration_unknowns": problem.H * problem.nm,
        "residuals": problem.m,
        "nnz": len(problem._rows),
        "nfev": int(res.nfev),
        "njev": int(res.njev) if res.njev is not None else None,
        "status": int(res.status),
        "message": str(res.message),
        "cost": float(res.cost),
        "optimality": float(res.optimality),
        "time_s": t_solve,
        "total_time_s": time.perf_counter() - t_start,
    }
    params = {f.name: (float(v0), float(v1)) for f, v0, v1 in
              zip(free_list, problem.p0, p, strict=True)}
    return DesignResult(table, after_table, pattern, free_list, params, before, after, solver,
                        weights, pattern.orientation, tols)


# ----------------------------------------------------------------------------
# Writing a DH table
# ----------------------------------------------------------------------------


def _toml_float(x: float, digits: int | None = None) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"cannot write a non-finite number {x} to a DH table file")
    if digits is not None:
        x = round(x, digits)
    return repr(x + 0.0)


def _deg(x: float) -> str:
    """An angle (rad) in degrees, rounded to 1e-12 deg (hides rad->deg round-off)."""
    return _toml_float(math.degrees(x), 12)


def _toml_list(v: Iterable[float]) -> str:
    return "[" + ", ".join(_toml_float(x) for x in v) + "]"


def dh_table_text(table: dh.DHTable, header: str = "") -> str:
    """``table`` as the text of a robots/-format TOML file (angles in degrees)."""
    if not isinstance(table, dh.DHTable):
        raise InputError(f"expected a DHTable, got {type(table).__name__}")
    out = [f"# {line}".rstrip() for line in header.splitlines()]
    if out:
        out.append("")
    out += [
        f"name = {json.dumps(table.name, ensure_ascii=False)}",
        f"description = {json.dumps(table.description, ensure_ascii=False)}",
        'angle_unit = "deg"',
        f"ee_frame = {json.dumps(table.ee_frame, ensure_ascii=False)}",
    ]
    for key in ("base", "tool"):
        T = getattr(table, key)
        rpy = np.array(pin.rpy.matrixToRpy(np.array(T[:3, :3])))
        out += ["", f"[{key}]", f"xyz = {_toml_list(T[:3, 3])}",
                "rpy = [" + ", ".join(_deg(v) for v in rpy) + "]"]
    for j in table.joints:
        ang = _deg if j.is_revolute else _toml_float
        out += [
            "",
            "[[joints]]",
            f"name = {json.dumps(j.name, ensure_ascii=False)}",
            f'type = "{j.type}"',
            f"theta = {_deg(j.theta)}",
            f"d = {_toml_float(j.d)}",
            f"a = {_toml_float(j.a)}",
            f"alpha = {_deg(j.alpha)}",
            f"lower = {ang(j.lower)}",
            f"upper = {ang(j.upper)}",
            f"velocity = {ang(j.velocity)}",
            f"radius = {_toml_float(j.radius)}",
        ]
        if j.capsule is not None:
            p0, p1 = j.capsule
            out.append(f"capsule = {{ p0 = {_toml_list(p0)}, p1 = {_toml_list(p1)} }}")
    return "\n".join(out) + "\n"


def write_dh_table(table: dh.DHTable, path: str | Path, header: str = "") -> Path:
    """Write ``table`` as a robots/-format TOML file that :func:`taskqp.load_robot` loads.

    Angles are written in degrees (``angle_unit = "deg"``), base and tool as
    ``xyz`` + ``rpy``; radii and explicit capsules are kept (explicit capsule
    ends are in DH frame i and do not follow a changed link length).
    ``header`` becomes comment lines at the top. Returns the path.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dh_table_text(table, header), encoding="utf-8")
    return out


# ----------------------------------------------------------------------------
# Plot
# ----------------------------------------------------------------------------


def _reach_grid(table: dh.DHTable, pattern: DrillPattern, Q: np.ndarray, step: float,
                margin: float, tols: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Reachability of points on the face (plane of the holes, mean direction)."""
    P = pattern.positions
    d = pattern.directions.mean(axis=0)
    d /= np.linalg.norm(d)
    ys = np.arange(P[:, 1].min() - margin, P[:, 1].max() + margin + 1e-9, step)
    zs = np.arange(P[:, 2].min() - margin, P[:, 2].max() + margin + 1e-9, step)
    Y, Z = np.meshgrid(ys, zs)
    x_face = float(P[:, 0].mean())
    pts = np.column_stack([np.full(Y.size, x_face), Y.ravel(), Z.ravel()])
    holes = tuple(Hole(f"g{k}", p, d) for k, p in enumerate(pts))
    grid = DrillPattern("grid", holes, "direction")
    near = np.argmin(np.linalg.norm(pts[:, None, 1:] - P[None, :, 1:], axis=2), axis=1)
    problem = DesignProblem(table, grid, (), Weights(joint_margin=1e-3))
    mid = 0.5 * (table.lower + table.upper)
    ok = np.zeros(len(pts), dtype=bool)
    for start in (Q[near], np.tile(mid, (len(pts), 1))):
        Qs = _batched_ik(problem, start, 60)
        rep = problem.report(problem.pack(None, Qs), *tols)
        ok |= rep.reached
    return Y, Z, ok.reshape(Y.shape)


def plot_design(result: DesignResult, path: str | Path, *, reach_step: float = 0.3) -> Path:
    """A figure of the pattern and the boom's reach before/after (PNG or any matplotlib format).

    Left: the face (y, z) with the tunnel profile, the holes (filled: reached
    after; red cross: not reached before) and the outline of the face region
    the structure reaches drilling along the pattern's mean direction, before
    (dashed) and after (solid), on a grid of ``reach_step`` m (0 = no
    outline). Right: side view (x, z) of the chain's DH frame origins at every
    hole, before (grey) and after (blue).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pat = result.pattern
    P = pat.positions
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1, 1.3]})
    if pat.profile is not None:
        ax.plot(pat.profile[:, 0], pat.profile[:, 1], "k-", lw=1.2, label="tunnel profile")
    if reach_step > 0:
        for tab, rep, style, lab in ((result.table_before, result.before, "--", "before"),
                                     (result.table_after, result.after, "-", "after")):
            Y, Z, ok = _reach_grid(tab, pat, rep.q, reach_step, 1.5, result.tolerances)
            if ok.any() and not ok.all():
                ax.contour(Y, Z, ok.astype(float), levels=[0.5], colors="tab:blue",
                           linestyles=style, linewidths=1.2)
            ax.plot([], [], color="tab:blue", ls=style, label=f"reach {lab} (mean direction)")
    kinds = sorted({h.kind for h in pat.holes})
    cmap = plt.get_cmap("tab10")
    for k, kind in enumerate(kinds):
        idx = [i for i, h in enumerate(pat.holes) if h.kind == kind]
        ok = result.after.reached[idx]
        ax.scatter(P[idx, 1], P[idx, 2], s=28, color=cmap(k % 10),
                   label=kind or "hole", edgecolors="k", linewidths=0.4,
                   alpha=[1.0 if o else 0.3 for o in ok])
        D = pat.directions[idx]
        ax.quiver(P[idx, 1], P[idx, 2], D[:, 1], D[:, 2], angles="xy", scale_units="xy",
                  scale=0.1, width=0.002, color=cmap(k % 10))
    bad = ~result.before.reached
    if bad.any():
        ax.scatter(P[bad, 1], P[bad, 2], marker="x", s=60, color="red",
                   label="not reached before")
    ax.set_xlabel("y (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal")
    ax.invert_xaxis()  # looking at the face from the boom: +y (left) on the left
    ax.set_title(f"{pat.name}: {result.after.n_reached}/{len(pat)} reached after, "
                 f"{result.before.n_reached} before\n(arrows: look-out, exaggerated x10)",
                 fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    for tab, rep, color in ((result.table_before, result.before, "0.6"),
                            (result.table_after, result.after, "tab:blue")):
        for q in rep.q:
            frames = tab.dh_frames(q)
            pts = np.array([T[:3, 3] for T in frames] + [(frames[-1] @ tab.tool)[:3, 3]])
            ax2.plot(pts[:, 0], pts[:, 2], "-", color=color, lw=0.6, alpha=0.5)
        ax2.plot([], [], "-", color=color, label=tab.name)
    ax2.scatter(P[:, 0], P[:, 2], s=10, color="k", zorder=3, label="holes")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("z (m)")
    ax2.set_aspect("equal")
    ax2.set_title("side view: the chain at every hole")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------

_DEFAULT_FREE = "default: every non-zero a and d of the table plus base.x, base.y, base.z"


def _default_free(table: dh.DHTable) -> list[str]:
    names = [f"{j.name}.{f}" for j in table.joints for f in ("a", "d") if getattr(j, f) != 0.0]
    return [*names, "base.x", "base.y", "base.z"]


def design_main(argv: Sequence[str] | None = None) -> int:
    """``taskqp design PATTERN [--robot R] [--free SPEC ...] [--weights K=V,...] --out DIR``.

    Prints the before/after table (or one JSON object with ``--json``),
    writes ``DIR/<robot>_opt.toml`` (robots/ format), ``DIR/design.json`` and
    ``DIR/design.png``. Exit code 0 when every hole is reached after the
    optimisation, 1 when some are not, 2 on an input error.
    """
    parser = argparse.ArgumentParser(
        prog="taskqp design",
        description="optimise a DH robot's structure (link lengths, offsets, base pose) so it "
        "reaches every hole of a drilling pattern within its joint limits",
    )
    parser.add_argument("pattern", help="a drilling pattern file (TOML) or a shipped name "
                        "(robots/patterns/*.toml, e.g. tunnel_5x5_far)")
    parser.add_argument("--robot", default="drill_boom",
                        help="DH table robot: a robots/ name, planar:N or a .toml path")
    parser.add_argument("--free", action="append", default=None, metavar="SPEC",
                        help="free parameter(s), comma-separated, repeatable: NAME, NAME=LO:HI "
                        "or NAME=+-D (m; angles in degrees); NAME may be a pattern like '*.a'. "
                        + _DEFAULT_FREE)
    parser.add_argument("--weights", action="append", default=[], metavar="K=V,...",
                        help="objective weights: position, orientation, joint_margin, "
                        "link_length, manipulability, structure_change "
                        f"(defaults {dataclasses.asdict(Weights())})")
    parser.add_argument("--orientation", choices=("direction", "full", "position"), default=None,
                        help="override the pattern's orientation requirement")
    parser.add_argument("--position-tolerance", type=float, default=1e-3,
                        help="a hole is reached within this position error (m)")
    parser.add_argument("--angle-tolerance", type=float, default=1e-3,
                        help="... and this orientation error (rad)")
    parser.add_argument("--max-nfev", type=int, default=500,
                        help="evaluation budget of the joint optimisation")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="write the optimised table, design.json and design.png here")
    parser.add_argument("--name", default=None, help="name of the optimised robot")
    parser.add_argument("--no-plot", action="store_true", help="do not write design.png")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        table = load_table(args.robot)
        weights = Weights.parse(args.weights) if args.weights else Weights()
        free = args.free if args.free else _default_free(table)
        result = optimize_structure(
            table, args.pattern, free, weights,
            orientation=args.orientation,
            position_tolerance=args.position_tolerance,
            angle_tolerance=args.angle_tolerance,
            max_nfev=args.max_nfev,
            name=args.name,
        )
        if args.out is not None:
            out = Path(args.out)
            header = (
                f"Generated by `taskqp design` from {table.name!r} for pattern "
                f"{result.pattern.name!r} ({len(result.pattern)} holes).\n"
                f"Free parameters: {', '.join(f.name for f in result.free)}.\n"
                f"Holes reached: {result.before.n_reached} before, "
                f"{result.after.n_reached} after.\n"
                "Format: see the header of robots/drill_boom.toml."
            )
            toml_path = write_dh_table(result.table_after, out / f"{result.table_after.name}.toml",
                                       header)
            result.files["table"] = str(toml_path)
            if not args.no_plot:
                result.files["plot"] = str(plot_design(result, out / "design.png"))
            result.files["json"] = str(out / "design.json")
            (out / "design.json").write_text(json.dumps(jsonable(result.to_dict()), indent=2))
    except TaskqpError as exc:
        print(f"taskqp: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(jsonable(result.to_dict())))
    else:
        print(result.summary())
    return 0 if result.all_reached else 1


if __name__ == "__main__":
    sys.exit(design_main())
