"""The reference solver's cycle with a goal, one group of secondary blocks and fed joint bounds.

The bench's planar chains (a pose goal, a posture one level below, joint limits): after
_Layout.fill's first test (the goal producers wrote into their slots' offers) only the
terms that are not goal objectives are checked and gathered (:attr:`_Layout.rest`), the
joint bounds are written by their producer into the solver's arena (:attr:`_Layout.
bounds_offer`) and the compiled kernel reads all but the secondary blocks from there
(:meth:`Kernels.block`; :meth:`Kernels.summed` with the blocks' sum made by numpy).
Checked here: these kernels against the eleven-argument kernel they stand for (bit for
bit: the same loop), the closed loop against the numpy
path (1e-9) and, on the numpy path, bit for bit against the same stack with every feed
removed; that the goal slots are not asked; that the redundancy warning is not consulted
without an avoidance objective.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import copied_term, reference_path, require_kernels

from taskqp.controller import Controller
from taskqp.eval import bench
from taskqp.solvers.objective_slot import ObjectiveSlot
from taskqp.solvers.redundancy import RedundancyWatch
from taskqp.solvers.reference import ReferenceSolver
from taskqp.solvers.reference_kernels import HEAD, NUMPY, arena_size
from taskqp.terms import JointBounds


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _planar(n: int, compiled: bool) -> tuple[Controller, Any, np.ndarray]:
    robot, tasks, q0, move = bench._planar_setup(n, 0.01)
    ctrl = Controller(robot, tasks, solver="reference", damping=0.01, dt=0.01)
    reference_path(ctrl, compiled)
    return ctrl, move, q0


class _Counting:
    """The solver's kernels, counting the calls of one of them."""

    def __init__(self, kernels: Any, name: str) -> None:
        self._kernels, self._name, self.calls = kernels, name, 0

    def __getattr__(self, name: str) -> Any:
        got = getattr(self._kernels, name)
        if name != self._name:
            return got

        def counted(*args: Any) -> Any:
            self.calls += 1
            return got(*args)

        return counted


def test_block_and_summed_kernels_are_the_eleven_argument_kernel_on_the_arena() -> None:
    require_kernels()
    solver = ReferenceSolver(3, 0.01)
    kern = solver._kernels
    if kern is None:
        pytest.skip("the compiled kernels are off")
    rng = np.random.default_rng(7)
    codes = set()
    for case in range(300):
        n = int(rng.integers(1, 9))
        m = int(rng.integers(0, 8))
        b = int(rng.integers(1, 5))
        R = b * int(rng.integers(0, 4))
        lam = float(rng.choice([0.01, 0.3, 1e-9, 0.0]))
        rows = m + n
        W = np.zeros(arena_size(n, rows))
        flags = int(rng.choice([0, 1, 3]))
        W[0], W[1], W[2], W[3] = lam, m, flags, b
        Bt = W[HEAD + 3 * n :].reshape(n + 1, rows)
        Bt[:, :m] = rng.normal(size=(n + 1, m))
        Bt[:n, m:] = lam * np.eye(n)  # (the kernel reads the goal columns only)
        lower, upper, inv = W[HEAD : HEAD + n], W[HEAD + n : HEAD + 2 * n], \
            W[HEAD + 2 * n : HEAD + 3 * n]
        lower[:] = -rng.uniform(0.0, 2.0, n)
        upper[:] = rng.uniform(0.0, 2.0, n)
        inv[:] = rng.uniform(0.0, 3.0, n)
        S = rng.normal(size=(R, n))
        sx = rng.normal(size=R)
        if case % 17 == 3 and R:
            S[0, 0] = np.nan
        if case % 19 == 5 and m:
            Bt[n, 0] = np.inf
        none = np.zeros(0)
        want = np.full(n, -7.0)
        got = np.full(n, -7.0)
        bounds = (lower if flags else none, upper if flags else none,
                  inv if flags & 2 else none)
        a = kern.eq318(Bt.copy(), m, lam, S, sx, b, none, *bounds, want)
        c = kern.block(W, S, sx, got)
        assert c[0] == a[0] and _bits(np.array(c[1])) == _bits(np.array(a[1]))
        if a[0] != NUMPY:
            np.testing.assert_array_equal(_bits(got), _bits(want))
        codes.add(a[0])
        z0 = rng.normal(size=n)  # the secondary sum given (Kernels.summed)
        if case % 23 == 7:
            z0[-1] = np.nan
        a = kern.eq318(Bt.copy(), m, lam, np.zeros((0, n)), none, 1, z0, *bounds, want)
        c = kern.summed(W, z0, got)
        assert c[0] == a[0] and _bits(np.array(c[1])) == _bits(np.array(a[1]))
        if a[0] != NUMPY:
            np.testing.assert_array_equal(_bits(got), _bits(want))
    assert len(codes) >= 3  # done, saturated and given back to numpy at least


