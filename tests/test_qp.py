"""QP mode (taskqp.solvers.qp): agreement with the reference formulas, constraints, fallbacks.

Reference values are computed here with plain numpy (pinv, solve), never with
taskqp.laws, so that the QP and the closed-form laws are checked independently.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import qpsolvers

import taskqp
from taskqp.controller import Controller
from taskqp.errors import InputError, SolverError
from taskqp.limits.joint_limits import JointLimits
from taskqp.solvers.qp import BACKENDS, QPSolver
from taskqp.tasks.base import Task
from taskqp.tasks.pose import PoseTask
from taskqp.tasks.posture import PostureTask
from taskqp.terms import Constraint, JointBounds, Objective, Role, Sense, Term, Use

TIGHT = {"eps_abs": 1e-12, "max_iter": 1000}


# ----------------------------------------------------------------- references
def dls(J: np.ndarray, xdot: np.ndarray, lam: float) -> np.ndarray:
    """Eq. 3.5: J^T (J J^T + lam^2 I)^-1 xdot."""
    return J.T @ np.linalg.solve(J @ J.T + lam**2 * np.eye(J.shape[0]), xdot)


def classical(J1: np.ndarray, x1: np.ndarray, J2: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """q = J1+ x1 + (J2 P1)+ (x2 - J2 J1+ x1), P1 = I - J1+ J1 (undamped)."""
    J1p = np.linalg.pinv(J1)
    P1 = np.eye(J1.shape[1]) - J1p @ J1
    q1 = J1p @ x1
    return q1 + np.linalg.pinv(J2 @ P1, rcond=1e-10) @ (x2 - J2 @ q1)


def eq318(J1: np.ndarray, x1: np.ndarray, J2: np.ndarray, x2: np.ndarray, lam: float) -> np.ndarray:
    """Eq. 3.18 with one avoidance block: J~1 x1 + (I - J~1 J1) J~2 x2."""
    J1d = J1.T @ np.linalg.inv(J1 @ J1.T + lam**2 * np.eye(J1.shape[0]))
    J2d = J2.T @ np.linalg.inv(J2 @ J2.T + lam**2 * np.eye(J2.shape[0]))
    return J1d @ x1 + (np.eye(J1.shape[1]) - J1d @ J1) @ (J2d @ x2)


def box(n: int, v: float, priority: int = 0) -> Constraint:
    return JointBounds("limits", -v * np.ones(n), v * np.ones(n), priority=priority)


def reference_qp(
    H: np.ndarray,
    g: np.ndarray,
    C: np.ndarray | None = None,
    lo: np.ndarray | None = None,
    up: np.ndarray | None = None,
) -> np.ndarray:
    """min 1/2 x'Hx + g'x s.t. lo <= Cx <= up, by quadprog (exact active set)."""
    G = h = None
    if C is not None:
        fin_u, fin_l = np.isfinite(up), np.isfinite(lo)
        G = np.vstack([C[fin_u], -C[fin_l]])
        h = np.concatenate([up[fin_u], -lo[fin_l]])
    x = qpsolvers.solve_qp(H, g, G, h, solver="quadprog")
    assert x is not None
    return x


# ------------------------------------------------------------- construction
def test_constructor_checks() -> None:
    with pytest.raises(SolverError, match="unknown QP back-end"):
        QPSolver(7, backend="cplex")
    with pytest.raises(InputError, match="nv"):
        QPSolver(0)
    with pytest.raises(InputError, match="damping"):
        QPSolver(7, damping=-1.0)
    with pytest.raises(InputError, match="strictly convex"):
        QPSolver(7, damping=0.0, regularization=0.0)
    s = QPSolver(7)
    assert s.settings()["backend"] == "proxsuite"
    assert set(BACKENDS) == {"proxsuite", "proxqp", "daqp", "osqp", "quadprog"}


def test_bad_terms_raise_clear_errors(rng: np.random.Generator) -> None:
    s = QPSolver(7)
    with pytest.raises(InputError, match="pose: J"):
        s.solve([Objective("pose", rng.standard_normal((6, 5)), np.zeros(6))])
    with pytest.raises(InputError, match="xdot"):
        s.solve([Objective("pose", rng.standard_normal((6, 7)), np.zeros(5))])
    with pytest.raises(InputError, match="identity"):
        s.solve([Constraint("c", None, np.zeros(3), np.ones(3))])
    with pytest.raises(InputError, match="terms\\[0\\]"):
        s.solve(["not a term"])  # type: ignore[list-item]


# ------------------------------------------------------- agreement, item 2
@pytest.mark.parametrize("shape", [(6, 7), (6, 8), (3, 7), (6, 6)])
@pytest.mark.parametrize("lam", [0.01, 0.1])
def test_one_level_equals_damped_least_squares(
    rng: np.random.Generator, shape: tuple[int, int], lam: float
) -> None:
    """One level with damping lambda gives J~ xdot of Eq. 3.5 (to 1e-8)."""
    s = QPSolver(shape[1], lam, regularization=0.0, **TIGHT)
    for _ in range(5):
        J = rng.standard_normal(shape)
        xdot = rng.standard_normal(shape[0])
        res = s.solve([Objective("pose", J, xdot)])
        assert res.status == "ok"
        np.testing.assert_allclose(res.qdot, dls(J, xdot, lam), rtol=0, atol=1e-8)


def test_one_level_dls_with_inactive_limits_and_near_singular(rng: np.random.Generator) -> None:
    """Inactive joint-limit rows change nothing; near a singularity the damping acts."""
    lam = 0.01
    U, _, Vt = np.linalg.svd(rng.standard_normal((6, 7)))
    J = U @ np.diag([3.0, 2.0, 1.0, 0.5, 0.1, 1e-4]) @ Vt[:6]
    xdot = rng.standard_normal(6)
    s = QPSolver(7, lam, regularization=0.0, **TIGHT)
    ref = dls(J, xdot, lam)
    res = s.solve([Objective("pose", J, xdot), box(7, 10 * np.abs(ref).max())])
    assert res.status == "ok"
    np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-8)


@pytest.mark.parametrize("rows", [(3, 4, 7), (6, 2, 8), (6, 1, 8), (2, 3, 7)])
def test_two_equality_levels_equal_classical_task_priority(
    rng: np.random.Generator, rows: tuple[int, int, int]
) -> None:
    """No damping, no active inequality: q = J1+ x1 + (J2 P1)+ (x2 - J2 J1+ x1)."""
    m1, m2, n = rows
    s = QPSolver(n, 0.0, regularization=1e-14, **TIGHT)
    for _ in range(5):
        J1, x1 = rng.standard_normal((m1, n)), rng.standard_normal(m1)
        J2, x2 = rng.standard_normal((m2, n)), rng.standard_normal(m2)
        s.reset()  # undamped flat directions are decided by the start point: start cold
        res = s.solve(
            [Objective("primary", J1, x1, priority=0), Objective("secondary", J2, x2, priority=1)]
        )
        assert res.status == "ok"
        assert res.info["levels"] == 2
        ref = classical(J1, x1, J2, x2)
        np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-7)
        np.testing.assert_allclose(J1 @ res.qdot, x1, rtol=0, atol=1e-8)  # primary exact


def test_lower_level_never_degrades_higher_level(rng: np.random.Generator) -> None:
    """Strict priorities: a huge weight at level 1 does not move level 0's task velocity."""
    n = 7
    J1, x1 = rng.standard_normal((4, n)), rng.standard_normal(4)
    J2, x2 = rng.standard_normal((5, n)), 100 * rng.standard_normal(5)
    alone = QPSolver(n, 0.01, **TIGHT).solve([Objective("p", J1, x1)]).qdot
    res = QPSolver(n, 0.01, **TIGHT).solve(
        [Objective("p", J1, x1, priority=0), Objective("s", J2, x2, weight=1e6, priority=1)]
    )
    np.testing.assert_allclose(J1 @ res.qdot, J1 @ alone, rtol=0, atol=1e-8)
    # ... whereas the same weight in one level trades the two off
    same = QPSolver(n, 0.01, **TIGHT).solve(
        [Objective("p", J1, x1), Objective("s", J2, x2, weight=1e6)]
    )
    assert np.linalg.norm(J1 @ same.qdot - J1 @ alone) > 1e-2


