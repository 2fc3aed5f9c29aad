"""Shared fixtures: robots are loaded once per session (pinocchio parsing is slow-ish)."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
from typing import Any

import numpy as np
import pytest
from hypothesis import settings

import taskqp
from taskqp.stack import StackItem
from taskqp.terms import JointBounds, Objective, Term, Use

# Property-based tests draw the same examples on every run: CI results are
# reproducible, and a failure found once is found again.
settings.register_profile("taskqp", derandomize=True, deadline=None)
settings.load_profile("taskqp")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Headless-browser tests are slow tests too (``pytest -m "not slow"`` skips both)."""
    for item in items:
        if item.get_closest_marker("browser") is not None:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="module")
def link() -> taskqp.Robot:
    """planar:1 at q = 0: the frame of joint_1 is the world frame (the geometry tests)."""
    robot = taskqp.load_robot("planar:1")
    robot.update(np.zeros(1))
    return robot


@pytest.fixture(scope="session")
def panda() -> taskqp.Robot:
    return taskqp.load_robot("panda")


@pytest.fixture(scope="session")
def ur5() -> taskqp.Robot:
    return taskqp.load_robot("ur5")


@pytest.fixture(scope="session")
def boom() -> taskqp.Robot:
    return taskqp.load_robot("drill_boom")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


def require_kernels() -> None:
    """Skip the calling test (or module, at module level) unless taskqp's compiled kernels
    are on: numba installed and not switched off by ``TASKQP_NUMBA=0``."""
    pytest.importorskip("numba")
    from taskqp.compiled import numba_module

    if numba_module() is None:
        pytest.skip("the compiled kernels are switched off (TASKQP_NUMBA=0)",
                    allow_module_level=True)


def copied_term(term: Term) -> Term:
    """``term`` with its own arrays and no feed (its arrays may be views of a solver's
    rows, valid until the next cycle): a solver given it copies every value."""
    if isinstance(term, Objective):
        return dataclasses.replace(term, J=np.array(term.J), xdot=np.array(term.xdot),
                                   feed=None)
    if isinstance(term, JointBounds):
        return dataclasses.replace(term, lower=np.array(term.lower),
                                   upper=np.array(term.upper), feed=None)
    return term


