"""The reference solver's short path (Eq. 3.18, a fixed λ > 0, at most one JointBounds:
goal objectives, avoidance blocks, lower levels; ReferenceSolver._solve_fast) gives the q̇,
status and info of the general path, cycle after cycle — saturated and clipped cycles, safe
stops, structure changes in both directions, λ changed between cycles, constant lower-level
Jacobians replaced — and both give Eq. 3.18 followed by the joint bounds, as derived here
with explicit pseudo-inverses and projector. Every test runs with the short path in numpy
(the same arithmetic as the general path: bit-equal info) and compiled
(:mod:`taskqp.solvers.reference_kernels`, skipped without numba: to rounding)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import require_kernels

from taskqp.solvers.reference import ReferenceSolver
from taskqp.terms import Constraint, JointBounds, Objective, Role, Sense, SolveResult, Term, Use

N = 7
_EXACT = [True]  # the short path of this run is numpy's (else the compiled kernel)


@pytest.fixture(autouse=True, params=["numpy", "compiled"])
def path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Solvers built in the test take the numpy short path, or the compiled one."""
    import taskqp.solvers.reference as reference

    if request.param == "numpy":
        monkeypatch.setattr(reference, "kernels", lambda: None)
    else:
        require_kernels()
        if reference.kernels() is None:
            pytest.skip("the compiled kernels are switched off (TASKQP_NUMBA=0)")
    _EXACT[0] = request.param == "numpy"
    return str(request.param)


def _constant(J: np.ndarray) -> np.ndarray:
    J = np.array(J, dtype=float)
    J.flags.writeable = False
    return J


def _stack(rng: np.random.Generator, kind: int, speed: float) -> list[Term]:
    """One cycle's terms; ``kind`` picks the structure, ``speed`` scales ẋ (large: the
    bounds scale and clip)."""
    pose = Objective("pose", rng.normal(size=(6, N)), speed * rng.normal(size=6),
                     float(rng.choice([1.0, 2.5])), 0)
    eye = _constant(np.eye(N))
    lo = -rng.uniform(0.05, 2.0, N)
    hi = rng.uniform(0.05, 2.0, N)
    lo[rng.integers(N)] = 0.2  # a joint pushed back inside its range: lower > 0
    velocity = rng.uniform(0.5, 3.0, N)
    velocity[rng.integers(N)] = np.inf
    bounds = JointBounds("limits", lo, hi, velocity, 0)
    terms: list[Term] = [pose, Objective("posture", eye, speed * rng.normal(size=N), 1e-4, 0),
                         bounds]
    if kind == 1:  # the posture one level down (constant J̃) after a lower level (level 2)
        terms[1] = Objective("posture", eye, speed * rng.normal(size=N), 1e-4, 1)
        terms.insert(1, Objective("low", rng.normal(size=(2, N)), rng.normal(size=2), 1.0, 2))
    elif kind in (2, 7, 8):  # a hard equality in the goal, a term for the QP alone, no
        # velocity limit; 7: the equality of another shape, 8: the QP's term another class
        rows = 2 if kind == 7 else 1
        terms.insert(1, Constraint("hold", rng.normal(size=(rows, N)), np.ones(rows),
                                   np.ones(rows), 0, Sense.EQUALITY))
        terms.insert(2, Objective("qp only", rng.normal(size=(2, N)), np.ones(2), use=Use.QP)
                     if kind == 8 else Constraint("qp only", rng.normal(size=(2, N)),
                                                  -np.ones(2), np.ones(2), 0, use=Use.QP))
        # (bounds on both sides of 0: the scale from the bounds is defined)
        terms[-1] = JointBounds("limits", -rng.uniform(0.05, 2.0, N), hi, None, 0)
    elif kind in (3, 9):  # no bounds; a lower-level hard equality (9: two levels down)
        terms[-1] = Constraint("low eq", rng.normal(size=(2, N)), np.zeros(2), np.zeros(2),
                               1 if kind == 3 else 2, Sense.EQUALITY)
    elif kind == 4:  # avoidance blocks (a goal of 13 rows: the redundancy watch warns)
        k = int(rng.integers(1, 4))
        terms.insert(2, Objective("avoid", rng.normal(size=(3 * k, N)), rng.normal(size=3 * k),
                                  1.0, 0, Role.AVOIDANCE, 3, Use.REFERENCE))
    elif kind == 5:  # a joint with a zero velocity limit (1/v = inf)
        velocity[0] = 0.0
    elif kind == 6:  # a constant lower-level J of another value (not the identity)
        terms[1] = Objective("posture", _constant(2.0 * np.eye(N)), rng.normal(size=N), 1.0, 1)
    return terms