def test_three_levels_and_weights_within_a_level(rng: np.random.Generator) -> None:
    """Three levels, two weighted objectives in the middle one, against a numpy cascade."""
    n, lam = 9, 0.0
    J1, x1 = rng.standard_normal((3, n)), rng.standard_normal(3)
    Ja, xa = rng.standard_normal((2, n)), rng.standard_normal(2)
    Jb, xb = rng.standard_normal((2, n)), rng.standard_normal(2)
    J3, x3 = rng.standard_normal((4, n)), rng.standard_normal(4)
    wa, wb = 2.0, 0.5
    res = QPSolver(n, lam, regularization=1e-14, **TIGHT).solve(
        [
            Objective("top", J1, x1, priority=0),
            Objective("a", Ja, xa, weight=wa, priority=3),
            Objective("b", Jb, xb, weight=wb, priority=3),
            Objective("low", J3, x3, priority=7),
        ]
    )
    # numpy: the middle level is the stacked weighted task
    J2 = np.vstack([math.sqrt(wa) * Ja, math.sqrt(wb) * Jb])
    x2 = np.concatenate([math.sqrt(wa) * xa, math.sqrt(wb) * xb])
    q = np.linalg.pinv(J1) @ x1
    N = np.linalg.svd(J1)[2][3:].T  # null space of J1
    for Jk, xk in ((J2, x2), (J3, x3)):
        z = np.linalg.pinv(Jk @ N) @ (xk - Jk @ q)
        q = q + N @ z
        N = N @ np.linalg.svd(Jk @ N)[2][Jk.shape[0] :].T
    np.testing.assert_allclose(res.qdot, q, rtol=0, atol=1e-7)


# ------------------------------------------------- QP hierarchy vs Eq. 3.18
def boom_case(boom: taskqp.Robot) -> tuple[np.ndarray, ...]:
    """Drill boom: 6-D pose task at the tool, a 3-D avoidance velocity at a link point."""
    q = np.array([0.3, -0.2, 0.9, 0.5, 0.3, -0.4, 1.0, 0.2])
    J1 = boom.frame_jacobian(q, boom.ee_frame)
    x1 = np.array([0.05, -0.1, 0.08, 0.05, -0.02, 0.1])
    jid = boom.joint_id("feed_tilt")
    point = boom.joint_placements(q)[jid].translation + np.array([0.0, 0.0, 0.2])
    J2 = boom.point_jacobian(q, jid, point)
    x2 = np.array([0.0, 0.0, 0.15])  # push the point up (the obstacle is below)
    return J1, x1, J2, x2


