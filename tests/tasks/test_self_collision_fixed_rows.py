"""Fixed rows of the self-collision floor (SelfCollisionAvoidance with a capacity that
holds every shape pair): one row per pair in pair order, the pairs beyond ρ₀ padding
(zero row, lower −inf, key −1). Checked against the same task whose rows are the pairs
within ρ₀ alone (a capacity one short of the pair count) along the bench's closed loop:
the same q̇, the same live rows and logged values; the padding itself; the kernel's
padding and flags; the default capacity; no row within ρ₀ at all."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import live_rows, require_kernels

import taskqp
from taskqp.geometry import RobotGeometry, SelfDistanceQuery
from taskqp.tasks import self_collision
from taskqp.terms import Constraint, Use

EXCLUDE = [("panda_link1", "panda_link3")]
GOAL = [-0.35, 0.25, 0.35]


def _task(capacity: int | None, rho0: float = 0.1) -> taskqp.SelfCollisionAvoidance:
    return taskqp.SelfCollisionAvoidance(rho0, 2e-5, hard=True, rho_s=0.2 * rho0, xi=0.3,
                                         exclude=EXCLUDE, capacity=capacity)


def _controller(panda, task) -> taskqp.Controller:
    hand = taskqp.PoseTask("panda_hand", GOAL, None, kv=1.5, v_max=0.3)
    posture = taskqp.PostureTask(panda.neutral(), gain=1.0, weight=1e-2)
    return taskqp.Controller(panda, [hand, posture, task, taskqp.JointLimits()], solver="qp",
                             damping=0.01, dt=0.01)


def _recording(task) -> list:
    """Wrap ``task.terms`` so that each cycle's terms are kept (the last one in [-1])."""
    seen: list = []
    inner = task.terms

    def terms(*a, **kw):
        out = inner(*a, **kw)
        seen.append(out)
        return out

    task.terms = terms
    return seen


