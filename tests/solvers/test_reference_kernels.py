"""The compiled short path of the reference solver (taskqp.solvers.reference_kernels) against
its numpy twin (the numpy short path, ReferenceSolver._solve_fast with no kernels): random
stacks (goal sizes, avoidance blocks, lower levels, bounds with and without velocity limits,
ill-conditioned and non-finite inputs), the cases the kernel leaves to numpy (bit-equal
then: the numpy path decides), numpy's clip rules, and the Panda bench loops closed over a
few hundred cycles on both paths."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import require_kernels

from taskqp.solvers import reference_kernels as rk
from taskqp.solvers.reference import ReferenceSolver
from taskqp.terms import JointBounds, Objective, Role, SolveResult, Term, Use

require_kernels()  # (the module: without the kernels there is nothing to compare)

EPS = float(np.finfo(float).eps)


@pytest.fixture(scope="module")
def kern() -> rk.Kernels:
    made = rk.kernels()
    if made is None:
        pytest.skip("the compiled kernels are switched off (TASKQP_NUMBA=0)")
    return made


def _pair(n: int, lam: float) -> tuple[ReferenceSolver, ReferenceSolver]:
    """(compiled, numpy) solvers of the same settings."""
    compiled, plain = ReferenceSolver(n, lam), ReferenceSolver(n, lam)
    assert compiled._kernels is not None
    plain._kernels = None
    return compiled, plain


def _constant(J: np.ndarray) -> np.ndarray:
    J = np.array(J, dtype=float)
    J.flags.writeable = False
    return J


def _kappa(solver: ReferenceSolver) -> float:
    """tr G/λ² of the solver's last goal rows: the bound of cond G that the numpy path tests
    (laws.well_conditioned); q̇'s rounding in either path is a few κ·eps relative."""
    lay = solver._layout
    assert lay is not None
    J = solver._buf[: lay.m, : solver.nv]
    lam2 = solver.damping ** 2
    if not np.isfinite(J).all():
        return 1.0
    return float(np.vdot(J, J) + solver.nv * lam2) / lam2


def _agree(a: SolveResult, b: SolveResult, solver: ReferenceSolver) -> None:
    """The same status and info keys; q̇ and the scale within 4 κ·eps (+1e-12) relative."""
    assert a.status == b.status
    assert a.info is not None and b.info is not None
    assert a.info.keys() == b.info.keys()
    rtol = 1e-12 + 4 * _kappa(solver) * EPS
    for key, value in a.info.items():
        if isinstance(value, float):
            assert value == pytest.approx(b.info[key], rel=rtol, abs=0.0)
        else:
            assert value == b.info[key]
    scale = float(np.nanmax(np.abs(b.qdot), initial=0.0))
    np.testing.assert_allclose(a.qdot, b.qdot, rtol=0.0, atol=1e-12 + rtol * scale)


def _stack(rng: np.random.Generator, n: int, case: int) -> list[Term]:
    """One cycle's terms of structure ``case`` (kept by the caller over a few cycles)."""
    m = int(rng.integers(1, n + 3))
    terms: list[Term] = [Objective("goal", rng.normal(size=(m, n)),
                                   rng.normal(size=m) * rng.choice([0.1, 1.0, 20.0]),
                                   float(rng.choice([1.0, 0.3])), 0)]
    if case % 2:  # a posture in the goal, of a small weight
        terms.append(Objective("posture", _constant(np.eye(n)), rng.normal(size=n), 1e-4, 0))
    k = case // 2 % 3  # 0, 1 or 2 avoidance points
    if k:
        terms.append(Objective("avoid", rng.normal(size=(3 * k, n)), rng.normal(size=3 * k),
                               1.0, 0, Role.AVOIDANCE, 3, Use.REFERENCE))
    if case // 6 % 2:  # a constant posture one level down (alone, or beside the blocks)
        terms.append(Objective("low", _constant(np.eye(n)), rng.normal(size=n), 1.0, 1))
    bounds = case // 12 % 4  # none, with velocity, without, with a zero velocity limit
    if bounds:
        lo, hi = -rng.uniform(0.05, 2.0, n), rng.uniform(0.05, 2.0, n)
        lo[0] = 0.1  # a joint pushed back inside its range
        v = None if bounds == 2 else rng.uniform(0.2, 3.0, n)
        if v is not None and bounds == 3:
            v[1] = 0.0
        terms.append(JointBounds("limits", lo, hi, v, 0))
    return terms