@pytest.mark.parametrize("lam", [0.0, 0.01])
def test_qp_hierarchy_differs_from_eq_318(boom: taskqp.Robot, lam: float) -> None:
    """Two levels (pose, obstacle point): the QP compensates what Eq. 3.18 does not.

    Eq. 3.18 resolves the avoidance velocity on its own and projects it; the QP
    minimises the avoidance residual over the null space of the pose task,
    counting the motion of the point the pose term causes. On the 8-DOF boom
    (2-D null space, 3-D avoidance velocity) neither meets x2 exactly, but the
    QP's residual is the smallest possible with the pose task intact.
    """
    J1, x1, J2, x2 = boom_case(boom)
    s = QPSolver(8, lam, regularization=1e-14, **TIGHT)
    res = s.solve(
        [
            Objective("pose", J1, x1, priority=0),
            Objective("avoid", J2, x2, priority=1, role=Role.AVOIDANCE, block=3),
        ]
    )
    q_qp = res.qdot
    q_eq = eq318(J1, x1, J2, x2, lam)
    if lam == 0.0:
        np.testing.assert_allclose(q_qp, classical(J1, x1, J2, x2), rtol=0, atol=1e-7)
    r_qp = np.linalg.norm(J2 @ q_qp - x2)
    r_eq = np.linalg.norm(J2 @ q_eq - x2)
    diff = np.linalg.norm(q_qp - q_eq)
    # the primary task velocity is the same (exactly when undamped)
    primary = J1 @ (dls(J1, x1, lam) if lam else np.linalg.pinv(J1) @ x1)
    np.testing.assert_allclose(J1 @ q_qp, primary, rtol=0, atol=1e-8)
    assert r_qp < r_eq - 1e-3  # the QP meets the avoidance velocity better ...
    assert diff > 1e-2  # ... with a clearly different joint velocity
    print(
        f"lambda={lam}: |q_qp - q_318| = {diff:.4f}, avoidance residual "
        f"QP {r_qp:.4f} vs Eq.3.18 {r_eq:.4f} (|x2| = {np.linalg.norm(x2):.3f})"
    )


def test_qp_hierarchy_meets_line_task_eq_318_does_not(boom: taskqp.Robot) -> None:
    """The 1-D task along the collision line fits the 2-D null space: QP exact, 3.18 not."""
    J1, x1, J2, _ = boom_case(boom)
    n_line = np.array([0.0, 0.0, 1.0])
    Jl, xl = n_line @ J2, np.array([0.15])
    res = QPSolver(8, 0.0, regularization=1e-14, **TIGHT).solve(
        [Objective("pose", J1, x1, priority=0), Objective("line", Jl[None, :], xl, priority=1)]
    )
    assert abs(float(Jl @ res.qdot) - 0.15) < 1e-8
    q_eq = eq318(J1, x1, Jl[None, :], xl, 0.0)
    assert abs(float(Jl @ q_eq) - 0.15) > 1e-3


# ---------------------------------------------------- constraints and limits
@pytest.mark.parametrize("backend", BACKENDS)
def test_joint_limit_box_is_respected_and_optimal(rng: np.random.Generator, backend: str) -> None:
    n, lam = 7, 0.01
    s = QPSolver(n, lam, backend)
    for _ in range(10):
        J, xdot = rng.standard_normal((6, n)), 3 * rng.standard_normal(6)
        lo, up = -rng.uniform(0.05, 0.5, n), rng.uniform(0.05, 0.5, n)
        lim = JointBounds("limits", lo, up)
        res = s.solve([Objective("pose", J, xdot), lim])
        assert res.status == "ok"
        assert np.all(res.qdot >= lo) and np.all(res.qdot <= up)  # exact: final clip
        ref = reference_qp(J.T @ J + lam**2 * np.eye(n), -J.T @ xdot, np.eye(n), lo, up)
        np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-5)


def test_joint_limits_apply_at_every_level(rng: np.random.Generator) -> None:
    """A joint-limit term binds level 0 even when given a low priority."""
    n = 7
    J, xdot = rng.standard_normal((6, n)), 5 * rng.standard_normal(6)
    res = QPSolver(n).solve([Objective("pose", J, xdot, priority=0), box(n, 0.1, priority=9)])
    assert res.status == "ok"
    assert res.info["levels"] == 1
    assert np.abs(res.qdot).max() <= 0.1
    assert np.abs(res.qdot).max() == pytest.approx(0.1)


def test_general_constraint_rows_and_infinite_bounds(rng: np.random.Generator) -> None:
    n, lam = 7, 0.01
    J, xdot = rng.standard_normal((6, n)), rng.standard_normal(6)
    C = rng.standard_normal((3, n))
    lo = np.array([-np.inf, 0.2, -0.1])
    up = np.array([0.05, np.inf, 0.1])
    res = QPSolver(n, lam).solve([Objective("pose", J, xdot), Constraint("c", C, lo, up)])
    assert res.status == "ok"
    c = C @ res.qdot
    assert np.all(c >= lo - 1e-7) and np.all(c <= up + 1e-7)
    ref = reference_qp(J.T @ J + lam**2 * np.eye(n), -J.T @ xdot, C, lo, up)
    np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-6)


def test_hard_equality_task(rng: np.random.Generator) -> None:
    """A hard task (equality rows) holds exactly; the objective uses what is left."""
    n = 7
    J, xdot = rng.standard_normal((6, n)), rng.standard_normal(6)
    post = rng.standard_normal(n)
    res = QPSolver(n, 0.01, **TIGHT).solve(
        [
            Constraint("pose", J, xdot, xdot.copy(), sense=Sense.EQUALITY),
            Objective("posture", np.eye(n), post, priority=1),
        ]
    )
    assert res.status == "ok"
    np.testing.assert_allclose(J @ res.qdot, xdot, rtol=0, atol=1e-8)


def test_objectives_marked_not_qp_are_ignored(rng: np.random.Generator) -> None:
    n = 7
    J, xdot = rng.standard_normal((6, n)), rng.standard_normal(6)
    other = Objective("ref only", rng.standard_normal((3, n)), 9 * np.ones(3), use=Use.REFERENCE)
    s = QPSolver(n, 0.01, **TIGHT)
    np.testing.assert_allclose(
        s.solve([Objective("pose", J, xdot), other]).qdot, dls(J, xdot, 0.01), atol=1e-8
    )


