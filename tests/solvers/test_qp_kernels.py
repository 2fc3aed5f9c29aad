"""The compiled one-level kernel (qp_kernels.single_shortcut) against its numpy twin.

* on random one-level QPs laid out as the plan holds them — identity and general rows,
  guesses right, wrong, too large or of another plan, nothing binding, rows binding,
  equality rows, dependent rows, infinite bounds, NaN/inf in the objective or in C,
  crossed bounds, ill-conditioned H, no rows at all — the kernel takes the numpy code's
  route (``kept_minimiser`` then ``factored_shortcut``, the box clip of ``Cascade.single``)
  with the same held rows, and its q̇ agrees to rounding (1e-14 κ(H) ‖q̇‖);
* closed loops: a solver on the kernel and one forced onto the numpy path
  (``Cascade._kern = None``) on the bench loops and on a stack whose rows bind on and off
  (the back-end reached too) agree to 1e-9 with the same statuses and routes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import require_kernels

from taskqp.solvers import qp_kernels
from taskqp.solvers.qp import QPSolver
from taskqp.solvers.qp_shortcut import (
    ActiveSet,
    factored_shortcut,
    guess_active_set,
    kept_minimiser,
)
from taskqp.terms import Constraint, JointBounds, Objective, Term

require_kernels()


@pytest.fixture(scope="module", autouse=True)
def kern() -> qp_kernels.QPKernels:
    made = qp_kernels.kernels()  # (require_kernels: numba is here and switched on)
    assert made is not None  # numba is here: the kernel must build
    return made


def _numpy_route(Jxd: np.ndarray, C: np.ndarray, lu: np.ndarray, d: float, c_eye: bool,
                 guess: ActiveSet | None, boxes: list[int], n: int
                 ) -> tuple[int, np.ndarray | None, ActiveSet | None]:
    """The numpy code of ``Cascade.single`` up to the back-end: (route, q̇, held rows)."""
    lo, up = lu[0], lu[1]
    if not np.isfinite(C).all():
        return qp_kernels.ROUTE_SKIP, None, None
    M = Jxd.T @ Jxd
    found = kept_minimiser(M[:n, :n], M[:n, :n].diagonal(), M[:n, n], d)
    if found is None:
        return qp_kernels.ROUTE_DECLINED, None, None
    z, held = factored_shortcut(found[0], found[1], found[2], None if c_eye else C, lo, up,
                                guess)
    if z is None:
        return qp_kernels.ROUTE_NONE, None, None
    if held is None:
        return qp_kernels.ROUTE_FREE, z, None
    if any(s <= i < s + n for i in held.row_list for s in boxes):
        for s in boxes:
            z = np.minimum(np.maximum(z, lo[s:s + n]), up[s:s + n])
    return (qp_kernels.ROUTE_GUESS if held is guess else qp_kernels.ROUTE_REFINED), z, held


def _kernel_route(kern: qp_kernels.QPKernels, Jxd: np.ndarray, C: np.ndarray, lu: np.ndarray,
                  d: float, guess: ActiveSet | None, boxes: list[int], n: int
                  ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The kernel's (route, q̇, held codes, M), from arenas laid out as a plan's (the work
    space NaN: the kernel must write what it reads)."""
    mo, m = Jxd.shape[0], lu.shape[1]
    f = np.full(qp_kernels.arena_size(n, mo, m), np.nan)
    views = qp_kernels.arena_views(f, n, mo, m)
    f[0] = d
    views[0][...], views[2][...], views[3][...] = Jxd, C, lu
    iw = qp_kernels.int_arena(n, mo, m, True, 3, boxes)
    codes = None
    if guess is not None and guess.slack.shape[0] == m:
        codes = qp_kernels.codes_of(guess.rows, guess.upper, guess.free_sign)
    qp_kernels.load_guess(iw, codes)
    route, k = kern.single_shortcut(f, iw)
    held = qp_kernels.held_codes(iw, k)
    if route == qp_kernels.ROUTE_FREE:
        assert iw[5] == 0  # the guess forgotten
    if route in (qp_kernels.ROUTE_GUESS, qp_kernels.ROUTE_REFINED):
        assert iw[5] == k  # the held set is the next guess
    return route, views[4].copy(), held, views[1].copy()


