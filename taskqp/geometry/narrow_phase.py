"""Narrow phase shared by every pair set: coal in C++ through pinocchio, and
the batched output of one narrow-phase path.

A *pair* has two sides: side ``a`` is always a robot shape (an index into
:class:`~taskqp.geometry.robot_geometry.RobotGeometry`), side ``b`` an
obstacle (robot–obstacle pairs, :mod:`taskqp.geometry.distance`) or a robot
shape (robot–robot pairs, :mod:`taskqp.geometry.self_distance`). Pairs are
*grouped* (per link pair, or per shape pair): a :class:`Batch` keeps the
closest candidate of each group, and witness points are read only for the
candidates finally selected (:mod:`taskqp.geometry.selection`).

:class:`PinocchioPairs` holds one ``pinocchio.GeometryModel`` with a fixed
list of pairs; each cycle the pairs the broad phase keeps are activated, and
one ``pin.updateGeometryPlacements`` + ``pin.computeDistances`` computes them
with signed distances. Only the activated pairs are read (inactive pairs hold
stale results), through one numpy view of all results
(:mod:`taskqp.geometry.result_table`) or, where that view is refused, coal's
accessors. Side a is always the pair's first object: witness point 1 lies on
side a and coal's normal points from a to b.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import coal
import numpy as np
import pinocchio as pin

from taskqp.geometry.result_table import ResultTable, read_results

__all__ = [
    "EPS_WITNESS",
    "PRIMITIVES",
    "ROWS_KEPT",
    "Batch",
    "CoalBatch",
    "Entry",
    "InPairOrder",
    "NormalRule",
    "PairRows",
    "PinBatch",
    "PinocchioPairs",
    "Witness",
    "coal_normals",
    "pinocchio_supports",
]

EPS_WITNESS = 1e-7  # m: below this |ρ| the witness difference has no usable direction
#: orders of selected pairs whose index data a pair set keeps (:meth:`PinocchioPairs.pair_rows`)
ROWS_KEPT = 32
#: coal primitives: a pair of two is cheaper to compute in C++ than to bound in numpy
PRIMITIVES = frozenset(("sphere", "capsule", "box", "cylinder"))

Entry = tuple[float, int, Any, int, int]  # (d, group key, payload, side a, side b)
# (p_a (k, 3), p_b (k, 3), n (k, 3), foot radius (k,) | None, rows that took coal's normal)
Witness = tuple[np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None", int]
# (d, side b, p_a, p_b, coal's normal b -> a or None) -> (unit normals b -> a, coal normals used)
NormalRule = Callable[[list[float], list[int], np.ndarray, np.ndarray, "np.ndarray | None"],
                      tuple[np.ndarray, int]]


def pinocchio_supports(geometries: Iterable[coal.CollisionGeometry]) -> bool:
    """True when pinocchio's narrow phase can pair these coal geometries: all
    but octrees (``pin.computeDistances`` returns no distance for them; the
    per-pair coal loop handles octree pairs, with the octree first)."""
    return not any(isinstance(g, coal.OcTree) for g in geometries)


class Batch:
    """Narrow-phase output of one path (pinocchio, coal loop, KD-tree cloud).

    ``dmin``, ``n_neg``, ``n_bad``: the smallest finite distance, the number of
    negative ones and of non-finite ones over the pairs the path computed
    within the horizon (they feed the clearance); ``lb`` the smallest exact
    distance of pairs it computed but culled (primitive pairs beyond the
    horizon); ``pairs``: how many it computed. ``best``: per group key the
    closest candidate — a pair with ``d <= ρ₀`` that can move — as ``(d,
    key, payload, a, b)``. :meth:`witness` gives, for the payloads of the
    candidates finally selected, ``(p_a (k, 3), p_b (k, 3), n (k, 3),
    foot_r (k,) | None, used)``: ``n`` is NaN where no direction is known yet
    (the fallbacks fill it); ``foot_r`` the capsule radius of point-cloud
    rows, whose ``p_a`` is then the axis foot (robot point = foot − r n,
    formed once the normal is final); ``used`` how many rows took coal's own
    normal (a fallback, counted).
    """

    __slots__ = ("best", "dmin", "lb", "n_bad", "n_neg", "pairs")

    def __init__(self, dl: list[float], best: dict[int, Entry]) -> None:
        self.lb = math.inf  # smallest exact distance of pairs culled beyond the horizon
        total = sum(dl)
        if not dl:
            self.dmin, self.n_neg, self.n_bad = math.inf, 0, 0
        elif total != total or total in (math.inf, -math.inf):  # a NaN or an inf somewhere
            good = [x for x in dl if math.isfinite(x)]
            self.dmin = min(good, default=math.inf)
            self.n_neg = sum(x < 0 for x in good)
            self.n_bad = len(dl) - len(good)
        else:
            self.dmin = min(dl)
            self.n_neg = sum(x < 0 for x in dl) if self.dmin < 0 else 0
            self.n_bad = 0
        self.pairs = len(dl)
        self.best = best

    @staticmethod
    def group(dl: list[float], shapes: list[int], obs: list[int], gkey: list[int], n_o: int,
              rho0: float) -> dict[int, Entry]:
        """The closest candidate per group (``gkey[shape] * n_o + obs``; a
        negative ``gkey`` — the fixed base — is clearance only); payload = the row."""
        best: dict[int, Entry] = {}
        for r, dk in enumerate(dl):
            if -math.inf < dk <= rho0:
                i = shapes[r]
                g = gkey[i]
                if g >= 0:  # the fixed base cannot move away: clearance only
                    key = g * n_o + obs[r]
                    cur = best.get(key)
                    if cur is None or dk < cur[0]:
                        best[key] = (dk, key, r, i, obs[r])
        return best

    def witness(self, payloads: list[Any], d: list[float], b: list[int],
                normals: NormalRule) -> Witness:
        raise NotImplementedError


class PinBatch(Batch):
    """pinocchio results: the payloads are pair indices, their witness points
    read on selection (through the result table, or coal's accessors)."""

    __slots__ = ("source",)

    def __init__(self, dl: list[float], best: dict[int, Entry], source: PinocchioPairs) -> None:
        super().__init__(dl, best)
        self.source = source

    def witness(self, payloads: list[Any], d: list[float], b: list[int],
                normals: NormalRule) -> Witness:
        # side a first: point 1 on side a, coal's normal a -> b
        touching = min(map(abs, d)) <= EPS_WITNESS  # coal's normal is needed only then
        pr, po, nc = self.source.witness(payloads, touching)
        n, used = normals(d, b, pr, po, nc)
        return pr, po, n, None, used


class CoalBatch(Batch):
    """Coal results of the Python loop: witness points and coal's normal
    (oriented b -> a) as arrays over the candidates."""

    __slots__ = ("nc", "po", "pr")

    def __init__(self, dl: list[float], best: dict[int, Entry], pr: np.ndarray,
                 po: np.ndarray, nc: np.ndarray) -> None:
        super().__init__(dl, best)
        self.pr, self.po, self.nc = pr, po, nc

    def witness(self, payloads: list[Any], d: list[float], b: list[int],
                normals: NormalRule) -> Witness:
        pr, po, nc = self.pr[payloads], self.po[payloads], self.nc[payloads]
        n, used = normals(d, b, pr, po, nc)
        return pr, po, n, None, used


def coal_normals(d: list[float], b: list[int], pr: np.ndarray, po: np.ndarray,
                 nc: np.ndarray | None, no_coal: Sequence[bool] | None = None
                 ) -> tuple[np.ndarray, int]:
    """Unit normals (b → a) of coal rows (a :data:`NormalRule`): from the
    witness points, ``(p_a − p_b)/ρ``; where |ρ| is too small for a direction,
    coal's own normal ``nc`` (oriented b → a) when it is a finite unit vector
    and ``no_coal[b[row]]`` is not set, else NaN (for the later fallbacks).
    Returns ``(n, number of rows that took coal's normal)``."""
    n = pr - po
    used = 0
    if min(map(abs, d)) > EPS_WITNESS:
        norm = np.sqrt(np.vecdot(n, n))
        if min(d) < 0:  # (p_a - p_b)/rho: flip the penetrating rows
            norm *= np.sign(d)
        n /= norm[:, None]
        return n, used
    assert nc is not None
    for r, dr in enumerate(d):
        if abs(dr) > EPS_WITNESS:
            n[r] /= math.copysign(math.sqrt(float(n[r] @ n[r])), dr)
            continue
        c = nc[r]  # touching contact: coal's normal when it is a unit vector
        cn = math.sqrt(float(c @ c))
        if math.isfinite(cn) and abs(cn - 1.0) < 1e-3 and not (no_coal and no_coal[b[r]]):
            n[r] = c / cn
            used += 1
        else:
            n[r] = np.nan
    return n, used


class PairRows:
    """Index data of a list of pairs of a :class:`PinocchioPairs` (built when
    the selected pairs change, reused while they stay the same): ``idx`` (k,)
    the pair indices; ``cols[c]`` (k,) column c of the pair set's
    :attr:`~PinocchioPairs.sides` (0: side a, 1: side b, then the pair set's
    own); ``a_list``/``b_list`` sides a and b as lists. The arrays are
    read-only: results hand them on without a copy."""

    __slots__ = ("a_list", "b_list", "cols", "idx", "pairs")

    def __init__(self, pairs: list[int], sides: np.ndarray) -> None:
        self.pairs = pairs
        self.idx = np.array(pairs, dtype=np.intp)
        block = sides.take(self.idx, 0).T.copy()  # (columns, k): each column contiguous
        block.flags.writeable = False  # (and so each row view of it)
        self.cols: list[np.ndarray] = list(block)
        self.a_list: list[int] = block[0].tolist()
        self.b_list: list[int] = block[1].tolist()


class InPairOrder:
    """Base of the rows of one cycle in pair order (``DistanceQuery.compute_in_pair_order``,
    ``SelfDistanceQuery.compute_in_pair_order``): ``rows`` the pairs' index data
    (:class:`PairRows`), ``w`` (k, 10) their results (ρ, coal's normal, the point on the
    first side, the point on the second; m), ``normals`` (k, 3) unit, second side → first
    (read-only: the query keeps them as the pairs' last normals), ``distances`` the ρᵢ as
    floats (m) and ``closest`` their minimum; ``clearance``, ``penetrating`` and
    ``pairs_checked`` as in the queries' results (attributes: the floor reads them every
    cycle)."""

    __slots__ = ("clearance", "closest", "distances", "pairs_checked", "penetrating", "rows",
                 "w")

    normals: np.ndarray  # (each subclass's: a slot, or formed when read)

    def __init__(self, rows: PairRows, w: np.ndarray, distances: list[float], closest: float,
                 clearance: float, penetrating: int, pairs_checked: int) -> None:
        self.rows, self.w = rows, w
        self.distances, self.closest, self.clearance = distances, closest, clearance
        self.penetrating, self.pairs_checked = penetrating, pairs_checked

    def __len__(self) -> int:
        return len(self.distances)


class PinocchioPairs:
    """A fixed list of pairs of the geometry objects of one GeometryModel,
    computed by coal in C++ (see the module docstring).

    ``objects[p]`` = (first, second) object indices of pair p (first <
    second, side a first); ``keys[p]`` its group key (< 0: clearance only),
    ``cheap[p]`` whether it is computed whatever its bound and culled on its
    exact distance (two primitives), ``sides[p]`` = (a, b) as the caller
    numbers them. The activation mask ``near`` passed to :meth:`run` lists the
    pairs in this order (any shape; its C-order elements are the pairs).
    pinocchio clears each result before its call (no stale pruning).
    """

    def __init__(self, gm: pin.GeometryModel, objects: Sequence[tuple[int, int]],
                 keys: list[int], cheap: list[bool], sides: list[tuple[int, int]]) -> None:
        for first, second in objects:
            gm.addCollisionPair(pin.CollisionPair(first, second))
        gd = gm.createData()
        for req in gd.distanceRequests:
            req.enable_signed_distance = True
        self.gm, self.gd = gm, gd
        self.pair_key, self.pair_cheap, self.pair_sides = keys, cheap, sides
        #: per pair (a, b), and any columns a subclass appends (read with :meth:`rows`)
        self.sides = np.array(sides, dtype=np.int64).reshape(-1, 2)
        self._first = np.array([f for f, _ in objects], dtype=np.intp)
        self._second = np.array([s for _, s in objects], dtype=np.intp)
        # all results as one array (checked on the first computation), else
        # element proxies: they read the current result on access (~5x cheaper
        # than indexing gd.distanceResults every cycle)
        self.table = ResultTable(gd)
        self.results = self.table.results
        self.active = np.zeros((gm.ngeoms, gm.ngeoms), dtype=bool)
        self._near: np.ndarray | None = None  # the mask of the last run and its pair ids
        self._pids: list[int] = []
        self.all_active = False  #: every pair active
        #: per pair computed (pair, culled on its distance?, group key, a, b), in pair order
        self.active_rows: list[tuple[int, bool, int, int, int]] = []
        #: (pair, group key) of each, and whether every one is alone in its group
        self.active_keys: list[tuple[int, int]] = []
        self.single_keys = True
        #: the pairs computed, in pair order, and whether their group keys rise along it
        #: (then a stable sort by distance orders them as a sort by (distance, key))
        self.active_ids: list[int] = []
        self.keys_rise = True
        self._last_rows = PairRows([], self.sides)  # of the last rows() call
        self._rows_kept: dict[tuple[int, ...], PairRows] = {}  # by pairs, in order

    def _place(self) -> None:
        """Rewrite the placements of objects on joint 0 that moved (subclasses)."""

    def compute(self, model: pin.Model, data: pin.Data, near: np.ndarray) -> list[float]:
        """Compute the pairs ``near`` marks (``model``/``data``: the robot whose
        joints carry the shapes, ``update(q)`` done); their distances (m), in
        pair order (:attr:`active_rows` lists those pairs)."""
        gm, gd = self.gm, self.gd
        if near is not self._near:  # else the same mask object as last cycle (the
            # layout's, never written): the active pairs are already set
            pids = np.flatnonzero(near).tolist()  # in pair order
            self.active[self._first, self._second] = near.ravel()
            gd.setActiveCollisionPairs(gm, self.active)
            self._near, self._pids = near, pids
            self.all_active = len(pids) == len(self.pair_key)
            # per active pair: (pair, culled on its distance?, group key, a, b)
            self.active_rows = [(p, self.pair_cheap[p], self.pair_key[p], *self.pair_sides[p])
                                for p in pids]
            self.active_keys = [(p, self.pair_key[p]) for p in pids]
            keys = [k for _, k in self.active_keys]
            self.single_keys = min(keys, default=0) >= 0 and len(set(keys)) == len(keys)
            self.active_ids = pids
            self.keys_rise = all(a < b for a, b in itertools.pairwise(keys))
        pids = self._pids
        if not pids:
            return []
        self._place()
        pin.updateGeometryPlacements(model, data, gm, gd)
        pin.computeDistances(gm, gd)
        tab = self.table
        if not tab.ok and not tab.failed:
            tab.verify(pids)  # the first computation: check the table against coal
        if tab.ok:
            dist: list[float] = tab.d.tolist() if self.all_active else tab.d[pids].tolist()
            return dist
        res = self.results
        return [res[p].min_distance for p in pids]

    def distances(self) -> list[float]:
        """The distances (m) of the pairs the last :meth:`compute` computed, in pair order
        (read again: what it returned while nothing computed since; its last lines, kept
        there too: no call in its cycle)."""
        pids = self._pids
        tab = self.table
        if tab.ok:
            dist: list[float] = tab.d.tolist() if self.all_active else tab.d[pids].tolist()
            return dist
        res = self.results
        return [res[p].min_distance for p in pids]

    def run(self, model: pin.Model, data: pin.Data, near: np.ndarray, rho0: float,
            horizon: float, dist: list[float] | None = None) -> PinBatch | None:
        """Exact distances of the pairs ``near`` marks (see :meth:`compute`;
        ``dist``: its result when it has already run this cycle), grouped."""
        if dist is None:
            dist = self.compute(model, data, near)
        pids = self._pids
        if not pids:
            return None
        best: dict[int, Entry] = {}
        get = best.get
        ninf = -math.inf
        culled = False
        # in pair order: ties in a group go to the first
        rows = self.active_rows
        for (p, cheap, key, i, j), dk in zip(rows, dist, strict=True):
            if dk > horizon and cheap:  # culled on its exact distance
                culled = True
                continue
            # witness points are read later, if selected; key < 0: clearance only
            if key >= 0 and ninf < dk <= rho0:
                cur = get(key)
                if cur is None or dk < cur[0]:
                    best[key] = (dk, key, p, i, j)
        lb = math.inf
        if culled:
            kept = [not (dk > horizon and r[1]) for r, dk in zip(rows, dist, strict=True)]
            lb = min(dk for dk, k in zip(dist, kept, strict=True) if not k)
            dist = [dk for dk, k in zip(dist, kept, strict=True) if k]
        batch = PinBatch(dist, best, self)
        batch.lb, batch.pairs = lb, len(pids)
        return batch

    def rows(self, pairs: list[int]) -> tuple[np.ndarray, PairRows]:
        """Of the ``pairs`` computed this cycle: their results (k, 10) —
        ``min_distance``, coal's normal (a → b), witness points on a and on b —
        copied out of the result table (or read one by one), and their index
        data (reused while the same pairs come in the same order)."""
        rows = self.pair_rows(pairs)
        tab = self.table
        w = tab.view.take(rows.idx, axis=0) if tab.ok else read_results(self.results, pairs)
        return w, rows

    def pair_rows(self, pairs: list[int], last: bool = True) -> PairRows:
        """The index data of ``pairs``: the last call's when they are the same, else the
        one built when these pairs last came in this order (the rows change order as the
        robot moves and often come back to an order seen a few cycles before; the same
        :class:`PairRows` then hands on the same read-only arrays, whose derived data the
        tasks and the robot keep by identity). At most :data:`ROWS_KEPT` are kept (the
        oldest made goes first). ``last=False``: a call aside from the cycle's own (the
        rows of a result built late), which the next cycle's call is not compared with."""
        rows = self._last_rows
        if pairs != rows.pairs:
            key = tuple(pairs)
            kept = self._rows_kept
            got = kept.get(key)
            if got is None:
                if len(kept) >= ROWS_KEPT:  # (one dropped at a time: no burst of frees)
                    del kept[next(iter(kept))]
                got = kept[key] = PairRows(pairs, self.sides)
            if not last:
                return got
            rows = self._last_rows = got
        return rows

    def witness(self, pairs: list[int], touching: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Witness points (k, 3) on sides a and b of ``pairs`` (computed this
        cycle) and, when ``touching``, coal's normal oriented b → a (else None)."""
        w, _ = self.rows(pairs)
        return w[:, 4:7], w[:, 7:10], (-w[:, 1:4] if touching else None)
