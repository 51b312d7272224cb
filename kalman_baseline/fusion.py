"""The thesis's fusion models (ch. 4, eq. 4.3–4.12 and the modified track-to-track fusion of
4.1.2.2) and the synchronisation of its chapter 5.

Two layers:

1. **Generic algebra** over ``(x, P, F, H, R)`` — plain numpy, any state dimension, used by the
   tests on linear Gaussian systems:
   :func:`kf_update`, :func:`augment` (4.3–4.4), :func:`mmse_measurement` (4.5–4.6),
   :func:`t2t_fuse` (4.7–4.8), :func:`cross_covariance_step` (4.9),
   :func:`rho_cross_covariance` (4.10), :func:`mtf_correct` (MTF, 4.1.2.2).
2. **The thesis's AHRS plug-in** (:func:`run_fusion`, one function for the five models): both sensors measure
   Euler angles ``z = [θ, φ, ψ]`` (roll, pitch, yaw) with the same prediction model, so
   ``H = [H_AHRS; H_AHRS]`` (ch. 5), yaw innovations wrapped. It drives
   :class:`kalman_baseline.ahrs_ekf.AhrsEkf` objects; the track-to-track models run two of them
   (AHRS filter: inclinometer + compass; SLAM filter: the same gyro process model and the SLAM's
   Euler angles), as the thesis does.

Where the two filters' 7-D states (bias °/s, quaternion) are combined (4.7–4.8, 4.10, MTF), the
combination happens in the 6-D error state ``[δb (°/s), δθ (rad)]`` (right perturbation
``q = q_ref ⊗ Exp(δθ)``) around a reference state: after the unit-norm projection each filter's
7×7 covariance is singular along its own ``q``, so the 7-D ``(P1 + P2 − P12 − P21)`` of 4.7 is
(nearly) singular along ``q`` while ``x2 − x1`` has a second-order component there; dividing one
by the other is numerically meaningless. In the 6-D chart everything is regular and, to first
order, identical to the thesis's 7-D algebra. The result is mapped back to a unit quaternion and
a tangent-projected 7×7 covariance (quaternion block ``¼ Ξ(q) P_θθ Ξ(q)ᵀ``, so its trace — the
thesis's metric — is ``trace(P_θθ)/4``).

:func:`run_fusion` has two backends: the reference above (``"python"``: the generic algebra
and :class:`~kalman_baseline.ahrs_ekf.AhrsEkf` objects, step by step, ≈1–5 k samples/s), the
readable statement of the equations, and the implementation (``"compiled"``, the default: C built
by pip at install, :func:`kalman_baseline.kernels.fusion_loop`), the scalar transcription of
the same loop on the EKF's compiled steps, each kernel naming the piece of the
reference it mirrors. The MTF step is the one place the kernel's algebra differs from the
reference's (not its result): :func:`mtf_correct_common_h`, 3×3 solves in the measurement space
instead of the pseudo-inverse of the rank-3 7-D S (an eigendecomposition per SLAM step). ``tests/test_kernels.py`` and ``tests/test_fusion_fast.py`` hold them equal.

Nothing here imports fgfusion: units are the thesis's (gyro °/s, angles rad).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from . import kernels
from . import quaternion as qm
from .ahrs_ekf import resolve_backend, xi_matrix

log = logging.getLogger(__name__)

__all__ = [
    "wrap_angle", "kf_update", "kalman_gain", "augment", "mmse_measurement", "t2t_fuse",
    "cross_covariance_step", "rho_cross_covariance", "rho_cross_covariance_matrix", "matched_rho", "mtf_correct", "mtf_correct_common_h",
    "euler_rate_jacobian", "euler_cov_from_rotation_cov", "xi_matrix", "to_error_state",
    "from_error_state", "SlamSchedule", "hold_schedule", "own_time_schedule", "MODELS",
]

MODELS = ("ahrs", "slam", "augmented", "mmse", "t2t", "t2t-exact", "convex", "mtf")


# ================================================================================================
# generic algebra


def wrap_angle(a):
    """Wrap to (−π, π]."""
    return -((-np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi)


def _wrap_rows(v: np.ndarray, wrap_indices) -> np.ndarray:
    v = np.array(v, dtype=float, copy=True)
    if wrap_indices is not None and len(wrap_indices):
        idx = list(wrap_indices)
        v[idx] = wrap_angle(v[idx])
    return v


def kalman_gain(P: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``K = P Hᵀ (H P Hᵀ + R)⁻¹``."""
    S = H @ P @ H.T + R
    return np.linalg.solve(S.T, (P @ H.T).T).T


def kf_update(x, P, z, H, R, h=None, wrap_indices=None):
    """One (extended) Kalman update. Innovation ``ν = z − h`` (``h = H x`` when not given), the
    components in ``wrap_indices`` wrapped to (−π, π]. Returns ``(x⁺, P⁺, K)`` with
    ``P⁺ = (I − K H) P`` symmetrised."""
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    H = np.atleast_2d(np.asarray(H, dtype=float))
    R = np.atleast_2d(np.asarray(R, dtype=float))
    hx = H @ x if h is None else np.asarray(h, dtype=float)
    nu = _wrap_rows(np.asarray(z, dtype=float) - hx, wrap_indices)
    K = kalman_gain(P, H, R)
    x_new = x + K @ nu
    P_new = (np.eye(len(x)) - K @ H) @ P
    return x_new, 0.5 * (P_new + P_new.T), K


def augment(z1, H1, R1, z2, H2, R2):
    """Augmented observation vector (4.3–4.4): ``z = [z1; z2]``, ``H = [H1; H2]``,
    ``R = blkdiag(R1, R2)``."""
    z = np.concatenate([np.atleast_1d(z1), np.atleast_1d(z2)])
    H = np.vstack([np.atleast_2d(H1), np.atleast_2d(H2)])
    R1, R2 = np.atleast_2d(R1), np.atleast_2d(R2)
    R = np.zeros((R1.shape[0] + R2.shape[0],) * 2)
    R[: R1.shape[0], : R1.shape[0]] = R1
    R[R1.shape[0]:, R1.shape[0]:] = R2
    return z, H, R


