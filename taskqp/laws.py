"""The seed's equations (3.3-3.18) as small, pure numpy functions.

Nothing here knows about pinocchio, robots or tasks: every function takes
plain arrays and returns a new float64 array (or a float). They are called
once per control cycle with small matrices, so argument checks are kept
light: shapes and the signs of scalar parameters are checked and raise
:class:`taskqp.errors.InputError` naming the argument; the *contents* of
arrays (NaN/inf) are not scanned, except where a NaN would otherwise be
silently turned into a plausible number.

Units: metres, radians, seconds. Quaternions are scalar-first ``(w, x, y, z)``.
A Jacobian ``J`` is an ``(m, n)`` matrix mapping joint velocities ``q̇``
(n,) to task velocities ``ẋ`` (m,); a pose Jacobian has rows
``[linear (3); angular (3)]``, world-aligned.

Equations (numbers as in the seed, chapter 3):

* 3.3  ``J⁺ = Jᵀ (J Jᵀ)⁻¹`` right pseudo-inverse (here: Moore-Penrose in general)
* 3.5/3.6 ``J̃ = Jᵀ (J Jᵀ + λ² I)⁻¹`` damped right pseudo-inverse
* 3.7  ``q̇ = J̃ ẋ + (I − J̃ J) z``
* 3.8  ``ṗ = k_v (p_d − p)``
* 3.9  ``e_O = η ε_d − η_d ε − S(ε_d) ε``
* 3.10 ``ω = k_w e_O``
* 3.11 ``ẋ = [ṗ; ω]`` (and :func:`pose_velocity`: 3.8–3.13 fused for the control loop)
* 3.12/3.13 ``v ← v v_max / max|v|`` when ``max|v| > v_max``
* 3.16 ``U = ½ µ (1/ρ − 1/ρ₀)²`` for ``ρ ≤ ρ₀``, else 0
* 3.17 ``|ẋ_O| = µ (1/ρ − 1/ρ₀) / ρ²`` for ``ρ ≤ ρ₀``, else 0
* 3.18 ``q̇ = J̃_G ẋ + Σᵢ (I − J̃_G J_G) J̃_Oi ẋ_Oi``

plus the classical task-priority law (Maciejewski & Klein 1985; Chiaverini
1997) ``q̇ = J̃ ẋ + (J_O P)~ (ẋ_O − J_O J̃ ẋ)``, ``P = I − J̃ J``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg.lapack import dposv as _dposv

from taskqp.errors import InputError
from taskqp.validation import as_float, float_array, matrix_view, quaternion_view, vector_view

__all__ = [
    "MAX_CONDITION",
    "RHO_MIN",
    "bound_floats",
    "bound_velocity",
    "damped_pinv",
    "null_space_law",
    "null_space_projector",
    "orientation_control",
    "pose_velocity",
    "position_control",
    "quaternion_error",
    "quaternion_error_floats",
    "repulsive_potential",
    "repulsive_speed",
    "stacked_velocity",
    "task_priority_law",
    "well_conditioned",
]

#: Default floor (m) applied to the distance ρ in Eqs. 3.16/3.17, so that
#: contact (ρ = 0) and penetration (ρ < 0) give a large but finite repulsion.
RHO_MIN = 1e-3

_EPS = float(np.finfo(np.float64).eps)


#: Largest bound tr H / d on the condition number of H = AᵀA + dI (every eigenvalue in
#: [d, tr H]) for which a Cholesky solve is trusted to ~1e-8 relative (:func:`well_conditioned`).
MAX_CONDITION = 1e8


# ------------------------------------------------------ Eqs 3.3, 3.5-3.7
def well_conditioned(H: np.ndarray, d: float, diagonal: np.ndarray | None = None) -> bool:
    """Whether ``H`` (symmetric, every eigenvalue ≥ ``d`` > 0, as AᵀA + dI) satisfies
    tr H ≤ :data:`MAX_CONDITION` · d: its condition number is then at most that bound and a
    Cholesky solve loses at most that factor of the machine precision. False for NaN.
    ``diagonal``: a view of H's diagonal a caller keeps (the same test, without taking
    the view each call)."""
    trace: float = sum((H.diagonal() if diagonal is None else diagonal).tolist())
    return trace <= MAX_CONDITION * d


def spd_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve ``A X = B`` for symmetric positive definite ``A`` (Cholesky, LAPACK dposv).

    ``J Jᵀ + λ² I`` with λ > 0 is SPD; Cholesky is the stable and cheap
    choice (about 1 µs from Python for 6×6, a quarter of ``np.linalg.solve``).
    Falls back to an LU solve if the factorisation fails (A not numerically
    positive definite).
    """
    if A.shape[0] == 0:
        return np.zeros(B.shape)
    X: np.ndarray
    _, X, info = _dposv(A, B)
    if info != 0:
        try:
            return np.linalg.solve(A, B)
        except np.linalg.LinAlgError:  # singular: the least-squares solution
            X = np.linalg.lstsq(A, B, rcond=None)[0]
    return X