def _by_hand(terms: list[Term], lam: float) -> np.ndarray:
    """Eq. 3.18 with explicit J̃ = Jᵀ(JJᵀ + λ²I)⁻¹ and P = I − J̃J, then the bounds: the
    largest s ≤ 1 with |s q̇| ≤ v (without v: s q̇ within the bounds), and the clip into
    [lower, upper]."""
    def pinv(J: np.ndarray) -> np.ndarray:
        return np.asarray(J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(J.shape[0])))

    top, rows, xs, avoid, lower = 0, [], [], [], []
    for t in terms:
        if isinstance(t, Objective) and t.use is not Use.QP:
            if t.role is Role.AVOIDANCE:
                b = t.block or t.rows
                avoid += [(t.J[i:i + b], t.xdot[i:i + b]) for i in range(0, t.rows, b)]
            elif t.priority == top:
                rows.append(np.sqrt(t.weight) * t.J)
                xs.append(np.sqrt(t.weight) * t.xdot)
            else:
                lower.append((t.priority, t.J, t.xdot))
        elif isinstance(t, Constraint) and t.use is not Use.QP:
            assert t.C is not None
            if t.priority == top:
                rows.append(t.C)
                xs.append(t.lower)
            else:
                lower.append((t.priority, t.C, t.lower))
    J, x = np.vstack(rows), np.concatenate(xs)
    Jp = pinv(J)
    secondary = avoid + [(Jl, xl) for _, Jl, xl in sorted(lower, key=lambda e: e[0])]
    z = sum((pinv(Jo) @ xo for Jo, xo in secondary), np.zeros(N))
    q = Jp @ x + (np.eye(N) - Jp @ J) @ z
    for t in terms:
        if isinstance(t, JointBounds):
            if t.velocity is not None:
                moving = np.abs(q) > 0
                s = min(1.0, float(np.min(t.velocity[moving] / np.abs(q[moving]))))
            else:  # the largest s ≤ 1 keeping s q̇ within the bounds on the sides of 0
                up, down = q > 0, q < 0
                s = min([1.0, *(np.maximum(t.upper[up], 0.0) / q[up]),
                         *(np.minimum(t.lower[down], 0.0) / q[down])])
            q = s * q
            q = np.minimum(np.maximum(q, t.lower), t.upper)
    return q


def _pair(lam: float) -> tuple[ReferenceSolver, ReferenceSolver, list[int]]:
    """A solver, the same with its short path switched off, and the count of cycles the
    first one answered by its short path."""
    fast, general = ReferenceSolver(N, lam), ReferenceSolver(N, lam)
    general._solve_fast = lambda *args: None  # type: ignore[method-assign]
    taken = [0]
    short = fast._solve_fast

    def counted(*args: Any) -> SolveResult | None:
        out = short(*args)
        taken[0] += out is not None
        return out

    fast._solve_fast = counted  # type: ignore[method-assign]
    return fast, general, taken


