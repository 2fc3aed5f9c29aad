"""From the narrow-phase batches of one cycle to the selected points: the
clearance over every pair, and for each group (link pair or shape pair) its
closest candidate with witness points and a unit normal.

Shared by the robot–obstacle query (:mod:`taskqp.geometry.distance`) and the
robot–robot query (:mod:`taskqp.geometry.self_distance`); each packs the
:class:`Selection` into its own result type. Sides as in
:mod:`taskqp.geometry.narrow_phase`: ``a`` a robot shape, ``b`` an obstacle
or a robot shape; normals point from b to a, ``p_a − p_b = ρ n``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from taskqp.errors import InputError
from taskqp.geometry.narrow_phase import (
    EPS_WITNESS,
    Batch,
    Entry,
    NormalRule,
    PairRows,
    PinBatch,
    coal_normals,
)
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.validation import as_float

log = logging.getLogger("taskqp.geometry.distance")

__all__ = ["Fallback", "Per", "PreviousNormals", "Selection", "check_geometry", "check_per",
           "fallback_directions", "influence_range", "select"]

Per = Literal["link", "shape"]

# directions (k, 3) for the rows (a (k,), b (k,)) whose witness points coincide
Fallback = Callable[[np.ndarray, np.ndarray], np.ndarray]

_Z1 = np.zeros(0)
_Z3 = np.zeros((0, 3))
_ZI = np.zeros(0, dtype=np.int64)


def influence_range(rho0: Any, horizon: Any) -> tuple[float, float]:
    """(ρ₀, horizon) of a query, m: ρ₀ > 0; horizon >= ρ₀, default 2 ρ₀, ``math.inf`` allowed."""
    r = as_float("rho0", rho0, minimum=0.0, strict=True)
    if horizon is None:
        hz = 2.0 * r
    elif isinstance(horizon, int | float) and horizon == math.inf:
        hz = math.inf
    else:
        hz = as_float("horizon", horizon)
    if hz < r:
        raise InputError(f"horizon: must be >= rho0 ({r:g} m), got {hz}")
    return r, hz


def check_per(per: Any) -> Per:
    """One point per link pair (``"link"``) or per shape pair (``"shape"``)."""
    if per == "link":
        return "link"
    if per == "shape":
        return "shape"
    raise InputError(f"per: expected 'link' or 'shape', got {per!r}")


def check_geometry(name: str, geometry: Any) -> RobotGeometry:
    """``geometry`` if it is a RobotGeometry, else InputError naming ``name``."""
    if not isinstance(geometry, RobotGeometry):
        raise InputError(f"{name}: expected a RobotGeometry, got {type(geometry).__name__}")
    return geometry


class Selection:
    """The clearance of one cycle and the closest candidate per group, closest first.

    ``clearance`` (m) is exact when ``exact``; ``penetrating`` counts the
    pairs with a negative distance, ``pairs`` those computed exactly,
    ``fallbacks`` the normals that needed a fallback. Row i: side ``a[i]``
    (``a_list`` the same as a list, None when there is no row), side
    ``b[i]``, ``distances[i]`` (m), witness points ``pa[i]``, ``pb[i]``
    (world, m), unit ``normals[i]`` b → a.
    """

    __slots__ = ("a", "a_list", "b", "clearance", "distances", "exact", "fallbacks", "normals",
                 "pa", "pairs", "pb", "penetrating", "sides")

    def __init__(self, clearance: float, exact: bool, penetrating: int = 0, pairs: int = 0,
                 rows: tuple[np.ndarray, np.ndarray, np.ndarray, list[int], np.ndarray,
                             np.ndarray, np.ndarray, int] | None = None) -> None:
        self.clearance, self.exact = clearance, exact
        self.penetrating, self.pairs = penetrating, pairs
        #: the index data of the selected pinocchio pairs (its columns after
        #: (a, b) are the pair set's own; see PinocchioPairs.sides), else None
        self.sides: PairRows | None = None
        if rows is None:
            self.distances, self.a, self.b = _Z1, _ZI, _ZI
            self.a_list: list[int] | None = None
            self.pa, self.pb, self.normals, self.fallbacks = _Z3, _Z3, _Z3, 0
        else:
            (self.distances, self.a, self.b, self.a_list, self.pa, self.pb, self.normals,
             self.fallbacks) = rows

    def __len__(self) -> int:
        return int(self.distances.shape[0])


def _merged(batches: list[Batch], normals: NormalRule
            ) -> tuple[list[Entry], tuple[np.ndarray, np.ndarray, np.ndarray,
                                          np.ndarray | None, int]] | None:
    """The closest candidate per group over several paths (a cloud's KD and
    octree rows may share a group: the first path wins ties) and their witnesses."""
    merged: dict[int, tuple[Entry, int]] = {}
    for bi, b in enumerate(batches):
        for key, v in b.best.items():
            cur = merged.get(key)
            if cur is None or v[0] < cur[0][0]:
                merged[key] = (v, bi)
    picks = sorted(merged.values())
    if not picks:
        return None
    sel = [v for v, _ in picks]
    dist_l = [s[0] for s in sel]
    ob_l = [s[4] for s in sel]
    parts, order = [], []
    for bi, b in enumerate(batches):
        mine = [k for k, (_, pb) in enumerate(picks) if pb == bi]
        if mine:
            parts.append(b.witness([sel[k][2] for k in mine], [dist_l[k] for k in mine],
                                   [ob_l[k] for k in mine], normals))
            order.extend(mine)
    inv = np.argsort(order)
    pr, po, n = (np.concatenate([x[c] for x in parts])[inv] for c in range(3))
    foot_r = None
    if any(x[3] is not None for x in parts):
        foot_r = np.concatenate([x[3] if x[3] is not None else np.zeros(x[0].shape[0])
                                 for x in parts])[inv]
    used = sum(x[4] for x in parts)
    return sel, (pr, po, n, foot_r, used)


def select(batches: list[Batch], lbs: np.ndarray | None, far: np.ndarray | None,
           lb_extra: float, horizon: float, normals: NormalRule, fallback: Fallback
           ) -> Selection:
    """Clearance over all computed pairs and the culled bounds (``lbs`` where
    ``far``: broad-phase bounds of the culled pairs; ``lb_extra``: other
    bounds, e.g. H for point-cloud pairs without a point within H), and the
    closest candidate of each group of ``batches`` (see :class:`Batch`), its
    normal from ``normals`` or, where the witness points coincide, ``fallback``."""
    if not batches:
        dmin, penetrating, pairs, n_bad = math.inf, 0, 0, 0
    elif len(batches) == 1:
        b0 = batches[0]
        dmin, penetrating, pairs, n_bad = b0.dmin, b0.n_neg, b0.pairs, b0.n_bad
    else:
        dmin = min(b.dmin for b in batches)
        penetrating = sum(b.n_neg for b in batches)
        pairs = sum(b.pairs for b in batches)
        n_bad = sum(b.n_bad for b in batches)
    if n_bad:  # belt and braces: never hand a NaN on
        log.warning("distance query: %d pair(s) with a non-finite coal distance dropped",
                    n_bad)
    # clearance over every computed pair and the bounds of the culled ones
    # (> H, and H for point-cloud pairs without a point within H): the
    # bounds are needed only when no computed pair is within the horizon
    if dmin <= horizon:
        clearance, exact = dmin, True
    else:
        lb_min = min(lb_extra, min((b.lb for b in batches), default=math.inf))
        if lbs is not None and far is not None:
            lb_min = min(lb_min, float(lbs.min(initial=math.inf, where=far)))
        clearance, exact = min(dmin, lb_min), bool(dmin <= lb_min)
    if not batches:
        return Selection(clearance, not math.isfinite(clearance))
    # the closest candidate per group, closest first
    if len(batches) == 1:
        b0 = batches[0]
        sel = sorted(b0.best.values())  # by distance, then group (keys are unique)
        if not sel:
            return Selection(clearance, exact, penetrating, pairs)
        dist_l = [e[0] for e in sel]
        payloads = [e[2] for e in sel]
        if isinstance(b0, PinBatch):  # pinocchio's results: rows and sides in one read each
            w, rows = b0.source.rows(payloads)
            pr, po = w[:, 4:7], w[:, 7:10]
            if normals is coal_normals and dist_l[0] > EPS_WITNESS:  # all apart (sorted by d)
                n = pr - po  # coal_normals' first case, inline
                n /= np.sqrt(np.vecdot(n, n))[:, None]
                used = 0
            else:
                touching = min(map(abs, dist_l)) <= EPS_WITNESS  # coal's normal only then
                n, used = normals(dist_l, rows.b_list, pr, po, -w[:, 1:4] if touching else None)
            if math.isfinite(float(np.add.reduce(n, None))):  # (else see _rows)
                out = Selection(clearance, exact, penetrating, pairs,
                                (w[:, 0], rows.cols[0], rows.cols[1], rows.a_list, pr, po, n,
                                 used))
            else:
                out = _rows(clearance, exact, penetrating, pairs, w[:, 0], rows.cols[0],
                            rows.cols[1], pr, po, n, None, used, fallback, rows.a_list)
            if out.a_list is rows.a_list:  # no row dropped
                out.sides = rows
            return out
        ob_l = [e[4] for e in sel]
        sh_l = [e[3] for e in sel]
        pr, po, n, foot_r, used = b0.witness(payloads, dist_l, ob_l, normals)
    else:
        found = _merged(batches, normals)
        if found is None:
            return Selection(clearance, exact, penetrating, pairs)
        sel, (pr, po, n, foot_r, used) = found
        dist_l = [s[0] for s in sel]
        ob_l = [s[4] for s in sel]
        sh_l = [s[3] for s in sel]
    ints = np.array([sh_l, ob_l], dtype=np.int64)
    return _rows(clearance, exact, penetrating, pairs, np.array(dist_l), ints[0], ints[1], pr, po,
                 n, foot_r, used, fallback)


def _rows(clearance: float, exact: bool, penetrating: int, pairs: int, dist: np.ndarray,
          sh: np.ndarray, ob: np.ndarray, pr: np.ndarray, po: np.ndarray, n: np.ndarray,
          foot_r: np.ndarray | None, fallbacks: int, fallback: Fallback,
          sh_l: list[int] | None = None) -> Selection:
    """The selection of the rows found (closest first): rows with non-finite
    witness points dropped, the fallback directions filled in where the normal
    is unknown, and the robot points of point-cloud rows formed."""
    if not math.isfinite(float(np.add.reduce(n, None))):
        # NaN witness points (never seen) give NaN normals: drop those rows
        ok = np.isfinite(po).all(axis=1) & np.isfinite(pr).all(axis=1)
        if not ok.all():
            log.warning("distance query: %d pair(s) with non-finite witness points dropped",
                        int((~ok).sum()))
            sh, ob, dist, sh_l = sh[ok], ob[ok], dist[ok], None
            pr, po, n = pr[ok], po[ok], n[ok]
            foot_r = foot_r[ok] if foot_r is not None else None
            if not sh.size:
                return Selection(clearance, exact, penetrating, pairs)
        bad = np.flatnonzero(~np.isfinite(n).all(axis=1))
        if bad.size:
            fallbacks += int(bad.size)
            n[bad] = fallback(sh[bad], ob[bad])
    if foot_r is not None:  # point-cloud rows: robot point = foot - r n
        pr = pr - foot_r[:, None] * n
    return Selection(clearance, exact, penetrating, pairs,
                     (dist, sh, ob, sh.tolist() if sh_l is None else sh_l, pr, po, n, fallbacks))


class PreviousNormals:
    """The last normal (b → a) of each pair (a, b), NaN = none yet: the first
    fallback of :func:`fallback_directions`. The rows a pinocchio one-pass
    cycle writes (the same rows cycle after cycle, mostly) are kept as one
    pending copy and written into :attr:`table` only when other rows come or
    the table is read."""

    __slots__ = ("_flat", "_idx", "_key", "_n", "_table")

    def __init__(self, n_a: int, n_b: int) -> None:
        self._table = np.full((n_a, n_b, 3), np.nan)
        self._flat = self._table.reshape(-1, 3)  # a view: row a * n_b + b
        self._key: object = None
        self._idx = _ZI
        self._n: np.ndarray | Callable[[], np.ndarray] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self._table.shape[0], self._table.shape[1]

    @property
    def table(self) -> np.ndarray:
        """(n_a, n_b, 3), every write so far included."""
        self.flush()
        return self._table

    def flush(self) -> None:
        n = self._n
        if n is not None:
            self._flat[self._idx] = n if isinstance(n, np.ndarray) else n()
            self._n, self._key = None, None

    def write(self, a: np.ndarray, b: np.ndarray, normals: np.ndarray) -> None:
        self.flush()
        self._table[a, b] = normals

    def write_rows(self, key: object, flat: np.ndarray,
                   normals: np.ndarray | Callable[[], np.ndarray], copy: bool = True) -> None:
        """Rows ``flat`` (a * n_b + b) get ``normals``; ``key`` names that set of
        rows (the same object while the rows stay the same). ``copy=False``: ``normals``
        is held as it is (a read-only array nobody changes, or a function that gives it,
        called when the table is written)."""
        if key is not self._key:
            self.flush()
        if copy:
            assert isinstance(normals, np.ndarray)
            normals = normals.copy()
        self._key, self._idx, self._n = key, flat, normals


def fallback_directions(prev: np.ndarray, a: np.ndarray, b: np.ndarray, centers_a: np.ndarray,
                        center_b: Callable[[int], np.ndarray]) -> np.ndarray:
    """Directions (k, 3) for the pairs (``a[k]``, ``b[k]``) whose witness points
    coincide: the previous cycle's normal of the pair (``prev[a, b]``, NaN =
    none), else the unit vector from side b's centre (``center_b(b)``) to side
    a's bounding-sphere centre (``centers_a[a]``), else +z."""
    out = np.empty((a.size, 3))
    for k, (i, j) in enumerate(zip(a.tolist(), b.tolist(), strict=True)):
        if not math.isnan(prev[i, j, 0]):  # the previous cycle's normal
            out[k] = prev[i, j]
            continue
        v = centers_a[i] - center_b(j)
        nv = float(np.linalg.norm(v))
        out[k] = v / nv if nv > 1e-9 else (0.0, 0.0, 1.0)
    log.debug("fallback collision-line direction for %d pair(s)", a.size)
    return out