def mmse_measurement(z1, R1, z2, R2, wrap_indices=None):
    """MMSE measurement fusion (4.5–4.6): ``z = z1 + R1 (R1 + R2)⁻¹ (z2 − z1)``,
    ``R = (R1⁻¹ + R2⁻¹)⁻¹``; the difference ``z2 − z1`` wrapped on ``wrap_indices`` (yaw), the
    result wrapped there too. Valid for a common ``H`` (H1 = H2)."""
    R1 = np.atleast_2d(np.asarray(R1, dtype=float))
    R2 = np.atleast_2d(np.asarray(R2, dtype=float))
    d = _wrap_rows(np.asarray(z2, dtype=float) - np.asarray(z1, dtype=float), wrap_indices)
    z = np.asarray(z1, dtype=float) + R1 @ np.linalg.solve(R1 + R2, d)
    # R1 (R1+R2)⁻¹ R2 equals (R1⁻¹ + R2⁻¹)⁻¹ and needs no inverse of a singular R
    R = R1 @ np.linalg.solve(R1 + R2, R2)
    return _wrap_rows(z, wrap_indices), 0.5 * (R + R.T)


def t2t_fuse(x1, P1, x2, P2, P12=None, *, rcond: float = 1e-12):
    """Track-to-track fusion (Bar-Shalom & Campo, 4.7–4.8):

    ``x = x1 + (P1 − P12)(P1 + P2 − P12 − P21)⁻¹ (x2 − x1)``,
    ``P = P1 − (P1 − P12)(P1 + P2 − P12 − P21)⁻¹ (P1 − P21)``, ``P21 = P12ᵀ``.

    ``P12 = None`` is the basic convex combination (4.11–4.12). The inverse is a pseudo-inverse
    (``rcond`` relative to the largest singular value): in the modified track-to-track fusion both
    tracks share one prior, and ``P1 + P2 − P12 − P21`` has rank ≤ the measurement dimension while
    ``x2 − x1`` lies in its range, so the pseudo-inverse is exact there."""
    x1 = np.asarray(x1, dtype=float)
    x2 = np.asarray(x2, dtype=float)
    P1 = np.asarray(P1, dtype=float)
    P2 = np.asarray(P2, dtype=float)
    P12 = np.zeros_like(P1) if P12 is None else np.asarray(P12, dtype=float)
    S = P1 + P2 - P12 - P12.T
    S = 0.5 * (S + S.T)
    # the pseudo-inverse of the diagonally scaled S: states of very different units (°/s biases,
    # quaternions) would otherwise set the rank threshold by the largest unit alone. The scale
    # comes from P1 + P2 (full rank), not from S, whose null directions must stay null.
    d = np.sqrt(np.clip(np.diag(P1) + np.diag(P2), 0.0, None))
    d = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    S_inv = d[:, None] * np.linalg.pinv(d[:, None] * S * d[None, :], rcond=rcond, hermitian=True) * d[None, :]
    W = (P1 - P12) @ S_inv
    x = x1 + W @ (x2 - x1)
    # P = P1 − W (P1 − P21), written symmetrically as P1 − W S Wᵀ... only when W is the optimal
    # gain; keep the thesis's form and symmetrise
    P = P1 - W @ (P1 - P12.T)
    return x, 0.5 * (P + P.T)


def cross_covariance_step(P12, F, GQG, A1, A2, F2=None):
    """The recursive cross-covariance (4.9):
    ``P12_k = A1 (F P12_{k−1} F2ᵀ + G Q Gᵀ) A2ᵀ`` with ``A_m = I − K_m H_m`` (``A_m = I`` for a
    filter that made no update at step k). ``F2`` defaults to ``F`` (the thesis's common model;
    an EKF pair evaluates each filter's Jacobian at its own state)."""
    F2 = F if F2 is None else F2
    return A1 @ (F @ P12 @ F2.T + GQG) @ A2.T


def rho_cross_covariance(P1, P2, rho: float = 0.4):
    """The thesis's approximation (4.10): ``P12 = ρ · √(P1 ∘ P2)`` element-wise. Off-diagonal
    products can be negative; the element keeps the sign of the product
    (``sign(P1ij P2ij) √|P1ij P2ij|``), which for the diagonal is the usual ``ρ √(σ1² σ2²)``."""
    prod = np.asarray(P1, dtype=float) * np.asarray(P2, dtype=float)
    return rho * np.sign(prod) * np.sqrt(np.abs(prod))


def rho_cross_covariance_matrix(P1, P2, rho: float = 0.4):
    """The matrix form of 4.10, ``P12 = ρ P1^½ P2^½`` (symmetric square roots): equal to 4.10
    when P1 and P2 are diagonal, and for |ρ| ≤ 1 always a valid cross-covariance
    (``[[P1, P12], [P21, P2]] = blkdiag(P1^½, P2^½) [[I, ρI], [ρI, I]] blkdiag(P1^½, P2^½) ⪰ 0``),
    which the element-wise form is not."""
    return rho * _sqrtm_psd(np.asarray(P1, dtype=float)) @ _sqrtm_psd(np.asarray(P2, dtype=float))


def mtf_correct(x_prior, P_prior, z1, H1, R1, z2, H2, R2, h1=None, h2=None, wrap1=None, wrap2=None):
    """Modified track-to-track fusion (4.1.2.2), the correction part: from ONE common prior
    ``(x⁻, P⁻)`` (the previous fused estimate, predicted), two corrections
    ``K_m = P⁻ H_mᵀ (H_m P⁻ H_mᵀ + R_m)⁻¹``, ``x_m = x⁻ + K_m (z_m − h_m)``,
    ``P_m = (I − K_m H_m) P⁻``, the cross-covariance ``P12 = (I − K1 H1) P⁻ (I − K2 H2)ᵀ``, fused
    by 4.7–4.8. Returns ``(x, P, parts)`` with ``parts = (x1, P1, x2, P2, P12)``."""
    n = len(x_prior)
    x1, P1, K1 = kf_update(x_prior, P_prior, z1, H1, R1, h1, wrap1)
    x2, P2, K2 = kf_update(x_prior, P_prior, z2, H2, R2, h2, wrap2)
    A1 = np.eye(n) - K1 @ np.atleast_2d(H1)
    A2 = np.eye(n) - K2 @ np.atleast_2d(H2)
    P12 = A1 @ P_prior @ A2.T
    x, P = t2t_fuse(x1, P1, x2, P2, P12)
    return x, P, (x1, P1, x2, P2, P12)


