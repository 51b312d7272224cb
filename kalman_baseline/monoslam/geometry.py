"""MonoSLAM geometry with analytic Jacobians (thesis ch. 1, app. B; Civera, Davison & Montiel,
"Inverse depth parametrization for monocular SLAM", IEEE T-RO 24(5), 2008).

Everything here is a pure function of numpy arrays, vectorised over features. Conventions:

* quaternions Hamilton, scalar first ``[w, x, y, z]``; the camera quaternion ``q`` maps camera
  vectors into the SLAM world frame (``R_wc``), and ``R(q)`` is the DCM of thesis eq. 3.13 — the
  quadratic form, so that derivatives with respect to all four components exist; every function
  of the state below is invariant to the scale of ``q`` (projection is a ratio, init uses atan2),
  so the EKF's quaternion never runs away along its norm;
* camera frame = OpenCV's (x right, y down, z forward). The thesis's pinhole 1.20 is written
  ``u = u0 − f hx/(sx hz)`` for a camera whose x and y axes point left and up; with OpenCV axes the
  same model reads ``u = cx + fx hx/hz``, ``v = cy + fy hy/hz`` (B.1–B.5);
* distortion: OpenCV's radial-tangential model ``(k1, k2, p1, p2)`` applied to the normalised
  coordinates (the thesis cites the calibrated distortion of its references; the EuRoC and
  rendered cameras are calibrated in this model);
* inverse-depth feature ``y = (x, y, z, θ, φ, ρ)`` (1.16): first camera centre, azimuth,
  elevation, inverse depth; ``u(θ, φ) = (cos φ sin θ, −sin φ, cos φ cos θ)`` (1.18); Civera's
  scaled ray ``h_W = ρ (p0 − r) + u`` (1.19 multiplied by ρ, which does not change the
  projection and stays finite as ρ → 0).
"""

from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------------------------------
# quaternions


def qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q (thesis 3.10), broadcasting."""
    pw, px, py, pz = np.moveaxis(np.asarray(p, float), -1, 0)
    qw, qx, qy, qz = np.moveaxis(np.asarray(q, float), -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def qleft(q: np.ndarray) -> np.ndarray:
    """Matrix L(q) with q ⊗ p = L(q) p (thesis 3.11)."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def qright(q: np.ndarray) -> np.ndarray:
    """Matrix R(q) with p ⊗ q = R(q) p."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def rotmat(q: np.ndarray) -> np.ndarray:
    """DCM of thesis 3.13 (quadratic in q; a rotation for unit q), broadcasting over (..., 4)."""
    w, x, y, z = np.moveaxis(np.asarray(q, float), -1, 0)
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (w * y + x * z)], -1),
        np.stack([2 * (w * z + x * y), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)


def drotmat(q: np.ndarray) -> np.ndarray:
    """(4, 3, 3): ∂R/∂w, ∂R/∂x, ∂R/∂y, ∂R/∂z of :func:`rotmat`."""
    w, x, y, z = q
    return 2.0 * np.array([
        [[w, -z, y], [z, w, -x], [-y, x, w]],
        [[x, y, z], [y, -x, -w], [z, w, -x]],
        [[-y, x, w], [x, y, z], [-w, z, -y]],
        [[-z, -w, x], [w, -z, y], [x, y, z]],
    ])


def qexp(w_dt: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector ``w_dt`` (thesis 3.24–3.30)."""
    a = float(np.linalg.norm(w_dt))
    if a < 1e-12:
        return np.array([1.0, 0.5 * w_dt[0], 0.5 * w_dt[1], 0.5 * w_dt[2]]) / np.sqrt(1 + 0.25 * a * a)
    return np.concatenate([[np.cos(a / 2)], np.sin(a / 2) / a * np.asarray(w_dt, float)])


def dqexp_dw(w: np.ndarray, dt: float) -> np.ndarray:
    """(4, 3) derivative of ``qexp(w·dt)`` with respect to ``w``."""
    n = float(np.linalg.norm(w))
    if n < 1e-10:
        return np.vstack([np.zeros((1, 3)), 0.5 * dt * np.eye(3)])
    a = n * dt
    s, c = np.sin(a / 2), np.cos(a / 2)
    d = np.empty((4, 3))
    d[0] = -0.5 * dt * s * w / n
    d[1:] = (s / n) * np.eye(3) + np.outer(w, w) / n * (0.5 * dt * c / n - s / (n * n))
    return d


def dnormalize(q: np.ndarray) -> np.ndarray:
    """(4, 4) Jacobian of q / |q|."""
    n = float(np.linalg.norm(q))
    return (np.eye(4) - np.outer(q, q) / (n * n)) / n


