"""The least-squares problem of a structure design: residuals and analytic Jacobians.

Unknowns: the free structure parameters and one joint configuration per hole,

    x = [p (structure, n_p); q_1; ...; q_H (one configuration per hole)]

(a joint with equal lower and upper limits is held fixed and is not an
unknown). The joint limits and the parameter bounds are the box of
:meth:`DesignProblem.bounds` (hard constraints of the solver,
:mod:`taskqp.design.solve`); the goals are residuals.

Residuals (each weighted by a :class:`~taskqp.design.parameters.Weights`
entry; cost = ½ Σ r²):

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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.sparse as sp

from taskqp.design.parameters import (
    BASE_FIELDS,
    TOOL_FIELDS,
    FreeParameter,
    Weights,
    base_rpy,
    describe_parameter,
    structure_parameters,
    table_with,
)
from taskqp.design.report import HoleReport
from taskqp.errors import InputError
from taskqp.model import dh
from taskqp.model.patterns import DrillPattern
from taskqp.validation import as_array

__all__ = ["DesignProblem", "Kinematics"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass
class Kinematics:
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
    free parameters (from :func:`~taskqp.design.parameters.free_parameters`;
    empty = configurations only, i.e. inverse kinematics of every hole);
    ``weights``; ``orientation``: ``None`` takes the pattern's. Unknowns
    ``x = [p; q_1 .. q_H]`` (a joint with equal lower and upper limits is held
    fixed and not an unknown).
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
        self.params = [describe_parameter(table, f.name) for f in self.free]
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
        self._kin: Kinematics | None = None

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

    @property
    def nnz(self) -> int:
        """Number of structural non-zeros of the Jacobian."""
        return len(self._rows)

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
        return table_with(self.table, self.params, np.asarray(p, float), name, description)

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

    def kinematics(self, x: np.ndarray) -> Kinematics:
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
        S = self._structure_twists(F, P) if self.n_p else np.zeros((H, 6, 0))
        self._kin = Kinematics(P, R, J, S)
        self._kin_key = key
        return self._kin

    def _structure_twists(self, F: np.ndarray, P: np.ndarray) -> np.ndarray:
        """(H, 6, n_p) LWA twists of the tool (at its point) for a unit change of each
        free parameter, from the DH frames ``F`` (H, n + 1, 3, 4) and tool points ``P``
        (the module docstring's list)."""
        H, n = self.H, self.n
        S = np.zeros((H, 6, self.n_p))
        rpy = base_rpy(self._current_table)
        for k, prm in enumerate(self.params):
            if prm.group == "tool":  # translation along an axis of DH frame n
                S[:, :3, k] = F[:, n, :, TOOL_FIELDS.index(prm.field)]
                continue
            if prm.group == "joint":
                i = prm.joint
                if prm.field in ("theta", "d"):
                    axis, origin = F[:, i - 1, :, 2], F[:, i - 1, :, 3]
                else:
                    axis, origin = F[:, i, :, 0], F[:, i, :, 3]
                rotation = prm.field in ("theta", "alpha")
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
                    a = np.eye(3)[BASE_FIELDS.index(prm.field)]
                axis = np.broadcast_to(a, (H, 3))
            if rotation:
                S[:, :3, k] = np.cross(axis, P - origin)
                S[:, 3:, k] = axis
            else:
                S[:, :3, k] = axis
        return S

    # ------------------------------------------------------------ residuals
    def _orientation_residual(self, kin: Kinematics) -> np.ndarray:
        if self.orientation == "direction":
            z = kin.R[:, :, 2]
            return np.einsum("hkc,hc->hk", self.e, z)
        if self.orientation == "full":
            return np.array(
                [pin.log3(Rd.T @ R) for Rd, R in zip(self.rotations, kin.R, strict=True)]
            ).reshape(self.H, 3)
        return np.zeros((self.H, 0))

    def _manipulability(self, kin: Kinematics) -> np.ndarray:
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

    def _manipulability_rows(self, kin: Kinematics, C: np.ndarray) -> np.ndarray:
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