def mtf_correct_common_h(x_prior, P_prior, H, z1, R1, z2, R2, h=None, wrap_indices=None):
    """:func:`mtf_correct` for two measurements of the same rows ``H`` (m×n) at one prior — the
    AHRS's and the SLAM's Euler angles, linearised at the common prediction (run_fusion's ``mtf``)
    — in the m-dimensional measurement space, without a pseudo-inverse. Components of ``z1``/``z2``
    that are not finite are not measured (their rows left out of that correction); ``h`` (default
    ``H x⁻``) the predicted measurement, ``wrap_indices`` the innovations wrapped to (−π, π].

    With ``U = P⁻Hᵀ``, ``G = H P⁻ Hᵀ`` and ``E_m = S_m⁻¹`` on the components measurement m has
    (zero elsewhere): ``x_m = x⁻ + U E_m ν_m``, ``P_m = P⁻ − U E_m Uᵀ``,
    ``P12 = P⁻ − U (E1 + E2 − E1 G E2) Uᵀ``; so 4.7's ``P1 + P2 − P12 − P21 = U B Uᵀ`` with
    ``B = E1 + E2 − E1 G E2 − E2 G E1``, ``P1 − P12 = U C Uᵀ`` with ``C = (I − E1 G) E2``, and
    ``x2 − x1 = U c``, ``c = E2 ν2 − E1 ν1``: everything lies in U's column space (why the n-D
    S has rank ≤ m), and 4.7–4.8 become ``x = x1 + U C B⁻¹ c``, ``P = P1 − U C B⁻¹ Cᵀ Uᵀ`` (B
    inverted over the components either measurement has; U of full column rank there). Returns
    ``(x, P)``, P symmetrised; ``tests/test_fusion_algebra.py`` holds it equal to
    :func:`mtf_correct`."""
    x = np.asarray(x_prior, dtype=float)
    P = np.asarray(P_prior, dtype=float)
    H = np.atleast_2d(np.asarray(H, dtype=float))
    z1, z2 = np.asarray(z1, dtype=float), np.asarray(z2, dtype=float)
    R1, R2 = np.atleast_2d(np.asarray(R1, dtype=float)), np.atleast_2d(np.asarray(R2, dtype=float))
    hx = H @ x if h is None else np.asarray(h, dtype=float)
    m1, m2 = np.isfinite(z1), np.isfinite(z2)
    U = P @ H.T
    G = H @ U

    def inv_on(mask, R):
        E = np.zeros_like(G)
        i = np.flatnonzero(mask)
        E[np.ix_(i, i)] = np.linalg.inv(G[np.ix_(i, i)] + R[np.ix_(i, i)])
        return E

    E1, E2 = inv_on(m1, R1), inv_on(m2, R2)
    nu1 = _wrap_rows(np.where(m1, z1 - hx, 0.0), wrap_indices)
    nu2 = _wrap_rows(np.where(m2, z2 - hx, 0.0), wrap_indices)
    C = E2 - E1 @ G @ E2
    B = E1 + E2 - E1 @ G @ E2 - E2 @ G @ E1
    i = np.flatnonzero(m1 | m2)
    X = np.zeros_like(G)
    X[:, i] = np.linalg.solve(B[np.ix_(i, i)], C[:, i].T).T  # C B⁻¹ (B symmetric)
    x_new = x + U @ (E1 @ nu1 + X @ (E2 @ nu2 - E1 @ nu1))
    P_new = 0.5 * (P + P.T) - U @ (E1 + X @ C.T) @ U.T
    return x_new, 0.5 * (P_new + P_new.T)


# ================================================================================================
# Euler angles and covariances


def euler_rate_jacobian(roll: float, pitch: float) -> np.ndarray:
    """``∂(roll, pitch, yaw)/∂δθ`` for a right (body-frame) perturbation ``C = Ĉ·Exp(δθ)`` of
    ``C = Rz(yaw) Ry(pitch) Rx(roll)`` (3.4): the inverse of the body-rate matrix ``ω = E · ė``,
    ``[[1, sinθ tanφ, cosθ tanφ], [0, cosθ, −sinθ], [0, sinθ/cosφ, cosθ/cosφ]]`` (θ roll, φ pitch,
    the thesis's symbols). Singular at pitch ±90°. Broadcasts: arrays of angles give (..., 3, 3)."""
    sr, cr = np.sin(roll), np.cos(roll)
    cp, tp = np.cos(pitch), np.tan(pitch)
    one, zero = np.ones_like(sr * cp), np.zeros_like(sr * cp)
    return np.stack([np.stack([one, sr * tp, cr * tp], -1),
                     np.stack([zero, cr * one, -sr * one], -1),
                     np.stack([zero, sr / cp, cr / cp], -1)], -2)


def euler_cov_from_rotation_cov(rot_cov: np.ndarray, roll, pitch) -> np.ndarray:
    """Euler-angle covariance ``J Σ Jᵀ`` of a 3×3 right-perturbation rotation covariance Σ (rad²)
    with ``J`` from :func:`euler_rate_jacobian` (first order); (..., 3, 3) for arrays of them."""
    J = euler_rate_jacobian(roll, pitch)
    C = J @ rot_cov @ np.swapaxes(J, -1, -2)
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def to_error_state(x: np.ndarray, P: np.ndarray, q_ref: np.ndarray, P_cross_ref=None):
    """Map a 7-state ``x = [b (3), q (4)]`` and its covariance into the 6-D error state
    ``[b − b_ref?, δθ]`` around the reference quaternion: ``δθ = Log(q_ref* ⊗ q)`` (right
    perturbation), ``P6 = J P Jᵀ`` with ``J = blkdiag(I₃, 2 Ξ(q)ᵀ)`` (the Jacobian of δθ at q;
    for q ≈ q_ref). Returns ``(e, P6, J)`` with ``e = [b, δθ]`` (the bias is kept absolute)."""
    b = x[:3]
    q = x[3:7] / np.linalg.norm(x[3:7])
    dtheta = qm.log(qm.normalize(qm.mul(qm.conj(q_ref), q)))
    J = np.zeros((6, 7))
    J[:3, :3] = np.eye(3)
    J[3:, 3:] = 2.0 * xi_matrix(q).T
    return np.concatenate([b, dtheta]), J @ P @ J.T, J