@pytest.mark.parametrize("kernels", [True, False])
def test_fixed_rows_give_the_answer_of_the_rows_within_rho0(panda, kernels: bool) -> None:
    if kernels:
        require_kernels()
    fixed, moving = _task(None), _task(41)
    if not kernels:
        fixed._kernels = moving._kernels = None
    cf, cm = _controller(panda, fixed), _controller(panda, moving)
    tf, tm = _recording(fixed), _recording(moving)
    q = panda.neutral()
    last_live = last_keys = None
    changes = padded = 0
    for k in range(400):
        qf = cf.step(q, 0.01 * k)
        qm = cm.step(q, 0.01 * k)
        np.testing.assert_allclose(qf, qm, rtol=0, atol=1e-9)
        (a,), (b,) = tf[-1], tm[-1]
        assert isinstance(a, Constraint) and isinstance(b, Constraint)
        n_pairs = len(fixed.query.pairs)
        assert a.C.shape == (n_pairs, panda.nv)  # every pair a row, every cycle
        C, lower, upper, keys = live_rows(a)
        np.testing.assert_allclose(C, b.C, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(lower, b.lower, rtol=1e-12, atol=1e-12)
        assert np.array_equal(upper, b.upper) and np.array_equal(keys, b.keys)
        assert not a.keys.flags.writeable
        live = a.keys >= 0
        padded += not live.all()
        if last_live is not None:
            if np.array_equal(live, last_live):
                assert a.keys is last_keys  # the same pairs within ρ₀: the same keys
            else:
                changes += 1
        last_live, last_keys = live, a.keys
        ef, em = fixed.errors(), moving.errors()
        assert ef["active_points"] == em["active_points"] <= live.sum()  # (per link pair)
        assert ef["clearance"] == em["clearance"]
        assert ef["floor_margin"] == pytest.approx(em["floor_margin"], rel=1e-9, abs=1e-15)
        if k % 25 == 0:
            pf, pm = fixed.points, moving.points
            assert np.array_equal(pf.distances, pm.distances)
            assert pf.links_a == pm.links_a and pf.links_b == pm.links_b
        q = panda.integrate(q, qf, 0.01)
    assert changes > 5 and padded > 300
    assert moving.capacity < len(moving.query.pairs)  # (its rows: the pairs within ρ₀)
    # rows that stay where they are: no more back-end solves than the rows within ρ₀ give
    assert cf.solver._cascade.shortcuts >= cm.solver._cascade.shortcuts


def test_the_default_capacity_holds_every_pair_up_to_the_bound(panda, monkeypatch) -> None:
    task = _task(None)
    task.serve(Use.QP)
    task.bind(panda)
    n = len(task.query.pairs)
    assert 0 < n <= self_collision.FIXED_ROWS_MAX and task.capacity == n
    monkeypatch.setattr(self_collision, "FIXED_ROWS_MAX", n - 1)
    task = _task(None)
    task.bind(panda)
    assert task.capacity == self_collision.CAPACITY
    assert _task(7).capacity == 7  # (given: kept)


def test_no_pair_within_rho0_is_every_row_padding_and_points_are_computes(panda) -> None:
    task = _task(None, rho0=0.005)  # the ready pose: no pair that close
    task.serve(Use.QP)
    q = panda.neutral()
    panda.update(q)
    (term,) = task.terms(panda, q, 0.0, 0.01)
    assert isinstance(term, Constraint)
    assert term.C.shape[0] == len(task.query.pairs)
    assert (term.keys == -1).all() and not term.C.any() and (term.lower == -np.inf).all()
    want = SelfDistanceQuery(RobotGeometry(panda), 0.005, exclude=EXCLUDE,
                             per="shape").compute(panda)
    got = task.points
    assert len(got) == len(want) == 0
    assert (got.clearance, got.clearance_exact, got.pairs_checked, got.penetrating) == (
        want.clearance, want.clearance_exact, want.pairs_checked, want.penetrating)
    assert task.errors()["active_points"] == 0.0


def test_a_capacity_raised_by_hand_gives_fixed_rows_at_once(panda) -> None:
    task = _task(8)
    ctrl = _controller(panda, task)
    seen = _recording(task)
    q = panda.neutral()
    q = panda.integrate(q, ctrl.step(q, 0.0), 0.01)
    assert seen[-1][0].C.shape[0] < len(task.query.pairs)
    task.capacity = 64
    qd = ctrl.step(q, 0.01)
    assert np.isfinite(qd).all()
    (term,) = seen[-1]
    assert term.C.shape[0] == len(task.query.pairs) and term.upper.shape == term.lower.shape


def test_pair_kernel_pads_rows_beyond_rho0_keeps_nothing_of_them_and_flags_changes(panda
                                                                                  ) -> None:
    require_kernels()
    from taskqp.geometry.damper_kernels import HEAD, kernels, pair_state_size, pair_state_views
    from taskqp.tasks.avoidance_points import support_mask

    kern = kernels()
    assert kern is not None
    rng = np.random.default_rng(7)
    q = panda.neutral()
    panda.update(q)
    nv, k, n_keys = panda.nv, 3, 10
    ja = np.array([7, 5, 6], dtype=np.intp)
    jb = np.array([2, 1, 3], dtype=np.intp)
    pa = rng.normal(scale=0.05, size=(k, 3))
    pb = pa + rng.normal(scale=0.05, size=(k, 3))
    rho = np.linalg.norm(pa - pb, axis=1)
    w = np.zeros((k, 10))
    w[:, 0], w[:, 4:7], w[:, 7:10] = rho, pa, pb
    rho0 = float(np.sort(rho)[1])  # two rows within, the farthest beyond
    far = int(np.argmax(rho))
    keys = np.array([1, 4, 8], dtype=np.int64)
    keys.flags.writeable = False
    support = support_mask(panda.model)
    mask_a, mask_b = support.take(ja, 0), support.take(jb, 0)
    st = np.zeros(pair_state_size(nv, n_keys))
    rate, rho_s = -5.0, 0.0
    st[:HEAD] = (rate, rho_s, 100.0, 0.05, n_keys)
    pair_state_views(st, nv)[1][:] = -1.0
    live = np.ones(k, dtype=bool)
    C, lower = np.full((k, nv), 7.0), np.zeros(k)
    top, changed = kern.pair_damper_rows(w, panda.kinematics.J, mask_a, mask_b, keys, q, st,
                                         C, lower, 1.0, False, rho0, live)
    inside = rho <= rho0
    assert changed and np.array_equal(live, inside) and top == 0.0
    assert not C[far].any() and lower[far] == -np.inf
    assert C[inside].any(axis=1).all()
    np.testing.assert_allclose(lower[inside], (rho[inside] - rho_s) * rate, rtol=1e-15)
    ticks = pair_state_views(st, nv)[1]
    assert ticks[keys[far]] == -1.0 and (ticks[keys[inside]] == 1.0).all()  # padding: kept nothing
    # the next call, every row within and closer than predicted: a margin on the rows the
    # first call kept, none on the row that was padding
    q2 = q + 1e-3
    panda.update(q2)
    w2 = w.copy()
    w2[:, 0] = rho - 0.005
    C2, lower2 = np.empty((k, nv)), np.empty(k)
    top2, changed2 = kern.pair_damper_rows(w2, panda.kinematics.J, mask_a, mask_b, keys, q2, st,
                                           C2, lower2, 2.0, True, 10.0, live)
    assert changed2 and live.all() and top2 > 0.0
    assert lower2[far] == (w2[far, 0] - rho_s) * rate
    assert (lower2[inside] > (w2[inside, 0] - rho_s) * rate).all()
    _, changed3 = kern.pair_damper_rows(w2, panda.kinematics.J, mask_a, mask_b, keys, q2, st,
                                        C2, lower2, 3.0, False, 10.0, live)
    assert not changed3


def test_handover_of_fixed_rows_keeps_only_the_rows_of_pairs_within_rho0(panda) -> None:
    """The compiled floor's memory handed to FloorMargin (a cycle of the numpy path next)
    holds the last call's rows of pairs within ρ₀ alone — not the stale rows the state
    still holds under the keys of padding rows."""
    require_kernels()
    task = _task(None)
    ctrl = _controller(panda, task)
    seen = _recording(task)
    q = panda.neutral()
    for k in range(400):
        q = panda.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
        (term,) = seen[-1]
        live = term.keys >= 0
        if task._pair_last is not None and not live.all() and k > 100:
            break
    else:
        pytest.fail("no cycle with the margin's rows kept and padding rows")
    task.pair_floor_handover()
    got = task._margin.last_rows()
    assert got is not None
    keys, C = got[0], got[2]
    assert np.array_equal(keys, term.keys[live])
    np.testing.assert_array_equal(C, term.C[live])
