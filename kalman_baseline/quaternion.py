"""Quaternion math of the thesis, ch. 3.3–3.4 (the one rotation module of ``kalman_baseline``).

Conventions, as the thesis's:

* ``q = [qs, qx, qy, qz]`` (scalar first, 3.6), Hamilton product (3.10), ``q`` maps body vectors
  into the navigation frame: ``r_n = q ⊗ r_b ⊗ q*`` (3.12), ``C = C_nb`` (3.13);
* Euler angles ZYX, ``C_nb = Rz(ψ) Ry(φ) Rx(θ)`` (3.4), ``q = q_yaw ⊗ q_pitch ⊗ q_roll`` (3.9).
  **The thesis names roll θ, pitch φ and yaw ψ** (θ/φ swapped relative to most texts); every
  function here takes and returns ``(roll, pitch, yaw)`` in that order, in radians;
* body rates ``w`` in rad/s in this module (the EKF's °/s live in :mod:`kalman_baseline.ahrs_ekf`).

Every function takes arrays of shape (..., 4) / (..., 3) and broadcasts over the leading axes.

Erratum found while checking 3.19 against the DCM: for φ → −π/2 the printed
``ψ + θ = atan2(c23 + c12, c13 − c22)`` is off by π (at φ = −π/2, c23 + c12 = −2 sin(ψ+θ) and
c13 − c22 = −2 cos(ψ+θ)); :func:`euler_near_gimbal_lock` uses ``atan2(−c23 − c12, c22 − c13)``.
3.18 (φ → +π/2) is right as printed. Both are tested against scipy.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "IDENTITY", "rot", "mul", "conj", "norm", "normalize", "left_matrix", "right_matrix", "rotate",
    "dcm", "from_euler", "euler", "euler_near_gimbal_lock", "GimbalLockEuler", "omega",
    "step_exact", "step_first_order", "exp_rotvec", "log", "wrap",
]

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def rot(angle, axis) -> np.ndarray:
    """``Rot(a, v) = (cos a/2, v sin a/2)`` (3.7–3.8); ``axis`` is normalised here."""
    angle = np.asarray(angle, dtype=float)
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * angle[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def mul(q, p) -> np.ndarray:
    """Hamilton product ``q ⊗ p`` (3.10)."""
    q = np.asarray(q, dtype=float)
    p = np.asarray(p, dtype=float)
    qs, qx, qy, qz = np.moveaxis(q, -1, 0)
    ps, px, py, pz = np.moveaxis(p, -1, 0)
    return np.stack([
        qs * ps - qx * px - qy * py - qz * pz,
        qs * px + qx * ps + qy * pz - qz * py,
        qs * py - qx * pz + qy * ps + qz * px,
        qs * pz + qx * py - qy * px + qz * ps,
    ], axis=-1)


def conj(q) -> np.ndarray:
    """``q* = [qs, −qx, −qy, −qz]``; the inverse of a unit quaternion."""
    return np.asarray(q, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])


def norm(q) -> np.ndarray:
    return np.linalg.norm(np.asarray(q, dtype=float), axis=-1)


def normalize(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def left_matrix(q) -> np.ndarray:
    """``Q(q)`` with ``q ⊗ p = Q(q) p`` (3.11)."""
    qs, qx, qy, qz = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([qs, -qx, -qy, -qz], -1),
        np.stack([qx, qs, -qz, qy], -1),
        np.stack([qy, qz, qs, -qx], -1),
        np.stack([qz, -qy, qx, qs], -1),
    ], axis=-2)


def right_matrix(p) -> np.ndarray:
    """``P(p)`` with ``q ⊗ p = P(p) q``."""
    ps, px, py, pz = np.moveaxis(np.asarray(p, dtype=float), -1, 0)
    return np.stack([
        np.stack([ps, -px, -py, -pz], -1),
        np.stack([px, ps, pz, -py], -1),
        np.stack([py, -pz, ps, px], -1),
        np.stack([pz, py, -px, ps], -1),
    ], axis=-2)


def rotate(q, v) -> np.ndarray:
    """``q ⊗ (0, v) ⊗ q*`` (3.12): body vector -> navigation frame for ``q = q_nb``."""
    v = np.asarray(v, dtype=float)
    vq = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)
    return mul(mul(q, vq), conj(q))[..., 1:]


def dcm(q) -> np.ndarray:
    """Direction cosine matrix ``C = C_nb`` of (3.13), (..., 3, 3); exact for unit ``q``."""
    qs, qx, qy, qz = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([qs**2 + qx**2 - qy**2 - qz**2, 2 * (qx * qy - qs * qz), 2 * (qs * qy + qx * qz)], -1),
        np.stack([2 * (qs * qz + qx * qy), qs**2 - qx**2 + qy**2 - qz**2, 2 * (qy * qz - qs * qx)], -1),
        np.stack([2 * (qx * qz - qs * qy), 2 * (qy * qz + qs * qx), qs**2 - qx**2 - qy**2 + qz**2], -1),
    ], axis=-2)


def from_euler(roll, pitch, yaw) -> np.ndarray:
    """``q = q_yaw ⊗ q_pitch ⊗ q_roll`` (3.9) with θ = roll (x), φ = pitch (y), ψ = yaw (z)."""
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    ex, ey, ez = np.eye(3)
    return mul(mul(rot(yaw, ez), rot(pitch, ey)), rot(roll, ex))


def euler(q) -> np.ndarray:
    """(..., 3) ``[roll θ, pitch φ, yaw ψ]`` (rad) of (3.15)–(3.17).

    θ, ψ ∈ (−π, π], φ ∈ [−π/2, π/2]. The asin argument is clipped to [−1, 1] (rounding); near
    φ = ±π/2 θ and ψ are ill-defined: use :class:`GimbalLockEuler` for a continuous output.
    """
    qs, qx, qy, qz = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    roll = np.arctan2(2 * (qy * qz + qs * qx), qs**2 - qx**2 - qy**2 + qz**2)
    pitch = np.arcsin(np.clip(-2 * (qx * qz - qs * qy), -1.0, 1.0))
    yaw = np.arctan2(2 * (qs * qz + qx * qy), qs**2 + qx**2 - qy**2 - qz**2)
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_near_gimbal_lock(c: np.ndarray, frozen: float, freeze: str) -> tuple[float, float]:
    """(roll θ, yaw ψ) at φ ≈ ±π/2 from the DCM ``c`` (3×3) with one of them frozen (3.18–3.19).

    ``freeze`` is ``"yaw"`` (ψ = ``frozen``, θ solved) or ``"roll"`` (θ = ``frozen``, ψ solved).
    φ ≈ +π/2: ``ψ − θ = atan2(c23 − c12, c13 + c22)`` (3.18);
    φ ≈ −π/2: ``ψ + θ = atan2(−c23 − c12, c22 − c13)`` (3.19, corrected by π, see module doc).
    Indices cij are 1-based as in the thesis.
    """
    c12, c13, c22, c23 = c[0, 1], c[0, 2], c[1, 1], c[1, 2]
    if c[2, 0] <= 0.0:  # c31 = −sin φ, so φ > 0
        diff = float(np.arctan2(c23 - c12, c13 + c22))  # ψ − θ
        if freeze == "yaw":
            return _wrap(frozen - diff), frozen
        return frozen, _wrap(frozen + diff)
    total = float(np.arctan2(-c23 - c12, c22 - c13))  # ψ + θ
    if freeze == "yaw":
        return _wrap(total - frozen), frozen
    return frozen, _wrap(total - frozen)


def wrap(a):
    """Angle(s) wrapped to (−π, π]."""
    return -((-np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi)


def _wrap(a: float) -> float:
    return float(wrap(a))


class GimbalLockEuler:
    """Euler angles of a stream of quaternions with the thesis's gimbal-lock handling (3.18–3.19).

    Away from φ = ±π/2 (|φ| < π/2 − ``threshold_rad``) it returns (3.15)–(3.17). Inside the band it
    freezes one of ψ, θ at its last value and solves the other from 3.18/3.19, alternating which
    one is frozen from one call to the next, as the thesis advises, so neither jumps.
    """

    def __init__(self, threshold_rad: float = np.radians(0.5)):
        self.threshold_rad = float(threshold_rad)
        self.last: np.ndarray | None = None
        self._freeze_yaw = True

    def __call__(self, q) -> np.ndarray:
        q = normalize(q)
        out = euler(q)
        if abs(out[1]) > np.pi / 2 - self.threshold_rad and self.last is not None:
            c = dcm(q)
            if self._freeze_yaw:
                roll, yaw = euler_near_gimbal_lock(c, float(self.last[2]), "yaw")
            else:
                roll, yaw = euler_near_gimbal_lock(c, float(self.last[0]), "roll")
            self._freeze_yaw = not self._freeze_yaw
            out = np.array([roll, out[1], yaw])
        self.last = out
        return out


def omega(w) -> np.ndarray:
    """Ω(w) of (3.20), (..., 4, 4): ``q̇ = ½ Ω q``, i.e. ``Ω q = q ⊗ (0, w)`` (body rates)."""
    w = np.asarray(w, dtype=float)
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    # entries written into one preallocated array (nested np.stack cost ~15 µs per 4×4)
    om = np.zeros(w.shape[:-1] + (4, 4))
    om[..., 0, 1], om[..., 0, 2], om[..., 0, 3] = -wx, -wy, -wz
    om[..., 1, 0], om[..., 1, 2], om[..., 1, 3] = wx, wz, -wy
    om[..., 2, 0], om[..., 2, 1], om[..., 2, 3] = wy, -wz, wx
    om[..., 3, 0], om[..., 3, 1], om[..., 3, 2] = wz, wy, -wx
    return om


def exp_rotvec(sigma) -> np.ndarray:
    """``r = [cos σ/2, σ_v sin(σ/2)/σ]`` of (3.25)–(3.28) for a rotation vector σ = wΔt (rad)."""
    sigma = np.asarray(sigma, dtype=float)
    s = np.linalg.norm(sigma, axis=-1, keepdims=True)
    ac = np.cos(0.5 * s)
    # sin(σ/2)/σ with its Taylor series near 0 (the printed 3.27 divides by zero at rest)
    safe = np.where(s > 1e-6, s, 1.0)
    as_ = np.where(s > 1e-6, np.sin(0.5 * safe) / safe, 0.5 - s**2 / 48.0)
    return np.concatenate([ac, as_ * sigma], axis=-1)


def log(q) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion (the inverse of :func:`exp_rotvec`), angle ≤ π."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    safe = np.where(s > 1e-12, s, 1.0)
    k = np.where(s > 1e-12, angle / safe, 2.0 / np.maximum(q[..., :1], 1e-300))
    return k * v


def step_exact(q, w, dt) -> np.ndarray:
    """Exact step for a constant body rate over Δt: ``q_k+1 = q_k ⊗ r_k`` (3.24–3.28), w in rad/s.

    Equal to ``M(σ) q_k`` of (3.29–3.30)."""
    w = np.asarray(w, dtype=float)
    return mul(q, exp_rotvec(w * np.asarray(dt, dtype=float)[..., None] if np.ndim(dt) else w * dt))


def step_first_order(q, w, dt) -> np.ndarray:
    """First-order step ``q_k+1 = (I + ½ Ω Δt) q_k`` (3.37), w in rad/s. Does not keep |q| = 1."""
    q = np.asarray(q, dtype=float)
    dq = np.einsum("...ij,...j->...i", omega(w), q)
    return q + 0.5 * np.asarray(dt, dtype=float)[..., None] * dq if np.ndim(dt) else q + 0.5 * dt * dq