def from_error_state(e: np.ndarray, P6: np.ndarray, q_ref: np.ndarray):
    """Inverse of :func:`to_error_state`: ``q = q_ref ⊗ Exp(δθ)`` (unit), 7×7 covariance
    ``Jᵀ⁺ P6 J⁺ᵀ`` with ``J⁺ = blkdiag(I₃, ½ Ξ(q))`` (tangent-projected)."""
    q = qm.mul(q_ref, qm.exp_rotvec(e[3:6]))
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    Jp = np.zeros((7, 6))
    Jp[:3, :3] = np.eye(3)
    Jp[3:, 3:] = 0.5 * xi_matrix(q)
    P = Jp @ P6 @ Jp.T
    return np.concatenate([e[:3], q]), 0.5 * (P + P.T)


# ================================================================================================
# synchronisation of the asynchronous SLAM stream onto the IMU time line


@dataclass
class SlamSchedule:
    """Which SLAM sample (index into the SLAM stream, −1 for none) is used at each IMU step, and
    its age ``t_imu − t_slam`` (s)."""

    index: np.ndarray  # (N,) int
    age_s: np.ndarray  # (N,) float, NaN where index is −1

    @property
    def used(self) -> np.ndarray:
        return self.index >= 0

    def uses_per_sample(self, n_slam: int) -> np.ndarray:
        return np.bincount(self.index[self.index >= 0], minlength=n_slam)


def hold_schedule(t_imu, t_slam, valid=None, lost_after_s: float = 0.5) -> SlamSchedule:
    """The thesis's zero-order hold (ch. 5): at each IMU step the newest SLAM sample with
    ``t_slam ≤ t_imu`` is used again and again until the next one arrives. A sample older than
    ``lost_after_s`` is *lost*: the SLAM stopped reporting (tracking lost), and no SLAM update is
    made until it reports again. Invalid samples (``valid`` False) are never used; their time
    still ends the hold of the previous sample (the SLAM did report, just not a usable pose)."""
    t_imu = np.asarray(t_imu, dtype=float)
    t_slam = np.asarray(t_slam, dtype=float)
    j = np.searchsorted(t_slam, t_imu, side="right") - 1
    idx = j.copy()
    age = np.full(t_imu.shape, np.nan)
    ok = j >= 0
    age[ok] = t_imu[ok] - t_slam[j[ok]]
    stale = ~ok | (np.nan_to_num(age, nan=np.inf) > lost_after_s)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        stale |= ok & ~v[np.clip(j, 0, None)]
    idx[stale] = -1
    age[stale] = np.nan
    return SlamSchedule(idx, age)


def own_time_schedule(t_imu, t_slam, valid=None, lost_after_s: float = 0.5) -> SlamSchedule:
    """Each SLAM sample used once, at the first IMU step at or after its own time stamp (a
    latency of less than one IMU period); when several fall into one IMU period the newest wins
    (the others are dropped, logged). ``lost_after_s`` keeps its meaning: a sample that reaches
    no IMU step within it is not used."""
    t_imu = np.asarray(t_imu, dtype=float)
    t_slam = np.asarray(t_slam, dtype=float)
    k = np.searchsorted(t_imu, t_slam, side="left")
    use = k < len(t_imu)
    if valid is not None:
        use &= np.asarray(valid, dtype=bool)
    idx = np.full(t_imu.shape, -1, dtype=int)
    age = np.full(t_imu.shape, np.nan)
    js = np.flatnonzero(use)
    ks = k[js]
    fresh = (t_imu[ks] - t_slam[js]) <= lost_after_s
    js, ks = js[fresh], ks[fresh]
    # t_slam increases, so ks is non-decreasing: keep the last (newest) sample of each IMU step
    last = np.r_[ks[1:] != ks[:-1], True] if len(ks) else np.zeros(0, bool)
    if (~last).sum():
        log.info("own-time synchronisation: %d SLAM samples shared an IMU step with a newer one "
                 "and were dropped", int((~last).sum()))
    js, ks = js[last], ks[last]
    idx[ks] = js
    age[ks] = t_imu[ks] - t_slam[js]
    return SlamSchedule(idx, age)


# ================================================================================================
# the thesis's AHRS plug-in: both sensors measure Euler angles, H = [H_AHRS; H_AHRS]

YAW = 2  # index of ψ in z = [θ, φ, ψ]


@dataclass
class SlamMeasurements:
    """The SLAM stream as Euler-angle measurements of the IMU body's attitude in the navigation
    frame (already aligned), in thesis units: ``z`` (M, 3) rad, and two noise models per sample:
    ``R_meas`` (M, 3, 3) rad² for the measurement-fusion models (from rest statistics, T5.1) and
    ``R_track`` (M, 3, 3) rad² for the SLAM filter of the track-to-track models (the SLAM's
    reported covariance, mapped to Euler angles)."""

    z: np.ndarray
    R_meas: np.ndarray
    R_track: np.ndarray


def _ekf_pair_gain(ekf, z, R):
    """The rows of z that are finite, their h, H, R and the wrap index list (roll, yaw)."""
    from .ahrs_ekf import measurement, measurement_jacobian
    inv = ekf.params.invariant_pitch
    h = measurement(ekf.x, inv)
    H = measurement_jacobian(ekf.x, inv)
    use = np.flatnonzero(np.isfinite(z))
    # roll and yaw are atan2 angles (±π); the EKF wraps both innovations, so do the fusions
    wrap = [k for k, i in enumerate(use) if i in (0, YAW)]
    return z[use], h[use], H[use], R[np.ix_(use, use)], wrap


def _norm_jacobian(ekf, x_unnormalised, norm: float | None = None) -> np.ndarray:
    """The Jacobian the EKF's ``normalize`` applies to P (``"project"``:
    ``blkdiag(I₃, (I − q̂q̂ᵀ)/|q|)``), so that a cross-covariance can follow it exactly. ``norm``:
    |q| before normalisation when ``x_unnormalised`` is already normalised."""
    if ekf.params.norm != "project":
        return np.eye(7)
    q = x_unnormalised[3:]
    n = float(np.linalg.norm(q)) if norm is None else float(norm)
    qh = q / np.linalg.norm(q)
    J = np.eye(7)
    J[3:, 3:] = (np.eye(4) - np.outer(qh, qh)) / n
    return J