def _pinv_svd(J: np.ndarray) -> np.ndarray:
    """Moore-Penrose pseudo-inverse with lstsq's rank rule.

    Singular values below ``max(m, n) · eps · σ_max`` are treated as zero
    (the default of ``np.linalg.lstsq`` and of MATLAB's ``pinv``; numpy's
    ``pinv`` default of ``1e-15 · σ_max`` keeps rounding noise as rank).
    """
    m, n = J.shape
    if m == 0 or n == 0:
        return np.zeros((n, m))
    try:
        U, s, Vt = np.linalg.svd(J, full_matrices=False)
    except np.linalg.LinAlgError:
        raise InputError("J: singular value decomposition failed (NaN or inf in J?)") from None
    tol = max(m, n) * _EPS * s[0]
    r = int(np.count_nonzero(s > tol))
    if r == 0:
        return np.zeros((n, m))
    pinv: np.ndarray = (Vt[:r].T / s[:r]) @ U[:, :r].T
    return pinv


def damped_pinv(J: ArrayLike, damping: float) -> np.ndarray:
    """Damped right pseudo-inverse ``J̃ = Jᵀ (J Jᵀ + λ² I)⁻¹`` (Eq. 3.6).

    Parameters
    ----------
    J : (m, n) array
        Task Jacobian (units: task velocity per joint velocity).
    damping : float
        λ >= 0, in the units of the singular values of ``J`` (m/rad for a
        linear Jacobian of a revolute arm). ``λ = 0`` gives Eq. 3.3, computed
        as the Moore-Penrose pseudo-inverse (SVD, rank cut-off
        ``max(m, n)·eps·σ_max`` as in ``np.linalg.lstsq``), so it is also
        defined for rank-deficient ``J``.

    Returns
    -------
    (n, m) array
        For ``λ > 0`` the result is obtained with a linear solve of the
        smaller of the two (equivalent) normal systems,
        ``(J Jᵀ + λ² I) X = J`` (m <= n) or ``(Jᵀ J + λ² I) X = Jᵀ`` (m > n),
        never with an explicit inverse. Its singular values are
        ``σ / (σ² + λ²) <= 1 / (2λ)``: bounded near singularities.

    Raises
    ------
    InputError
        ``J`` not 2-D, ``damping`` negative or not finite.
    """
    J = matrix_view("J", J)
    lam = as_float("damping", damping, minimum=0.0)
    if lam * lam == 0.0:  # λ = 0, or so small that λ² underflows: Eq. 3.3
        return _pinv_svd(J)
    m, n = J.shape
    lam2 = lam * lam
    if m <= n:
        A = J @ J.T
        A.flat[:: m + 1] += lam2
        return spd_solve(A, J).T
    A = J.T @ J
    A.flat[:: n + 1] += lam2
    return spd_solve(A, J.T)


def _damped_apply(J: np.ndarray, x: np.ndarray, lam: float) -> np.ndarray:
    """``J̃ x`` (Eq. 3.6 applied to a vector) without forming ``J̃``; J checked by caller."""
    m, n = J.shape
    out: np.ndarray
    if lam * lam == 0.0:  # λ = 0, or so small that λ² underflows: Eq. 3.3
        out = _pinv_svd(J) @ x
        return out
    lam2 = lam * lam
    if m == 1:  # one row (e.g. along a collision line): a scalar division
        row = J[0]
        out = row * (float(x[0]) / (float(row @ row) + lam2))
        return out
    if m <= n:
        A = J @ J.T
        A.flat[:: m + 1] += lam2
        out = J.T @ spd_solve(A, x)
        return out
    A = J.T @ J
    A.flat[:: n + 1] += lam2
    return spd_solve(A, J.T @ x)