@pytest.mark.parametrize("n", [3, 7, 12])
@pytest.mark.parametrize("lam", [0.01, 0.1])
def test_the_kernel_gives_the_numpy_answer_on_random_stacks(n: int, lam: float) -> None:
    rng = np.random.default_rng(n * 100 + int(lam * 1000))
    statuses: set[str] = set()
    for case in range(48):
        compiled, plain = _pair(n, lam)
        for _ in range(3):  # a new layout, then cycles through it
            terms = _stack(rng, n, case)
            a, b = compiled.solve(terms), plain.solve(terms)
            _agree(a, b, plain)
            statuses.add(a.status)
            m = plain._layout.m if plain._layout is not None else 0
            # the goal rows the kernel wrote (ObjectiveSlot.accept): fill's, bit for bit
            np.testing.assert_array_equal(compiled._buf[:m], plain._buf[:m])
    assert {"ok", "ok:saturated"} <= statuses


def _counted(solver: ReferenceSolver) -> list[int]:
    """Count the codes the solver's kernels return (wrappers around them)."""
    codes: list[int] = []
    kernels = solver._kernels
    assert kernels is not None

    def wrap(inner: Any) -> Any:
        def counted(*args: Any) -> tuple[int, float]:
            code, scale = inner(*args)
            codes.append(code)
            return code, scale
        return counted

    class Wrapped:
        eq318 = wrap(kernels.eq318)
        filled = tuple(wrap(k) for k in kernels.filled)

    solver._kernels = Wrapped()  # type: ignore[assignment]
    return codes


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("bad", ["tiny_damping", "nan_goal_x", "nan_goal_J", "inf_goal_J",
                                 "nan_avoid", "inf_avoid", "big_avoid", "negative_weight"])
def test_what_the_kernel_leaves_to_numpy_is_numpys_answer(bad: str) -> None:
    """Σ‖S‖² or tr G beyond MAX_CONDITION λ² (NaN, inf, a tiny λ) and a negative weight (NaN
    rows): the kernel answers NUMPY and the numpy path gives the answer, so it is numpy's
    bit for bit (the same statuses: the safe stop for non-finite rows, the m × m form
    for a tiny λ); a NaN ẋ_G with finite rows is the kernel's, the safe stop too."""
    rng = np.random.default_rng(abs(hash(bad)) % 1000)
    n = 7
    compiled, plain = _pair(n, 1e-7 if bad == "tiny_damping" else 0.05)
    codes = _counted(compiled)
    for cycle in range(4):
        goal = Objective("goal", rng.normal(size=(4, n)), rng.normal(size=4), 1.0, 0)
        avoid = Objective("avoid", rng.normal(size=(6, n)), rng.normal(size=6), 1.0, 0,
                          Role.AVOIDANCE, 3, Use.REFERENCE)
        if cycle >= 2:
            if bad == "nan_goal_x":
                goal.xdot[1] = np.nan
            elif bad == "nan_goal_J":
                goal.J[2, 3] = np.nan
            elif bad == "inf_goal_J":
                goal.J[0, 0] = np.inf
            elif bad == "nan_avoid":
                avoid.J[4, 1] = np.nan
            elif bad == "inf_avoid":
                avoid.xdot[0] = np.inf
                avoid.J[0, 0] = np.inf
            elif bad == "big_avoid":
                avoid.J[...] *= 1e5  # Σ‖S‖² > 1e8 λ²: numpy's np.linalg.solve path
            elif bad == "negative_weight":
                goal = Objective("goal", goal.J, goal.xdot, -1.0, 0)
        terms: list[Term] = [goal, avoid,
                             JointBounds("limits", -np.ones(n), np.ones(n), np.full(n, 2.0))]
        before = len(codes)
        a, b = compiled.solve(terms), plain.solve(terms)
        assert len(codes) == before + 1  # (a new layout's first cycle too)
        if cycle < 2 and bad != "tiny_damping":
            _agree(a, b, plain)
            continue
        assert codes[-1] == (rk.LAW if bad == "nan_goal_x" else rk.NUMPY)
        assert a.status == b.status and a.info == b.info
        if bad in ("tiny_damping", "big_avoid"):
            assert not a.status.startswith("fallback")
        else:
            assert a.status == "fallback:safe_stop(non-finite law output)"
        if bad != "nan_goal_x":
            np.testing.assert_array_equal(a.qdot, b.qdot)
        else:
            np.testing.assert_array_equal(a.qdot, np.zeros(n))
    assert codes  # the kernel was asked every short-path cycle


def test_zero_damping_never_reaches_the_kernel() -> None:
    """λ = 0 is refused by the short path (and so by the kernel): the general law."""
    rng = np.random.default_rng(2)
    compiled, plain = _pair(7, 0.0)
    codes = _counted(compiled)
    for _ in range(3):
        terms: list[Term] = [Objective("goal", rng.normal(size=(4, 7)), rng.normal(size=4)),
                             JointBounds("limits", -np.ones(7), np.ones(7), np.full(7, 2.0))]
        a, b = compiled.solve(terms), plain.solve(terms)
        assert a.status == b.status and a.info == b.info
        np.testing.assert_array_equal(a.qdot, b.qdot)
    assert codes == []