def _update(ekf, z, R):
    """EKF update through ``ekf.update_general``; returns ``A = J (I − K H)`` (7×7), the map of the
    error covariance used by 4.9 and the MTF cross-covariance, including the EKF's normalisation
    Jacobian J (identity when nothing was measured)."""
    zu, hu, Hu, Ru, wrap = _ekf_pair_gain(ekf, np.asarray(z, dtype=float), np.asarray(R, dtype=float))
    if zu.size == 0:
        return np.eye(7)
    K = kalman_gain(ekf.P, Hu, Ru)
    A = np.eye(7) - K @ Hu
    nu = _wrap_rows(zu - hu, wrap)
    Jn = _norm_jacobian(ekf, ekf.x + K @ nu)
    ekf.update_general(zu, hu, Hu, Ru, wrap)
    return Jn @ A


def _predict(ekf, gyr_deg_s, dt):
    """``ekf.predict``; returns the error-covariance map ``J F`` (normalisation included) and J."""
    from .ahrs_ekf import DEG2RAD, process_jacobian
    exact = ekf.params.exact_step
    F = process_jacobian(ekf.x, gyr_deg_s, dt, exact)
    # the predicted quaternion's norm before normalisation: 1 for the exact step (3.24); for the
    # first-order step (3.37) Ω is skew, so |q + ½Δt Ω q| = |q| √(1 + (½Δt|ω|)²)
    w = DEG2RAD * (np.asarray(gyr_deg_s, dtype=float) - ekf.x[:3])
    n0 = float(np.linalg.norm(ekf.x[3:]))
    norm = n0 if exact else n0 * np.sqrt(1.0 + (0.5 * dt * float(np.linalg.norm(w))) ** 2)
    ekf.predict(gyr_deg_s, dt)
    Jn = _norm_jacobian(ekf, ekf.x, norm)
    return Jn @ F, Jn


def _fuse_states(x1, P1, x2, P2, P12, q_ref):
    """4.7–4.8 in the 6-D error state around ``q_ref`` (module doc); P12 = None: convex."""
    e1, P61, J1 = to_error_state(x1, P1, q_ref)
    e2, P62, J2 = to_error_state(x2, P2, q_ref)
    P612 = None if P12 is None else J1 @ P12 @ J2.T
    e, P6 = t2t_fuse(e1, P61, e2, P62, P612)
    # an approximated cross-covariance (4.10) need not be consistent with P1, P2: the fused P can
    # come out indefinite. Then its negative eigenvalues are clipped (to 1e-12 of the largest
    # rotation variance) and the step is flagged; the exact 4.9 and P12 = 0 never need it, but 4.8
    # rounds: at 4.9's first step the two tracks share their prior (P1 − P12 = 0 up to the EKF's
    # normalisation), and the pseudo-inverse of the rank-2 S turns that rounding into an eigenvalue
    # of −2e-9 of the largest (EuRoC). Within 1e-8 of the largest below zero it is floored without
    # a flag; 4.10's invalid cross-covariances (~1e-3) are flagged as before
    w, V = np.linalg.eigh(P6)
    clipped = bool(w.min() < -1e-8 * max(np.abs(w).max(), 1e-300))
    if w.min() < 0:
        floor = 1e-12 * max(np.max(np.diag(P6)[3:]), 1e-300)
        P6 = (V * np.maximum(w, floor)) @ V.T
    x, P = from_error_state(e, P6, q_ref)
    return x, P, clipped


def _rho_6d(P1, P2, x1, x2, rho, mode="elementwise"):
    """ρ-approximated 7×7 cross-covariance whose 6-D image is ``ρ √(P1₆ ∘ P2₆)`` (4.10 applied to
    the error-state covariances; returned in 7-D through the pseudo-inverse charts).
    ``mode="diagonal"`` keeps only its diagonal (the thesis's AHRS covariance "came out diagonal,
    so the approximated cross-covariance was diagonal too", ch. 5); ``mode="matrix"`` uses the
    matrix form ``ρ P1^½ P2^½`` (symmetric square roots), which equals 4.10 for diagonal P's and
    always gives a valid joint covariance (``[[P1, P12], [P21, P2]] ⪰ 0`` for |ρ| ≤ 1)."""
    _, P61, J1 = to_error_state(x1, P1, x1[3:])
    _, P62, J2 = to_error_state(x2, P2, x2[3:])
    if mode == "matrix":
        P612 = rho_cross_covariance_matrix(P61, P62, rho)
    else:
        P612 = rho_cross_covariance(P61, P62, rho)
        if mode == "diagonal":
            P612 = np.diag(np.diag(P612))
        elif mode != "elementwise":
            raise ValueError(f"rho_mode must be 'elementwise', 'diagonal' or 'matrix', got {mode!r}")
    # back to 7-D so that _fuse_states maps it again: J⁺ = blkdiag(I, ½Ξ) is J's right inverse
    Jp1 = np.zeros((7, 6))
    Jp1[:3, :3] = np.eye(3)
    Jp1[3:, 3:] = 0.5 * xi_matrix(x1[3:] / np.linalg.norm(x1[3:]))
    Jp2 = np.zeros((7, 6))
    Jp2[:3, :3] = np.eye(3)
    Jp2[3:, 3:] = 0.5 * xi_matrix(x2[3:] / np.linalg.norm(x2[3:]))
    return Jp1 @ P612 @ Jp2.T