# --------------------------------------------------- persistence, warm start
@pytest.mark.parametrize("shortcut", [False, True])
def test_capacity_padding_varies_rows_without_rebuild(rng: np.random.Generator,
                                                       shortcut: bool) -> None:
    """0..10 active avoidance rows in a 10-row reservation: one QP object, no re-init
    (the back-end alone; with the shortcuts, which may answer every QP, the same answers)."""
    n, lam, cap = 7, 0.01, 10
    s = QPSolver(n, lam, eps_abs=1e-10, shortcut=shortcut)
    J, xdot = rng.standard_normal((6, n)), rng.standard_normal(6)
    lim = box(n, 1.0)
    counts = [3, 0, 10, 7, 1, 10, 0, 5, 2, 9]
    qps = None
    for k in counts:
        C = rng.standard_normal((k, n))
        lo = -0.05 * rng.uniform(size=k)  # q = 0 feasible, as for avoidance rows beyond rho_s
        avoid = Constraint("avoid", C, lo, np.full(k, np.inf), capacity=cap)
        res = s.solve([Objective("pose", J, xdot), lim, avoid])
        assert res.status == "ok"
        assert s.replans == 1
        if not shortcut:
            if qps is None:
                qps = s.qp_objects
                rebuilds = s.rebuilds
            assert s.rebuilds == rebuilds == 1
            assert s.qp_objects.keys() == qps.keys()
            assert all(s.qp_objects[key] is qps[key] for key in qps)
        ref = reference_qp(
            J.T @ J + lam**2 * np.eye(n),
            -J.T @ xdot,
            np.vstack([np.eye(n), C]),
            np.concatenate([-np.ones(n), lo]),
            np.concatenate([np.ones(n), np.full(k, np.inf)]),
        )
        np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-6)


def test_vacated_rows_lose_their_multipliers_at_the_next_back_end_solve() -> None:
    """clear_duals only notes the rows (a cycle a shortcut answers pays nothing); the next
    solve of that QP restarts from its last x and z with those rows' multipliers zeroed,
    rows vacated over several cycles all of them."""
    from taskqp.solvers.qp_backends import ProxsuiteBackend

    be = ProxsuiteBackend(1e-9, 100, 1e-5)
    n, key = 3, (0, 3, 3)
    H, g = np.eye(n), -np.ones(n)
    C, lo, up = np.eye(n), np.full(n, -1.0), np.full(n, 0.5)  # every row binds at 0.5
    x_first, _ = be.solve(key, H, g, C, lo, up, False, 0)
    assert x_first is not None and np.allclose(x_first, 0.5)
    qp = be.qps[key]
    z_last = np.array(qp.results.z)
    assert np.all(z_last > 0.1)
    be.clear_duals((key, (9, 9, 9)), [0])  # (a key with no QP object: nothing)
    be.clear_duals((key,), [2, 7])  # (row 7 is past the rows: ignored)
    assert np.array_equal(np.array(qp.results.z), z_last)  # nothing done yet

    class Spy:  # the QP object, its solve's warm start recorded
        def __init__(self, inner: Any) -> None:
            self.inner, self.seeds = inner, []

        def solve(self, *args: Any) -> None:
            self.seeds.append([np.array(a) for a in args if a is not None])
            self.inner.solve(*args)

        def __getattr__(self, name: str) -> Any:
            return getattr(self.inner, name)

    be.qps[key] = spy = Spy(qp)
    x, _ = be.solve(key, H, g, C, lo, up, False, 0)
    assert x is not None and np.allclose(x, 0.5)
    x0, z0 = spy.seeds[0]
    assert np.array_equal(z0, [0.0, z_last[1], 0.0])
    assert np.array_equal(x0, x_first)  # restarted from the last x
    be.solve(key, H, g, C, lo, up, False, 0)  # no row vacated since: the plain warm start
    assert spy.seeds[1] == []


def test_outgrowing_capacity_grows_once(rng: np.random.Generator) -> None:
    """The back-end's QP objects (the shortcuts off: they may answer every QP here)."""
    n = 7
    s = QPSolver(n, shortcut=False)
    J, xdot = rng.standard_normal((6, n)), rng.standard_normal(6)
    for k in [2, 12, 3, 12, 8]:
        avoid = Constraint(
            "avoid",
            rng.standard_normal((k, n)),
            -np.ones(k),
            np.ones(k),
                        capacity=4,
        )
        assert s.solve([Objective("pose", J, xdot), avoid]).status == "ok"
    assert s.rebuilds == 2  # 4 rows, then 12 rows (sticky)


def test_warm_start_across_cycles(rng: np.random.Generator) -> None:
    """A slowly moving problem: one QP object, warm solves no dearer than cold ones (the
    back-end's warm start: the shortcuts off)."""
    n, lam = 7, 0.01
    s = QPSolver(n, lam, shortcut=False)
    J0, x0 = rng.standard_normal((6, n)), rng.standard_normal(6)
    dJ, dx = rng.standard_normal((6, n)), rng.standard_normal(6)
    lim = box(n, 0.3)
    warm, cold = [], []
    for k in range(200):
        t = 0.005 * k
        terms = [Objective("pose", J0 + 0.2 * math.sin(t) * dJ, x0 + 0.5 * math.cos(t) * dx), lim]
        res = s.solve(terms)
        assert res.status == "ok"
        warm.append(res.info["iterations"])
        if k % 20 == 0:
            fresh = QPSolver(n, lam, shortcut=False).solve(terms)
            cold.append(fresh.info["iterations"])
            np.testing.assert_allclose(res.qdot, fresh.qdot, rtol=0, atol=1e-6)
    assert s.rebuilds == 1 and len(s.qp_objects) == 1
    assert np.median(warm[1:]) <= np.median(cold)
    # an unchanged problem is solved from the previous result at once
    assert s.solve(terms).info["iterations"] <= 1