def _case(rng: np.random.Generator, kind: str) -> dict[str, Any]:
    """One random one-level QP of ``kind``, laid out as the plan holds it."""
    n = int(rng.integers(2, 9))
    mo = int(rng.integers(1, 14))
    d = 10.0 ** rng.uniform(-4, -1)
    Jxd = np.zeros((mo + n, n + 1))
    Jxd[:mo] = rng.standard_normal((mo, n + 1))
    Jxd[:mo, n] *= rng.uniform(0.2, 3.0)
    Jxd[mo:, :n] = np.sqrt(d) * np.eye(n)
    box = rng.uniform() < 0.6 or kind == "identity"
    mg = 0 if kind == "identity" else int(rng.integers(0, 60 if kind == "many" else 8))
    m = (n if box else 0) + mg
    C = np.zeros((m, n))
    boxes: list[int] = []
    if box:
        C[:n] = np.eye(n)
        boxes = [0]
    if mg:
        C[m - mg:] = rng.standard_normal((mg, n))
    H = Jxd[:, :n].T @ Jxd[:, :n]
    free = np.linalg.solve(H, Jxd[:, :n].T @ Jxd[:, n])
    cx = C @ (free * rng.uniform(0.3, 1.2))
    lo = cx - rng.uniform(-0.2, 0.6, m)
    up = cx + rng.uniform(-0.2, 0.6, m)
    lo, up = np.minimum(lo, up), np.maximum(lo, up)
    if kind == "equality" and m:
        i = int(rng.integers(m))
        lo[i] = up[i] = cx[i]
    if kind == "dependent" and mg >= 2:  # a row repeated, with bounds that never both bind
        C[-1] = C[-2]  # (held together, their rounding decides: no route to compare)
        lo[-1], up[-1] = lo[-2] - 0.05, up[-2] + 0.05
    if kind == "inf" and m:
        lo[rng.uniform(size=m) < 0.4] = -np.inf
        up[rng.uniform(size=m) < 0.4] = np.inf
    if kind == "crossed" and m:
        i = int(rng.integers(m))
        lo[i], up[i] = up[i] + 0.1, lo[i]
    if kind == "nan_obj":
        Jxd[int(rng.integers(mo)), int(rng.integers(n + 1))] = rng.choice([np.nan, np.inf])
    if kind == "nan_c" and mg:
        C[-1, 0] = np.nan
    if kind == "nan_bound" and m:
        lo[int(rng.integers(m))] = np.nan
    if kind == "ill":  # tr H near and beyond MAX_CONDITION · d
        d = 1e-12
        Jxd[mo:, :n] = np.sqrt(d) * np.eye(n)
        Jxd[:mo, :n] *= 10.0 ** rng.uniform(-3, 0.5)
    if kind == "wide":  # nothing binds
        lo, up = lo - 10.0, up + 10.0
    lu = np.ascontiguousarray(np.stack((lo, up)))
    return {"Jxd": Jxd, "C": C, "lu": lu, "d": d, "boxes": boxes, "n": n,
            "c_eye": box and mg == 0}


KINDS = ("general", "identity", "many", "equality", "dependent", "inf", "crossed", "nan_obj",
         "nan_c", "nan_bound", "ill", "wide")


def _guesses(rng: np.random.Generator, case: dict[str, Any]) -> list[ActiveSet | None]:
    """No guess, the rows binding at the QP's solution (when a shortcut finds it), a wrong
    guess, one with more rows than variables and one of another plan (other row count)."""
    C, lu, n = case["C"], case["lu"], case["n"]
    m = lu.shape[1]
    out: list[ActiveSet | None] = [None]
    if not m:
        return out
    ref = _numpy_route(case["Jxd"], C, lu, case["d"], False, None, case["boxes"], n)
    if ref[1] is not None and np.isfinite(C).all():
        out.append(guess_active_set(C, ref[1], lu[0], lu[1]))
    k = int(rng.integers(1, min(m, n) + 1))
    rows = np.sort(rng.choice(m, size=k, replace=False))
    out.append(ActiveSet(rows, rng.uniform(size=k) < 0.5, lu[1, rows] - lu[0, rows] <= 0.0, m))
    if m > n:
        rows = np.arange(n + 1)
        out.append(ActiveSet(rows, np.zeros(n + 1, bool), np.zeros(n + 1, bool), m))
    out.append(ActiveSet(np.array([0]), np.array([True]), np.array([False]), m + 1))
    return out


def test_kernel_takes_the_numpy_route(kern: qp_kernels.QPKernels) -> None:
    rng = np.random.default_rng(71)
    seen: dict[int, int] = {}
    for trial in range(1500):
        kind = KINDS[trial % len(KINDS)]
        case = _case(rng, kind)
        n = case["n"]
        for guess in _guesses(rng, case):
            route, z, held = _numpy_route(case["Jxd"], case["C"], case["lu"], case["d"],
                                          case["c_eye"], guess, case["boxes"], n)
            got, x, codes, M = _kernel_route(kern, case["Jxd"], case["C"], case["lu"],
                                             case["d"], guess, case["boxes"], n)
            assert got == route, (trial, kind)
            seen[route] = seen.get(route, 0) + 1
            Mref = case["Jxd"].T @ case["Jxd"]
            if np.isfinite(Mref).all():  # (else both NaN/inf where their sums meet one)
                np.testing.assert_allclose(M, Mref, rtol=0, atol=1e-14 * np.abs(Mref).max())
            if z is None:
                continue
            # rounding (other summation orders) amplified by H's condition number κ: the
            # differences seen stay below 2e-15 κ ‖q̇‖ (1e-12 ‖q̇‖ for κ ≤ 100)
            A = case["Jxd"][:, :n]
            tol = 1e-14 * np.linalg.cond(A.T @ A) * max(1.0, float(np.abs(z).max()))
            np.testing.assert_allclose(x, z, rtol=0, atol=tol, err_msg=kind)
            if held is not None:
                want = qp_kernels.codes_of(held.rows, held.upper, held.free_sign)
                assert codes.tolist() == want.tolist(), (trial, kind)
    # every route occurs
    assert all(seen.get(r, 0) >= 20 for r in range(-2, 4)), seen