def run_fusion(model: str, gyr_deg_s, dt, z_ahrs, params, slam: SlamMeasurements | None,
               slam_index, *, R_ahrs=None, rho=0.4,
               rho_mode: str = "elementwise", heading_noise=None, backend: str = "auto") -> dict[str, np.ndarray]:
    """Run one of :data:`MODELS` over a recording (thesis units).

    ``gyr_deg_s`` (N, 3) °/s; ``dt`` scalar or (N−1,) s; ``z_ahrs`` (N, 3) rad (inclinometer +
    compass, NaN yaw = no compass); ``params`` an :class:`~kalman_baseline.ahrs_ekf.AhrsEkfParams`
    (both filters use its process model, Q and x0/P0); ``slam`` the SLAM measurements and
    ``slam_index`` (N,) int: which SLAM sample is used at IMU step k (−1: none; from
    :func:`hold_schedule` or :func:`own_time_schedule`). ``R_ahrs`` defaults to ``params.R``.
    Step k is the AHRS EKF's: predict with ``gyr[k−1]`` over ``dt[k−1]``, then the update(s).

    Models: ``ahrs`` (filter 1 alone); ``slam`` (filter 2 alone: the gyro process model corrected
    by the SLAM only, with R_track); ``augmented`` (4.3–4.4, R_meas); ``mmse`` (4.5–4.6, R_meas);
    ``t2t`` (4.7–4.8 with 4.10, ρ — a scalar, (N,) one per step, or a function of t2t's two
    filters' tracks (the ``ahrs`` and ``slam`` models' outputs, ``heading_noise`` on the first)
    returning (N,), e.g. :func:`matched_rho`: the two filters are then run once, for ρ and the
    fusion both, and ``out["rho"]`` is what it gave; ``rho_mode``: "elementwise" as printed, "diagonal", or "matrix" —
    ``ρ P1^½ P2^½``, 4.10 for the diagonal covariances the thesis had and a valid joint covariance
    for any, :func:`rho_cross_covariance_matrix`), ``t2t-exact`` (4.7–4.9), ``convex`` (4.11–4.12): two
    independent filters (AHRS with R_ahrs, SLAM with R_track), fused every step, no feedback;
    ``mtf``: the modified track-to-track fusion (common prediction from the fused estimate, the
    AHRS correction with R_ahrs and the SLAM correction with R_meas, fused with the exact
    common-prior cross-covariance, fed back).

    ``heading_noise`` (N−1,) rad² or None: extra process noise of the AHRS filter (filter 1 of
    ``ahrs``, ``t2t``, ``t2t-exact``, ``convex``) on the rotation about the navigation vertical at
    each predict, ``P_q += h_k v vᵀ`` with ``v = ½ (0, e_z) ⊗ q`` (= ``½ Ξ(q) C_nbᵀ e_z``): the heading
    variance of an AHRS without a compass grown as its gyro's bias uncertainty integrates
    (:func:`open_loop_heading_noise`; not the thesis's, whose AHRS had a compass). None: the
    faithful filters.

    ``backend``: ``"python"`` (the reference below, step by step on
    :class:`~kalman_baseline.ahrs_ekf.AhrsEkf`), ``"compiled"`` (the same algorithm in C,
    :func:`kalman_baseline.kernels.fusion_loop`; ≈100× faster, equal to rounding) or ``"auto"``
    (:func:`kalman_baseline.ahrs_ekf.resolve_backend`); the one that ran is ``out["backend"]``.

    Returns ``x`` (N, 7), ``P`` (N, 7, 7), ``quat`` (N, 4), ``quat_cov_trace`` (N,),
    ``rot_cov`` (N, 3, 3) rad², ``slam_used`` (N,) bool, ``cov_clipped`` (N,) bool (steps whose
    fused covariance came out indefinite and was clipped: only with the ρ approximation).
    """
    from .ahrs_ekf import AhrsEkf, _flags

    if model not in MODELS:
        raise ValueError(f"run_fusion: unknown model {model!r}; known: {', '.join(MODELS)}")
    gyr = np.asarray(gyr_deg_s, dtype=float)
    z1s = np.asarray(z_ahrs, dtype=float)
    n = gyr.shape[0]
    if z1s.shape != (n, 3):
        raise ValueError(f"run_fusion: z_ahrs must be ({n}, 3), got {z1s.shape}")
    dts = np.broadcast_to(np.asarray(dt, dtype=float), (max(n - 1, 0),)) if np.ndim(dt) == 0 \
        else np.asarray(dt, dtype=float)
    idx = np.asarray(slam_index, dtype=int)
    if idx.shape != (n,):
        raise ValueError(f"run_fusion: slam_index must be ({n},), got {idx.shape}")
    if slam is None:
        idx = np.full(n, -1)
    R1 = params.R if R_ahrs is None else np.asarray(R_ahrs, dtype=float)
    hq = np.zeros(max(n - 1, 0)) if heading_noise is None else np.asarray(heading_noise, dtype=float)
    if hq.shape != (max(n - 1, 0),) or not np.all(np.isfinite(hq)) or (hq < 0).any():
        raise ValueError(f"run_fusion: heading_noise must be ({max(n - 1, 0)},) finite and >= 0")
    if model not in ("ahrs", "t2t", "t2t-exact", "convex"):
        hq = np.zeros_like(hq)  # the other models' one filter takes the SLAM's heading updates itself
    if rho_mode not in _RHO_MODES:
        raise ValueError(f"rho_mode must be 'elementwise', 'diagonal' or 'matrix', got {rho_mode!r}")
    backend = resolve_backend(backend, "run_fusion")
    tracks = None
    if callable(rho):  # 4.10's ρ from t2t's two filters, run once here and handed on (matched_rho)
        if model != "t2t":
            rho = 0.4  # not used by the other models (the default)
        else:
            run = lambda m, **kw: run_fusion(m, gyr, dts, z1s, params, slam, idx, R_ahrs=R_ahrs,  # noqa: E731
                                             backend=backend, **kw)
            tracks = run("ahrs", heading_noise=heading_noise), run("slam")
            rho = rho(*tracks)
    rhos = np.broadcast_to(np.asarray(rho, dtype=float), (n,)).copy() if np.ndim(rho) == 0 \
        else np.asarray(rho, dtype=float)
    if rhos.shape != (n,) or not np.all(np.isfinite(rhos)) or (np.abs(rhos) > 1.0).any():
        raise ValueError(f"run_fusion: rho must be a number, ({n},) or a function of the two tracks giving "
                         f"that, finite, |rho| <= 1")
    used = idx >= 0

    if backend == "compiled" and tracks is not None:  # the two filters ran above: only the fusion
        x_out, P_out, clipped = kernels.t2t_tracks(tracks[0]["x"], tracks[0]["P"], tracks[1]["x"],
                                                   tracks[1]["P"], rhos, _RHO_MODES.index(rho_mode))
        return dict(_fusion_outputs(x_out, P_out, used, clipped, backend), rho=rhos)

    if backend == "compiled":
        x_out = np.empty((n, 7))
        P_out = np.empty((n, 7, 7))
        clipped = np.zeros(n, dtype=bool)
        if slam is None:
            sz, srm, srt = np.zeros((1, 3)), np.zeros((1, 3, 3)), np.zeros((1, 3, 3))
        else:
            sz, srm, srt = slam.z, slam.R_meas, slam.R_track
        a = kernels.as_arg
        exact, mode, inv, qgyro, *_ = _flags(params)
        kernels.fusion_loop(
            MODELS.index(model), a(gyr), a(dts), a(z1s), a(R1), a(params.Q), a(params.x0), a(params.P0),
            exact, mode, inv, qgyro, a(params.gyro_var_deg2_s2), a(sz), a(srm), a(srt),
            a(idx, np.int64), a(rhos), _RHO_MODES.index(rho_mode), a(np.r_[hq, 0.0]), x_out, P_out, clipped)
        return _fusion_outputs(x_out, P_out, used, clipped, backend)

    f1 = AhrsEkf(params, backend="python")  # the AHRS filter (or the single filter of the feedback models)
    f2 = AhrsEkf(params, backend="python")  # the SLAM filter (track-to-track models)
    P12 = f1.P.copy()  # both start from the same prior: identical initial errors
    x_out = np.empty((n, 7))
    P_out = np.empty((n, 7, 7))
    clipped = np.zeros(n, dtype=bool)

    for k in range(n):
        j = idx[k]
        if model in ("ahrs", "augmented", "mmse", "slam"):
            f = f2 if model == "slam" else f1
            if k > 0:
                f.predict(gyr[k - 1], dts[k - 1])
                _add_heading_noise(f, hq[k - 1])
            z1 = z1s[k]
            if model == "ahrs" or (j < 0 and model != "slam"):
                _update(f, z1, R1)
            elif model == "slam":
                if j >= 0:
                    _update(f, slam.z[j], slam.R_track[j])
            elif model == "augmented":
                zu1, hu1, Hu1, Ru1, w1 = _ekf_pair_gain(f, z1, R1)
                zu2, hu2, Hu2, Ru2, w2 = _ekf_pair_gain(f, slam.z[j], slam.R_meas[j])
                z, H, R = augment(zu1, Hu1, Ru1, zu2, Hu2, Ru2)
                f.update_general(z, np.concatenate([hu1, hu2]), H, R, w1 + [len(zu1) + i for i in w2])
            else:  # mmse: needs H1 = H2, so the compass-less yaw comes from the SLAM alone
                z2, R2 = slam.z[j], slam.R_meas[j]
                zf, Rf = mmse_measurement(np.where(np.isfinite(z1), z1, z2), R1, z2, R2, [0, YAW])
                if not np.isfinite(z1[YAW]):
                    zf[YAW], Rf[YAW, :], Rf[:, YAW] = z2[YAW], R2[YAW, :], R2[:, YAW]
                _update(f, zf, Rf)
            x_out[k], P_out[k] = f.x, f.P
            continue

        if model == "mtf":
            if k > 0:
                f1.predict(gyr[k - 1], dts[k - 1])
            if j < 0:
                _update(f1, z1s[k], R1)
                x_out[k], P_out[k] = f1.x, f1.P
                continue
            # both corrections from the one prior, in the EKF's own 7-D linearisation, where the
            # common-prior algebra is exact (S has rank 3 and x2 − x1 lies in its range); then
            # the EKF's normalisation of the fused state
            zu1, hu1, Hu1, Ru1, w1 = _ekf_pair_gain(f1, z1s[k], R1)
            zu2, hu2, Hu2, Ru2, w2 = _ekf_pair_gain(f1, slam.z[j], slam.R_meas[j])
            x, P, _ = mtf_correct(f1.x, f1.P, zu1, Hu1, Ru1, zu2, Hu2, Ru2, hu1, hu2, w1, w2)
            f1.x, f1.P = x, P  # feedback
            f1.normalize()
            x_out[k], P_out[k] = f1.x, f1.P
            continue

        # t2t, t2t-exact, convex: two independent filters
        if k > 0:
            x1_prev, x2_prev = f1.x.copy(), f2.x.copy()
            F1, Jn1 = _predict(f1, gyr[k - 1], dts[k - 1])
            _add_heading_noise(f1, hq[k - 1])  # filter 1's own noise: P12 (4.9) is unchanged
            F2, Jn2 = _predict(f2, gyr[k - 1], dts[k - 1])
            if model == "t2t-exact":
                # 4.9's prediction, with each filter's normalisation: J1 (F1 P12 F2ᵀ + Q12) J2ᵀ;
                # the process noise is common (one gyro): Q12 = Q, or with quat_noise="gyro"
                # the gyro noise through each filter's own G: G1 Σw G2ᵀ
                P12 = F1 @ P12 @ F2.T + Jn1 @ _cross_process_noise(params, x1_prev, x2_prev, dts[k - 1]) @ Jn2.T
        A1 = _update(f1, z1s[k], R1)
        A2 = _update(f2, slam.z[j], slam.R_track[j]) if j >= 0 else np.eye(7)
        if model == "t2t-exact":
            P12 = A1 @ P12 @ A2.T
            C = P12
        elif model == "t2t":
            C = _rho_6d(f1.P, f2.P, f1.x, f2.x, rhos[k], rho_mode)
        else:
            C = None
        x_out[k], P_out[k], clip = _fuse_states(f1.x, f1.P, f2.x, f2.P, C, f1.quaternion)
        clipped[k] = clip

    out = _fusion_outputs(x_out, P_out, used, clipped, "python")
    return out if tracks is None else dict(out, rho=rhos)