def rot_cov_from_quat_cov(q: np.ndarray, Pq: np.ndarray) -> np.ndarray:
    """3×3 right-perturbation covariance (``q_true = q ⊗ Exp(δθ)``) of a 4×4 quaternion covariance:
    ``δθ ≈ 2·vec(q⁻¹ ⊗ δq)``."""
    qc = np.array([q[0], -q[1], -q[2], -q[3]]) / float(np.dot(q, q))
    J = 2.0 * qleft(qc)[1:, :]
    return J @ Pq @ J.T


# ------------------------------------------------------------------------------------------
# camera: pinhole + radial-tangential distortion (1.20, app. B)


class Camera:
    """Pinhole intrinsics ``K`` and OpenCV radial-tangential distortion ``(k1, k2, p1, p2)``."""

    def __init__(self, K: np.ndarray, dist=None, width: int = 0, height: int = 0):
        K = np.asarray(K, float)
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.K = K
        d = np.zeros(4) if dist is None else np.asarray(dist, float).ravel()
        if d.size < 4:
            d = np.concatenate([d, np.zeros(4 - d.size)])
        if d.size > 4 and np.any(d[4:] != 0):
            raise ValueError(f"Camera.dist: only (k1, k2, p1, p2) are modelled, got {d.tolist()}")
        self.k1, self.k2, self.p1, self.p2 = d[:4]
        self.width, self.height = int(width), int(height)
        self.has_dist = bool(np.any(d[:4] != 0))

    def distort(self, xn: np.ndarray, jac: bool = False):
        """Normalised undistorted (n, 2) -> normalised distorted (n, 2) [, (n, 2, 2) Jacobian]."""
        x, y = xn[..., 0], xn[..., 1]
        r2 = x * x + y * y
        rad = 1 + self.k1 * r2 + self.k2 * r2 * r2
        xd = x * rad + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * rad + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        out = np.stack([xd, yd], -1)
        if not jac:
            return out
        drad = 2 * (self.k1 + 2 * self.k2 * r2)  # ∂rad/∂x = drad·x
        J = np.empty(xn.shape[:-1] + (2, 2))
        J[..., 0, 0] = rad + x * drad * x + 2 * self.p1 * y + 6 * self.p2 * x
        J[..., 0, 1] = x * drad * y + 2 * self.p1 * x + 2 * self.p2 * y
        J[..., 1, 0] = y * drad * x + 2 * self.p1 * x + 2 * self.p2 * y
        J[..., 1, 1] = rad + y * drad * y + 6 * self.p1 * y + 2 * self.p2 * x
        return out, J

    def undistort(self, xd: np.ndarray, iters: int = 12):
        """Normalised distorted -> undistorted by Newton's method; returns (xn, ∂xn/∂xd)."""
        xn = np.array(xd, float, copy=True)
        if not self.has_dist:
            J = np.broadcast_to(np.eye(2), xn.shape[:-1] + (2, 2)).copy()
            return xn, J
        for _ in range(iters):
            f, J = self.distort(xn, jac=True)
            xn = xn - np.linalg.solve(J, (f - xd)[..., None])[..., 0]
        _, J = self.distort(xn, jac=True)
        return xn, np.linalg.inv(J)

    def project(self, hc: np.ndarray, jac: bool = False):
        """Camera-frame rays (n, 3) -> pixels (n, 2) [, ∂pixel/∂hc (n, 2, 3)]."""
        hz = hc[..., 2]
        xn = hc[..., :2] / hz[..., None]
        if jac:
            xd, Jd = self.distort(xn, jac=True)
        else:
            xd = self.distort(xn)
        uv = np.stack([self.cx + self.fx * xd[..., 0], self.cy + self.fy * xd[..., 1]], -1)
        if not jac:
            return uv
        Jp = np.zeros(hc.shape[:-1] + (2, 3))
        Jp[..., 0, 0] = 1 / hz
        Jp[..., 1, 1] = 1 / hz
        Jp[..., 0, 2] = -hc[..., 0] / hz**2
        Jp[..., 1, 2] = -hc[..., 1] / hz**2
        F = np.array([[self.fx, 0.0], [0.0, self.fy]])
        return uv, F @ Jd @ Jp

    def pixel_to_ray(self, uv: np.ndarray):
        """Pixels (n, 2) -> camera rays (n, 3) with z = 1 and ∂ray/∂uv (n, 3, 2)."""
        xd = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], -1)
        xn, Ju = self.undistort(xd)
        ray = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], -1)
        J = np.zeros(uv.shape[:-1] + (3, 2))
        J[..., :2, :] = Ju @ np.diag([1 / self.fx, 1 / self.fy])
        return ray, J


# ------------------------------------------------------------------------------------------
# motion models (1.11–1.13)


