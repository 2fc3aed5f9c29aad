"""Tests of taskqp.laws against independent derivations of the seed's equations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from taskqp import laws
from taskqp.errors import InputError

SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
SHAPES = st.tuples(st.integers(1, 7), st.integers(1, 9))
DAMPINGS = st.floats(min_value=1e-3, max_value=2.0)


def random_matrix(rng: np.random.Generator, m: int, n: int, rank: int | None = None) -> np.ndarray:
    """A random (m, n) matrix; of the given rank when ``rank`` is set."""
    if rank is None:
        return rng.standard_normal((m, n))
    return rng.standard_normal((m, rank)) @ rng.standard_normal((rank, n))


# ---------------------------------------------------------------- helpers
def hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion product a ⊗ b, scalar-first, written out component by component."""
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return np.array(
        [
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        ]
    )


def conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()  # scipy is scalar-last
    return np.array([w, x, y, z])


def from_wxyz(q: np.ndarray) -> Rotation:
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q)


def flipped_error(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Eq. 3.9 with the S term's sign flipped (the body-frame error, misused)."""
    if q @ qd < 0:
        qd = -qd
    return q[0] * qd[1:] - qd[0] * q[1:] + np.cross(qd[1:], q[1:])


def normal_equation_pinv(J: np.ndarray, lam: float) -> np.ndarray:
    """(JᵀJ + λ²I)⁻¹ Jᵀ — the left form, with an explicit inverse."""
    n = J.shape[1]
    return np.linalg.inv(J.T @ J + lam**2 * np.eye(n)) @ J.T


def svd_damped_pinv(J: np.ndarray, lam: float) -> np.ndarray:
    """V diag(σ / (σ² + λ²)) Uᵀ."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    return Vt.T @ np.diag(s / (s**2 + lam**2)) @ U.T


# ============================================================ damped_pinv
@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, shape=SHAPES, lam=DAMPINGS)
def test_damped_pinv_matches_normal_equations_and_svd(seed, shape, lam):
    rng = np.random.default_rng(seed)
    J = random_matrix(rng, *shape)
    got = laws.damped_pinv(J, lam)
    assert got.shape == (shape[1], shape[0])
    np.testing.assert_allclose(got, svd_damped_pinv(J, lam), rtol=1e-9, atol=1e-10)
    # explicit inverses of matrices with condition number up to ~‖J‖²/λ²:
    # allow rounding differences of that size
    loose = 1e-10 + 1e-14 / lam**2
    np.testing.assert_allclose(got, normal_equation_pinv(J, lam), rtol=1e-9, atol=loose)
    right = J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(shape[0]))  # Eq. 3.6 as written
    np.testing.assert_allclose(got, right, rtol=1e-9, atol=loose)


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, shape=SHAPES, rank_drop=st.integers(0, 3))
def test_damped_pinv_zero_damping_is_moore_penrose(seed, shape, rank_drop):
    m, n = shape
    rng = np.random.default_rng(seed)
    rank = max(min(m, n) - rank_drop, 1)
    A = random_matrix(rng, m, n, rank)
    X = laws.damped_pinv(A, 0.0)
    assert X.shape == (n, m)
    tol = dict(rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(A @ X @ A, A, **tol)  # 1
    np.testing.assert_allclose(X @ A @ X, X, **tol)  # 2
    np.testing.assert_allclose((A @ X).T, A @ X, **tol)  # 3
    np.testing.assert_allclose((X @ A).T, X @ A, **tol)  # 4


def test_damped_pinv_zero_damping_full_row_rank_is_eq_3_3():
    rng = np.random.default_rng(3)
    J = rng.standard_normal((6, 8))
    np.testing.assert_allclose(
        laws.damped_pinv(J, 0), J.T @ np.linalg.inv(J @ J.T), rtol=1e-10, atol=1e-12
    )


def test_damped_pinv_is_bounded_at_a_singularity():
    # two identical rows: singular J Jᵀ; undamped pinv is fine but the damped
    # one must stay bounded by 1/(2λ) even as the rows approach each other.
    lam = 0.05
    for gap in (1e-2, 1e-6, 0.0):
        J = np.array([[1.0, 0.0, 0.0], [1.0, gap, 0.0]])
        Jd = laws.damped_pinv(J, lam)
        assert np.linalg.norm(Jd, 2) <= 1 / (2 * lam) + 1e-9
    J = np.array([[1.0, 0.0, 0.0], [1.0, 1e-6, 0.0]])
    assert np.linalg.norm(laws.damped_pinv(J, 0.0), 2) > 1e5  # the undamped blow-up


def test_damped_pinv_zero_matrix_and_rank_cutoff():
    np.testing.assert_array_equal(laws.damped_pinv(np.zeros((3, 5)), 0.0), np.zeros((5, 3)))
    # rounding-level singular value is treated as zero (lstsq rule), not inverted
    J = np.array([[1.0, 0.0], [0.0, 1e-17]])
    np.testing.assert_allclose(laws.damped_pinv(J, 0.0), np.diag([1.0, 0.0]))


def test_damped_pinv_does_not_modify_input():
    J = np.arange(6.0).reshape(2, 3)
    J0 = J.copy()
    laws.damped_pinv(J, 0.1)
    laws.damped_pinv(J, 0.0)
    np.testing.assert_array_equal(J, J0)


# ==================================================== null_space_projector
@settings(max_examples=40, deadline=None)
@given(seed=SEEDS, shape=SHAPES, lam=st.sampled_from([0.0, 0.01, 0.3]))
def test_null_space_projector(seed, shape, lam):
    rng = np.random.default_rng(seed)
    J = random_matrix(rng, *shape)
    n = shape[1]
    P = laws.null_space_projector(J, lam)
    Jd = svd_damped_pinv(J, lam) if lam > 0 else np.linalg.pinv(J)
    np.testing.assert_allclose(P, np.eye(n) - Jd @ J, rtol=1e-9, atol=1e-9)
    if lam == 0.0:
        np.testing.assert_allclose(J @ P, 0, atol=1e-9)
        np.testing.assert_allclose(P @ P, P, atol=1e-9)
        np.testing.assert_allclose(P, P.T, atol=1e-9)


def test_damped_projector_is_not_exact():
    rng = np.random.default_rng(1)
    J = rng.standard_normal((3, 5)) * 0.05  # small singular values: damping matters
    P = laws.null_space_projector(J, 0.1)
    assert np.abs(J @ P).max() > 1e-3


# ================================================ position / orientation
def test_position_control():
    np.testing.assert_allclose(
        laws.position_control([1.0, 2.0, 3.0], [2.0, 0.0, 3.5], 2.0), [2.0, -4.0, 1.0]
    )
    with pytest.raises(InputError, match="p_desired"):
        laws.position_control([0, 0, 0], [0, 0], 1.0)
    with pytest.raises(InputError, match="kv"):
        laws.position_control([0, 0, 0], [1, 0, 0], -1.0)


@settings(max_examples=100, deadline=None)
@given(seed=SEEDS)
def test_quaternion_error_is_vector_part_of_hamilton_product(seed):
    rng = np.random.default_rng(seed)
    q, qd = random_quat(rng), random_quat(rng)
    e = laws.quaternion_error(q, qd)
    prod = hamilton(qd, conj(q))  # σ_d ⊗ σ⁻¹
    if prod[0] < 0:  # short way: same rotation, scalar part >= 0
        prod = -prod
    np.testing.assert_allclose(e, prod[1:], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seed=SEEDS)
def test_quaternion_error_matches_scipy_world_frame_rotation(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=rng.integers(2**31))
    Rd = Rotation.random(random_state=rng.integers(2**31))
    e = laws.quaternion_error(wxyz(R), wxyz(Rd))
    rv = (Rd * R.inv()).as_rotvec()  # world-frame rotation R_d Rᵀ, angle in [0, π]
    theta = np.linalg.norm(rv)
    np.testing.assert_allclose(e, np.sin(theta / 2) * rv / theta, atol=1e-9)
    # the body-frame error Rᵀ R_d would be a different vector in general
    rv_body = (R.inv() * Rd).as_rotvec()
    if np.linalg.norm(rv - rv_body) > 1e-3:
        assert np.linalg.norm(e - np.sin(theta / 2) * rv_body / theta) > 1e-6


def test_quaternion_error_small_rotation_is_half_rotvec():
    rng = np.random.default_rng(7)
    for _ in range(20):
        R = Rotation.random(random_state=rng.integers(2**31))
        small = rng.standard_normal(3) * 1e-4
        Rd = Rotation.from_rotvec(small) * R  # world-frame perturbation
        e = laws.quaternion_error(wxyz(R), wxyz(Rd))
        np.testing.assert_allclose(e, small / 2, rtol=1e-6, atol=1e-12)


def test_quaternion_error_short_way_flip():
    rng = np.random.default_rng(11)
    for _ in range(20):
        q, qd = random_quat(rng), random_quat(rng)
        e = laws.quaternion_error(q, qd)
        np.testing.assert_allclose(laws.quaternion_error(q, -qd), e, atol=1e-14)
        np.testing.assert_allclose(laws.quaternion_error(-q, qd), e, atol=1e-14)
    # desired = 270° about z from identity: the short way is −90° about z
    theta = 1.5 * np.pi
    qd = np.array([np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)])
    assert qd[0] < 0
    e = laws.quaternion_error([1.0, 0, 0, 0], qd)
    np.testing.assert_allclose(e, [0.0, 0.0, -np.sin(np.pi / 4)], atol=1e-12)


def test_quaternion_error_zero_at_goal():
    rng = np.random.default_rng(5)
    q = random_quat(rng)
    np.testing.assert_allclose(laws.quaternion_error(q, q), 0, atol=1e-15)
    np.testing.assert_allclose(laws.quaternion_error(q, -q), 0, atol=1e-15)


def test_quaternion_error_rejects_bad_quaternions():
    with pytest.raises(InputError, match="quat_desired"):
        laws.quaternion_error([1, 0, 0, 0], [1, 1, 0, 0])
    with pytest.raises(InputError, match="quat"):
        laws.quaternion_error([0, 0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(InputError, match="quat"):
        laws.quaternion_error([1, 0, 0], [1, 0, 0, 0])
    with pytest.raises(InputError, match="quat"):
        laws.quaternion_error([np.nan, 0, 0, 0], [1, 0, 0, 0])


def test_orientation_control_and_stacking():
    rng = np.random.default_rng(2)
    q, qd = random_quat(rng), random_quat(rng)
    w = laws.orientation_control(q, qd, 3.0)
    np.testing.assert_allclose(w, 3.0 * laws.quaternion_error(q, qd))
    x = laws.stacked_velocity([1.0, 2.0, 3.0], w)
    assert x.shape == (6,)
    np.testing.assert_array_equal(x[:3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(x[3:], w)
    with pytest.raises(InputError, match="omega"):
        laws.stacked_velocity([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(InputError, match="kw"):
        laws.orientation_control(q, qd, -1.0)


def _closed_loop(err, R0: Rotation, qd: np.ndarray, kw=2.0, dt=0.01, steps=1500) -> float:
    """Integrate Ṙ = S(ω) R, ω = kw err(q, q_d), with the exact exponential map."""
    R = R0
    for _ in range(steps):
        omega = kw * err(wxyz(R), qd)
        R = Rotation.from_rotvec(omega * dt) * R  # world-frame ω: left-multiply
    return (from_wxyz(qd) * R.inv()).magnitude()


@pytest.mark.slow
@pytest.mark.parametrize("goal_angle_deg", [120.0, 170.0])
def test_closed_loop_converges_and_flipped_sign_does_not(goal_angle_deg):
    rng = np.random.default_rng(int(goal_angle_deg))
    axis = np.array([0.3, -0.5, 0.8])
    Rd = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(goal_angle_deg))
    qd = wxyz(Rd)
    starts = [Rotation.random(random_state=rng.integers(2**31)) for _ in range(12)]
    good = [_closed_loop(laws.quaternion_error, R0, qd) for R0 in starts]
    assert max(good) < 1e-4, good
    bad = [_closed_loop(flipped_error, R0, qd) for R0 in starts]
    # the wrong-frame law is unstable around R_d for goals beyond 90°
    assert min(bad) > 0.1, bad


# ========================================================= bound_velocity
VECS = hnp.arrays(
    np.float64, st.integers(1, 6), elements=st.floats(-100, 100, allow_subnormal=False)
)


@settings(max_examples=200, deadline=None)
@given(v=VECS, v_max=st.floats(1e-3, 50.0))
def test_bound_velocity(v, v_max):
    out = laws.bound_velocity(v, v_max)
    peak = np.abs(v).max()
    if peak > v_max:
        np.testing.assert_allclose(np.abs(out).max(), v_max, rtol=1e-12)
        np.testing.assert_allclose(out * peak, v * v_max, rtol=1e-12, atol=1e-12)
    else:
        np.testing.assert_array_equal(out, v)
    assert np.all(np.sign(out) == np.sign(v))


def test_bound_velocity_uses_max_abs_not_norm():
    np.testing.assert_array_equal(laws.bound_velocity([3.0, -4.0, 0.0], 4.0), [3.0, -4.0, 0.0])
    np.testing.assert_allclose(laws.bound_velocity([3.0, -4.0, 0.0], 2.0), [1.5, -2.0, 0.0])
    np.testing.assert_array_equal(laws.bound_velocity([30.0, 0.0, 0.0], None), [30.0, 0, 0])
    v = np.array([1.0, 5.0, -2.0])
    laws.bound_velocity(v, 1.0)
    np.testing.assert_array_equal(v, [1.0, 5.0, -2.0])  # input not modified


@pytest.mark.parametrize("v_max", [0.0, -1.0, np.nan, np.inf])
def test_bound_velocity_rejects_bad_v_max(v_max):
    with pytest.raises(InputError, match="v_max"):
        laws.bound_velocity([1.0, 2.0], v_max)


# ================================================== repulsion (3.16/3.17)
RHO0, MU = 0.3, 2e-4


@settings(max_examples=200, deadline=None)
@given(rho=st.floats(min_value=2e-3, max_value=0.299))
def test_repulsive_speed_is_negative_potential_derivative(rho):
    h = 1e-7 * rho
    dU = (
        laws.repulsive_potential(rho + h, RHO0, MU) - laws.repulsive_potential(rho - h, RHO0, MU)
    ) / (2 * h)
    speed = laws.repulsive_speed(rho, RHO0, MU)
    np.testing.assert_allclose(speed, -dU, rtol=1e-5)
    assert speed > 0


def test_repulsion_values_beyond_and_at_rho0():
    assert laws.repulsive_speed(0.5, 1.0, 2.0) == pytest.approx(8.0)
    assert laws.repulsive_potential(0.5, 1.0, 2.0) == pytest.approx(1.0)
    for rho in (RHO0, RHO0 * 1.0001, 1.0, 1e9, np.inf):
        assert laws.repulsive_speed(rho, RHO0, MU) == 0.0
        assert laws.repulsive_potential(rho, RHO0, MU) == 0.0
    # continuous at rho0 from below
    for f in (laws.repulsive_speed, laws.repulsive_potential):
        assert f(RHO0 * (1 - 1e-9), RHO0, MU) == pytest.approx(0.0, abs=1e-9)
    assert laws.repulsive_speed(RHO0 * (1 - 1e-3), RHO0, MU) > 0


def test_repulsion_is_vectorised_and_monotone():
    rho = np.linspace(-0.1, 0.5, 301).reshape(7, 43)
    s = laws.repulsive_speed(rho, RHO0, MU)
    U = laws.repulsive_potential(rho, RHO0, MU)
    assert s.shape == rho.shape and U.shape == rho.shape
    for idx in [(0, 0), (3, 17), (6, 42)]:
        assert s[idx] == laws.repulsive_speed(float(rho[idx]), RHO0, MU)
        assert U[idx] == laws.repulsive_potential(float(rho[idx]), RHO0, MU)
    flat = laws.repulsive_speed(np.sort(rho.ravel()), RHO0, MU)
    assert np.all(np.diff(flat) <= 0)
    assert isinstance(laws.repulsive_speed(0.1, RHO0, MU), float)


def test_repulsion_contact_and_penetration_are_finite():
    floor = laws.repulsive_speed(laws.RHO_MIN, RHO0, MU)
    expected = MU * (1 / laws.RHO_MIN - 1 / RHO0) / laws.RHO_MIN**2
    assert floor == pytest.approx(expected)
    for rho in (0.0, -0.05, 5e-4):
        assert laws.repulsive_speed(rho, RHO0, MU) == floor
        assert np.isfinite(laws.repulsive_potential(rho, RHO0, MU))
    assert laws.repulsive_speed(0.0, RHO0, MU, rho_min=0.01) == pytest.approx(
        MU * (1 / 0.01 - 1 / RHO0) / 0.01**2
    )


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(rho0=0.0, mu=1.0), "rho0"),
        (dict(rho0=-1.0, mu=1.0), "rho0"),
        (dict(rho0=0.3, mu=-1.0), "mu"),
        (dict(rho0=0.3, mu=1.0, rho_min=0.0), "rho_min"),
        (dict(rho0=0.3, mu=1.0, rho_min=0.5), "rho_min"),
    ],
)
def test_repulsion_rejects_bad_parameters(kwargs, name):
    for f in (laws.repulsive_speed, laws.repulsive_potential):
        with pytest.raises(InputError, match=name):
            f(0.1, **kwargs)


def test_repulsion_rejects_nan_rho():
    with pytest.raises(InputError, match="rho"):
        laws.repulsive_speed(np.array([0.1, np.nan]), RHO0, MU)


# ========================================================= null_space_law
def explicit_eq_3_18(J, x, avoidance, lam):
    def pinv(A):
        A = np.atleast_2d(A)
        if lam == 0:
            return np.linalg.pinv(A)
        return A.T @ np.linalg.inv(A @ A.T + lam**2 * np.eye(len(A)))

    JG = pinv(J)
    P = np.eye(J.shape[1]) - JG @ J
    q = JG @ x
    for Jo, xo in avoidance:
        q = q + P @ pinv(Jo) @ np.atleast_1d(xo)
    return q


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, n=st.integers(4, 9), lam=st.sampled_from([0.0, 0.01, 0.2]),
       k=st.integers(0, 4))
def test_null_space_law_matches_explicit_formula(seed, n, lam, k):
    rng = np.random.default_rng(seed)
    m = min(n - 1, 6) if n > 1 else 1
    J = rng.standard_normal((m, n))
    x = rng.standard_normal(m)
    avoidance = []
    for i in range(k):
        rows = 3 if i % 2 == 0 else 1
        avoidance.append((rng.standard_normal((rows, n)), rng.standard_normal(rows)))
    got = laws.null_space_law(J, x, avoidance, lam)
    np.testing.assert_allclose(got, explicit_eq_3_18(J, x, avoidance, lam), rtol=1e-8, atol=1e-9)
    if lam == 0.0:  # full-row-rank goal, undamped: goal velocity exactly achieved
        np.testing.assert_allclose(J @ got, x, atol=1e-9)


def test_null_space_law_empty_avoidance_and_1d_rows():
    rng = np.random.default_rng(4)
    J, x = rng.standard_normal((6, 8)), rng.standard_normal(6)
    np.testing.assert_allclose(
        laws.null_space_law(J, x, [], 0.05), normal_equation_pinv(J, 0.05) @ x, atol=1e-12
    )
    row, xo = rng.standard_normal(8), 0.7
    a = laws.null_space_law(J, x, [(row, xo)], 0.0)
    b = laws.null_space_law(J, x, [(row.reshape(1, 8), np.array([xo]))], 0.0)
    np.testing.assert_allclose(a, b)
    assert np.linalg.norm(a - laws.null_space_law(J, x, [], 0.0)) > 1e-6


def test_null_space_law_avoidance_changes_only_null_space_motion():
    rng = np.random.default_rng(8)
    J, x = rng.standard_normal((6, 8)), rng.standard_normal(6)
    Jo, xo = rng.standard_normal((3, 8)), rng.standard_normal(3)
    q0 = laws.null_space_law(J, x, [], 0.0)
    q1 = laws.null_space_law(J, x, [(Jo, xo)], 0.0)
    np.testing.assert_allclose(J @ q1, J @ q0, atol=1e-10)
    assert np.linalg.norm(q1 - q0) > 1e-3


def test_null_space_law_rejects_bad_inputs():
    J, x = np.eye(3, 5), np.zeros(3)
    with pytest.raises(InputError, match="damping"):
        laws.null_space_law(J, x, [], -0.1)
    with pytest.raises(InputError, match="xdot_goal"):
        laws.null_space_law(J, np.zeros(4), [], 0.1)
    with pytest.raises(InputError, match="J_goal"):
        laws.null_space_law(np.zeros(5), x, [], 0.1)
    with pytest.raises(InputError, match=r"avoidance\[0\] J_O"):
        laws.null_space_law(J, x, [(np.zeros((3, 4)), np.zeros(3))], 0.1)
    with pytest.raises(InputError, match=r"avoidance\[1\] xdot_O"):
        laws.null_space_law(J, x, [(np.zeros((3, 5)), np.zeros(3)),
                                   (np.zeros((3, 5)), np.zeros(2))], 0.1)
    with pytest.raises(InputError, match=r"avoidance\[0\]"):
        laws.null_space_law(J, x, [np.zeros(3)], 0.1)


# ====================================================== task_priority_law
def explicit_task_priority(J1, x1, J2, x2):
    J1p = np.linalg.pinv(J1, rcond=1e-12)
    P1 = np.eye(J1.shape[1]) - J1p @ J1
    return J1p @ x1 + np.linalg.pinv(J2 @ P1, rcond=1e-10) @ (x2 - J2 @ J1p @ x1)


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, n=st.integers(4, 10), m1=st.integers(1, 6), m2=st.integers(1, 3))
def test_task_priority_undamped_matches_formula(seed, n, m1, m2):
    m1 = min(m1, n - 1)
    rng = np.random.default_rng(seed)
    J1, x1 = rng.standard_normal((m1, n)), rng.standard_normal(m1)
    J2, x2 = rng.standard_normal((m2, n)), rng.standard_normal(m2)
    q = laws.task_priority_law(J1, x1, J2, x2, 0.0)
    np.testing.assert_allclose(q, explicit_task_priority(J1, x1, J2, x2), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(J1 @ q, x1, atol=1e-8)  # primary always met
    if m1 + m2 <= n:  # null space large enough: secondary met exactly too
        np.testing.assert_allclose(J2 @ q, x2, atol=1e-7)
    else:  # secondary least squares within the null space
        N = np.linalg.svd(J1)[2][m1:].T
        z = np.linalg.lstsq(J2 @ N, x2 - J2 @ np.linalg.pinv(J1) @ x1, rcond=None)[0]
        best = np.linalg.norm(J2 @ (np.linalg.pinv(J1) @ x1 + N @ z) - x2)
        assert np.linalg.norm(J2 @ q - x2) <= best + 1e-8


@settings(max_examples=40, deadline=None)
@given(seed=SEEDS, lam=DAMPINGS)
def test_task_priority_damped_matches_formula(seed, lam):
    rng = np.random.default_rng(seed)
    J1, x1 = rng.standard_normal((6, 8)), rng.standard_normal(6)
    J2, x2 = rng.standard_normal((3, 8)), rng.standard_normal(3)
    J1d = svd_damped_pinv(J1, lam)
    P = np.eye(8) - np.linalg.pinv(J1) @ J1  # exact projector (singularity-robust form)
    expected = J1d @ x1 + svd_damped_pinv(J2 @ P, lam) @ (x2 - J2 @ J1d @ x1)
    got = laws.task_priority_law(J1, x1, J2, x2, lam)
    # the test forms J2 P explicitly: its rounding (≈1e-16·‖J‖) in the zero
    # singular direction is amplified by up to 1/λ² in σ/(σ²+λ²)
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-10 + 1e-12 / lam**2)
    # the secondary term lies in null(J1): the primary velocity is J̃1 ẋ1's
    np.testing.assert_allclose(J1 @ got, J1 @ (J1d @ x1), atol=1e-9)


def test_task_priority_meets_secondary_where_eq_3_18_does_not():
    rng = np.random.default_rng(21)
    n = 8
    J1, x1 = rng.standard_normal((3, n)), rng.standard_normal(3)
    J2, x2 = rng.standard_normal((3, n)), rng.standard_normal(3)
    q_tp = laws.task_priority_law(J1, x1, J2, x2, 0.0)
    q_ns = laws.null_space_law(J1, x1, [(J2, x2)], 0.0)
    np.testing.assert_allclose(J1 @ q_tp, x1, atol=1e-10)
    np.testing.assert_allclose(J1 @ q_ns, x1, atol=1e-10)
    np.testing.assert_allclose(J2 @ q_tp, x2, atol=1e-10)
    assert np.linalg.norm(J2 @ q_ns - x2) > 0.1 * np.linalg.norm(x2)


def test_task_priority_eight_dof_pose_task_collision_line():
    # 8-DOF, 6-D pose task: 2-D null space. A 3-D ẋ_O cannot be met, but the
    # 1-D task along the collision line (nᵀ J_O) can.
    rng = np.random.default_rng(13)
    J, x = rng.standard_normal((6, 8)), rng.standard_normal(6)
    Jo = rng.standard_normal((3, 8))
    nrm = np.array([0.0, 0.6, 0.8])
    speed = 0.4
    q3 = laws.task_priority_law(J, x, Jo, speed * nrm, 0.0)
    assert np.linalg.norm(Jo @ q3 - speed * nrm) > 1e-3
    q1 = laws.task_priority_law(J, x, nrm @ Jo, [speed], 0.0)
    assert nrm @ Jo @ q1 == pytest.approx(speed, abs=1e-10)
    np.testing.assert_allclose(J @ q1, x, atol=1e-10)
    q1_ns = laws.null_space_law(J, x, [(nrm @ Jo, speed)], 0.0)
    assert abs(nrm @ Jo @ q1_ns - speed) > 1e-3


def test_task_priority_square_primary_ignores_secondary():
    rng = np.random.default_rng(2)
    J, x = rng.standard_normal((5, 5)), rng.standard_normal(5)
    q = laws.task_priority_law(J, x, rng.standard_normal((2, 5)), [1.0, 2.0], 0.0)
    np.testing.assert_allclose(q, np.linalg.solve(J, x), atol=1e-10)


def test_task_priority_rejects_bad_inputs():
    J, x = np.eye(3, 5), np.zeros(3)
    with pytest.raises(InputError, match="J_secondary"):
        laws.task_priority_law(J, x, np.zeros((2, 4)), np.zeros(2), 0.0)
    with pytest.raises(InputError, match="xdot_secondary"):
        laws.task_priority_law(J, x, np.zeros((2, 5)), np.zeros(3), 0.0)
    with pytest.raises(InputError, match="damping"):
        laws.task_priority_law(J, x, np.zeros((2, 5)), np.zeros(2), -1e-3)


# ============================================================ bad inputs
@pytest.mark.parametrize("damping", [-0.01, np.nan, np.inf, "a", None, True])
def test_damping_rejected(damping):
    with pytest.raises(InputError, match="damping"):
        laws.damped_pinv(np.eye(2), damping)
    with pytest.raises(InputError, match="damping"):
        laws.null_space_projector(np.eye(2), damping)


@pytest.mark.parametrize("J", [np.zeros(3), np.zeros((2, 2, 2)), [["a", "b"]]])
def test_damped_pinv_rejects_non_matrices(J):
    with pytest.raises(InputError, match="J"):
        laws.damped_pinv(J, 0.1)


def test_damped_pinv_nan_undamped_raises_input_error():
    with pytest.raises(InputError):
        laws.damped_pinv(np.array([[np.nan, 1.0]]), 0.0)