def null_space_projector(J: ArrayLike, damping: float) -> np.ndarray:
    """``P = I − J̃ J`` (Eq. 3.7), (n, n), dimensionless.

    With ``damping = 0`` it is the orthogonal projector onto the null space
    of ``J`` (``J P = 0``, ``P² = P = Pᵀ``). With damping > 0 it is *not* an
    exact projector: ``J P = λ² (J Jᵀ + λ² I)⁻¹ J ≠ 0``.
    """
    J = matrix_view("J", J)
    P: np.ndarray = damped_pinv(J, damping) @ J
    np.negative(P, out=P)
    P.flat[:: J.shape[1] + 1] += 1.0
    return P


# --------------------------------------------------------- Eqs 3.8-3.13
def position_control(p: ArrayLike, p_desired: ArrayLike, kv: float) -> np.ndarray:
    """Proportional position controller ``ṗ = k_v (p_d − p)`` (Eq. 3.8).

    ``p``, ``p_desired`` in m, same 1-D shape (normally (3,)); ``kv >= 0`` in
    1/s; returns ``ṗ`` in m/s.
    """
    p = vector_view("p", p)
    p_desired = vector_view("p_desired", p_desired, p.shape[0])
    gain = as_float("kv", kv, minimum=0.0)
    pdot: np.ndarray = gain * (p_desired - p)
    return pdot


def quaternion_error(quat: ArrayLike, quat_desired: ArrayLike) -> np.ndarray:
    """Orientation error ``e_O = η ε_d − η_d ε − S(ε_d) ε`` (Eq. 3.9), (3,).

    ``quat = σ = (η, ε)`` is the current and ``quat_desired = σ_d = (η_d, ε_d)``
    the desired orientation, unit quaternions, scalar-first ``(w, x, y, z)``
    (norm within ~1e-6 of one, else InputError). ``S(a) b = a × b``.

    ``e_O`` is the vector part of ``σ_d ⊗ σ⁻¹`` (the rotation ``R_d Rᵀ``
    that takes the current to the desired orientation, expressed in the
    world frame): ``e_O = sin(θ/2) u`` for that rotation's angle θ and unit
    axis u. So ``ω = k_w e_O`` (Eq. 3.10) is a world-frame angular velocity
    and ``Ṙ = S(ω) R`` converges to ``R_d``. When ``σ · σ_d < 0``, ``σ_d``
    is negated first (same rotation), so θ <= π: the error points the short
    way round. Dimensionless (|e_O| <= 1).
    """
    q = quaternion_view("quat", quat)
    qd = quaternion_view("quat_desired", quat_desired)
    return _quaternion_error(q, qd)


