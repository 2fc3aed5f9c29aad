r"""QP back-ends of the QP mode: persistent proxsuite QPs, or qpsolvers by name.

Each back-end solves ``min ½xᵀHx + gᵀx  s.t.  lo ≤ Cx ≤ up`` for the cascade
(:mod:`taskqp.solvers.qp_cascade`) and answers ``(x, iterations)``, ``x = None``
when the QP was not solved. A QP is named by its key ``(level, n_z, n_in)``
(the slack step of a level is ``("slack", level, n_z + m_new, n_in)``, m_new its
level's new rows); the key is what persists, and it fixes the QP's size.

proxsuite (default)
-------------------
* One persistent proxsuite ``dense.QP`` per key. It is built (``init``) on
  first use; afterwards each cycle calls ``update(H, g, [C,] l, u)`` and a
  warm-started ``solve()`` (``InitialGuess.WARM_START_WITH_PREVIOUS_RESULT``).
  ``C`` is passed only when it changed (a single level of identity joint
  limits never resends it).
* Joint limits are plain inequality rows ``I q̇``, not proxsuite box
  constraints (those looped forever in proxsuite 0.8.0, see docs/pitfalls.md).
* Settings chosen for control (measured on the Panda problem of
  ``taskqp/eval/bench_qp.py``):

  - ``eps_abs = 1e-7``, ``eps_rel = 0``: against an exact active-set
    solution (quadprog) q̇ is off by ≤ 3e-6 rad/s on the benchmark run
    (≤ 2e-5 in badly conditioned directions, H's smallest eigenvalue being
    λ² = 1e-4), far below anything a drive resolves; warm solves take one
    iteration. 1e-9 costs a second iteration (≈ +4 µs) for 2e-8 rad/s.
    Tests that check formulas pass ``eps_abs = 1e-12``.
  - ``max_iter = 50``: warm solves take 1–3 iterations, cold ones ≈ 10; the
    cap bounds the cost of detecting an infeasible level.
  - ``check_duality_gap = True`` (``eps_duality_gap_abs = eps_abs``): without
    it proxsuite 0.8.0 accepts a warm start as optimal after a bound loosens
    (a stale active row leaves both residuals at zero: 0 iterations, wrong x).
  - ``eps_primal_inf = 1e-8``: the default 1e-4 declared feasible but thin
    relaxed QPs infeasible.
  - ``mu_in = 1e-5`` passed at every ``update`` (proxsuite otherwise restarts
    the inequality proximal parameter at 0.1 and needs 3–5 more iterations).
  - no preconditioner (the rows are in m/s and rad/s already; the
    equilibration would be computed at ``init`` only; without it the proximal
    iterations from zero give the minimum-norm q̇ in directions nothing
    determines, so undamped cascades reproduce the pseudo-inverse formulas).
  - ``solve(x, y, z)`` (used to re-seed a warm start) leaves proxsuite's
    ``initial_guess`` at ``WARM_START``, which would restart every later
    solve from that seed; it is set back to
    ``WARM_START_WITH_PREVIOUS_RESULT`` each time. When rows turn into
    padding their multipliers are zeroed in the seed (a zero row's stale
    multiplier is never corrected and made proxsuite report infeasibility).
  - a solve that ends at the iteration cap counts as solved when both
    residuals are within ``1e3 · eps_abs``; any other failure marks the key
    cold (its warm start is garbage): the next solve of that key starts from
    zeros, or from the primal guess the cascade hands in.

qpsolvers
---------
Other back-ends by name through ``qpsolvers.solve_problem``: ``"daqp"``,
``"osqp"``, ``"quadprog"``, ``"proxqp"``; the same cascade, a fresh solve per
QP (warm-started with the previous primal solution where the back-end accepts
one). Rows with equal bounds go in as equalities, one-sided rows as
``G x ≤ h``. osqp (first order) runs at ``max(eps_abs, 1e-6)`` with polishing
and up to 20000 iterations; ``"proxqp"`` gets the duality-gap check too, but
qpsolvers gives no access to ``eps_primal_inf``, so its re-solve after a
relaxation may fail and keep the slack solution (reported).

A failure is ``None``: no solution, a solution whose residuals say it does not
solve the QP (:meth:`QpsolversBackend.judge`), or one of the errors a back-end
raises on a QP it cannot take (:data:`_BACKEND_FAILURES`: qpsolvers'
``QPError`` family, the ``ValueError`` family that back-ends and numpy raise
on infeasible or degenerate input, osqp's ``OSQPException``). Anything else
(a ``TypeError`` from a wrong keyword, say) is a bug and propagates.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from taskqp.errors import SolverError

__all__ = [
    "BACKENDS",
    "BIG",
    "Backend",
    "Key",
    "ProxsuiteBackend",
    "QPCall",
    "QpsolversBackend",
    "make_backend",
]

#: Magnitude standing in for an infinite bound in the QP (proxsuite convention).
BIG = 1e20
_HALF_BIG = 0.5 * BIG

#: Back-end names :class:`~taskqp.solvers.qp.QPSolver` accepts.
BACKENDS = ("proxsuite", "proxqp", "daqp", "osqp", "quadprog")

_PRECONDITION = False  # see "Settings" in the module docstring

#: A QP's key: ``(level, n_z, n_in)``, or ``("slack", level, n_z + m_new, n_in)``.
Key = tuple[Any, ...]
Arr = np.ndarray  # float64 throughout

#: Solve ``min ½xᵀHx + gᵀx s.t. lo <= Cx <= up`` → ``(x or None, iterations)``: a
#: back-end's ``solve(key, H, g, C, lo, up, c_changed, version, x0)``, or a stand-in.
#: ``c_changed``: C differs from the one sent last (else it is resent only when the
#: plan ``version`` changed); ``x0``: a primal warm start instead of the previous result.
QPCall = Callable[[Key, Arr, Arr, Arr, Arr, Arr, bool, int, Arr | None], tuple[Arr | None, int]]


class ProxsuiteBackend:
    """Persistent, warm-started proxsuite dense QPs, one per key (module docstring)."""

    name = "proxsuite"

    def __init__(self, eps_abs: float, max_iter: int, mu_in: float) -> None:
        try:
            from proxsuite import proxqp
        except ImportError as exc:  # pragma: no cover - proxsuite is a dependency
            raise SolverError(f"backend 'proxsuite' is not importable: {exc}") from None
        self.eps_abs, self.max_iter, self.mu_in = eps_abs, max_iter, mu_in
        self._proxqp: Any = proxqp  # untyped extension module
        self._warm_prev: Any = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self._solved: Any = proxqp.QPSolverOutput.PROXQP_SOLVED
        self._max_iter_reached: Any = proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED
        self.rebuilds = 0  #: QP objects created (proxsuite ``init``)
        self.qps: dict[Key, Any] = {}  # proxsuite dense.QP objects (untyped)
        self._c_sent: dict[Key, int] = {}  # plan version whose C each QP holds
        self._cold: set[Key] = set()  # keys whose last solve failed
        self._seed: dict[Key, tuple[np.ndarray, np.ndarray]] = {}  # (x, z) to restart from
        self._vacant: dict[Key, set[int]] = {}  # rows whose multipliers to zero (clear_duals)

    def reset(self) -> None:
        """Forget every QP object and warm start (``rebuilds`` keeps counting)."""
        self.qps.clear()
        self._c_sent.clear()
        self._cold.clear()
        self._seed.clear()
        self._vacant.clear()

    def spoilt(self, key: Key) -> bool:
        """Whether the last solve of ``key`` failed (its warm start is garbage)."""
        return key in self._cold

    def solve(  # the signature of QPCall
        self, key: Key, H: Arr, g: Arr, C: Arr, lo: Arr, up: Arr, c_changed: bool, version: int,
        x0: Arr | None = None,
    ) -> tuple[Arr | None, int]:
        """Solve ``min ½xᵀHx + gᵀx s.t. lo <= Cx <= up``; None when not solved (:data:`QPCall`)."""
        qp = self.qps.get(key)
        nin = C.shape[0]
        if self._vacant and qp is not None:
            vacant = self._vacant.pop(key, None)
            if vacant:
                self._zero_duals(key, qp, vacant)
        if qp is not None and key in self._cold and x0 is None and key not in self._seed:
            # its last solve failed: start over with a new object, whose equilibration
            # fits this problem (an update keeps the one of the first cycle, which a
            # drifting problem can outgrow: proxsuite then stalls even from a cold start)
            self._cold.discard(key)
            qp = None
        if qp is None:
            qp = self._new_qp(key, H, g, C, lo, up, version)
            qp.solve()  # a fresh object starts from zeros
            return self._result(key, qp)
        if not nin:
            qp.update(H=H, g=g)
        elif c_changed or self._c_sent.get(key) != version:
            qp.update(H=H, g=g, C=C, l=lo, u=up, mu_in=self.mu_in)
            self._c_sent[key] = version
        else:
            qp.update(H=H, g=g, l=lo, u=up, mu_in=self.mu_in)
        seed = self._seed.pop(key, None) if self._seed else None
        if x0 is not None or seed is not None or key in self._cold:
            self._cold.discard(key)
            if x0 is not None:
                seed = (x0, np.zeros(nin))
            elif seed is None:
                seed = (np.zeros(H.shape[0]), np.zeros(nin))
            qp.solve(seed[0], None, seed[1])
            # solve(x, y, z) leaves initial_guess at WARM_START (restart from that
            # guess every later solve); put the warm start from the last result back
            qp.settings.initial_guess = self._warm_prev
        else:
            qp.solve()  # steady state: warm start from the last result
        return self._result(key, qp)

    def _new_qp(
        self,
        key: Key,
        H: np.ndarray,
        g: np.ndarray,
        C: np.ndarray,
        lo: np.ndarray,
        up: np.ndarray,
        version: int,
    ) -> Any:
        """A proxsuite dense QP with the control settings of the module docstring."""
        nin = C.shape[0]
        qp = self._proxqp.dense.QP(H.shape[0], 0, nin)
        s = qp.settings
        s.eps_abs = self.eps_abs
        s.eps_rel = 0.0
        s.max_iter = self.max_iter
        s.verbose = False
        s.compute_timings = False
        # without the duality-gap test a warm start is accepted as optimal when a bound
        # loosens (stale active rows: primal and dual residuals are both zero)
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self.eps_abs
        s.eps_duality_gap_rel = 0.0
        s.eps_primal_inf = 1e-8  # the default 1e-4 flags feasible, degenerate QPs
        s.initial_guess = self._warm_prev
        if nin:
            qp.init(H, g, None, None, C, lo, up, _PRECONDITION, mu_in=self.mu_in)
        else:
            qp.init(H, g, None, None, None, None, None, _PRECONDITION)
        self.qps[key] = qp
        self._c_sent[key] = version
        self.rebuilds += 1
        return qp

    def _result(self, key: Key, qp: Any) -> tuple[np.ndarray | None, int]:
        """(x, iterations) of a proxsuite solve, x = None when it did not succeed."""
        res = qp.results
        info = res.info
        status = info.status
        if status == self._solved or (
            status == self._max_iter_reached
            and info.pri_res <= 1e3 * self.eps_abs
            and info.dua_res <= 1e3 * self.eps_abs
        ):
            return np.array(res.x), info.iter
        self._cold.add(key)  # the warm start is now garbage
        return None, info.iter

    def clear_duals(self, keys: tuple[Key, ...], rows: list[int]) -> None:
        """Zero the warm-start multipliers of rows that became padding (zero rows).

        A zero row's multiplier does not enter ``Hx + g + Cᵀz``, so a stale
        positive value is never corrected and makes proxsuite report the QP
        infeasible. The warm start of each QP in ``keys`` (a level's QP and its
        slack step, whose constraint rows are the same) is re-seeded with the
        previous x and z — at its next solve, before it (the multipliers are those of its
        last solve until then; a cycle a shortcut answers pays nothing here).
        """
        for k in keys:
            if k in self.qps:
                got = self._vacant.get(k)
                if got is None:
                    self._vacant[k] = set(rows)
                else:
                    got.update(rows)

    def _zero_duals(self, key: Key, qp: Any, rows: set[int]) -> None:
        """:meth:`clear_duals`' re-seeding of ``key``'s warm start, before its solve."""
        seed = self._seed.get(key)
        z = np.array(qp.results.z) if seed is None else seed[1]
        idx = [r for r in rows if r < z.shape[0]]
        if idx and np.any(z[idx] != 0.0):
            z[idx] = 0.0
            self._seed[key] = (np.array(qp.results.x) if seed is None else seed[0], z)


def _failures(name: str) -> tuple[type[BaseException], ...]:
    """What the qpsolvers route of back-end ``name`` raises on a QP it cannot solve."""
    from qpsolvers.exceptions import QPError

    found: tuple[type[BaseException], ...] = (QPError, ValueError)  # LinAlgError is a ValueError
    if name == "osqp":
        import osqp

        # osqp >= 1 re-raises its setup errors as OSQPException (0.6 raised ValueError)
        extra = getattr(osqp, "OSQPException", None)
        if isinstance(extra, type) and issubclass(extra, Exception):
            found += (extra,)
    return found


class QpsolversBackend:
    """A fresh solve per QP through ``qpsolvers.solve_problem`` (module docstring)."""

    def __init__(self, name: str, eps_abs: float, max_iter: int) -> None:
        import qpsolvers

        if name not in qpsolvers.available_solvers:
            raise SolverError(
                f"backend {name!r} is not installed for qpsolvers "
                f"(available: {', '.join(qpsolvers.available_solvers)})"
            )
        self.name = name
        self.eps_abs = eps_abs
        self.rebuilds = 0  # no persistent QP objects
        self.qps: dict[Key, Any] = {}  # always empty
        self._qpsolvers = qpsolvers
        #: back-end failures that mean "not solved" (module docstring)
        self.failures = _failures(name)
        self._warm: dict[Key, np.ndarray] = {}
        self._kw: dict[str, Any] = {}
        if name == "daqp":
            self._kw = {"primal_tol": max(eps_abs, 1e-12)}
        elif name == "osqp":
            self._kw = {
                "eps_abs": max(eps_abs, 1e-6),  # first-order: 1e-9 often ends at max_iter
                "eps_rel": 0.0,
                "max_iter": max(max_iter, 20000),
                "polish": True,
                "verbose": False,
            }
        elif name == "proxqp":
            self._kw = {
                "eps_abs": eps_abs,
                "eps_rel": 0.0,
                "max_iter": max(max_iter, 1000),
                "check_duality_gap": True,
                "eps_duality_gap_abs": eps_abs,
                "eps_duality_gap_rel": 0.0,
            }

    def reset(self) -> None:
        """Forget the warm starts."""
        self._warm.clear()

    def spoilt(self, key: Key) -> bool:
        """Never: every solve is fresh (a failed key's warm start was dropped)."""
        return False

    def clear_duals(self, keys: tuple[Key, ...], rows: list[int]) -> None:
        """Nothing to clear: no multipliers are kept between solves."""

    def solve(  # the signature of QPCall
        self, key: Key, H: Arr, g: Arr, C: Arr, lo: Arr, up: Arr, c_changed: bool, version: int,
        x0: Arr | None = None,
    ) -> tuple[Arr | None, int]:
        """One QP through ``qpsolvers.solve_problem`` (G x <= h, A x = b form)."""
        eq = (up - lo) <= 0.0
        hi = (up < _HALF_BIG) & ~eq
        lw = (lo > -_HALF_BIG) & ~eq
        G = np.vstack([C[hi], -C[lw]]) if (hi.any() or lw.any()) else None
        h = np.concatenate([up[hi], -lo[lw]]) if G is not None else None
        A = C[eq] if eq.any() else None
        b = 0.5 * (lo[eq] + up[eq]) if A is not None else None
        kw = dict(self._kw)
        if x0 is None:
            x0 = self._warm.get(key)
        if self.name != "quadprog" and x0 is not None and x0.shape == g.shape:
            kw["initvals"] = x0
        qps = self._qpsolvers
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qps.solve_problem(qps.Problem(H, g, G, h, A, b), solver=self.name, **kw)
        except self.failures:  # the back-end could not take this QP: not solved
            sol = None
        x = self.judge(sol)
        if x is None:
            self._warm.pop(key, None)
            return None, 0
        self._warm[key] = x
        return x, 0

    def judge(self, sol: Any) -> np.ndarray | None:
        """The solution's x if its residuals say it solves the QP, else None.

        The back-end's status flag alone is not the judge: at a degenerate vertex
        (more active rows than free variables, the common case in a lower level of
        the cascade) proxqp's infeasibility test, whose threshold the qpsolvers
        route cannot set, flags QPs it has solved to ``pri_res = 0``,
        ``dua_res = 1e-12``. A solution not flagged as found is accepted when the
        back-end reports KKT residuals (and duality gap) within the tolerance. The
        primal residual is then recomputed here, the same for every back-end (osqp
        stopping at max_iter on an infeasible problem also reports a solution).

        ``sol`` is a ``qpsolvers.Solution`` or None; its ``extras["info"]`` is the
        back-end's own (untyped) record.
        """
        if sol is None or sol.x is None:
            return None
        tol = 1e3 * max(self.eps_abs, 1e-9)
        if not sol.found and not self._residuals_ok(sol.extras, tol):
            return None
        x = np.asarray(sol.x, dtype=np.float64)
        if not np.all(np.isfinite(x)):
            return None
        pb = sol.problem
        if pb.G is not None and float((pb.G @ x - pb.h).max()) > tol:
            return None
        if pb.A is not None and float(np.abs(pb.A @ x - pb.b).max()) > tol:
            return None
        return x

    @staticmethod
    def _residuals_ok(extras: Any, tol: float) -> bool:
        """Whether the back-end's own KKT residuals (and gap) are all within ``tol``."""
        info = extras.get("info") if isinstance(extras, dict) else None
        pri = getattr(info, "pri_res", getattr(info, "prim_res", None))
        dua = getattr(info, "dua_res", getattr(info, "dual_res", None))
        gap = getattr(info, "duality_gap", 0.0)
        return pri is not None and dua is not None and max(abs(pri), abs(dua), abs(gap)) <= tol


Backend = ProxsuiteBackend | QpsolversBackend


def make_backend(name: str, eps_abs: float, max_iter: int, mu_in: float) -> Backend:
    """The back-end called ``name`` (one of :data:`BACKENDS`, already lower-case)."""
    if name == "proxsuite":
        return ProxsuiteBackend(eps_abs, max_iter, mu_in)
    return QpsolversBackend(name, eps_abs, max_iter)
