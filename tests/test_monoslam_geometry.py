# ruff: noqa: B023  (finite-difference lambdas are called inside the loop that defines them)
"""MonoSLAM models (kalman_baseline.monoslam.geometry): every Jacobian against central finite
differences over seeded random states, the camera model against OpenCV's projectPoints, and the
initialisation as the inverse of the measurement."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalman_baseline.monoslam import geometry as g

cv2 = pytest.importorskip("cv2")

K = np.array([[300.0, 0, 161.3], [0, 290.0, 118.7], [0, 0, 1]])
DIST = (-0.28, 0.074, 0.0012, -0.0008)  # EuRoC-like, strong barrel distortion


def fd(f, x, eps=1e-6):
    """Central differences of f (returning any shape) with respect to vector x -> (..., n)."""
    x = np.asarray(x, float)
    cols = []
    for j in range(x.size):
        d = np.zeros_like(x)
        d.flat[j] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)


def rand_q(rng, unit=True):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return q if unit else q * rng.uniform(0.8, 1.2)


def test_rotmat_matches_scipy_and_its_derivative():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rand_q(rng)
        R_ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        np.testing.assert_allclose(g.rotmat(q), R_ref, atol=1e-12)
        qs = rand_q(rng, unit=False)  # the quadratic form, off the unit sphere too
        num = fd(g.rotmat, qs)  # (3, 3, 4)
        np.testing.assert_allclose(np.moveaxis(g.drotmat(qs), 0, -1), num, atol=1e-8)


def test_quaternion_product_matrices():
    rng = np.random.default_rng(1)
    p, q = rand_q(rng), rand_q(rng)
    np.testing.assert_allclose(g.qleft(p) @ q, g.qmul(p, q), atol=1e-14)
    np.testing.assert_allclose(g.qright(q) @ p, g.qmul(p, q), atol=1e-14)
    # q ⊗ p rotates like R(q) R(p)
    np.testing.assert_allclose(g.rotmat(g.qmul(p, q)), g.rotmat(p) @ g.rotmat(q), atol=1e-12)


@pytest.mark.parametrize("w", [np.array([0.3, -1.2, 0.7]), np.array([1e-13, 0, 0])])
def test_qexp_derivative(w):
    dt = 0.05
    np.testing.assert_allclose(g.dqexp_dw(w, dt), fd(lambda v: g.qexp(v * dt), w), atol=1e-8)
    # the exponential is the rotation about w by |w| dt
    q = g.qexp(w * dt)
    ref = Rotation.from_rotvec(w * dt).as_quat()
    np.testing.assert_allclose(q, [ref[3], ref[0], ref[1], ref[2]], atol=1e-12)


@pytest.mark.parametrize("model", ["constant_velocity", "constant_position"])
def test_motion_model_jacobian_and_noise(model):
    rng = np.random.default_rng(2)
    dt, sa, sal = 0.05, 1.3, 2.1
    for _ in range(3):
        xv = np.concatenate([rng.normal(size=3), rand_q(rng), rng.normal(size=3), rng.normal(size=3)])
        if model == "constant_position":
            xv[7:13] = 0.0
        x1, F, Q = g.predict_camera(xv, dt, sa, sal, model)
        np.testing.assert_allclose(F, fd(lambda x: g.predict_camera(x, dt, sa, sal, model)[0], xv), atol=1e-7)
        # Q = G diag(noise) Gᵀ with G = ∂f/∂(V, Ω): the impulses enter as the velocities do (1.12–1.13)
        if model == "constant_velocity":
            G = fd(lambda n: g.predict_camera(np.concatenate([xv[:7], xv[7:] + n]), dt, sa, sal, model)[0],
                   np.zeros(6))
            noise = np.r_[np.full(3, (sa * dt) ** 2), np.full(3, (sal * dt) ** 2)]
        else:
            def f_noise(n):
                x = np.array(xv)
                x[0:3] += n[0:3] * dt
                x[3:7] = g.qmul(xv[3:7], g.qexp(n[3:6] * dt))
                return x
            G = fd(f_noise, np.zeros(6))
            noise = np.r_[np.full(3, sa**2), np.full(3, sal**2)]
        np.testing.assert_allclose(Q, (G * noise) @ G.T, atol=1e-10)
        # constant velocity: the quaternion turns by ω·Δt in the camera frame
        if model == "constant_velocity":
            ref = g.rotmat(xv[3:7]) @ Rotation.from_rotvec(xv[10:13] * dt).as_matrix()
            np.testing.assert_allclose(g.rotmat(x1[3:7]), ref, atol=1e-12)


def test_camera_projection_matches_opencv():
    cam = g.Camera(K, DIST, 320, 240)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.8, 0.8, 50), rng.uniform(1.0, 4.0, 50)])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(DIST))
    np.testing.assert_allclose(cam.project(pts), ref[:, 0, :], atol=1e-9)
    # and back: pixel -> ray -> pixel
    ray, _ = cam.pixel_to_ray(ref[:, 0, :])
    np.testing.assert_allclose(ray[:, :2], pts[:, :2] / pts[:, 2:], atol=1e-9)


def test_camera_jacobians():
    cam = g.Camera(K, DIST, 320, 240)
    hc = np.array([[0.3, -0.2, 1.5], [-0.6, 0.4, 2.0]])
    _, J = cam.project(hc, jac=True)
    for k in range(len(hc)):
        np.testing.assert_allclose(J[k], fd(lambda h: cam.project(h[None])[0], hc[k]), rtol=1e-6, atol=1e-6)
    uv = np.array([[20.0, 30.0], [200.0, 150.0]])
    _, Jr = cam.pixel_to_ray(uv)
    for k in range(len(uv)):
        np.testing.assert_allclose(Jr[k], fd(lambda u: cam.pixel_to_ray(u[None])[0][0], uv[k]), atol=1e-9)


def _random_map(rng, n_id=4, n_xyz=3):
    r = rng.normal(scale=0.3, size=3)
    q = rand_q(rng, unit=False)
    R = g.rotmat(q / np.linalg.norm(q))
    # features roughly in front of the camera
    dirs = R @ np.column_stack([rng.uniform(-0.4, 0.4, n_id), rng.uniform(-0.3, 0.3, n_id), np.ones(n_id)]).T
    dirs = dirs.T
    p0 = r + rng.normal(scale=0.05, size=(n_id, 3))
    th = np.arctan2(dirs[:, 0], dirs[:, 2])
    ph = np.arctan2(-dirs[:, 1], np.hypot(dirs[:, 0], dirs[:, 2]))
    y_id = np.column_stack([p0, th, ph, rng.uniform(0.2, 1.0, n_id)])
    pts = R @ np.column_stack([rng.uniform(-0.5, 0.5, n_xyz), rng.uniform(-0.4, 0.4, n_xyz),
                               rng.uniform(1.5, 3.0, n_xyz)]).T
    y_xyz = r + pts.T
    return r, q, y_id, y_xyz


def test_measurement_jacobians():
    cam = g.Camera(K, DIST, 320, 240)
    rng = np.random.default_rng(4)
    for _ in range(3):
        r, q, y_id, y_xyz = _random_map(rng)
        uv, hz, Jc, Jid, Jxyz = g.measure(cam, r, q, y_id, y_xyz)
        assert np.all(hz > 0)
        num_c = fd(lambda rq: g.measure(cam, rq[:3], rq[3:], y_id, y_xyz, jac=False)[0], np.r_[r, q])
        np.testing.assert_allclose(Jc, num_c, rtol=1e-5, atol=1e-5)
        for k in range(len(y_id)):
            def f(y, k=k):
                yy = y_id.copy()
                yy[k] = y
                return g.measure(cam, r, q, yy, y_xyz, jac=False)[0][k]
            np.testing.assert_allclose(Jid[k], fd(f, y_id[k]), rtol=1e-5, atol=1e-5)
        for k in range(len(y_xyz)):
            def f(y, k=k):
                yy = y_xyz.copy()
                yy[k] = y
                return g.measure(cam, r, q, y_id, yy, jac=False)[0][len(y_id) + k]
            np.testing.assert_allclose(Jxyz[k], fd(f, y_xyz[k]), rtol=1e-5, atol=1e-5)
        # scale invariance in q (so the EKF cannot run away along the quaternion's norm)
        np.testing.assert_allclose(g.measure(cam, r, 1.7 * q, y_id, y_xyz, jac=False)[0], uv, atol=1e-9)
        np.testing.assert_allclose(Jc[:, :, 3:] @ q, 0.0, atol=1e-7)


def test_initialisation_jacobians_and_inverse():
    cam = g.Camera(K, DIST, 320, 240)
    rng = np.random.default_rng(5)
    r = rng.normal(size=3)
    q = rand_q(rng)
    uv = np.array([[15.0, 20.0], [160.0, 120.0], [300.0, 220.0]])
    y, Jr, Jq, Juv, Jrho = g.init_feature(cam, r, q, uv, 0.5)
    for k in range(len(uv)):
        np.testing.assert_allclose(Jr[k], fd(lambda v, k=k: g.init_feature(cam, v, q, uv[k:k + 1], 0.5)[0][0], r), atol=1e-8)
        np.testing.assert_allclose(Jq[k], fd(lambda v, k=k: g.init_feature(cam, r, v, uv[k:k + 1], 0.5)[0][0], q), atol=1e-7)
        np.testing.assert_allclose(Juv[k], fd(lambda v: g.init_feature(cam, r, q, v[None], 0.5)[0][0], uv[k]), atol=1e-8)
        np.testing.assert_allclose(Jrho, fd(lambda v: g.init_feature(cam, r, q, uv[k:k + 1], v[0])[0][0], [0.5]).ravel(), atol=1e-9)
    # the new feature projects back to its pixel from the same camera, at any inverse depth,
    # and from another camera position its ray passes through the point at depth 1/ρ
    for rho in (1e-4, 0.5, 3.0):
        yy = y.copy()
        yy[:, 5] = rho
        np.testing.assert_allclose(g.measure(cam, r, q, yy, np.zeros((0, 3)), jac=False)[0], uv, atol=1e-8)
    pts = np.array([g.id_to_xyz(yk)[0] for yk in y])
    r2 = r + np.array([0.1, -0.05, 0.02])
    np.testing.assert_allclose(g.measure(cam, r2, q, y, np.zeros((0, 3)), jac=False)[0],
                               g.measure(cam, r2, q, np.zeros((0, 6)), pts, jac=False)[0], atol=1e-8)


def test_inverse_depth_to_xyz_jacobian():
    y = np.array([0.1, -0.2, 0.3, 0.4, -0.3, 0.6])
    p, J = g.id_to_xyz(y)
    np.testing.assert_allclose(J, fd(lambda v: g.id_to_xyz(v)[0], y), atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(p - y[:3]), 1 / 0.6, rtol=1e-12)


def test_linearity_index_falls_with_parallax():
    y = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # 2 m ahead along z
    no_parallax = g.linearity_index(np.zeros(3), y, 0.05)
    parallax = g.linearity_index(np.array([1.0, 0.0, 0.0]), y, 0.05)
    assert parallax < no_parallax
    np.testing.assert_allclose(no_parallax, 4 * (0.05 / 0.25) / 2.0)


def test_rotation_covariance_from_quaternion_covariance():
    rng = np.random.default_rng(6)
    q = rand_q(rng)
    # δq for a right perturbation δθ: q ⊗ Exp(δθ) − q ≈ ½ q ⊗ (0, δθ) => J maps it back to δθ
    A = 0.5 * g.qleft(q)[:, 1:]  # 4×3
    Sigma = np.diag([1e-4, 4e-4, 9e-4])
    Pq = A @ Sigma @ A.T
    np.testing.assert_allclose(g.rot_cov_from_quat_cov(q, Pq), Sigma, atol=1e-15)