def _quaternion_error(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Eq. 3.9 on already validated unit quaternions (the hot-path kernel)."""
    return np.array(quaternion_error_floats(q.tolist(), qd.tolist()))


def quaternion_error_floats(q: list[float], qd: list[float]) -> list[float]:
    """Eq. 3.9 on plain floats ``(w, x, y, z)``: ``η ε_d − η_d ε − ε_d × ε``.

    The unchecked kernel of :func:`quaternion_error` for callers that
    validated their unit quaternions once (a task in the control loop).
    """
    w, x, y, z = q
    wd, xd, yd, zd = qd
    if w * wd + x * xd + y * yd + z * zd < 0.0:
        wd, xd, yd, zd = -wd, -xd, -yd, -zd
    return [
        w * xd - wd * x - (yd * z - zd * y),
        w * yd - wd * y - (zd * x - xd * z),
        w * zd - wd * z - (xd * y - yd * x),
    ]


def bound_floats(v: list[float], v_max: float | None) -> list[float]:
    """Eqs. 3.12/3.13 on plain floats: ``v · v_max / max|vᵢ|`` when ``max|vᵢ| > v_max``.

    The unchecked kernel of :func:`bound_velocity` (``v_max`` > 0 or None).
    """
    if v_max is None or not v:
        return v
    peak = max(map(abs, v))
    if peak > v_max:
        s = v_max / peak
        return [c * s for c in v]
    return v


def orientation_control(quat: ArrayLike, quat_desired: ArrayLike, kw: float) -> np.ndarray:
    """Proportional orientation controller ``ω = k_w e_O`` (Eq. 3.10).

    ``kw >= 0`` in rad/s per unit of ``e_O``; returns the world-frame angular
    velocity (rad/s), (3,). See :func:`quaternion_error`.
    """
    gain = as_float("kw", kw, minimum=0.0)
    return gain * quaternion_error(quat, quat_desired)


def stacked_velocity(pdot: ArrayLike, omega: ArrayLike) -> np.ndarray:
    """Task velocity ``ẋ = [ṗ; ω]`` (Eq. 3.11), (6,): m/s then rad/s."""
    pdot = vector_view("pdot", pdot, 3)
    omega = vector_view("omega", omega, 3)
    return np.concatenate((pdot, omega))


def bound_velocity(v: ArrayLike, v_max: float | None) -> np.ndarray:
    """Bound a velocity by its largest component (Eqs. 3.12/3.13).

    ``v ← v · v_max / max|v|`` when ``max|v| > v_max`` (max-abs of the
    components, *not* the Euclidean norm), else ``v`` unchanged; the
    direction is kept. ``v_max > 0`` in the units of ``v`` (m/s for ṗ,
    rad/s for ω); ``v_max = None`` means no bound.

    Returns a float64 array; when no scaling is needed this may be the
    input array itself (no copy), so do not modify the result in place
    if you still need ``v``.
    """
    arr = float_array("v", v)
    if v_max is None or arr.size == 0:
        return arr
    vmax = as_float("v_max", v_max, minimum=0.0, strict=True)
    if np.isnan(arr).any():
        raise InputError("v: contains NaN")
    return _bound(arr, vmax)


def _bound(v: np.ndarray, v_max: float | None) -> np.ndarray:
    """Eqs. 3.12/3.13 on a validated array and bound (the hot-path kernel)."""
    if v_max is None:
        return v
    peak = float(np.max(np.abs(v)))
    return v * (v_max / peak) if peak > v_max else v


def pose_velocity(
    p: ArrayLike,
    quat: ArrayLike | None,
    p_desired: ArrayLike,
    quat_desired: ArrayLike | None,
    kv: float,
    kw: float,
    v_max: float | None = None,
    w_max: float | None = None,
    feedforward: ArrayLike | None = None,
    *,
    check: bool = True,
) -> np.ndarray:
    """End-effector path control velocity, Eqs. 3.8–3.13 in one call.

    ``ẋ = [bound(k_v (p_d − p) + ṗ_ff, v_max); bound(k_w e_O + ω_ff, w_max)]``
    (m/s; rad/s), the orientation rows only when both quaternions are given.
    ``feedforward`` is an optional [ṗ_ff; ω_ff] of the goal's own motion (3 or
    6 values; None = the source's law exactly). Equal to composing
    :func:`position_control`, :func:`orientation_control`,
    :func:`bound_velocity` and :func:`stacked_velocity`; ``check=False`` skips
    the argument checks for callers that validated once (a task in the
    control loop).
    """
    if check:
        p = vector_view("p", p, 3)
        p_desired = vector_view("p_desired", p_desired, 3)
        kv = as_float("kv", kv, minimum=0.0)
        kw = as_float("kw", kw, minimum=0.0)
        if v_max is not None:
            v_max = as_float("v_max", v_max, minimum=0.0, strict=True)
        if w_max is not None:
            w_max = as_float("w_max", w_max, minimum=0.0, strict=True)
        if (quat is None) != (quat_desired is None):
            raise InputError("quat, quat_desired: give both or neither")
        if quat is not None:
            quat = quaternion_view("quat", quat)
            quat_desired = quaternion_view("quat_desired", quat_desired)
        if feedforward is not None:
            feedforward = vector_view("feedforward", feedforward, 3 if quat is None else 6)
    # six components: plain floats and one array at the end beat a dozen tiny numpy ops
    x, y, z = np.asarray(p, dtype=np.float64).tolist()
    xd, yd, zd = np.asarray(p_desired, dtype=np.float64).tolist()
    pdot = [kv * (xd - x), kv * (yd - y), kv * (zd - z)]
    ff = None if feedforward is None else np.asarray(feedforward, dtype=np.float64).tolist()
    if ff is not None:
        pdot = [a + b for a, b in zip(pdot, ff, strict=False)]
    pdot = bound_floats(pdot, v_max)
    if quat is None:
        return np.array(pdot)
    e = quaternion_error_floats(
        np.asarray(quat, dtype=np.float64).tolist(),
        np.asarray(quat_desired, dtype=np.float64).tolist(),
    )
    omega = [kw * e[0], kw * e[1], kw * e[2]]
    if ff is not None:
        omega = [a + b for a, b in zip(omega, ff[3:], strict=True)]
    return np.array(pdot + bound_floats(omega, w_max))


# --------------------------------------------------------- Eqs 3.16/3.17
def _repulsion_terms(
    rho: ArrayLike, rho0: float, mu: float, rho_min: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """(clamped ρ, max(1/ρ − 1/ρ₀, 0), µ) after checking the parameters."""
    r0 = as_float("rho0", rho0, minimum=0.0, strict=True)
    m = as_float("mu", mu, minimum=0.0)
    rmin = as_float("rho_min", rho_min, minimum=0.0, strict=True)
    if rmin >= r0:
        raise InputError(f"rho_min: must be < rho0 ({r0:g}), got {rmin:g}")
    r = float_array("rho", rho)
    if np.isnan(r).any():
        raise InputError("rho: contains NaN")
    r = np.maximum(r, rmin)
    # 1/ρ − 1/ρ₀ is negative exactly when ρ > ρ₀: clipping at 0 is the
    # "else 0" branch, and ρ = +inf gives 0 as well.
    d = np.maximum(1.0 / r - 1.0 / r0, 0.0)
    return r, d, m


def _as_result(values: np.ndarray) -> Any:
    return float(values) if values.ndim == 0 else values


def repulsive_potential(
    rho: ArrayLike, rho0: float, mu: float, rho_min: float = RHO_MIN
) -> Any:
    """Repulsive potential ``U = ½ µ (1/ρ − 1/ρ₀)²`` for ρ <= ρ₀, else 0 (Eq. 3.16).

    ``rho`` (m): a distance or an array of distances (vectorised, same shape
    out; a float for scalar input). ``rho0 > 0`` (m) is the influence
    distance, ``mu >= 0`` the gain (m⁴/s, so that −dU/dρ of Eq. 3.17 is a
    speed in m/s). ρ is first clamped to ``rho_min`` (default
    :data:`RHO_MIN` = 1e-3 m, ``0 < rho_min < rho0``), so contact (ρ = 0) and
    penetration (ρ < 0) give the finite value ``U(rho_min)``; the same floor
    as :func:`repulsive_speed`, so that speed = −dU/dρ for ρ > rho_min.
    """
    _, d, m = _repulsion_terms(rho, rho0, mu, rho_min)
    return _as_result(0.5 * m * d * d)


def repulsive_speed(rho: ArrayLike, rho0: float, mu: float, rho_min: float = RHO_MIN) -> Any:
    """Repulsion speed ``µ (1/ρ − 1/ρ₀) / ρ²`` for ρ <= ρ₀, else 0 (Eq. 3.17).

    The magnitude of ``ẋ_O = −∇U`` (m/s); multiply by the unit direction of
    the collision line (from the obstacle towards the robot point) to get
    ``ẋ_O``. It is >= 0, decreasing in ρ, and continuous at ρ₀ (where it is
    0). Vectorised over ``rho`` like :func:`repulsive_potential`.

    The formula diverges as ρ → 0: ρ is clamped to ``rho_min`` (default
    :data:`RHO_MIN` = 1e-3 m, must satisfy ``0 < rho_min < rho0``), so for
    contact or penetration (ρ <= rho_min) the result is the finite value
    ``µ (1/rho_min − 1/ρ₀) / rho_min²`` — for µ = 1e-4 and ρ₀ = 0.3 about
    1e2 m/s, i.e. "as fast as the bounds allow". Choose ``rho_min`` to set
    the saturation.
    """
    r, d, m = _repulsion_terms(rho, rho0, mu, rho_min)
    return _as_result(m * d / (r * r))


# ------------------------------------------------------ Eq 3.18 and TP law
def _secondary_task(J_name: str, J_O: Any, x_name: str, xdot_O: Any, n: int,
                    match: str) -> tuple[np.ndarray, np.ndarray]:
    """A lower-priority task's ``(J (k, n), ẋ (k,))``; a 1-D J is one row (shapes checked)."""
    J = float_array(J_name, J_O)
    if J.ndim == 1:
        J = J.reshape(1, -1)
    if J.ndim != 2 or J.shape[1] != n:
        raise InputError(f"{J_name}: expected shape (k, {n}), got {J.shape}")
    x = float_array(x_name, xdot_O)
    if x.ndim > 1 or x.size != J.shape[0]:
        raise InputError(
            f"{x_name}: expected shape ({J.shape[0]},) to match {match}, got {x.shape}"
        )
    return J, x.reshape(-1)


def null_space_law(
    J_goal: ArrayLike,
    xdot_goal: ArrayLike,
    avoidance: Sequence[tuple[ArrayLike, ArrayLike]],
    damping: float,
) -> np.ndarray:
    """Collision-free path control ``q̇ = J̃_G ẋ + Σᵢ (I − J̃_G J_G) J̃_Oi ẋ_Oi`` (Eq. 3.18).

    Parameters
    ----------
    J_goal : (m, n) array
        Goal (end-effector) Jacobian ``J_G``.
    xdot_goal : (m,) array
        Desired goal velocity ``ẋ`` (Eq. 3.11).
    avoidance : sequence of ``(J_Oi, ẋ_Oi)`` pairs
        One per obstacle avoidance point: ``J_Oi`` (k, n) — (3, n) for a
        point's linear Jacobian, (1, n) (or (n,)) for the component along the
        collision line — and ``ẋ_Oi`` (k,) (Eq. 3.17). Empty: ``q̇ = J̃_G ẋ``.
    damping : float
        λ >= 0, used for ``J̃_G`` and every ``J̃_Oi`` (see :func:`damped_pinv`).

    Returns
    -------
    (n,) array
        Joint velocity ``q̇`` (rad/s or m/s per joint).

    Notes
    -----
    Each avoidance velocity is resolved on its own (``J̃_Oi ẋ_Oi``) and
    then projected; the motion of the avoidance point caused by the goal
    term is not compensated, so ``J_Oi q̇ = ẋ_Oi`` is in general *not*
    met even when the null space would allow it (see
    :func:`task_priority_law`). With damping 0 and full-row-rank ``J_G``,
    ``J_G q̇ = ẋ`` exactly.
    """
    J = matrix_view("J_goal", J_goal)
    m, n = J.shape
    x = vector_view("xdot_goal", xdot_goal, m)
    lam = as_float("damping", damping, minimum=0.0)
    if len(avoidance) == 0:
        return _damped_apply(J, x, lam)
    z = np.zeros(n)
    for i, pair in enumerate(avoidance):
        try:
            J_O, xdot_O = pair
        except (TypeError, ValueError):
            raise InputError(f"avoidance[{i}]: expected a (J_O, xdot_O) pair") from None
        Jo, xo = _secondary_task(f"avoidance[{i}] J_O", J_O, f"avoidance[{i}] xdot_O", xdot_O,
                                 n, "J_O")
        z += _damped_apply(Jo, xo, lam)
    # J̃ ẋ + (I − J̃ J) z = z + J̃ (ẋ − J z): one solve, no n×n projector
    qdot: np.ndarray = z + _damped_apply(J, x - J @ z, lam)
    return qdot


def task_priority_law(
    J_goal: ArrayLike,
    xdot_goal: ArrayLike,
    J_secondary: ArrayLike,
    xdot_secondary: ArrayLike,
    damping: float,
) -> np.ndarray:
    """Classical two-level task-priority law (Maciejewski & Klein; Chiaverini).

    ``q̇ = J̃ ẋ + (J_O P)~ (ẋ_O − J_O J̃ ẋ)``, ``P = I − J⁺ J``, where ``~`` is
    :func:`damped_pinv` with the same ``damping`` for both inverses and ``P``
    the *exact* orthogonal projector onto the null space of ``J`` (the
    singularity-robust form of Chiaverini 1997).

    ``J_goal`` (m, n), ``xdot_goal`` (m,), ``J_secondary`` (k, n) (or (n,)
    for one row), ``xdot_secondary`` (k,). Returns ``q̇`` (n,).

    Unlike Eq. 3.18 the secondary term compensates the secondary-task motion
    caused by the primary one. With damping 0 the secondary task is met in
    the least-squares sense inside the null space of ``J_goal``: exactly when
    ``J_O`` restricted to that null space has full row rank (e.g. 8 joints,
    a 6-D pose task and a 1-D task along the collision line), never at the
    expense of the primary task. Undamped, the null space is taken from the
    SVD of ``J_goal`` (``(J_O P)⁺ = N (J_O N)⁺`` for an orthonormal
    null-space basis N), which avoids treating rounding noise in ``J_O P``
    as rank. The same basis is used with damping: the damped ``I − J̃ J`` is
    not a projector (its eigenvalues along the task directions are
    λ²/(σ² + λ²), not 0), and ``(J_O (I − J̃J))~`` amplifies those small
    components by up to ~1/λ, which destroys the primary task in closed loop;
    with the exact ``P`` the secondary term lies in null(J) and cannot
    disturb it.
    """
    J = matrix_view("J_goal", J_goal)
    m, n = J.shape
    x = vector_view("xdot_goal", xdot_goal, m)
    Jo, xo = _secondary_task("J_secondary", J_secondary, "xdot_secondary", xdot_secondary, n,
                             "J_secondary")
    lam = as_float("damping", damping, minimum=0.0)

    # One SVD of J gives the (damped) pseudo-inverse and an orthonormal basis N
    # of the exact null space, P = N Nᵀ = I − J⁺J.
    if m == 0:
        r, Jp, N = 0, np.zeros((n, 0)), np.eye(n)
    else:
        try:
            U, s, Vt = np.linalg.svd(J, full_matrices=True)
        except np.linalg.LinAlgError:
            raise InputError("J_goal: SVD failed (NaN or inf in J_goal?)") from None
        tol = max(m, n) * _EPS * s[0] if s.size else 0.0
        r = int(np.count_nonzero(s > tol))
        gains = s[:r] / (s[:r] ** 2 + lam * lam)  # σ/(σ² + λ²): Eq. 3.6 in the SVD basis
        Jp = (Vt[:r].T * gains) @ U[:, :r].T
        N = Vt[r:].T
    qdot: np.ndarray = Jp @ x
    if r == n:
        return qdot
    # (J_O P)~ = N (J_O N)~ for P = N Nᵀ: the secondary term lies in null(J) exactly
    qdot = qdot + N @ _damped_apply(Jo @ N, xo - Jo @ qdot, lam)
    return qdot


# ------------------------------------------- manipulability and variable damping
# (not in the seed: Yoshikawa 1985; Nakamura & Hanafusa 1986; Chiaverini 1997)
def _singular_values(name: str, A: np.ndarray) -> np.ndarray:
    try:
        s: np.ndarray = np.linalg.svd(A, compute_uv=False)
    except np.linalg.LinAlgError:
        raise InputError(f"{name}: SVD failed (NaN or inf in {name}?)") from None
    return s


def manipulability(J: ArrayLike) -> float:
    """Yoshikawa's manipulability w = √det(J Jᵀ) = Π σᵢ of an (m, n) Jacobian.

    The product of the min(m, n) singular values σᵢ of J, so for m > n it is
    √det(Jᵀ J), the volume of the velocity ellipsoid of the n joints. Units:
    the product of the rows' units (m³ for three linear rows of a revolute arm,
    m³ · 1 for a full 6-row frame Jacobian). w = 0 exactly at a singularity.
    """
    A = matrix_view("J", J)
    if A.size == 0:
        return 1.0
    return float(np.prod(_singular_values("J", A)))


def manipulability_gradient(
    J: ArrayLike, dJ: ArrayLike, log: bool = False, sigma_min: float = 1e-9
) -> tuple[float, np.ndarray]:
    """``(w, ∇w)`` of w(q) = √det(J Jᵀ) from J (m, n) and its derivative tensor.

    ``dJ`` (m, n, nv) holds ∂J/∂q_k in ``dJ[:, :, k]``. With J = U Σ Vᵀ
    (thin SVD), dσᵢ = uᵢᵀ dJ vᵢ, so

        ∂w/∂q_k = Σᵢ (Π_{j≠i} σⱼ) uᵢᵀ (∂J/∂q_k) vᵢ,

    which equals the closed form w · tr((J Jᵀ)⁻¹ (∂J/∂q_k) Jᵀ) where J Jᵀ is
    invertible and stays finite at a singularity (only one σ is zero there).
    ``log=True`` gives ∇ log w = Σᵢ uᵢᵀ (∂J/∂q_k) vᵢ / σᵢ instead (unit-free
    per joint unit: 1/rad), each σᵢ floored at ``sigma_min`` so the gradient
    is large but finite at a singularity.
    """
    A = matrix_view("J", J)
    m, n = A.shape
    T = float_array("dJ", dJ)
    if T.ndim != 3 or T.shape[:2] != (m, n):
        raise InputError(f"dJ: expected shape ({m}, {n}, nv), got {T.shape}")
    if m == 0 or n == 0:
        return 1.0, np.zeros(T.shape[2])
    try:
        U, s, Vt = np.linalg.svd(A, full_matrices=False)
    except np.linalg.LinAlgError:
        raise InputError("J: SVD failed (NaN or inf in J?)") from None
    # d[k, i] = uᵢᵀ (∂J/∂q_k) vᵢ = ∂σᵢ/∂q_k
    d = ((U.T @ T.transpose(2, 0, 1)) * Vt[None]).sum(axis=2)
    w = float(np.prod(s))
    if log:
        grad: np.ndarray = d @ (1.0 / np.maximum(s, sigma_min))
        return w, grad
    # Π_{j≠i} σⱼ as prefix times suffix products (no division: exact at σᵢ = 0)
    left = np.concatenate(([1.0], np.cumprod(s[:-1])))
    right = np.concatenate((np.cumprod(s[:0:-1])[::-1], [1.0]))
    return w, d @ (left * right)


def variable_damping(measure: float, threshold: float, damping_max: float) -> float:
    """Damping λ for a damped least-squares step that rises only near a singularity.

    λ² = λ₀² (1 − (m/m₀)²) for m < m₀, else 0, with m the measure of how far
    the Jacobian is from singular — the manipulability w (Nakamura & Hanafusa
    1986) or the smallest singular value σ_min (Chiaverini 1997; Maciejewski &
    Klein 1988) — m₀ = ``threshold`` (> 0, units of m) and λ₀ = ``damping_max``
    (≥ 0, the damping at the singularity itself). Returns λ (not λ²), so it
    plugs into :func:`damped_pinv`; λ is continuous in m and 0 away from the
    singular region (tracking there is exact). A negative or NaN measure
    counts as singular (λ = λ₀).
    """
    m0 = as_float("threshold", threshold, minimum=0.0, strict=True)
    lam0 = as_float("damping_max", damping_max, minimum=0.0)
    m = float(measure)
    if not m >= 0.0:  # NaN or negative: treat as singular
        return lam0
    if m >= m0:
        return 0.0
    ratio = m / m0
    return lam0 * float(np.sqrt(1.0 - ratio * ratio))


def singular_value_damping(J: ArrayLike, threshold: float, damping_max: float) -> float:
    """:func:`variable_damping` on the smallest singular value of J (m, n):
    λ² = λ₀² (1 − (σ_min/ε)²) for σ_min < ε = ``threshold``, else 0 (Chiaverini 1997).

    σ_min is the smallest of the min(m, n) singular values (units of J's rows
    per joint unit); an empty J has no singular direction (λ = 0).
    """
    A = matrix_view("J", J)
    if A.size == 0:
        return 0.0
    return variable_damping(float(_singular_values("J", A)[-1]), threshold, damping_max)


__all__ += [
    "manipulability",
    "manipulability_gradient",
    "singular_value_damping",
    "variable_damping",
]
