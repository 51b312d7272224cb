"""The thesis's fusion models (ch. 4, eq. 4.3–4.12 and the modified track-to-track fusion of
4.1.2.2) and the synchronisation of its chapter 5.

Two layers:

1. **Generic algebra** over ``(x, P, F, H, R)`` — plain numpy, any state dimension, used by the
   tests on linear Gaussian systems:
   :func:`kf_update`, :func:`augment` (4.3–4.4), :func:`mmse_measurement` (4.5–4.6),
   :func:`t2t_fuse` (4.7–4.8), :func:`cross_covariance_step` (4.9),
   :func:`rho_cross_covariance` (4.10), :func:`mtf_correct` (MTF, 4.1.2.2).
2. **The thesis's AHRS plug-in** (:class:`AhrsFusion`, :func:`run_fusion`): both sensors measure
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

Nothing here imports fgfusion: units are the thesis's (gyro °/s, angles rad).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "wrap_angle", "kf_update", "kalman_gain", "augment", "mmse_measurement", "t2t_fuse",
    "cross_covariance_step", "rho_cross_covariance", "mtf_correct",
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
    W = (P1 - P12) @ np.linalg.pinv(0.5 * (S + S.T), rcond=rcond, hermitian=True)
    x = x1 + W @ (x2 - x1)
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


# ================================================================================================
# Euler angles and covariances


def euler_rate_jacobian(roll: float, pitch: float) -> np.ndarray:
    """``∂(roll, pitch, yaw)/∂δθ`` for a right (body-frame) perturbation ``C = Ĉ·Exp(δθ)`` of
    ``C = Rz(yaw) Ry(pitch) Rx(roll)`` (3.4): the inverse of the body-rate matrix ``ω = E · ė``,
    ``[[1, sinθ tanφ, cosθ tanφ], [0, cosθ, −sinθ], [0, sinθ/cosφ, cosθ/cosφ]]`` (θ roll, φ pitch,
    the thesis's symbols). Singular at pitch ±90°."""
    sr, cr = np.sin(roll), np.cos(roll)
    cp, tp = np.cos(pitch), np.tan(pitch)
    return np.array([[1.0, sr * tp, cr * tp],
                     [0.0, cr, -sr],
                     [0.0, sr / cp, cr / cp]])


def euler_cov_from_rotation_cov(rot_cov: np.ndarray, roll: float, pitch: float) -> np.ndarray:
    """Euler-angle covariance ``J Σ Jᵀ`` of a 3×3 right-perturbation rotation covariance Σ (rad²)
    with ``J`` from :func:`euler_rate_jacobian` (first order)."""
    J = euler_rate_jacobian(roll, pitch)
    C = J @ rot_cov @ J.T
    return 0.5 * (C + C.T)


def xi_matrix(q: np.ndarray) -> np.ndarray:
    """``Ξ(q)`` (4×3) with ``q ⊗ [0, v] = Ξ(q) v`` (Hamilton, scalar first). Its columns are
    orthonormal and orthogonal to a unit ``q``; ``Ξ(q)ᵀ p`` is the vector part of ``q* ⊗ p``."""
    s, x, y, z = q
    return np.array([[-x, -y, -z],
                     [s, -z, y],
                     [z, s, -x],
                     [-y, x, s]])


def _qmul(p, q):
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw])


def _qconj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _qexp(v):
    a = float(np.linalg.norm(v))
    if a < 1e-12:
        q = np.concatenate([[1.0], 0.5 * np.asarray(v, dtype=float)])
        return q / np.linalg.norm(q)
    return np.concatenate([[np.cos(a / 2)], np.sin(a / 2) * np.asarray(v, dtype=float) / a])


def _qlog(q):
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def to_error_state(x: np.ndarray, P: np.ndarray, q_ref: np.ndarray, P_cross_ref=None):
    """Map a 7-state ``x = [b (3), q (4)]`` and its covariance into the 6-D error state
    ``[b − b_ref?, δθ]`` around the reference quaternion: ``δθ = Log(q_ref* ⊗ q)`` (right
    perturbation), ``P6 = J P Jᵀ`` with ``J = blkdiag(I₃, 2 Ξ(q)ᵀ)`` (the Jacobian of δθ at q;
    for q ≈ q_ref). Returns ``(e, P6, J)`` with ``e = [b, δθ]`` (the bias is kept absolute)."""
    b = x[:3]
    q = x[3:7] / np.linalg.norm(x[3:7])
    dtheta = _qlog(_qmul(_qconj(q_ref), q))
    J = np.zeros((6, 7))
    J[:3, :3] = np.eye(3)
    J[3:, 3:] = 2.0 * xi_matrix(q).T
    return np.concatenate([b, dtheta]), J @ P @ J.T, J


def from_error_state(e: np.ndarray, P6: np.ndarray, q_ref: np.ndarray):
    """Inverse of :func:`to_error_state`: ``q = q_ref ⊗ Exp(δθ)`` (unit), 7×7 covariance
    ``Jᵀ⁺ P6 J⁺ᵀ`` with ``J⁺ = blkdiag(I₃, ½ Ξ(q))`` (tangent-projected)."""
    q = _qmul(q_ref, _qexp(e[3:6]))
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