_RHO_MODES = ("elementwise", "diagonal", "matrix")


def _add_heading_noise(ekf, h: float) -> None:
    """``P_q += h v vᵀ``, ``v = ½ (0, e_z) ⊗ q``: variance h (rad²) on the rotation about the
    navigation vertical (run_fusion's ``heading_noise``); v ⟂ q, so P stays on the tangent."""
    if h <= 0.0:
        return
    qs, qx, qy, qz = ekf.x[3:] / np.linalg.norm(ekf.x[3:])
    v = 0.5 * np.array([-qz, -qy, qx, qs])
    ekf.P[3:, 3:] += h * np.outer(v, v)


def open_loop_heading_noise(t, params) -> np.ndarray:
    """Per-step heading variance increments (N−1,) rad² of an AHRS without a compass: its heading
    is the gyro integrated, so its error variance grows as ``v(t) = σ_b0² t² + σ_bw² t³ / 3``
    (t from the first sample; σ_b0² the prior bias variance, the mean of ``P0``'s bias block;
    σ_bw² the bias random walk per second, Q's bias terms over the median step), the gyro's
    white noise being in Q already. An EKF whose tilt measurements appear to observe the
    vertical bias in motion (accelerations read as tilt) shrinks its heading variance below
    this; the fusion models add the difference of v between steps to the AHRS filter's heading,
    so 4.7–4.8 hand the heading to the SLAM as it goes stale (issue 31)."""
    from .ahrs_ekf import DEG2RAD
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return np.zeros(0)
    dt = float(np.median(np.diff(t)))
    sb0 = float(np.mean(np.diag(params.P0)[:3])) * DEG2RAD**2
    sbw = float(np.mean(np.diag(params.Q)[:3])) * DEG2RAD**2 / max(dt, 1e-12)
    s = t - t[0]
    v = sb0 * s**2 + sbw * s**3 / 3.0
    return np.maximum(np.diff(v), 0.0)


