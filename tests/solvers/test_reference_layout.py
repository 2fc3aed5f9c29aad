"""The reference solver's term layout (reused while a cycle's terms keep their structure)
assembles what the module docstring states (checked against an assembly by hand) and gives
exactly what a fresh solver's new layout gives, cycle after cycle, as the terms
change shape, priority, weight, use and order, and never keeps a stale constant J."""

from __future__ import annotations

import numpy as np
import pytest

from taskqp.errors import InputError, SolverError
from taskqp.solvers.reference import ReferenceSolver
from taskqp.terms import Constraint, JointBounds, Objective, Role, Sense, Term, Use

N = 7


@pytest.fixture(autouse=True)
def _numpy_short_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The layout's solves on numpy's short path (the same arithmetic as a fresh solver's
    general path, so exact agreement); the compiled one is test_reference_fast's and
    test_reference_kernels' subject."""
    import taskqp.solvers.reference as reference

    monkeypatch.setattr(reference, "kernels", lambda: None)


def _cycle(rng: np.random.Generator, variant: int) -> list[Term]:
    """One cycle's terms; ``variant`` changes their structure (0 is the plain stack)."""
    pose = Objective("pose", rng.normal(size=(6, N)), rng.normal(size=6), 1.0, 0)
    eye = np.eye(N)
    eye.flags.writeable = False
    posture = Objective("posture", eye, rng.normal(size=N), 1e-4, 0)
    lo = -rng.uniform(0.5, 2.0, N)
    bounds = JointBounds("limits", lo, -lo, np.full(N, 2.5), 0)
    k = int(rng.integers(0, 4))  # avoidance points come and go
    avoid = Objective("avoid", rng.normal(size=(3 * k, N)), rng.normal(size=3 * k), 1.0, 0,
                      Role.AVOIDANCE, 3, Use.REFERENCE)
    damper = Constraint("damper", rng.normal(size=(k, N)), -np.ones(k), np.full(k, np.inf), 0,
                        use=Use.QP)
    terms: list[Term] = [pose, posture, avoid, damper, bounds]
    if variant == 1:  # the posture one level down: a secondary objective
        terms[1] = Objective("posture", eye, posture.xdot, 1e-4, 1)
    elif variant == 2:  # another weight and a second goal
        terms[0] = Objective("pose", pose.J, pose.xdot, 4.0, 0)
        terms.insert(1, Objective("extra", rng.normal(size=(2, N)), rng.normal(size=2), 0.5, 0))
    elif variant == 3:  # a hard pose (an equality) and two lower levels out of order
        terms[0] = Constraint("pose", pose.J, pose.xdot, pose.xdot, 0, Sense.EQUALITY)
        terms.append(Objective("low2", rng.normal(size=(3, N)), rng.normal(size=3), 1.0, 2))
        terms.append(Objective("low1", rng.normal(size=(2, N)), rng.normal(size=2), 1.0, 1))
    elif variant == 4:  # a goal of another shape, two bound terms
        terms[0] = Objective("pose", pose.J[:3], pose.xdot[:3], 1.0, 0)
        terms.append(JointBounds("more", lo * 0.5, -lo * 0.5, None, 0))
    elif variant == 5:  # a negative weight: NaN rows, the safe stop
        terms[1] = Objective("posture", eye, posture.xdot, -1.0, 0)
    return terms