def test_single_level_path_matches_an_exact_qp(rng: np.random.Generator) -> None:
    """The lean one-level path (weights, padded general rows, a box) against quadprog."""
    n, lam, v = 7, 0.05, 0.4
    s = QPSolver(n, lam, **TIGHT)
    for k in range(40):
        J, x = rng.standard_normal((6, n)), 3.0 * rng.standard_normal(6)
        target = rng.standard_normal(n)
        m = k % 4  # 0..3 active rows of a term reserving 3: padding comes and goes
        C = rng.standard_normal((m, n))
        lower = -0.1 * rng.random(m)
        terms: list[Term] = [
            Objective("pose", J, x),
            Objective("posture", np.eye(n), target, weight=1e-2),
            Constraint("rows", C, lower, np.full(m, np.inf), capacity=3),
            box(n, v),
        ]
        res = s.solve(terms)
        assert res.status == "ok" and s.plan is not None and s.plan.single
        H = J.T @ J + 1e-2 * np.eye(n) + lam**2 * np.eye(n)
        g = -(J.T @ x + 1e-2 * target)
        Cs = np.vstack([C, np.eye(n)])
        ref = reference_qp(
            H, g, Cs, np.concatenate([lower, -v * np.ones(n)]),
            np.concatenate([np.full(m, np.inf), v * np.ones(n)]),
        )
        np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-7)
    assert s.rebuilds == 1 and s.replans == 1


def test_two_level_rebuilds_stay_constant(rng: np.random.Generator) -> None:
    n = 8
    s = QPSolver(n, 0.01)
    for _ in range(30):
        terms = [
            Objective("pose", rng.standard_normal((6, n)), rng.standard_normal(6), priority=0),
            Objective("line", rng.standard_normal((1, n)), rng.standard_normal(1), priority=1),
            box(n, 0.5),
        ]
        assert s.solve(terms).status == "ok"
    assert s.rebuilds == 2 and s.replans == 1


def test_replanning_is_decided_by_the_structure_of_the_terms(rng: np.random.Generator) -> None:
    """Values refill the plan; class, priority, use, shape or form of C replan it."""
    n = 7
    s = QPSolver(n, 0.01, **TIGHT)
    J, x = rng.standard_normal((6, n)), rng.standard_normal(6)
    C = rng.standard_normal((1, n))
    hard = Constraint("hard", C, np.array([-0.1]), np.array([0.1]))
    ident = Constraint("box", None, -np.ones(n), np.ones(n))
    plans = []
    for terms in (
        [Objective("pose", J, x), hard],
        [Objective("pose", J + 0.1, 2 * x, weight=3.0), hard],  # values only
        [Objective("pose", J[:3], x[:3]), hard],  # another shape
        [Objective("pose", J[:3], x[:3], priority=1), hard],  # another priority
        [Objective("pose", J[:3], x[:3], priority=1), box(n, 0.1)],  # another class
        [Objective("pose", J[:3], x[:3], priority=1), ident],  # identity C, not joint limits
    ):
        s.solve(terms)
        plans.append(s.replans)
    assert plans == [1, 1, 2, 3, 4, 5]
    # a constraint handed to the closed-form law only is no longer honoured
    s.solve([Objective("pose", J, x), hard])
    ref = Constraint("hard", C, hard.lower, hard.upper, use=Use.REFERENCE)
    free = s.solve([Objective("pose", J, x), ref])
    assert s.replans == 7
    np.testing.assert_allclose(free.qdot, dls(J, x, 0.01), rtol=0, atol=1e-8)
    # a value the plan cannot take raises on any cycle, not only when a plan is built
    with pytest.raises(InputError, match="pose: weight"):
        s.solve([Objective("pose", J, x, weight=-1.0), hard])
    with pytest.raises(InputError, match="terms"):
        s.solve(t for t in [Objective("pose", J, x), hard])  # type: ignore[arg-type]
    with pytest.raises(InputError, match="hard: C"):
        s.solve([Objective("pose", J, x), Constraint("hard", C[:, :3], hard.lower, hard.upper)])


def test_slack_qps_are_kept_by_their_own_size(rng: np.random.Generator) -> None:
    """Two plans whose level 1 has the same (level, n_z, n_in) but another split between
    the rows above and its own: each gets a slack QP of its size (a shared one raised
    proxsuite's "wrong argument size")."""
    n = 7
    J, x = rng.standard_normal((4, n)), rng.standard_normal(4)
    c = rng.standard_normal((1, n))

    def stack(m0: int, m1: int, tag: str) -> list[Term]:
        C1 = np.vstack([c, c, rng.standard_normal((m1 - 2, n))])  # two rows contradict
        return [
            Objective("top", J, x),
            Constraint("a" + tag, rng.standard_normal((m0, n)), -np.ones(m0), np.ones(m0)),
            Constraint(
                "b" + tag,
                C1,
                np.r_[1.0, -np.inf, -np.ones(m1 - 2)],
                np.r_[np.inf, -1.0, np.ones(m1 - 2)],
                priority=1,
            ),
            Objective("low", np.eye(n), np.ones(n), priority=1),
        ]

    s = QPSolver(n)
    for terms in (stack(2, 3, ""), stack(1, 4, "2"), stack(2, 3, "")):
        res = s.solve(terms)
        assert res.status == "fallback:relaxed"
        assert np.all(np.isfinite(res.qdot))
    assert {k for k in s.qp_objects if k[0] == "slack"} == {("slack", 1, 6, 5), ("slack", 1, 7, 5)}


def test_plan_is_read_only(rng: np.random.Generator) -> None:
    s = QPSolver(7)
    assert s.plan is None
    s.solve([Objective("pose", rng.standard_normal((6, 7)), np.zeros(6))])
    assert s.plan is not None and s.plan.single
    with pytest.raises(AttributeError):
        s.plan = None  # type: ignore[misc]