RHO_MAX = 0.95  # matched_rho's upper bound: 4.10's joint covariance is valid to 1, S singular there


def matched_rho(track1: dict, track2: dict, slam_used, tau_steps: float, rho_max: float = RHO_MAX) -> np.ndarray:
    """4.10's ρ per step, estimated causally from the two tracks of the track-to-track models
    (``track1`` the AHRS filter's, ``track2`` the SLAM filter's :func:`run_fusion` outputs — the
    ``ahrs`` and ``slam`` models, which are t2t's two filters: t2t has no feedback) by covariance
    matching on their difference, not the thesis's (its ρ = 0.4 is a fixed guess).

    The difference ``d = Log(q1⁻¹ ⊗ q2)`` of two tracks with covariances P1, P2 (rotation blocks)
    and cross-covariance ``P12 = ρ P1^½ P2^½`` (4.10, matrix form) has
    ``E[d dᵀ] = P1 + P2 − ρ C`` with ``C = P1^½ P2^½ + (P1^½ P2^½)ᵀ``; whitened by
    ``S0 = P1 + P2``: ``E[dᵀ S0⁻¹ d] = 3 − ρ tr(S0⁻¹ C)``, so
    ``ρ̂_k = (3 − ⟨dᵀ S0⁻¹ d⟩_k) / ⟨tr(S0⁻¹ C)⟩_k``, the means exponentially weighted over the
    steps up to k (time constant ``tau_steps``), from the first step the SLAM filter was
    corrected (0 before: nothing to match), clipped to ``[0, rho_max]``. Two tracks whose
    difference is larger than their covariances allow (overconfident, or correlated negatively)
    get ρ̂ = 0: the basic convex combination (4.11–4.12). Returns (N,)."""
    from .quaternion import conj, log, mul, normalize
    q1, q2 = track1["quat"], track2["quat"]
    P1, P2 = track1["rot_cov"], track2["rot_cov"]
    n = len(q1)
    d = log(normalize(mul(conj(q1), q2)))
    S0 = P1 + P2
    C = _sqrtm_psd(P1) @ _sqrtm_psd(P2)
    C = C + np.swapaxes(C, 1, 2)
    Si = np.linalg.inv(S0)
    nis = np.einsum("ni,nij,nj->n", d, Si, d)
    trc = np.einsum("nij,nji->n", Si, C)
    used = np.asarray(slam_used, dtype=bool)
    rho = np.zeros(n)
    if not used.any():
        return rho
    k0 = int(np.flatnonzero(used)[0])
    # the exponentially weighted means from k0 on: y_k = a y_{k−1} + (1 − a) x_k, y_{k0} = x_{k0}
    from scipy.signal import lfilter
    a = float(np.exp(-1.0 / max(tau_steps, 1.0)))
    nis_mean, trc_mean = (lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])[0] for x in (nis[k0:], trc[k0:]))
    rho[k0:] = (3.0 - nis_mean) / np.maximum(trc_mean, 1e-12)
    return np.clip(rho, 0.0, rho_max)


def _fusion_outputs(x_out, P_out, used, clipped, backend: str) -> dict[str, np.ndarray]:
    """run_fusion's read-outs: unit quaternion, ``G P_q Gᵀ`` (rotation_error_jacobian), trace
    (the compiled backend's by :func:`kalman_baseline.kernels.track_outputs`, the same sums)."""
    if backend == "compiled":
        quat, rot_cov, trace = kernels.track_outputs(x_out, P_out)
        return {"x": x_out, "P": P_out, "quat": quat, "rot_cov": rot_cov, "quat_cov_trace": trace,
                "slam_used": used, "cov_clipped": clipped, "backend": backend}
    quat = x_out[:, 3:] / np.linalg.norm(x_out[:, 3:], axis=1, keepdims=True)
    qs, qx, qy, qz = quat.T
    # G = 2 [−q_v, qs I − [q_v]×] per sample (kalman_baseline.ahrs_ekf.rotation_error_jacobian)
    G = 2.0 * np.stack([np.stack([-qx, qs, qz, -qy], -1), np.stack([-qy, -qz, qs, qx], -1),
                        np.stack([-qz, qy, -qx, qs], -1)], axis=-2)
    rot_cov = G @ P_out[:, 3:, 3:] @ np.swapaxes(G, 1, 2)
    return {"x": x_out, "P": P_out, "quat": quat, "rot_cov": 0.5 * (rot_cov + np.swapaxes(rot_cov, 1, 2)),
            "quat_cov_trace": np.trace(P_out[:, 3:, 3:], axis1=1, axis2=2), "slam_used": used,
            "cov_clipped": clipped, "backend": backend}


def _cross_process_noise(params, x1, x2, dt):
    """The process-noise cross term of two filters driven by the same gyro (module doc of
    :mod:`kalman_baseline.ahrs_ekf` for ``quat_noise``)."""
    if getattr(params, "quat_noise", "thesis") != "gyro":
        return params.Q
    from .ahrs_ekf import DEG2RAD
    Q = params.Q.copy()
    G1 = 0.5 * DEG2RAD * dt * xi_matrix(x1[3:])
    G2 = 0.5 * DEG2RAD * dt * xi_matrix(x2[3:])
    Q[3:, 3:] = G1 @ np.diag(params.gyro_var_deg2_s2) @ G2.T
    return Q


def _sqrtm_psd(P):
    """The symmetric square root of the PSD part of P (..., n, n)."""
    w, V = np.linalg.eigh(0.5 * (P + np.swapaxes(P, -1, -2)))
    return (V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]) @ np.swapaxes(V, -1, -2)