def _by_hand(terms: list[Term]) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray,
                                                                            np.ndarray]]]:
    """J_G, ẋ_G and the secondary pairs as the module docstring states them, assembled
    term by term: the goal is every ordinary objective and hard equality at the highest
    level, rows scaled by √weight (Eq. 3.14); the secondary terms are the avoidance
    blocks (in term order), then the lower-level objectives by priority."""
    goals = []
    for t in terms:  # term order
        if isinstance(t, Objective) and t.use is not Use.QP and t.role is Role.TASK:
            goals.append((t.priority, t.J, t.xdot, t.weight))
        elif isinstance(t, Constraint) and t.use is not Use.QP:
            goals.append((t.priority, t.C, t.lower, 1.0))
    goals.sort(key=lambda g: g[0])  # stable: term order within a level
    top = goals[0][0]
    J = np.vstack([np.sqrt(w) * Jg for p, Jg, _, w in goals if p == top])
    x = np.concatenate([np.sqrt(w) * xg for p, _, xg, w in goals if p == top])
    blocks = [(t.J[i:i + 3], t.xdot[i:i + 3]) for t in terms
              if isinstance(t, Objective) and t.role is Role.AVOIDANCE and t.use is not Use.QP
              for i in range(0, t.rows, 3)]
    lower = [(Jg, xg) for p, Jg, xg, _ in goals if p != top and Jg.shape[0]]
    return J, x, blocks + lower


@pytest.mark.parametrize("law", ["eq318", "task_priority"])
def test_layout_equals_the_general_path_as_the_structure_changes(law: str) -> None:
    rng = np.random.default_rng(7)
    kept = ReferenceSolver(N, 0.05, law)  # type: ignore[arg-type]
    variants = [0, 0, 0, 1, 1, 0, 2, 2, 3, 3, 3, 0, 4, 4, 5, 0, 0, 3, 1]
    for variant in variants:
        terms = _cycle(rng, variant)
        if variant == 5 and law == "task_priority":  # NaN goal rows: the same named error
            with pytest.raises(InputError, match="J_goal") as kept_err:
                kept.solve(terms)
            with pytest.raises(InputError, match="J_goal") as fresh_err:
                ReferenceSolver(N, 0.05, law).solve(terms)  # type: ignore[arg-type]
            assert str(kept_err.value) == str(fresh_err.value)
            continue
        if variant != 5:  # the layout's assembly against the one by hand
            J, x, secondary, _ = kept.split(terms)
            J_h, x_h, sec_h = _by_hand(terms)
            np.testing.assert_allclose(J, J_h, rtol=0, atol=1e-15)
            np.testing.assert_allclose(x, x_h, rtol=0, atol=1e-15)
            assert len(secondary) == len(sec_h)
            for (a, b), (c, d) in zip(secondary, sec_h, strict=True):
                np.testing.assert_array_equal(a, c)
                np.testing.assert_array_equal(b, d)
        got = kept.solve(terms)
        fresh = ReferenceSolver(N, 0.05, law).solve(terms)  # type: ignore[arg-type]
        assert got.status == fresh.status, variant
        np.testing.assert_allclose(got.qdot, fresh.qdot, rtol=0, atol=1e-13)
        assert got.info == fresh.info
        if variant == 5:  # NaN goal rows (eq318): the safe stop
            assert got.status.startswith("fallback:safe_stop") and not got.qdot.any()


def test_a_constant_jacobian_is_copied_once_and_a_new_one_is_seen() -> None:
    rng = np.random.default_rng(1)
    solver = ReferenceSolver(N, 0.1)
    pose = Objective("pose", rng.normal(size=(6, N)), rng.normal(size=6), 1.0, 0)
    a = np.eye(N)
    a.flags.writeable = False
    b = 2.0 * np.eye(N)
    b.flags.writeable = False
    for J in (a, a, b, b, a):
        terms = [pose, Objective("posture", J, np.ones(N), 1e-2, 0)]
        np.testing.assert_allclose(solver.solve(terms).qdot,
                                   ReferenceSolver(N, 0.1).solve(terms).qdot, atol=1e-13)


def test_an_inequality_after_a_laid_out_cycle_is_still_refused() -> None:
    rng = np.random.default_rng(2)
    solver = ReferenceSolver(N, 0.1)
    pose = Objective("pose", rng.normal(size=(6, N)), rng.normal(size=6), 1.0, 0)
    solver.solve([pose])
    solver.solve([pose])
    bad = Constraint("floor", rng.normal(size=(2, N)), -np.ones(2), np.ones(2), 0)
    with pytest.raises(SolverError, match="inequality"):
        solver.solve([pose, bad])