@pytest.mark.parametrize("lower", [np.full(7, -1.0, np.float32), np.full(7, -1, np.int64)])
def test_arrays_the_kernel_does_not_take_go_to_numpy(lower: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    compiled, plain = _pair(7, 0.05)
    for _ in range(3):
        terms: list[Term] = [Objective("goal", rng.normal(size=(4, 7)), rng.normal(size=4)),
                             JointBounds("limits", lower, -lower, np.full(7, 0.5), 0)]
        a, b = compiled.solve(terms), plain.solve(terms)
        assert a.status == b.status and a.info == b.info
        np.testing.assert_array_equal(a.qdot, b.qdot)


def test_a_kernel_that_refuses_its_arrays_leaves_the_goal_rows_to_numpy() -> None:
    """Bounds the kernel does not take (float32) in the cycle a new constant J arrives: the
    rows are written by numpy's fill (the new J with them), the answer numpy's bit for bit;
    later cycles the kernel's."""
    rng = np.random.default_rng(4)
    n = 7
    compiled, plain = _pair(n, 0.05)
    first, second = _constant(np.eye(n)), _constant(np.diag(rng.uniform(0.5, 2.0, n)))
    for cycle in range(6):
        lower = np.full(n, -1.0, np.float32 if cycle == 2 else np.float64)
        terms: list[Term] = [Objective("goal", rng.normal(size=(4, n)), rng.normal(size=4)),
                             Objective("posture", first if cycle < 2 else second,
                                       rng.normal(size=n), 0.2, 0),
                             JointBounds("limits", lower, -lower, np.full(n, 0.5), 0)]
        a, b = compiled.solve(terms), plain.solve(terms)
        m = 4 + n
        np.testing.assert_array_equal(compiled._buf[:m], plain._buf[:m])
        if cycle == 2:
            assert a.status == b.status and a.info == b.info
            np.testing.assert_array_equal(a.qdot, b.qdot)
        else:
            _agree(a, b, plain)


def test_the_kernel_clips_as_numpy_signed_zeros_ties_and_nan_included(kern: rk.Kernels) -> None:
    """The kernel's clip is numpy's min(max(q̇, lower), upper): a NaN bound gives NaN, ties
    keep the bound's value, a signed zero the one numpy keeps."""
    rng = np.random.default_rng(5)
    n, m, lam = 7, 9, 0.05
    for trial in range(40):
        Bt = np.zeros((n + 1, m + n))
        Bt[:n, :m] = rng.normal(size=(n, m))
        Bt[n, :m] = 0.0 if trial % 4 == 0 else rng.normal(size=m)  # q̇ = 0 exactly, or not
        none, rows = np.zeros(0), np.zeros((0, n))
        q = np.empty(n)
        code, _ = kern.eq318(Bt, m, lam, rows, none, 1, none, none, none, none, q)
        assert code == rk.DONE
        lo = rng.choice([-np.inf, -1.0, -0.0, 0.0, 0.5, np.nan], size=n)
        hi = rng.choice([np.inf, 1.0, 0.0, -0.0, 0.5, np.nan], size=n)
        lo[:2], hi[2:4] = q[:2], q[2:4]  # ties with the bounds
        got = np.empty(n)
        code, scale = kern.eq318(Bt, m, lam, rows, none, 1, none, lo, hi, np.zeros(n), got)
        assert code == rk.DONE and scale == 1.0
        want = np.minimum(np.maximum(q, lo), hi)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(np.signbit(got), np.signbit(want))


def _pinv(A: np.ndarray, lam: float) -> np.ndarray:
    """J̃ = Aᵀ (A Aᵀ + λ² I)⁻¹ (Eq. 3.6), explicitly."""
    return np.asarray(A.T @ np.linalg.inv(A @ A.T + lam**2 * np.eye(A.shape[0])))


def test_the_kernels_law_is_eq_318_by_hand(kern: rk.Kernels) -> None:
    """q̇ = J̃_G ẋ_G + (I − J̃_G J_G) Σ_k J̃_k ẋ_k (Eq. 3.18, J̃ of Eq. 3.6) with explicit
    pseudo-inverses, blocks of 1 to MAX_BLOCK rows and a z0 added."""
    rng = np.random.default_rng(6)
    n = 7
    for b in (1, 3, 5, rk.MAX_BLOCK):
        for _ in range(5):
            lam = float(rng.uniform(0.02, 0.3))
            m = int(rng.integers(1, 9))
            J, x = rng.normal(size=(m, n)), rng.normal(size=m)
            k = int(rng.integers(0, 3))
            S, sx = rng.normal(size=(k * b, n)), rng.normal(size=k * b)
            z0 = rng.normal(size=n)
            Bt = np.zeros((n + 1, m + n))
            Bt[:n, :m], Bt[n, :m] = J.T, x

            z = z0 + sum((_pinv(S[i:i + b], lam) @ sx[i:i + b] for i in range(0, k * b, b)),
                         np.zeros(n))
            Jp = _pinv(J, lam)
            want = Jp @ x + (np.eye(n) - Jp @ J) @ z
            q = np.empty(n)
            none = np.zeros(0)
            code, scale = kern.eq318(Bt, m, lam, S, sx, b, z0, none, none, none, q)
            assert code == rk.DONE and scale == 1.0
            np.testing.assert_allclose(q, want, rtol=1e-9, atol=1e-9)


def test_the_cholesky_solve_matches_numpy_and_refuses_what_is_not_spd() -> None:
    rng = np.random.default_rng(8)
    for k in (1, 2, 5, 9):
        A0 = rng.normal(size=(k, k))
        A = A0 @ A0.T + 0.1 * np.eye(k)
        y = rng.normal(size=k)
        want = np.linalg.solve(A, y)
        work, got = A.copy(), y.copy()
        assert rk._cholesky_solve(work, got, k)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        bad = A.copy()
        bad[k - 1, k - 1] = -1.0 - float(np.abs(A).sum())
        assert not rk._cholesky_solve(bad, y.copy(), k)
        bad = A.copy()
        bad[0, 0] = np.nan
        assert not rk._cholesky_solve(bad, y.copy(), k)


def _bench(kind: str, compiled: bool, cycles: int) -> np.ndarray:
    """q̇ of the Panda bench loop (bench_qp's targets, pose + posture + joint limits, and an
    avoidance task for 'refavoid') in reference mode, on the compiled or the numpy path."""
    from taskqp.controller import Controller
    from taskqp.eval import bench_qp
    from taskqp.limits import JointLimits
    from taskqp.model.loading import load_robot
    from taskqp.tasks import PoseTask, PostureTask

    robot = load_robot("panda")
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
    tasks: list[Any] = [pose, PostureTask(q.copy(), gain=1.0, weight=bench_qp.POSTURE_WEIGHT),
                        JointLimits()]
    if kind == "refavoid":
        from taskqp.geometry.obstacles import Sphere
        from taskqp.tasks.avoidance import ObstacleAvoidance

        center = p0 + np.array([0.0, 0.25, -0.1])
        tasks.append(ObstacleAvoidance([Sphere(center, 0.08)], 0.6, 1e-4, hard=True,
                                       rho_s=0.05, xi=0.5, capacity=16))
    ctrl = Controller(robot, tasks, solver="reference", damping=0.01, dt=0.01)
    solver = ctrl.solver
    assert isinstance(solver, ReferenceSolver)
    if not compiled:
        solver._kernels = None
    assert (solver._kernels is not None) == compiled
    out = []
    for k in range(cycles):
        t = k * 0.01
        pose.set_target(bench_qp.target(p0, t))
        qdot = ctrl.step(q, t)
        out.append(qdot.copy())
        q = robot.integrate(q, qdot, 0.01)
    return np.array(out)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("kind", ["ref", "refavoid"])
def test_the_bench_loops_agree_on_both_paths(kind: str) -> None:
    a, b = _bench(kind, True, 300), _bench(kind, False, 300)
    np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-9)
    assert np.abs(b).max() > 0.05  # the loop moves


def test_read_only_lower_level_rows_reach_the_kernel_and_follow_their_buffer() -> None:
    """A lower level's read-only J (a posture's identity, or a read-only view of rows
    its task rewrites) is passed as a writable copy: kept while it is a constant array,
    copied again each cycle when it is a view whose buffer may change."""
    n = 5
    rng = np.random.default_rng(3)
    compiled, plain = _pair(n, 0.05)
    codes = _counted(compiled)
    store = rng.normal(size=(3, n))
    view = store[:, :]
    view.flags.writeable = False
    for cycle in range(6):
        goal = Objective("goal", rng.normal(size=(2, n)), rng.normal(size=2), 1.0, 0)
        lower_J = _constant(np.eye(n)) if cycle < 3 else view
        if cycle >= 3:
            store[...] = rng.normal(size=(3, n))  # the view's buffer rewritten in place
        lower = Objective("lower", lower_J, rng.normal(size=lower_J.shape[0]), 1.0, 1)
        terms: list[Term] = [goal, lower]
        before = len(codes)
        a, b = compiled.solve(terms), plain.solve(terms)
        assert len(codes) == before + 1  # the kernel answered
        assert a.status == b.status
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=1e-11, atol=1e-13)