# ------------------------------------------------------------- back-ends
def random_stack(rng: np.random.Generator, n: int) -> list[Constraint | Objective]:
    J1, x1 = rng.standard_normal((4, n)), rng.standard_normal(4)
    J2, x2 = rng.standard_normal((3, n)), rng.standard_normal(3)
    C = rng.standard_normal((2, n))
    return [
        Objective("primary", J1, x1, priority=0),
        Constraint("hard", C, np.array([-0.3, -np.inf]), np.array([0.3, 0.2]), priority=0),
        Objective("secondary", J2, x2, weight=2.0, priority=1),
        Objective("posture", np.eye(n), rng.standard_normal(n), weight=1e-2, priority=1),
        box(n, 0.6),
    ]


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "proxsuite"])
def test_backends_agree_on_well_posed_problems(rng: np.random.Generator, backend: str) -> None:
    n = 8
    native = QPSolver(n, 0.05, **TIGHT)
    other = QPSolver(n, 0.05, backend, eps_abs=1e-9)
    tol = 1e-4 if backend == "osqp" else 1e-6
    for _ in range(8):
        terms = random_stack(rng, n)
        a, b = native.solve(terms), other.solve(terms)
        assert a.status == b.status == "ok"
        np.testing.assert_allclose(b.qdot, a.qdot, rtol=0, atol=tol)


def _other_cpu(*args: Any, **kwargs: Any) -> QPSolver:
    """A solver whose level-0 answers carry the rounding of another CPU (FMA, BLAS kernel).

    Each level-0 x leaves the solver 1e-13 rad/s off (outward of active bounds as
    often as inward): far below every tolerance, and enough to flip an exact
    active-set back-end's feasibility verdict of the next level at a degenerate vertex.
    The nudge goes in at the solver's back-end seam ``_qp``, which every QP passes.
    """
    solver = QPSolver(*args, **kwargs)
    real_qp = solver._qp

    def qp(key, *args, **kwargs):  # type: ignore[no-untyped-def]
        x, it = real_qp(key, *args, **kwargs)
        if x is not None and key[0] == 0:
            x = x * (1.0 + 1e-14) + 1e-13
        return x, it

    solver._qp = qp
    return solver


@pytest.mark.parametrize("backend", ["proxsuite", "quadprog", "daqp"])
def test_lower_levels_do_not_hang_on_the_last_bits_of_the_level_above(
    rng: np.random.Generator, backend: str
) -> None:
    """Issue 12: quadprog read a solved level 1 as infeasible on another machine."""
    n = 8
    for _ in range(40):
        terms = random_stack(rng, n)
        exact = QPSolver(n, 0.05, **TIGHT).solve(terms)
        nudged = _other_cpu(n, 0.05, backend, eps_abs=1e-9).solve(terms)
        if exact.status != "ok":
            continue  # not a well-posed problem for the native solver either
        assert nudged.status == "ok", nudged.info.get("fallback")
        np.testing.assert_allclose(nudged.qdot, exact.qdot, rtol=0, atol=1e-6)


# ------------------------------------------------------------- fallbacks
@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_hard_level_is_relaxed_lexicographically(
    rng: np.random.Generator, backend: str
) -> None:
    """A hard 6-D equality that joint velocity limits cannot meet: least violation, finite."""
    n, v = 7, 0.2
    J, xdot = rng.standard_normal((6, n)), 5 * rng.standard_normal(6)
    terms = [
        box(n, v),
        Constraint("pose_hard", J, xdot, xdot.copy(), priority=0, sense=Sense.EQUALITY),
        Objective("posture", np.eye(n), rng.standard_normal(n), priority=1),
    ]
    s = QPSolver(n, 0.01, backend)
    # the lexicographic answer: least-squares violation inside the box
    ref = reference_qp(
        J.T @ J + 1e-9 * np.eye(n), -J.T @ xdot, np.eye(n), -v * np.ones(n), v * np.ones(n)
    )
    for _ in range(3):  # first cycle detects, later cycles go straight to the slack step
        res = s.solve(terms)
        assert res.status.startswith("fallback:") and "relaxed" in res.status
        assert "pose_hard" in str(res.info["fallback"])
        assert np.all(np.isfinite(res.qdot))
        assert np.abs(res.qdot).max() <= v
        np.testing.assert_allclose(res.qdot, ref, rtol=0, atol=1e-5)
    # feasible again: back to "ok", exact equality
    small = 0.01 * xdot
    terms[1] = Constraint("pose_hard", J, small, small.copy(), priority=0, sense=Sense.EQUALITY)
    for _ in range(2):
        res = s.solve(terms)
        assert res.status == "ok"
        np.testing.assert_allclose(J @ res.qdot, small, rtol=0, atol=1e-6)


def test_infeasible_lower_level_keeps_the_level_above(rng: np.random.Generator) -> None:
    n = 7
    J1, x1 = rng.standard_normal((4, n)), rng.standard_normal(4)
    c = rng.standard_normal((1, n))
    alone = QPSolver(n, 0.01, **TIGHT).solve([Objective("top", J1, x1)]).qdot
    res = QPSolver(n, 0.01).solve(
        [
            Objective("top", J1, x1, priority=0),
            Constraint(
                "impossible",
                np.vstack([c, c]),
                np.array([1.0, -np.inf]),
                np.array([np.inf, -1.0]),
                priority=1,
            ),
            Objective("low", np.eye(n), np.ones(n), priority=1),
        ]
    )
    assert res.status.startswith("fallback:")
    np.testing.assert_allclose(J1 @ res.qdot, J1 @ alone, rtol=0, atol=1e-6)
    assert np.all(np.isfinite(res.qdot))


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_crossed_bounds_and_nan_take_the_fallback(rng: np.random.Generator) -> None:
    n = 7
    J, xdot = rng.standard_normal((6, n)), rng.standard_normal(6)
    s = QPSolver(n)
    crossed = Constraint("crossed", rng.standard_normal((1, n)), np.array([1.0]), np.array([-1.0]))
    res = s.solve([Objective("pose", J, xdot), crossed, box(n, 0.5)])
    assert res.status.startswith("fallback:") and np.all(np.isfinite(res.qdot))
    assert np.abs(res.qdot).max() <= 0.5
    Jn = J.copy()
    Jn[2, 3] = np.nan
    res = s.solve([Objective("pose", Jn, xdot), box(n, 0.5)])
    assert res.status == "fallback:safe_stop" and "pose" in str(res.info["fallback"])
    np.testing.assert_array_equal(res.qdot, np.zeros(n))
    res = s.solve([Objective("pose", J, np.full(6, np.inf)), box(n, 0.5)])
    assert res.status == "fallback:safe_stop"
    # the safe stop respects a box that excludes zero (a joint beyond its limit moves back)
    lim = JointBounds("limits", 0.1 * np.ones(n), 0.3 * np.ones(n))
    res = s.solve([Objective("pose", Jn, xdot), lim])
    np.testing.assert_allclose(res.qdot, 0.1 * np.ones(n))
    # and the next good cycle is fine again
    assert s.solve([Objective("pose", J, xdot), box(n, 0.5)]).status == "ok"


