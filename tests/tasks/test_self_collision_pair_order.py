"""The self-collision floor in pair order (SelfDistanceQuery.compute_in_pair_order and
SelfCollisionAvoidance._floor_terms): the shape pairs within ρ₀ as the pairs come (side a
major, so their keys rise), no sort. Checked against the general path — the same
query's ``compute`` and the base class's ``point_terms`` — along a closed loop whose
pairs enter and leave ρ₀ and swap their distance order, with margins running; and the
lazily built ``last``/``points`` (closest first) against ``compute``'s, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    assert_same_floor,
    count_calls,
    general_path,
    live_rows,
    random_configuration,
    require_kernels,
)

import taskqp
from taskqp.geometry import RobotGeometry, SelfDistanceQuery
from taskqp.terms import Use

EXCLUDE = [("panda_link1", "panda_link3")]
POINT_FIELDS = ("joint_ids_a", "joint_ids_b", "points_a", "points_b", "distances", "normals",
                "shapes_a", "shapes_b")


def _same_points(a, b) -> None:
    assert len(a) == len(b)
    for f in POINT_FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    for f in ("links_a", "links_b", "clearance", "clearance_exact", "penetrating",
              "fallback_normals", "pairs_checked", "two_robots"):
        assert getattr(a, f) == getattr(b, f), f


def _floor(per: str) -> taskqp.SelfCollisionAvoidance:
    task = taskqp.SelfCollisionAvoidance(0.1, 2e-5, hard=True, rho_s=0.02, xi=0.3,
                                         exclude=EXCLUDE, per=per, capacity=4)
    task.serve(Use.QP)
    return task


def _loop(panda, n: int):
    """The configurations of a closed loop folding the hand back past the shoulder (the
    bench's self-collision motion): pairs enter and leave ρ₀."""
    hand = taskqp.PoseTask("panda_hand", [-0.35, 0.25, 0.35], None, kv=1.5, v_max=0.3)
    driver = taskqp.SelfCollisionAvoidance(0.1, 2e-5, hard=True, rho_s=0.02, xi=0.3,
                                           exclude=EXCLUDE, capacity=64)
    ctrl = taskqp.Controller(panda, [hand, driver, taskqp.JointLimits()], solver="qp", dt=0.01)
    q = panda.neutral()
    for k in range(n):
        yield k, q
        q = panda.integrate(q, ctrl.step(q, 0.01 * k), 0.01)


def test_query_rows_in_pair_order_are_computes_rows_by_key_and_last_is_computes(panda
                                                                                ) -> None:
    fast = SelfDistanceQuery(RobotGeometry(panda), 0.1, exclude=EXCLUDE, per="shape")
    slow = SelfDistanceQuery(RobotGeometry(panda), 0.1, exclude=EXCLUDE, per="shape")
    n_s = len(fast.geometry)
    taken = swaps = changes = 0
    last_keys = None
    for _, q in _loop(panda, 300):
        panda.update(q)
        rows = fast.compute_in_pair_order(panda)
        want = slow.compute(panda)
        if rows is None:  # compute ran instead
            _same_points(fast.last, want)
            continue
        taken += 1
        keys = want.shapes_a * n_s + want.shapes_b
        order = np.argsort(keys, kind="stable")
        assert np.array_equal(rows.keys, keys[order])  # the rows by key, rising
        assert not rows.keys.flags.writeable
        assert rows.distances == want.distances[order].tolist()
        assert np.array_equal(rows.normals, want.normals[order])
        assert np.array_equal(rows.points_a, want.points_a[order])
        assert np.array_equal(rows.points_b, want.points_b[order])
        assert np.array_equal(rows.joint_ids_a, want.joint_ids_a[order])
        assert rows.closest == want.distances[0] and rows.clearance == want.clearance
        assert rows.penetrating == want.penetrating
        assert rows.pairs_checked == want.pairs_checked
        swaps += not np.array_equal(order, np.arange(len(order)))
        if last_keys is not None:
            changes += rows.keys is not last_keys
            if np.array_equal(rows.keys, last_keys):
                assert rows.keys is last_keys  # the same pairs: the same read-only array
        last_keys = rows.keys
        _same_points(fast.last, want)  # closest first, built when read
    assert taken > 200 and swaps > 20 and changes > 5


@pytest.mark.parametrize("path", ["numpy", "compiled"])
@pytest.mark.parametrize("per", ["link", "shape"])
def test_floor_terms_in_pair_order_are_point_terms_bit_for_bit(panda, per: str, path: str
                                                               ) -> None:
    """Two floor-only tasks, one in pair order, one through compute and point_terms: the
    same damper (rows, bounds, keys) and logged values, bit for bit on the numpy path (to
    rounding with the compiled pair floor: its sums run in another order, and its margin's
    memory is kept by pair key in the kernel's state), and the same points (read only now
    and then: the pair-order cycles build them lazily); the capacity is raised once."""
    if path == "compiled":
        require_kernels()
    fast, slow = _floor(per), _floor(per)
    if path == "numpy":
        fast._kernels = None
    else:
        assert fast._kernels is not None
    fast.bind(panda)
    slow.bind(panda)
    general_path(slow)
    ran = count_calls(fast, "_floor_terms")
    # every seventh cycle the general path for the fast task too: the margin's memory
    # moves from the kernel's state to FloorMargin and back (pair_floor_handover)
    query = fast.query
    assert query is not None
    in_order = query.compute_in_pair_order
    forced = {"k": -1}

    def sometimes(robot=None, every_pair=False):
        if forced["k"] % 7 == 3:
            query.compute(robot)
            return None
        return in_order(robot, every_pair)

    query.compute_in_pair_order = sometimes  # type: ignore[method-assign]
    margins = handed = fixed = 0
    seen = set()
    for k, q in _loop(panda, 300):
        t = 0.01 * k
        forced["k"] = k
        panda.update(q)
        ca, cb = assert_same_floor(fast, slow, fast.terms(panda, q, t, 0.01),
                                   slow.terms(panda, q, t, 0.01), exact=path == "numpy")
        assert (ca.keys is None) == (cb.keys is None)
        live_keys = live_rows(ca)[3]
        if ca.keys is not None:
            assert np.array_equal(live_keys, cb.keys)
        if k % 5 == 0:
            _same_points(fast.points, slow.points)
        seen.add(cb.C.shape[0])
        fixed += ca.C.shape[0] == len(query.pairs) != cb.C.shape[0]
        margins += fast.errors()["floor_margin"] > 0.0
        handed += k % 7 in (3, 4) and fast.errors()["floor_margin"] > 0.0
    assert len(ran) > 200  # the pair-order path ran
    assert len(seen) >= 3 and margins > 5 and handed > 2
    assert fast.capacity_growths == slow.capacity_growths == 1
    assert fixed > 100  # (grown to every pair: fixed rows, those beyond ρ₀ padding)


def test_pair_kernel_rows_are_the_relative_jacobian_and_a_key_out_of_range_is_kept_nowhere(
        panda) -> None:
    """pair_damper_rows on random witness points: each row is nᵀ(J_a(p_a) − J_b(p_b))
    from robot.point_jacobians (an independent derivation, to rounding) and its bound
    −(γ/dt)(ρ − ρ_s); a second call finds the first call's rows by key for Eq. (4),
    except the row whose key lies outside the state (kept nowhere: no margin, nothing
    written past the state)."""
    require_kernels()
    from taskqp.geometry.damper_kernels import HEAD, kernels, pair_state_size, pair_state_views

    kern = kernels()
    assert kern is not None
    rng = np.random.default_rng(4)
    q = random_configuration(panda, rng)
    panda.update(q)
    nv, k, n_keys = panda.nv, 3, 10
    ja = np.array([7, 5, 6], dtype=np.intp)
    jb = np.array([2, 1, 3], dtype=np.intp)
    pa, pb = rng.normal(scale=0.3, size=(k, 3)), rng.normal(scale=0.3, size=(k, 3))
    rho = np.linalg.norm(pa - pb, axis=1)
    w = np.zeros((k, 10))
    w[:, 0], w[:, 4:7], w[:, 7:10] = rho, pa, pb
    keys = np.array([2, 9, n_keys + 5], dtype=np.int64)
    keys.flags.writeable = False
    from taskqp.tasks.avoidance_points import support_mask

    support = support_mask(panda.model)
    mask_a, mask_b = support.take(ja, 0), support.take(jb, 0)
    st = np.zeros(pair_state_size(nv, n_keys) + 64)  # (+64: a tail the kernel must not touch)
    rate, rho_s = -5.0, 0.02
    st[:HEAD] = (rate, rho_s, 100.0, 0.05, n_keys)
    pair_state_views(st, nv)[1][:] = -1.0  # (no key kept)
    tail = st[pair_state_size(nv, n_keys):].copy()
    J = panda.kinematics.J
    C, lower = np.empty((k, nv)), np.empty(k)
    live = np.zeros(k, dtype=bool)
    kern.pair_damper_rows(w, J, mask_a, mask_b, keys, q, st, C, lower, 1.0, False, np.inf, live)
    assert live.all()
    n = (pa - pb) / rho[:, None]
    want = np.einsum("ki,kin->kn", n, panda.point_jacobians(q, ja, pa)
                     - panda.point_jacobians(q, jb, pb))
    np.testing.assert_allclose(C, want, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(lower, (rho - rho_s) * rate, rtol=1e-15)
    q2 = q + 1e-3
    panda.update(q2)
    w2 = w.copy()
    w2[:, 0] = rho - 0.01  # closer than the rows predict: a remainder on rows kept
    C2, lower2 = np.empty((k, nv)), np.empty(k)
    top, changed = kern.pair_damper_rows(w2, panda.kinematics.J, mask_a, mask_b, keys, q2, st,
                                         C2, lower2, 2.0, True, np.inf, live)
    assert not changed
    rem = C @ (q2 - q) + rho - w2[:, 0]
    m = np.clip(rem, 0.0, 0.05)
    assert m[0] > 0.0 and m[1] > 0.0
    np.testing.assert_allclose(lower2[:2], (w2[:2, 0] - rho_s) * rate + 100.0 * m[:2],
                               rtol=1e-9)
    assert lower2[2] == (w2[2, 0] - rho_s) * rate  # (its key outside the state: no margin)
    assert top == pytest.approx(max(m[:2]), rel=1e-9)
    np.testing.assert_array_equal(st[pair_state_size(nv, n_keys):], tail)