def _kappa(solver: ReferenceSolver) -> float:
    """tr G/λ² of the solver's last goal rows (G = J_GᵀJ_G + λ²I): the bound of G's condition
    number that laws.well_conditioned tests, so q̇'s rounding is within κ·eps of it."""
    lay = solver._layout
    assert lay is not None
    lam2 = solver.damping ** 2
    J = solver._buf[: lay.m, : solver.nv]
    return float(np.vdot(J, J) + solver.nv * lam2) / lam2


def _same(a: SolveResult, b: SolveResult, solver: ReferenceSolver) -> None:
    """The same status and info, and q̇: bit for bit (numpy's short path, the general path's
    arithmetic), or within rounding (the kernel: its sums run in another order than BLAS's,
    so the two answers may differ by a few κ·eps relative, κ = :func:`_kappa`; at most
    0.25 κ·eps over 400 random stacks)."""
    assert a.status == b.status
    assert a.info is not None and b.info is not None
    if _EXACT[0]:
        assert a.info == b.info
        np.testing.assert_allclose(a.qdot, b.qdot, rtol=1e-12, atol=1e-12)
        return
    kappa = _kappa(solver) if np.isfinite(solver._buf).all() else 1.0
    rtol = 1e-12 + 4 * kappa * np.finfo(float).eps
    assert a.info.keys() == b.info.keys()
    for key, value in a.info.items():
        assert value == (pytest.approx(b.info[key], rel=rtol, abs=0.0)
                         if isinstance(value, float) else b.info[key])
    scale = float(np.abs(b.qdot).max(initial=0.0))
    np.testing.assert_allclose(a.qdot, b.qdot, rtol=0.0, atol=1e-12 + rtol * scale)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_short_path_gives_the_general_answer_and_eq_318(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fast, general, taken = _pair(0.05)
    kinds = [0, 0, 0, 1, 1, 1, 0, 4, 0, 0, 2, 2, 7, 7, 2, 8, 8, 2, 3, 3, 9, 9, 3, 4, 1, 1,
             5, 5, 0, 6, 6, 0, 6, 1, 1, 0]
    statuses = set()
    for cycle, kind in enumerate(kinds):
        if cycle == 28:  # λ changed by the caller between cycles (damping rows rewritten)
            fast.damping = general.damping = 0.02
        speed = float(rng.choice([0.1, 1.0, 30.0]))
        terms = _stack(rng, kind, speed)
        a, b = fast.solve(terms), general.solve(terms)
        _same(a, b, fast)
        statuses.add(a.status)
        np.testing.assert_allclose(a.qdot, _by_hand(terms, fast.damping), rtol=1e-9, atol=1e-9)
        assert np.isfinite(a.qdot).all()
    assert {"ok", "ok:saturated"} <= statuses
    assert taken[0] >= 15  # the short path answered the repeated structures


def test_saturated_and_clipped_cycles_agree_joint_by_joint() -> None:
    rng = np.random.default_rng(5)
    fast, general, taken = _pair(0.01)
    clipped = scaled = 0
    for cycle in range(60):  # runs of 10 cycles of one structure
        terms = _stack(rng, cycle // 10 % 2, float(rng.choice([0.3, 3.0, 50.0])))
        a, b = fast.solve(terms), general.solve(terms)
        _same(a, b, fast)
        bounds = terms[-1]
        assert isinstance(bounds, JointBounds)
        clipped += int(np.any((a.qdot == bounds.lower) | (a.qdot == bounds.upper)))
        assert a.info is not None
        scaled += a.info["scale"] < 1.0
    assert clipped > 5 and scaled > 5
    assert taken[0] >= 50


def test_safe_stops_and_tiny_damping_agree() -> None:
    rng = np.random.default_rng(9)
    # λ = 1e-7: tr G/λ² beyond the bound, the m × m form (a 6-row goal: JJᵀ is regular)
    for lam, kind in ((0.05, 0), (1e-7, 1)):
        fast, general, _ = _pair(lam)
        for cycle in range(8):
            terms = _stack(rng, kind, 1.0)
            pose = terms[0]
            assert isinstance(pose, Objective)
            if cycle in (3, 4):  # a NaN goal velocity: the safe stop (then the bounds' clip)
                pose.xdot[2] = np.nan
            if cycle == 5:  # a negative weight: NaN rows, the safe stop
                terms[0] = Objective("pose", pose.J, pose.xdot, -1.0, 0)
            a, b = fast.solve(terms), general.solve(terms)
            _same(a, b, fast)
            if cycle in (3, 4, 5):
                assert a.status.startswith("fallback:safe_stop")
                bounds = terms[-1]
                assert isinstance(bounds, JointBounds)
                np.testing.assert_array_equal(a.qdot, np.clip(0.0, bounds.lower, bounds.upper))
            else:
                np.testing.assert_allclose(a.qdot, _by_hand(terms, lam), rtol=1e-7, atol=1e-7)


def test_the_answer_is_the_callers_own_array() -> None:
    rng = np.random.default_rng(4)
    solver = ReferenceSolver(N, 0.05)
    for kind in (0, 3):  # with bounds (the clip makes a new array) and without
        first = solver.solve(_stack(rng, kind, 1.0))
        kept = first.qdot.copy()
        for _ in range(3):
            solver.solve(_stack(rng, kind, 1.0))
        np.testing.assert_array_equal(first.qdot, kept)


def test_a_failed_cholesky_falls_back_on_the_product_again(monkeypatch: pytest.MonkeyPatch) -> None:
    """dposv overwrites G in place; when it fails (G not numerically positive definite) the
    product is formed again for the general solve's LU fallback."""
    import taskqp.solvers.reference as reference

    rng = np.random.default_rng(3)
    stacks = [_stack(rng, kind, 1.0) for kind in (0, 0, 1, 1)]
    want = [r.qdot for r in map(ReferenceSolver(N, 0.05).solve, stacks)]

    def failing(a: np.ndarray, b: np.ndarray, *args: int) -> tuple[Any, np.ndarray, int]:
        a[...] = np.nan  # what is left of G after a failed factorisation
        b[...] = np.nan
        return a, b, 1

    monkeypatch.setattr(reference, "_dposv", failing)
    solver = ReferenceSolver(N, 0.05)
    for terms, q in zip(stacks, want, strict=True):
        np.testing.assert_allclose(solver.solve(terms).qdot, q, rtol=1e-12, atol=1e-12)


def test_a_kept_constant_pseudo_inverse_follows_its_jacobian_and_the_damping() -> None:
    """J̃ of a constant lower-level J is kept between cycles: the same J object and λ reuse
    it; another J object (other values) or another λ does not."""
    rng = np.random.default_rng(11)
    solver = ReferenceSolver(N, 0.05)
    first, second = _constant(np.eye(N)), _constant(np.diag(rng.uniform(0.5, 2.0, N)))
    pose = Objective("pose", rng.normal(size=(6, N)), rng.normal(size=6))
    for cycle in range(12):
        if cycle == 4:
            solver.damping = 0.2
        posture = Objective("posture", second if 6 <= cycle < 9 else first,
                            rng.normal(size=N), 1.0, 1)
        terms: list[Term] = [pose, posture]
        got = solver.solve(terms)
        np.testing.assert_allclose(got.qdot, _by_hand(terms, solver.damping), rtol=1e-9,
                                   atol=1e-9)
        fresh = ReferenceSolver(N, solver.damping).solve(terms)
        _same(got, fresh, solver)


@pytest.mark.parametrize("lower", [np.full((1, N), -1.0), np.full(N, -1.0, np.float32)])
def test_bounds_of_another_shape_or_type_meet_the_general_path(lower: np.ndarray) -> None:
    """Bounds the short path does not take as they are (a (1, nv) row, float32) give what
    the general path gives: the same answer, or the same error."""
    rng = np.random.default_rng(12)
    fast, general, _ = _pair(0.05)
    for _ in range(3):
        pose = Objective("pose", rng.normal(size=(6, N)), rng.normal(size=6))
        terms: list[Term] = [pose, JointBounds("limits", lower, -lower, np.full(N, 0.5), 0)]
        try:
            want = general.solve(terms)
        except ValueError as exc:
            with pytest.raises(type(exc)):
                fast.solve(terms)
            continue
        _same(fast.solve(terms), want, fast)


def _avoidance(rng: np.random.Generator, rows: int, block: int) -> Objective:
    return Objective(f"avoid{rows}/{block}", rng.normal(size=(rows, N)), rng.normal(size=rows),
                     1.0, 0, Role.AVOIDANCE, block, Use.REFERENCE)


@pytest.mark.parametrize("blocks", [
    [(9, 3)],  # one term, three points: one batch
    [(3, 3)],  # one point alone: its own solve
    [(7, 3)],  # two points and a last, shorter block
    [(6, 3), (3, 3), (4, 1)],  # two terms batched together, and points along a line
    [(20, 10)],  # blocks beyond the batched size
    [(5, 0)],  # not split: one block
])
def test_avoidance_blocks_with_lower_levels_agree_with_eq_318(
        blocks: list[tuple[int, int]]) -> None:
    """Avoidance blocks (batched by size with a 3-row lower level) and a constant posture
    one level down: the short path, the general path and Eq. 3.18 by hand agree."""
    rng = np.random.default_rng(13)
    fast, general, taken = _pair(0.05)
    posture = _constant(np.eye(N))
    for _ in range(5):
        pose = Objective("pose", rng.normal(size=(4, N)), rng.normal(size=4), 1.0, 0)
        terms: list[Term] = [pose, *(_avoidance(rng, r, b) for r, b in blocks),
                             Objective("low", rng.normal(size=(3, N)), rng.normal(size=3), 1.0, 1),
                             Objective("posture", posture, rng.normal(size=N), 1.0, 2)]
        a, b = fast.solve(terms), general.solve(terms)
        _same(a, b, fast)
        np.testing.assert_allclose(a.qdot, _by_hand(terms, 0.05), rtol=1e-9, atol=1e-9)
        points = sum(-(-rows // (block or rows)) for rows, block in blocks)
        assert a.info == {"secondary": points + 2}
        assert len(fast.split(terms)[2]) == points + 2
    assert taken[0] == (4 if _EXACT[0] else 5)  # (compiled: a new layout's cycle too)


def test_saturate_zero_limit_at_rest_still_scales_the_others() -> None:
    """A joint with a zero velocity limit at rest (0/0) must not switch the scale off."""
    from taskqp.solvers.reference import saturate

    qdot = np.array([0.0, 5.0])
    out, scale = saturate(qdot, np.full(2, -10.0), np.full(2, 10.0), np.array([0.0, 1.0]))
    np.testing.assert_allclose(out, [0.0, 1.0])
    assert scale == pytest.approx(0.2)


def test_saturate_without_velocity_is_symmetric() -> None:
    """Without velocity limits a joint moving towards a bound at or past 0 stops every
    joint, on the lower side as on the upper."""
    from taskqp.solvers.reference import saturate

    for qdot, lower, upper in (([1.0, 2.0], [-5.0, -5.0], [0.0, 5.0]),
                               ([-1.0, 2.0], [0.0, -5.0], [5.0, 5.0]),
                               ([-1.0, 2.0], [0.5, -5.0], [5.0, 5.0])):
        out, scale = saturate(np.array(qdot), np.array(lower), np.array(upper))
        assert scale == 0.0
        np.testing.assert_allclose(out, np.clip(0.0, lower, upper))
    # room on both sides: the tighter one sets the scale
    out, scale = saturate(np.array([-2.0, 1.0]), np.array([-1.0, -5.0]), np.array([5.0, 4.0]))
    assert scale == pytest.approx(0.5)
    np.testing.assert_allclose(out, [-1.0, 0.5])


@pytest.mark.parametrize("bad", [
    {"lower": -np.ones((1, 7)), "upper": np.ones((1, 7))},
    {"lower": [0.0] * 7},
    {"velocity": np.ones(3)},
    {"upper": np.ones(6)},
])
def test_malformed_joint_bounds_name_the_field(bad: dict[str, Any]) -> None:
    """Joint bounds of the wrong shape or type, on the first cycle or after good ones,
    give an InputError naming the term and the field (not a numpy error)."""
    from taskqp.errors import InputError

    goal = Objective("goal", np.eye(7)[:3], np.ones(3))
    fields: dict[str, Any] = {"lower": -np.ones(7), "upper": np.ones(7), "velocity": None}
    fields.update(bad)
    field = next(iter(bad))
    for warm in (False, True):
        solver = ReferenceSolver(7)
        if warm:
            solver.solve([goal, JointBounds("jb", -np.ones(7), np.ones(7), np.full(7, 2.0))])
        with pytest.raises(InputError, match=f"jb: {field}"):
            solver.solve([goal, JointBounds("jb", **fields)])


def test_batched_blocks_call_the_stacked_solve_straight_only_when_well_conditioned(
        monkeypatch: pytest.MonkeyPatch, path: str) -> None:
    """The avoidance blocks' batched solve calls np.linalg.solve's gufunc straight when
    ‖J‖²_F ≤ MAX_CONDITION λ² (no pivot can vanish) — the same answer bit for bit as
    np.linalg.solve, λ changed between cycles included — and np.linalg.solve itself for a
    tiny λ or non-finite rows (NaN, inf: the safe stop, as before)."""
    import taskqp.solvers.reference as reference

    if path == "compiled":
        pytest.skip("the numpy path's batched solve (the kernel solves the blocks itself)")
    calls = [0]
    stacked = reference._solve_stacked

    def counted(*args: Any, **kwargs: Any) -> np.ndarray:
        calls[0] += 1
        return stacked(*args, **kwargs)

    monkeypatch.setattr(reference, "_solve_stacked", counted)
    rng = np.random.default_rng(21)
    for lam, straight in ((0.05, True), (0.02, True), (1e-7, False)):
        solver = ReferenceSolver(N, lam)
        for _ in range(3):
            J, x = rng.normal(size=(12, N)), rng.normal(size=12)
            before = calls[0]
            z = reference._secondary_sum([(J, x, 3)], lam * lam, N)
            assert calls[0] - before == int(straight)
            As = np.matmul(J.reshape(4, 3, N), J.reshape(4, 3, N).transpose(0, 2, 1))
            As += lam * lam * np.eye(3)
            y = np.linalg.solve(As, x.reshape(4, 3, 1))
            want = np.zeros(N)
            want += np.dot(y.reshape(-1), J)
            assert z is not None
            np.testing.assert_array_equal(z, want)
            terms: list[Term] = [Objective("pose", rng.normal(size=(4, N)), rng.normal(size=4)),
                                 _avoidance(rng, 9, 3)]
            if lam > 1e-6:  # (the m × m form of a tiny λ is checked above)
                np.testing.assert_allclose(solver.solve(terms).qdot, _by_hand(terms, lam),
                                           rtol=1e-9, atol=1e-9)
    for bad in (np.nan, np.inf):
        fast, general, _ = _pair(0.05)
        for cycle in range(3):
            avoid = _avoidance(rng, 9, 3)
            if cycle == 1:
                avoid.J[4, 2] = bad
            terms = [Objective("pose", rng.normal(size=(4, N)), rng.normal(size=4)), avoid,
                     JointBounds("limits", -np.ones(N), np.ones(N), np.full(N, 2.0))]
            before = calls[0]
            a, b = fast.solve(terms), general.solve(terms)
            _same(a, b, fast)
            if cycle == 1:
                assert calls[0] == before  # np.linalg.solve took the non-finite rows
                assert a.status.startswith("fallback:safe_stop")
                np.testing.assert_array_equal(a.qdot, np.zeros(N))
            else:
                assert calls[0] == before + 2
                assert not a.status.startswith("fallback")


def test_the_clip_is_max_then_min() -> None:
    """saturate's one-call clip gives np.minimum(np.maximum(q̇, lower), upper): ties, signed
    zeros, infinite and NaN bounds included."""
    from taskqp.solvers.reference import saturate

    rng = np.random.default_rng(17)
    for _ in range(50):
        q = rng.choice([-2.0, -1.0, -0.0, 0.0, 0.5, 1.0, 3.0], size=N) * rng.uniform(0.5, 1.5)
        lo = rng.choice([-np.inf, -1.0, -0.0, 0.0, 0.5, np.nan], size=N)
        hi = rng.choice([np.inf, 1.0, 0.0, -0.0, 0.5, np.nan], size=N)
        lo[:2], hi[:2] = q[:2], q[:2]  # ties with both bounds
        out, scale = saturate(q.copy(), lo, hi, np.full(N, np.inf), np.zeros(N))
        assert scale == 1.0
        np.testing.assert_array_equal(out, np.minimum(np.maximum(q, lo), hi))


def test_the_kept_diagonal_view_is_the_diagonal_of_g() -> None:
    """The trace test of the n × n solve reads G's diagonal through a kept view."""
    solver = ReferenceSolver(N)
    solver._P[...] = np.arange(solver._P.size, dtype=float).reshape(solver._P.shape)
    np.testing.assert_array_equal(solver._G_diag, np.diagonal(solver._G))
    assert np.shares_memory(solver._G_diag, solver._P)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # the inf ẋ (as before)
def test_a_diagonal_kept_pseudo_inverse_is_applied_as_its_diagonal() -> None:
    """A constant lower-level J whose J̃ is diagonal (the posture's identity, a diagonal
    scaling) is applied as d ∘ ẋ: the z of J̃ ẋ bit for bit; a J̃ with any other non-zero
    entry keeps the product; a non-finite ẋ gives the safe stop either way."""
    import taskqp.solvers.reference as reference

    rng = np.random.default_rng(23)
    lam2 = 0.05**2
    dense = rng.normal(size=(N, N))
    for J, diagonal in ((np.eye(N), True), (np.diag(rng.uniform(0.5, 2.0, N)), True),
                        (dense, False), (np.eye(N)[:5], False)):
        Jc = _constant(J)
        entry = reference._kept_pinv(Jc, lam2)
        assert (entry[3] is not None) == diagonal
        for _ in range(5):
            x = rng.normal(size=J.shape[0]) * rng.choice([1e-3, 1.0, 1e3])
            kept: list[Any] = []
            z = reference._secondary_sum([(Jc, x, J.shape[0])], lam2, N, kept)
            assert kept[0][3] is entry[3] or diagonal
            np.testing.assert_array_equal(z, np.dot(reference._damped_pinv(Jc, lam2), x))
    fast, general, _ = _pair(0.05)
    eye = _constant(np.eye(N))
    for cycle in range(4):
        xp = rng.normal(size=N)
        if cycle == 2:
            xp[3] = np.inf
        terms: list[Term] = [Objective("pose", rng.normal(size=(6, N)), rng.normal(size=6)),
                             Objective("posture", eye, xp, 1.0, 1)]
        a, b = fast.solve(terms), general.solve(terms)
        _same(a, b, fast)
        assert a.status.startswith("fallback:safe_stop") == (cycle == 2)
        if cycle != 2:
            np.testing.assert_allclose(a.qdot, _by_hand(terms, 0.05), rtol=1e-9, atol=1e-9)