def test_time_budget_skips_lower_levels(rng: np.random.Generator) -> None:
    n = 7
    J1, x1 = rng.standard_normal((3, n)), rng.standard_normal(3)
    terms = [
        Objective("a", J1, x1, priority=0),
        Objective("b", rng.standard_normal((2, n)), np.ones(2), priority=1),
        Objective("c", rng.standard_normal((2, n)), np.ones(2), priority=2),
    ]
    res = QPSolver(n, 0.01, time_budget_us=1e-3).solve(terms)
    assert res.status == "fallback:time_budget"
    assert res.info["levels_solved"] == 1
    np.testing.assert_allclose(res.qdot, dls(J1, x1, 0.01), atol=1e-6)


# ------------------------------------------------------ closed loop (robots)
def _run_against_limits(robot: taskqp.Robot, steps: int, dt: float) -> tuple[float, float]:
    q = robot.neutral()
    p, _ = robot.frame_pose(q, robot.ee_frame)
    far = p + np.array([3.0, -2.0, 2.5])  # out of reach: the arm stretches into its limits
    beyond = np.where(np.arange(robot.nq) % 2 == 0, robot.upper + 0.5, robot.lower - 0.5)
    tasks = [
        PoseTask(None, far, None, kv=20.0, priority=0),
        PostureTask(beyond, gain=20.0, priority=1),
        JointLimits(),
    ]
    ctrl = Controller(robot, tasks, solver="qp", damping=0.01, dt=dt)
    worst_pos, worst_vel = -np.inf, -np.inf
    at_limit = 0
    for k in range(steps):
        qdot = ctrl.step(q, k * dt)
        assert np.all(np.isfinite(qdot))
        worst_vel = max(worst_vel, float(np.max(np.abs(qdot) - robot.velocity_limit)))
        q = robot.integrate(q, qdot, dt)
        worst_pos = max(worst_pos, float(np.max(q - robot.upper)), float(np.max(robot.lower - q)))
        at_limit = max(at_limit, int(np.sum((q >= robot.upper - 1e-9) | (q <= robot.lower + 1e-9))))
    assert at_limit >= 2, "the run should actually push joints onto their limits"
    return worst_pos, worst_vel


@pytest.mark.slow
@pytest.mark.parametrize("name", ["drill_boom", "panda"])
def test_closed_loop_hard_joint_limits_never_exceeded(name: str) -> None:
    """Long runs pushing into the limits: position and velocity limits hold (to rounding)."""
    robot = taskqp.load_robot(name)
    if name == "drill_boom":
        assert robot.prismatic.any()
    worst_pos, worst_vel = _run_against_limits(robot, 3000, 0.01)
    assert worst_pos <= 1e-12
    assert worst_vel <= 1e-12