def predict_camera(xv: np.ndarray, dt: float, sigma_a: float, sigma_alpha: float,
                   model: str = "constant_velocity"):
    """Camera state ``xv = [r, q, v, ω]`` (13) one step ahead.

    Returns ``(xv', F (13×13), Q (13×13))``. Constant velocity (1.12): ``r += v·Δt``,
    ``q ⊗= q(ω·Δt)``, v and ω constant, impulses ``V = a·Δt``, ``Ω = α·Δt`` (1.13) with
    ``a ~ N(0, σ_a²)``, ``α ~ N(0, σ_α²)`` per axis; ``Q = G diag(σ_a²Δt², σ_α²Δt²) Gᵀ``.
    Constant position (1.11): v and ω are zero, the impulses are the velocities themselves
    (``σ_a``, ``σ_alpha`` are then read as m/s and rad/s): ``r += V·Δt``, ``q ⊗= q(Ω·Δt)``.
    """
    r, q, v, w = xv[0:3], xv[3:7], xv[7:10], xv[10:13]
    out = np.array(xv, float, copy=True)
    F = np.eye(13)
    G = np.zeros((13, 6))
    if model == "constant_velocity":
        qw = qexp(w * dt)
        dq_dw = qleft(q) @ dqexp_dw(w, dt)
        out[0:3] = r + v * dt
        out[3:7] = qmul(q, qw)
        F[0:3, 7:10] = dt * np.eye(3)
        F[3:7, 3:7] = qright(qw)
        F[3:7, 10:13] = dq_dw
        G[0:3, 0:3] = dt * np.eye(3)
        G[3:7, 3:6] = dq_dw
        G[7:10, 0:3] = np.eye(3)
        G[10:13, 3:6] = np.eye(3)
        noise = np.concatenate([np.full(3, (sigma_a * dt) ** 2), np.full(3, (sigma_alpha * dt) ** 2)])
    elif model == "constant_position":
        out[7:13] = 0.0
        F[7:13, 7:13] = 0.0
        G[0:3, 0:3] = dt * np.eye(3)
        G[3:7, 3:6] = qleft(q) @ dqexp_dw(np.zeros(3), dt)
        noise = np.concatenate([np.full(3, sigma_a**2), np.full(3, sigma_alpha**2)])
    else:
        raise ValueError(f"motion model {model!r}: expected 'constant_velocity' or 'constant_position'")
    Q = (G * noise) @ G.T
    return out, F, Q


# ------------------------------------------------------------------------------------------
# features and the measurement model (1.14–1.20)


def ray_u(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """u(θ, φ) = (cos φ sin θ, −sin φ, cos φ cos θ) (1.18)."""
    return np.stack([np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)], -1)


def ray_u_derivs(theta: np.ndarray, phi: np.ndarray):
    du_dth = np.stack([np.cos(phi) * np.cos(theta), np.zeros_like(theta), -np.cos(phi) * np.sin(theta)], -1)
    du_dph = np.stack([-np.sin(phi) * np.sin(theta), -np.cos(phi), -np.sin(phi) * np.cos(theta)], -1)
    return du_dth, du_dph


