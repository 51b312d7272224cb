"""The one rotation-math module of ``fgfusion`` (``kalman_baseline`` has its own, transcribing the
thesis). Quaternions are Hamilton, scalar first ``[w, x, y, z]``, arrays (..., 4). Conversions to
other orders happen here and only here (scipy/rerun/TUM are ``[x, y, z, w]``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

# the Hamilton product written once, as the thesis's (3.10) in kalman_baseline (which imports
# nothing of fgfusion): the same formula, so the same roundings in both packages
from kalman_baseline.quaternion import mul as _hamilton

# q_NED_ENU: maps ENU-frame vectors to NED (x_N = y_E, y_E... swap x/y, flip z); a 180° turn about
# (1, 1, 0)/√2. q_NED = Q_NED_FROM_ENU ⊗ q_ENU for a body-to-nav quaternion.
Q_NED_FROM_ENU = np.array([0.0, 1.0 / np.sqrt(2.0), 1.0 / np.sqrt(2.0), 0.0])


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def to_rotation(q_wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(wxyz_to_xyzw(q_wxyz))


def from_rotation(r: Rotation) -> np.ndarray:
    return canonical(xyzw_to_wxyz(r.as_quat()))


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]  # np.linalg.norm: 3x slower


def canonical(q: np.ndarray) -> np.ndarray:
    """Sign-fixed copy with w ≥ 0 (q and −q are the same rotation)."""
    q = np.array(q, dtype=float, copy=True)
    flip = q[..., 0] < 0
    q[flip] *= -1
    return q


def conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q, broadcasting over leading dimensions."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.ndim == 1 and q.ndim > 1:
        # one quaternion times many (a frame turn of a track): its 4x4 left-product matrix in one
        # product, ~2x faster than the broadcast below. einsum, not `@`: a matrix product this
        # size goes to the multithreaded BLAS, whose threads then spin for ~0.1 s of CPU after it
        # (it doubled ahrs-ekf's CPU time on BROAD, issue 32)
        w, x, y, z = p
        return np.einsum("ij,kj->ik", q, np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]))
    return _hamilton(p, q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """q ⊗ (0, v) ⊗ q*: body vectors into the navigation frame for q = q_nb."""
    v = np.asarray(v, dtype=float)
    qv = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)
    return mul(mul(q, qv), conj(q))[..., 1:]


def exp(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation vector (rad)."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a with its series near zero
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 0, angle, 1.0), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half), k * rotvec], axis=-1)


def log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a quaternion, angle in [0, π]."""
    q = canonical(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(s > 1e-12, angle / np.where(s > 0, s, 1.0), 2.0 / np.maximum(q[..., :1], 1e-300))
    return k * v


def to_matrix(q: np.ndarray) -> np.ndarray:
    return to_rotation(q).as_matrix()


# the orthonormality :func:`from_matrix` asks of a matrix to skip scipy's checks: 10x inside the
# tolerance of scipy's own test (``m·mᵀ`` within 1e-12 of I, else it orthonormalises by an SVD)
ORTHONORMAL_TOL = 1e-13


def _orthonormal(m: np.ndarray) -> bool:
    """Every matrix of ``m`` (..., 3, 3) right-handed with ``m·mᵀ`` within :data:`ORTHONORMAL_TOL` of
    I (the six distinct entries, in plain elementwise arithmetic; NaN fails)."""
    a, b, c, d, e, f, g, h, i = np.reshape(m, (-1, 9)).T
    gram = (a * a + b * b + c * c - 1.0, d * d + e * e + f * f - 1.0, g * g + h * h + i * i - 1.0,
            a * d + b * e + c * f, a * g + b * h + c * i, d * g + e * h + f * i)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return bool(all((np.abs(x) <= ORTHONORMAL_TOL).all() for x in gram) and (det > 0.0).all())


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) of rotation matrices (..., 3, 3), scipy's ``from_matrix``. Matrices
    orthonormal to round-off (the solver's, their products) skip scipy's validation — a LAPACK
    determinant and a Gram test per matrix, ~12x the conversion itself (651 matrices 386 -> 29 µs,
    one 90 -> 13 µs) — which they pass: the same quaternions, bit for bit."""
    m = np.asarray(m, dtype=float)
    valid = m.size > 0 and m.shape[-2:] == (3, 3) and _orthonormal(m)  # (else scipy's checks and messages)
    return from_rotation(Rotation.from_matrix(m, assume_valid=valid))


def angle_between_matrices(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) of aᵀb for rotation matrices (..., 3, 3): ``‖a − b‖_F² = 8·sin²(θ/2)``, so
    ``θ = 2·asin(‖a − b‖_F / √8)`` — as precise as :func:`angle_between` for small angles (no
    cancellation) without two conversions to quaternions (scipy's from_matrix, ~1 ms each per
    2 000 matrices)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    s = np.sqrt(np.einsum("...ij,...ij->...", d, d) / 8.0)
    return 2.0 * np.arcsin(np.minimum(s, 1.0))


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Angle (rad) of p ⊗ q⁻¹; q and −q compare equal. ``2·atan2(|v|, |w|)`` of the product
    (:func:`rotation_angle`)."""
    d = mul(normalize(p), conj(normalize(q)))
    return rotation_angle(d[..., 0], np.linalg.norm(d[..., 1:], axis=-1))


def rotation_angle(w: np.ndarray, vector_norm: np.ndarray) -> np.ndarray:
    """The angle (rad) of a quaternion from its scalar part and its vector part's norm:
    ``2·atan2(|v|, |w|)`` in [0, π] (q and −q alike; any common scale cancels). The arccos of
    |w| is blind below ~1e-6° (the future-cut and live-vs-offline tests compare estimates that
    agree to round-off)."""
    return 2.0 * np.arctan2(vector_norm, np.abs(w))


def angle_between_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angle (rad, in [0, π]) between the directions of vectors ``a`` and ``b`` (..., 3):
    ``atan2(|a × b|, a · b)``, of any length (no normalisation or clip) and exact to round-off at
    tiny angles, where the arccos of the unit vectors' dot product is blind below ~1e-6°."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def relative_parts(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The components (w, x, y, z) of ``p ⊗ q*`` (q⁻¹ for a unit q), each (...,) and written out
    (no normalisation, stacking or conjugate copy): for several angles of one error rotation over
    10⁵ samples (``metrics.angle_errors``), where :func:`angle_between`'s arrays cost 3x."""
    pw, px, py, pz = np.moveaxis(np.asarray(p, dtype=float), -1, 0)
    qw, qx, qy, qz = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return (pw * qw + px * qx + py * qy + pz * qz,
            -pw * qx + px * qw - py * qz + pz * qy,
            -pw * qy + px * qz + py * qw - pz * qx,
            -pw * qz - px * qy + py * qx + pz * qw)


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) rad of ``C = Rz(yaw) Ry(pitch) Rx(roll)`` — aerospace ZYX, the thesis's
    3.4 (where θ is roll and φ pitch)."""
    yaw, pitch, roll = np.moveaxis(to_rotation(q).as_euler("ZYX"), -1, 0)
    return np.stack([roll, pitch, yaw], axis=-1)


def from_euler_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    angles = np.stack(np.broadcast_arrays(yaw, pitch, roll), axis=-1)
    return from_rotation(Rotation.from_euler("ZYX", angles))


def ned_from_enu(q_enu_wxyz: np.ndarray) -> np.ndarray:
    """Body-to-ENU quaternion -> body-to-NED (same body frame)."""
    return mul(Q_NED_FROM_ENU, q_enu_wxyz)


def enu_from_ned(q_ned_wxyz: np.ndarray) -> np.ndarray:
    return mul(conj(Q_NED_FROM_ENU), q_ned_wxyz)


def _ned_turn(frame: str) -> np.ndarray:
    """``q_NED_frame``: body-to-``frame`` quaternions become body-to-NED by ``q_NED_frame ⊗ q``."""
    turns = {"NED": np.array([1.0, 0.0, 0.0, 0.0]), "ENU": Q_NED_FROM_ENU}
    if frame not in turns:
        raise ValueError(f"navigation frame {frame!r} not supported (NED or ENU)")
    return turns[frame]


def frame_from_ned(q_ned_wxyz: np.ndarray, frame: str) -> np.ndarray:
    """A body-to-NED quaternion expressed in the navigation frame ``frame`` ("NED" or "ENU")."""
    return mul(conj(_ned_turn(frame)), np.asarray(q_ned_wxyz, dtype=float))


def ned_from_frame(q_wxyz: np.ndarray, frame: str) -> np.ndarray:
    """A body-to-``frame`` quaternion ("NED" or "ENU") expressed in NED."""
    return mul(_ned_turn(frame), np.asarray(q_wxyz, dtype=float))


def z_rotation(psi_rad: float) -> np.ndarray:
    """The quaternion of a rotation by ``psi_rad`` about z."""
    return np.array([np.cos(psi_rad / 2), 0.0, 0.0, np.sin(psi_rad / 2)])


def z_rotation_matrix(psi_rad) -> np.ndarray:
    """The matrices of rotations by ``psi_rad`` (rad; scalar → (3, 3), (K,) → (K, 3, 3)) about z."""
    a = np.asarray(psi_rad, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def best_z_rotation(q_from: np.ndarray, q_to: np.ndarray, weights: np.ndarray | None = None) -> float:
    """ψ of the constant rotation about z with ``q_to ≈ Rz(ψ) ⊗ q_from`` in the chordal
    least-squares sense: maximise ``tr(Rz N)``, ``N = Σ w_k A_k B_kᵀ`` (``A = C(q_from)``,
    ``B = C(q_to)``), so ``ψ = atan2(N01 − N10, N00 + N11)``."""
    A = to_matrix(np.asarray(q_from, dtype=float).reshape(-1, 4))
    B = to_matrix(np.asarray(q_to, dtype=float).reshape(-1, 4))
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=float)
    N = np.einsum("k,kij,klj->il", w, A, B)
    return float(np.arctan2(N[0, 1] - N[1, 0], N[0, 0] + N[1, 1]))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to (−π, π]."""
    return -((-np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi)


def average(quats_wxyz: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Markley's quaternion average (sign-insensitive)."""
    return from_rotation(to_rotation(quats_wxyz).mean(weights=weights))


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices: ``skew(a) @ b == a × b``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SO(3) at rotation vectors ``phi`` (..., 3):
    ``Log(Exp(φ)·Exp(δ)) ≈ φ + J_r⁻¹(φ) δ``, ``J_r⁻¹ = I + ½[φ]× + c·[φ]×²`` with
    ``c = 1/θ² − (1 + cos θ)/(2θ sin θ)`` (1/12 near 0), written entry by entry with
    ``[φ]×² = φφᵀ − θ²·I`` (as :func:`right_jacobian`: no per-vector matrix product; the SLAM
    factors take one per sample per online update)."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.einsum("...i,...i->...", phi, phi)
    th = np.sqrt(th2)
    big = th > 1e-5
    ts = np.where(big, th, 1.0)
    c = np.where(big, 1.0 / ts**2 - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)), 1.0 / 12.0)
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    d = 1.0 - c * th2
    hx, hy, hz = 0.5 * x, 0.5 * y, 0.5 * z
    cxy, cxz, cyz = c * x * y, c * x * z, c * y * z
    out = np.empty(phi.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 1, 1], out[..., 2, 2] = d + c * x * x, d + c * y * y, d + c * z * z
    out[..., 0, 1], out[..., 1, 0] = -hz + cxy, hz + cxy
    out[..., 0, 2], out[..., 2, 0] = hy + cxz, -hy + cxz
    out[..., 1, 2], out[..., 2, 1] = -hx + cyz, hx + cyz
    return out


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at rotation vectors ``phi`` (..., 3): ``Exp(φ + δ) ≈ Exp(φ)·Exp(J_r(φ) δ)``,
    ``J_r = I − (1 − cos θ)/θ²·[φ]× + (θ − sin θ)/θ³·[φ]×²`` (GTSAM's ``Rot3::Expmap`` derivative),
    written entry by entry with ``[φ]×² = φφᵀ − θ²·I`` (no per-vector matrix product)."""
    phi = np.asarray(phi, dtype=float)
    th2 = np.einsum("...i,...i->...", phi, phi)
    th = np.sqrt(th2)
    big = th > 1e-5
    ts = np.where(big, th, 1.0)
    a = np.where(big, (1.0 - np.cos(ts)) / ts**2, 0.5 - th2 / 24.0)
    b = np.where(big, (ts - np.sin(ts)) / ts**3, 1.0 / 6.0 - th2 / 120.0)
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    d = 1.0 - b * th2
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    out = np.empty(phi.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 1, 1], out[..., 2, 2] = d + b * x * x, d + b * y * y, d + b * z * z
    out[..., 0, 1], out[..., 1, 0] = a * z + bxy, -a * z + bxy
    out[..., 0, 2], out[..., 2, 0] = -a * y + bxz, a * y + bxz
    out[..., 1, 2], out[..., 2, 1] = a * x + byz, -a * x + byz
    return out


def exp_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues), (..., 3) -> (..., 3, 3); plain numpy, cheap
    for single vectors in loops (scipy's per-call overhead is ~30 µs)."""
    v = np.asarray(rotvec, dtype=float)
    if v.shape == (3,):  # the loop case: plain floats
        x, y, z = float(v[0]), float(v[1]), float(v[2])
        t2 = x * x + y * y + z * z
        if t2 > 1e-16:
            t = math.sqrt(t2)
            a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
        else:
            a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
        # (a flat list reshaped: numpy's conversion of nested lists was a third of the call)
        return np.array([1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z,
                         a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z,
                         -a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)]).reshape(3, 3)
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    k = skew(v)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-8, np.sin(th) / np.where(th > 0, th, 1.0), 1.0 - th**2 / 6.0)
        b = np.where(th > 1e-8, (1.0 - np.cos(th)) / np.where(th > 0, th, 1.0) ** 2, 0.5 - th**2 / 24.0)
    return np.eye(3) + a * k + b * (k @ k)


def log_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); plain numpy (scipy's
    from_matrix re-orthogonalises and costs ~1 ms per call), scipy near π where the skew part vanishes."""
    m = np.asarray(m, dtype=float)
    tr = np.trace(m, axis1=-2, axis2=-1)
    c = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    th = np.arccos(c)
    w = 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    s = np.sin(th)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(th > 1e-6, th / np.where(s > 0, s, 1.0), 1.0 + th**2 / 6.0)
    out = k[..., None] * w
    near_pi = th > np.pi - 1e-3
    if np.any(near_pi):
        out[near_pi] = Rotation.from_matrix(m[near_pi]).as_rotvec()
    return out