class PointRows(Task):
    """Hard obstacle rows for points fixed on the Panda's links (a stand-in for
    ObstacleAvoidance): n_i^T J_Oi qdot >= -xi (rho_i - rho_s) / (rho0 - rho_s)
    for the points with rho_i < rho0 (a varying number, padded to 10)."""

    def __init__(
        self,
        center: np.ndarray,
        radius: float,
        rho0: float = 0.4,
        rho_s: float = 0.05,
        xi: float = 0.5,
    ) -> None:
        super().__init__(name="obstacle")
        self.center, self.radius = center, radius
        self.rho0, self.rho_s, self.xi = rho0, rho_s, xi
        self.ids = np.repeat(np.arange(3, 8), 2)
        self.offsets = np.tile([[0.0, 0.0, 0.0], [0.0, 0.0, 0.08]], (5, 1))
        self.counts: set[int] = set()

    def points(self, robot: taskqp.Robot, q: np.ndarray | None) -> np.ndarray:
        oMi = robot.joint_placements(q)
        return np.array([oMi[int(j)].act(o) for j, o in zip(self.ids, self.offsets, strict=True)])

    def clearance(self, robot: taskqp.Robot, q: np.ndarray) -> float:
        d = np.linalg.norm(self.points(robot, q) - self.center, axis=1)
        return float(d.min() - self.radius)

    def terms(self, robot: taskqp.Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        pts = self.points(robot, None)
        d = pts - self.center
        dist = np.linalg.norm(d, axis=1)
        rho = dist - self.radius
        near = rho < self.rho0
        self.counts.add(int(near.sum()))
        n = d[near] / dist[near, None]
        C = np.einsum("ki,kij->kj", n, robot.point_jacobians(None, self.ids[near], pts[near]))
        lower = -self.xi * (rho[near] - self.rho_s) / (self.rho0 - self.rho_s)
        return [
            Constraint(
                "obstacle", C, lower, np.full(lower.shape, np.inf), capacity=10
            )
        ]


@pytest.mark.slow
def test_closed_loop_obstacle_rows_keep_clearance(panda: taskqp.Robot) -> None:
    """A sphere in the wrist's way: without the rows the arm goes through it; with them
    the clearance of every obstacle avoidance point stays above rho_s."""
    dt = 0.01
    q0 = panda.neutral()
    p0, quat0 = panda.frame_pose(q0, "panda_hand")
    rows = PointRows(p0 + np.array([0.0, 0.15, -0.1]), 0.08, rho0=0.25)

    def run(with_rows: bool) -> tuple[float, set[str], int]:
        pose = PoseTask("panda_hand", p0, quat0, kv=10.0, kw=10.0)
        tasks: list[Task] = [pose, PostureTask(q0.copy(), weight=1e-4), JointLimits()]
        if with_rows:
            tasks.append(rows)
        ctrl = Controller(panda, tasks, solver="qp", damping=0.01, dt=dt)
        q, worst, statuses = q0.copy(), np.inf, set()
        for k in range(600):
            t = k * dt
            w = 2 * math.pi * 0.5
            pose.set_target(p0 + 0.1 * np.array([0.0, math.sin(w * t), math.cos(w * t) - 1.0]))
            q = panda.integrate(q, ctrl.step(q, t), dt)
            statuses.add(ctrl.last_status)
            worst = min(worst, rows.clearance(panda, q))
        return worst, statuses, ctrl.solver.rebuilds

    free, _, _ = run(False)
    kept, statuses, rebuilds = run(True)
    assert free < 0.0  # the unconstrained task collides
    assert kept >= rows.rho_s
    assert statuses == {"ok"}
    assert len(rows.counts) >= 2  # the number of rows near the obstacle varies ...
    assert rebuilds == 1  # ... and the QP is never rebuilt


def test_tolerances_that_would_silently_break_the_solve_are_refused() -> None:
    """Issue 12 item 12: rank_tol > 1 lost strict priority, eps_abs = 1 passed q-dot = 0 as ok."""
    with pytest.raises(InputError, match="rank_tol"):
        QPSolver(4, rank_tol=2.0)
    with pytest.raises(InputError, match="eps_abs"):
        QPSolver(4, eps_abs=1.0)
    QPSolver(4, rank_tol=1e-6, eps_abs=1e-5)


class _FakeClock:
    """A clock (ns) that the back-end advances by ``per_qp`` at every QP it solves."""

    def __init__(self, per_qp: float) -> None:
        self.now, self.per_qp = 0, per_qp

    def __call__(self) -> int:
        return int(self.now)


def test_time_budget_bounds_the_wall_time_with_an_injected_clock(rng: np.random.Generator) -> None:
    """Each QP 'takes' 100 µs on an injected clock: a 250 µs budget never lets a solve run
    past it (+10%) once the levels have been timed, and skips only what does not fit."""
    n = 7
    terms: list[Term] = [Objective(f"l{k}", rng.standard_normal((1, n)), np.ones(1), priority=k)
                         for k in range(5)]
    s = QPSolver(n, 0.01, time_budget_us=250.0, shortcut=False)
    clock = _FakeClock(100_000.0)
    s._cascade.clock = clock
    real = s._qp

    def qp(*args: Any, **kwargs: Any) -> Any:
        clock.now += clock.per_qp
        return real(*args, **kwargs)

    s._qp = qp
    spent = []
    for _ in range(5):
        res = s.solve(terms)
        assert res.info is not None
        spent.append(float(res.info["solve_us"]))
        assert res.status == "fallback:time_budget"
        assert "predicted" in str(res.info["fallback"])
    # unseen levels are predicted at the dearest level timed (level 0): never past the budget
    assert max(spent) <= 250.0 * 1.1, spent
    assert res.info["levels_solved"] == 2  # 2 x 100 µs fit, a third would not
    # a larger budget lets more levels run; no budget runs them all
    s.time_budget_us = 520.0
    res = s.solve(terms)
    assert res.info is not None and res.info["levels_solved"] == 5 and res.status == "ok"
    s.time_budget_us = 450.0
    res = s.solve(terms)
    assert res.info is not None and res.info["levels_solved"] == 4
    assert float(res.info["solve_us"]) <= 450.0 * 1.1


@pytest.mark.parametrize("stack", ["one level", "two levels"])
def test_damping_changed_between_cycles_is_the_damping_of_the_next_ones(
        panda: taskqp.Robot, stack: str) -> None:
    """solver.damping assigned mid-run: the next cycles are those of a solver built with
    it (at the same q), on the one-level path and in the cascade; a bad value is refused
    and changes nothing."""
    q = panda.neutral()
    p, quat = panda.frame_pose(q, "panda_hand")

    def make(damping: float) -> Controller:
        low = 1 if stack == "two levels" else 0
        goal = p + np.array([0.2, -0.3, 0.1])
        return Controller(panda, [PoseTask("panda_hand", goal, quat, kv=5.0),
                                  PostureTask(q, weight=1e-3, priority=low), JointLimits()],
                          solver="qp", damping=damping, dt=0.01)

    changed, built = make(0.01), make(0.3)
    qa = q.copy()
    for _ in range(5):
        qa = panda.integrate(qa, changed.step(qa), 0.01)
    assert isinstance(changed.solver, QPSolver)
    with pytest.raises(InputError, match="damping"):
        changed.solver.damping = -1.0
    assert changed.solver.damping == 0.01
    before = changed.step(qa)
    changed.solver.damping = 0.3
    assert changed.solver.settings()["damping"] == 0.3
    for _ in range(20):
        da, db = changed.step(qa), built.step(qa)
        np.testing.assert_allclose(da, db, rtol=0.0, atol=1e-6)
        qa = panda.integrate(qa, da, 0.01)
    assert not np.allclose(before, da, atol=1e-3)  # (it did change the answer)