class Unfed(StackItem):
    """The same item, its terms without their feed: the solver copies every value. With
    ``arrays`` the terms' arrays are copied too (:func:`copied_term`; they may be views of
    another controller's rows), else only the feed is dropped."""

    def __init__(self, item: StackItem, *, arrays: bool = False) -> None:
        super().__init__(priority=item.priority, name=item.name)
        self.item = item
        self.arrays = arrays

    def bind(self, robot: taskqp.Robot) -> None:
        self.item.bind(robot)

    def serve(self, use: Any) -> None:
        self.item.serve(use)

    def terms(self, robot: taskqp.Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        out = self.item.terms(robot, q, t, dt)
        if self.arrays:
            return [copied_term(term) for term in out]
        return [dataclasses.replace(term, feed=None) for term in out]

    def errors(self) -> dict[str, float]:
        return self.item.errors()


def reference_path(ctrl: taskqp.Controller, compiled: bool) -> None:
    """Put a reference-mode controller's solver on one path: its compiled kernels
    (the test skips when they are off: no numba, or ``TASKQP_NUMBA=0``) or numpy."""
    from taskqp.solvers.reference import ReferenceSolver

    solver = ctrl.solver
    assert isinstance(solver, ReferenceSolver)
    if not compiled:
        solver._kernels = None
    elif solver._kernels is None:
        pytest.skip("the compiled kernels are off (no numba, or TASKQP_NUMBA=0)")


def random_configuration(robot: taskqp.Robot, rng: np.random.Generator) -> np.ndarray:
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    return lo + (hi - lo) * rng.uniform(0.05, 0.95, robot.nq)


@pytest.fixture
def kernel_searches(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The compiled kernels searched again for arguments that no signature of theirs names
    exactly (tests/test_kernel_signatures.py says why); always empty on the numpy path."""
    from taskqp import compiled

    seen: list[str] = []
    if compiled.numba_module() is None:
        return seen
    import numba
    from numba.core import dispatcher

    once: set[str] = set()
    search = dispatcher.Dispatcher._search_new_conversions

    def record(self: Any, *args: Any, **kws: Any) -> Any:
        types = tuple(numba.typeof(a) for a in args)
        if types not in self.signatures:
            call = f"{self.py_func.__module__}.{self.py_func.__name__}{types}"
            if call in once:
                seen.append(call)
            once.add(call)
        return search(self, *args, **kws)

    monkeypatch.setattr(dispatcher.Dispatcher, "_search_new_conversions", record)
    return seen


def popen_sigint(*args: Any, **kwargs: Any) -> subprocess.Popen[Any]:
    """``subprocess.Popen`` for a child a test sends SIGINT, with SIGINT's default action
    in it. A pytest started in the background by a shell ignores SIGINT; a child inherits
    that, and Python then keeps ignoring it (Ctrl-C would do nothing). While the child is
    started the parent handles SIGINT itself, and a handled signal is reset to its default
    action at exec (no ``preexec_fn``: it is unsafe beside threads)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen(*args, **kwargs)
    finally:
        signal.signal(signal.SIGINT, previous)


def near_hand(robot: taskqp.Robot) -> np.ndarray:
    """The centre (m) of the robot's third-last collision shape at its neutral
    configuration (by the Panda's hand; the robot's kinematics left there): where the
    hard-floor avoidance tests put their obstacles."""
    from taskqp.geometry.robot_geometry import RobotGeometry

    robot.update(robot.neutral())
    geom = RobotGeometry(robot)
    geom.update(robot)
    centre: np.ndarray = geom.centers[len(geom) - 3].copy()
    return centre


def floor_task(robot: taskqp.Robot, obstacles: list[Any], **kwargs: Any) -> Any:
    """A hard :class:`~taskqp.tasks.avoidance.ObstacleAvoidance` (ρ₀ 0.25 m, μ 1e-4,
    ρ_s 0.03 m, ξ 0.5 m/s; ``kwargs``: capacity, per, ...) serving the QP, bound to
    ``robot``: the hard-floor avoidance tests' task."""
    from taskqp.tasks.avoidance import ObstacleAvoidance

    task = ObstacleAvoidance(obstacles, 0.25, 1e-4, hard=True, rho_s=0.03, xi=0.5, **kwargs)
    task.serve(Use.QP)
    task.bind(robot)
    return task


class CountedDamper:
    """Damper kernels (``taskqp.geometry.damper_kernels.Kernels``) with each
    ``damper_rows`` call recorded in :attr:`calls`: True when the margin ran in it."""

    def __init__(self, kern: Any) -> None:
        self.gather_rows = kern.gather_rows
        self._rows = kern.damper_rows
        self.calls: list[bool] = []

    def damper_rows(self, *a: Any) -> float:
        self.calls.append(bool(a[10]))
        top: float = self._rows(*a)
        return top


def assert_same_floor(fast: Any, slow: Any, a: list[Term], b: list[Term], exact: bool
                      ) -> tuple[Any, Any]:
    """Two floor-only avoidance tasks' terms of one cycle, ``a`` and ``b``: one damper
    constraint each, the same rows, bounds and logged values — bit for bit when ``exact``
    (the numpy path), else to the rounding of a compiled floor (rows of unit normals
    times J, ~1 m: its sums run in another order, ~1e-16 m) —, the same upper bounds and
    capacity either way. Returns the two constraints."""
    from taskqp.terms import Constraint

    assert len(a) == len(b) == 1
    ca, cb = a[0], b[0]
    assert isinstance(ca, Constraint) and isinstance(cb, Constraint)
    assert ca.C is not None and cb.C is not None
    (Ca, la, ua, _), (Cb, lb, ub, _) = live_rows(ca), live_rows(cb)
    if exact:
        assert np.array_equal(Ca, Cb) and np.array_equal(la, lb)
        assert fast.errors() == slow.errors()
    else:
        np.testing.assert_allclose(Ca, Cb, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(la, lb, rtol=1e-12, atol=1e-12)
        ea, eb = fast.errors(), slow.errors()
        assert ea.keys() == eb.keys()
        assert {k: v for k, v in ea.items() if k != "floor_margin"} == \
            {k: v for k, v in eb.items() if k != "floor_margin"}
        assert ea["floor_margin"] == pytest.approx(eb["floor_margin"], rel=1e-9, abs=1e-15)
    assert np.array_equal(ua, ub) and ca.capacity == cb.capacity
    return ca, cb


def live_rows(c: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """A damper constraint's rows that stand for a pair, ``(C, lower, upper, keys)``: all
    of them, or of fixed rows (one per pair; self-collision with a capacity that holds every
    pair) those whose key is not −1, after checking that the others are padding (a zero
    row, ``lower = −inf``, ``upper = +inf``)."""
    keys = c.keys
    if keys is None or not (keys < 0).any():
        return c.C, c.lower, c.upper, keys
    pad = keys < 0
    assert (keys[pad] == -1).all()
    assert not c.C[pad].any()
    assert (c.lower[pad] == -np.inf).all() and (c.upper[pad] == np.inf).all()
    live = ~pad
    return c.C[live], c.lower[live], c.upper[live], keys[live]


def count_calls(obj: Any, name: str) -> list[int]:
    """Wrap method ``name`` of ``obj`` (on the instance) so that each call appends to the
    list returned; the method still runs."""
    calls: list[int] = []
    inner = getattr(obj, name)

    def counted(*a: Any, **kw: Any) -> Any:
        calls.append(1)
        return inner(*a, **kw)

    setattr(obj, name, counted)
    return calls


def general_path(task: Any) -> None:
    """Make a floor-only avoidance task's query take the general path (``compute``) every
    cycle: its ``compute_in_pair_order`` runs ``compute`` and answers None."""
    query = task.query
    assert query is not None

    def general(robot: Any = None, every_pair: bool = False) -> None:
        query.compute(robot)

    query.compute_in_pair_order = general