@pytest.mark.parametrize(("n", "kernel"), [(3, "block"), (12, "block"), (24, "summed")])
def test_planar_chain_compiled_against_the_numpy_path(n: int, kernel: str) -> None:
    """A posture of n ≤ MAX_BLOCK rows: its block solved in the kernel; beyond, its J̃ ẋ
    summed by numpy first (the kept diagonal J̃ of the identity)."""
    require_kernels()
    fast, move, q0 = _planar(n, compiled=True)
    slow, move_slow, _ = _planar(n, compiled=False)
    solver = fast.solver
    assert isinstance(solver, ReferenceSolver)
    spy = solver._kernels = _Counting(solver._kernels, kernel)
    qa, qb = q0.copy(), q0.copy()
    worst = 0.0
    for k in range(300):
        t = k * 0.01
        move(k, t)
        move_slow(k, t)
        a, b = fast.step(qa, t), slow.step(qb, t)
        assert fast.last_status == slow.last_status
        assert fast.last_result is not None and slow.last_result is not None
        assert fast.last_result.info == pytest.approx(slow.last_result.info, rel=1e-9)
        worst = max(worst, float(np.max(np.abs(a - b))))
        qa, qb = fast.robot.integrate(qa, a, 0.01), slow.robot.integrate(qb, b, 0.01)
    assert worst <= 1e-9
    assert spy.calls >= 298  # the arena's kernel from the layout's first cycles on
    lay = solver._layout
    assert lay is not None and lay.bounds_offer is not None
    bounds = fast.last_terms[-1]
    assert isinstance(bounds, JointBounds) and bounds.feed is not None
    assert bounds.feed.written is lay.bounds_offer  # written into the arena by the limits
    assert float(np.max(np.abs(qa - q0))) > 1e-2  # the loop moved


@pytest.mark.parametrize("compiled", [False, True])
def test_fed_planar_chain_asks_no_goal_slot_and_gives_the_copied_answer(compiled: bool) -> None:
    """After the first test only the lower level and the bounds are looked at: the goal
    slot's fill and accept replaced by failing ones; the answer bit for bit that of the
    same terms copied (numpy path) or to rounding (compiled: another kernel's call)."""
    if compiled:
        require_kernels()
    fed, move, q0 = _planar(3, compiled)
    plain = ReferenceSolver(fed.robot.nv, 0.01)
    if not compiled:
        plain._kernels = None
    q = q0.copy()
    for k in range(40):
        t = k * 0.01
        move(k, t)
        copies = [copied_term(term) for term in fed.terms(q, t)]
        want = plain.solve(copies)
        saved = ObjectiveSlot.fill, ObjectiveSlot.accept
        if k >= 3:
            def refuse(*_: Any) -> Any:
                raise AssertionError("a goal slot was asked although its producer wrote")

            ObjectiveSlot.fill = refuse  # type: ignore[method-assign,assignment]
            ObjectiveSlot.accept = refuse  # type: ignore[method-assign,assignment]
        try:
            got = fed.step(q, t)
        finally:
            ObjectiveSlot.fill, ObjectiveSlot.accept = saved  # type: ignore[method-assign]
        if compiled:
            np.testing.assert_allclose(got, want.qdot, rtol=1e-12, atol=1e-15)
        else:
            np.testing.assert_array_equal(_bits(got), _bits(want.qdot))
        assert fed.last_status == want.status
        q = fed.robot.integrate(q, got, 0.01)
    assert float(np.max(np.abs(q - q0))) > 1e-3


@pytest.mark.parametrize("compiled", [False, True])
def test_no_redundancy_check_without_an_avoidance_objective(
        compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The planar chain's goal has as many rows as joints (m = n): the watch could only
    warn for an avoidance objective, and there is none, so it is not asked."""
    if compiled:
        require_kernels()
    ctrl, move, q0 = _planar(3, compiled)

    def refuse(*_: Any) -> bool:
        raise AssertionError("the redundancy watch was asked")

    monkeypatch.setattr(RedundancyWatch, "check", refuse)
    q = q0.copy()
    for k in range(5):
        move(k, k * 0.01)
        q = ctrl.robot.integrate(q, ctrl.step(q, k * 0.01), 0.01)
    solver = ctrl.solver
    assert isinstance(solver, ReferenceSolver) and solver._layout is not None
    assert solver._layout.m >= ctrl.robot.nv and not solver._layout.avoid