def test_kernel_without_rows_is_the_minimiser(kern: qp_kernels.QPKernels) -> None:
    rng = np.random.default_rng(72)
    n = 7
    Jxd = np.vstack((np.hstack((rng.standard_normal((6, n)), rng.standard_normal((6, 1)))),
                     np.hstack((0.1 * np.eye(n), np.zeros((n, 1))))))
    got, x, _, _ = _kernel_route(kern, Jxd, np.zeros((0, n)), np.zeros((2, 0)), 1e-2, None, [],
                                 n)
    A, b = Jxd[:, :n], Jxd[:, n]
    assert got == qp_kernels.ROUTE_FREE
    np.testing.assert_allclose(x, np.linalg.solve(A.T @ A, A.T @ b), rtol=1e-12)


# ------------------------------------------------------------ closed loops
def _pair(**kw: Any) -> tuple[QPSolver, QPSolver]:
    fast, slow = QPSolver(7, **kw), QPSolver(7, **kw)
    assert fast._cascade._kern is not None
    slow._cascade._kern = None
    return fast, slow


def _binding_terms(k: int, J: np.ndarray, rows: np.ndarray, n: int) -> list[Term]:
    """A one-level stack whose rows bind on and off, a joint box and five general rows (as
    tests/solvers/test_qp_fastpath.py's, its target moving fast enough that a few cycles'
    binding rows change beyond what the refinements reach: the back-end runs)."""
    amp = 1.5 + 1.5 * np.sin(0.02 * k)
    box = 1.0 + 0.8 * np.cos(0.013 * k)
    return [
        Objective("pose", J, amp * np.sin(0.21 * k + np.arange(6)), 1.0, 0),
        Objective("posture", np.eye(n), 0.1 * np.cos(0.03 * k + np.arange(n)), 0.01, 0),
        JointBounds("limits", -box * np.ones(n), box * np.ones(n), box * np.ones(n)),
        Constraint("rows", rows, -0.2 * np.ones(5), 0.2 * np.ones(5)),
    ]


def test_closed_loop_kernel_equals_numpy_path() -> None:
    rng = np.random.default_rng(73)
    n = 7
    J, row = rng.standard_normal((6, n)), rng.standard_normal((5, n))
    fast, slow = _pair(damping=0.05)
    for k in range(400):
        terms = _binding_terms(k, J, row, n)
        a, b = fast.solve(terms), slow.solve(terms)
        assert a.status == b.status
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=0, atol=1e-9)
        assert (fast.shortcuts, fast.active_set_shortcuts) == \
            (slow.shortcuts, slow.active_set_shortcuts), k
    # held rows, and the back-end, reached
    assert fast.active_set_shortcuts > 100 and fast.shortcuts < 400


@pytest.mark.parametrize("kind", ["qp", "avoid", "obs10"])
def test_bench_loops_kernel_equals_numpy_path(kind: str) -> None:
    from taskqp.controller import Controller
    from taskqp.eval import bench_qp
    from taskqp.limits import JointLimits
    from taskqp.model.loading import load_robot
    from taskqp.tasks import PoseTask, PostureTask

    runs = []
    for compiled in (True, False):
        robot = load_robot("panda")
        q = robot.neutral()
        p0, quat0 = robot.frame_pose(q, "panda_hand")
        pose = PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
        tasks: list[Any] = [pose, PostureTask(q.copy(), gain=1.0,
                                              weight=bench_qp.POSTURE_WEIGHT), JointLimits()]
        center = p0 + np.array([0.0, 0.15, -0.1])
        if kind == "obs10":
            tasks.append(bench_qp.PointObstacleRows(center, 0.08))
        elif kind == "avoid":
            from taskqp.geometry.obstacles import Sphere
            from taskqp.tasks.avoidance import ObstacleAvoidance
            tasks.append(ObstacleAvoidance([Sphere(center + np.array([0.0, 0.10, 0.0]), 0.08)],
                                           0.6, 1e-4, hard=True, rho_s=0.05, xi=0.5,
                                           capacity=12))
        ctrl = Controller(robot, tasks, solver="qp", damping=0.01, dt=0.01)
        solver = ctrl.solver
        assert isinstance(solver, QPSolver)
        if not compiled:
            solver._cascade._kern = None
        else:
            assert solver._cascade._kern is not None
        qs, st = [], []
        for k in range(300):
            pose.set_target(bench_qp.target(p0, k * 0.01))
            qd = ctrl.step(q, k * 0.01)
            assert ctrl.last_result is not None
            st.append(ctrl.last_result.status)
            qs.append(qd.copy())
            q = robot.integrate(q, qd, 0.01)
        runs.append((np.array(qs), st, solver.shortcuts, solver.active_set_shortcuts))
    (qa, sa, na, ha), (qb, sb, nb, hb) = runs
    np.testing.assert_allclose(qa, qb, rtol=0, atol=1e-9)
    assert sa == sb and (na, ha) == (nb, hb)