def ray_world_id(r: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Scaled world ray h_W = ρ (p0 − r) + u(θ, φ) of inverse-depth features y (n, 6)."""
    return y[:, 5:6] * (y[:, 0:3] - r) + ray_u(y[:, 3], y[:, 4])


def measure(cam: Camera, r: np.ndarray, q: np.ndarray, y_id: np.ndarray, y_xyz: np.ndarray,
            jac: bool = True):
    """Predicted pixels of inverse-depth features ``y_id`` (n, 6) and XYZ features ``y_xyz`` (k, 3)
    seen from camera (r, q).

    Returns ``(uv (n+k, 2), hz (n+k,), Jc (n+k, 2, 7), Jid (n, 2, 6), Jxyz (k, 2, 3))``: Jc is the
    Jacobian with respect to ``[r, q]``, the others with respect to each feature's own parameters
    (1.15, 1.19, 1.20). ``hz`` (camera-frame depth of the scaled ray) tells which rays point forward.
    """
    R = rotmat(q)
    hw_id = ray_world_id(r, y_id) if len(y_id) else np.zeros((0, 3))
    hw_xyz = y_xyz - r if len(y_xyz) else np.zeros((0, 3))
    hw = np.vstack([hw_id, hw_xyz])
    hc = hw @ R  # rows: R^T h_W
    if not jac:
        return cam.project(hc), hc[:, 2]
    uv, Jpix = cam.project(hc, jac=True)  # (m, 2, 3)
    n = len(y_id)
    Rt = R.T
    dR = drotmat(q)
    dhc_dq = np.einsum("nk,jkl->nlj", hw, dR)  # (m, 3, 4): column j = dR_jᵀ h_W
    rho = np.concatenate([y_id[:, 5], np.ones(len(y_xyz))])
    dhc_dr = -rho[:, None, None] * Rt  # (m, 3, 3)
    Jc = np.concatenate([Jpix @ dhc_dr, Jpix @ dhc_dq], axis=2)
    Jid = np.zeros((n, 2, 6))
    if n:
        du_dth, du_dph = ray_u_derivs(y_id[:, 3], y_id[:, 4])
        dhw = np.empty((n, 3, 6))
        dhw[:, :, 0:3] = y_id[:, 5, None, None] * np.eye(3)
        dhw[:, :, 3] = du_dth
        dhw[:, :, 4] = du_dph
        dhw[:, :, 5] = y_id[:, 0:3] - r
        Jid = Jpix[:n] @ (Rt @ dhw)
    Jxyz = Jpix[n:] @ Rt
    return uv, hc[:, 2], Jc, Jid, Jxyz


def init_feature(cam: Camera, r: np.ndarray, q: np.ndarray, uv: np.ndarray, rho0: float):
    """Undelayed inverse-depth initialisation (1.21–1.23) of features at pixels ``uv`` (n, 2).

    Returns ``(y (n, 6), Jr (n, 6, 3), Jq (n, 6, 4), Juv (n, 6, 2), Jrho (6,))``:
    ``h_C = (x̄, ȳ, 1)`` from the undistorted normalised pixel, ``h_W = R(q) h_C`` (1.22),
    ``θ = atan2(h_x, h_z)``, ``φ = atan2(−h_y, √(h_x² + h_z²))`` (1.23 paired as 1.18 requires),
    ``ρ = ρ0``.
    """
    uv = np.atleast_2d(np.asarray(uv, float))
    n = uv.shape[0]
    hc, Jray = cam.pixel_to_ray(uv)  # (n, 3), (n, 3, 2)
    R = rotmat(q)
    hw = hc @ R.T
    hx, hy, hz = hw[:, 0], hw[:, 1], hw[:, 2]
    s2 = hx * hx + hz * hz
    s = np.sqrt(s2)
    n2 = s2 + hy * hy
    y = np.empty((n, 6))
    y[:, 0:3] = r
    y[:, 3] = np.arctan2(hx, hz)
    y[:, 4] = np.arctan2(-hy, s)
    y[:, 5] = rho0
    dang_dhw = np.zeros((n, 2, 3))
    dang_dhw[:, 0, 0] = hz / s2
    dang_dhw[:, 0, 2] = -hx / s2
    dang_dhw[:, 1, 0] = hx * hy / (s * n2)
    dang_dhw[:, 1, 1] = -s / n2
    dang_dhw[:, 1, 2] = hy * hz / (s * n2)
    dhw_dq = np.einsum("jkl,nl->nkj", drotmat(q), hc)  # column j = dR_j h_C
    Jr = np.zeros((n, 6, 3))
    Jr[:, 0:3, :] = np.eye(3)
    Jq = np.zeros((n, 6, 4))
    Jq[:, 3:5, :] = dang_dhw @ dhw_dq
    Juv = np.zeros((n, 6, 2))
    Juv[:, 3:5, :] = dang_dhw @ (R @ Jray)
    Jrho = np.zeros(6)
    Jrho[5] = 1.0
    return y, Jr, Jq, Juv, Jrho


def id_to_xyz(y: np.ndarray):
    """Inverse depth (6) -> point (3) and its Jacobian (3, 6) (1.17)."""
    th, ph, rho = y[3], y[4], y[5]
    u = ray_u(np.array([th]), np.array([ph]))[0]
    du_dth, du_dph = ray_u_derivs(np.array([th]), np.array([ph]))
    J = np.zeros((3, 6))
    J[:, 0:3] = np.eye(3)
    J[:, 3] = du_dth[0] / rho
    J[:, 4] = du_dph[0] / rho
    J[:, 5] = -u / rho**2
    return y[0:3] + u / rho, J


def linearity_index(r: np.ndarray, y: np.ndarray, sigma_rho: float) -> float:
    """Civera et al. 2008's linearity index of an inverse-depth feature seen from camera
    centre r: ``L = 4 σ_d |cos α| / d1`` with ``σ_d = σ_ρ / ρ²``, d1 the distance from the current
    camera, α the parallax angle between the first and the current rays. Below ~0.1 the XYZ
    parametrisation is linear enough to replace it."""
    rho = y[5]
    if rho <= 0:
        return np.inf
    u = ray_u(np.array([y[3]]), np.array([y[4]]))[0]
    m = y[0:3] + u / rho
    hw = m - r
    d1 = float(np.linalg.norm(hw))
    cos_a = float(np.dot(u, hw) / d1)
    return 4.0 * (sigma_rho / rho**2) * abs(cos_a) / d1
