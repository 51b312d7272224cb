"""kalman_baseline.quaternion against scipy's Rotation (an independent implementation) on 10 000
random rotations, and the thesis's gimbal-lock handling (3.18–3.19) at φ = ±π/2."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalman_baseline import quaternion as qm

N = 10_000


def _wxyz(r: Rotation) -> np.ndarray:
    x = r.as_quat()
    return np.concatenate([x[:, 3:], x[:, :3]], axis=1)


def _same_rotation(p, q, atol=1e-12):
    # q and −q are the same rotation
    d = np.minimum(np.abs(p - q).max(axis=-1), np.abs(p + q).max(axis=-1))
    assert d.max() < atol, d.max()


@pytest.fixture(scope="module")
def rots():
    rng = np.random.default_rng(7)
    r1 = Rotation.random(N, random_state=rng)
    r2 = Rotation.random(N, random_state=rng)
    return r1, r2, rng


def test_mul_conj_rotate_dcm_match_scipy(rots):
    r1, r2, rng = rots
    q1, q2 = _wxyz(r1), _wxyz(r2)
    _same_rotation(qm.mul(q1, q2), _wxyz(r1 * r2))  # 3.10: composition
    _same_rotation(qm.conj(q1), _wxyz(r1.inv()))
    v = rng.normal(size=(N, 3))
    np.testing.assert_allclose(qm.rotate(q1, v), r1.apply(v), atol=1e-12)  # 3.12 maps body -> nav
    np.testing.assert_allclose(qm.dcm(q1), r1.as_matrix(), atol=1e-12)  # 3.13
    # 3.11 left and the right-product matrices
    np.testing.assert_allclose(np.einsum("nij,nj->ni", qm.left_matrix(q1), q2), qm.mul(q1, q2), atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", qm.right_matrix(q2), q1), qm.mul(q1, q2), atol=1e-12)


def test_euler_zyx_both_ways_match_scipy(rots):
    r1, _, _ = rots
    ypr = r1.as_euler("ZYX")  # yaw, pitch, roll
    keep = np.abs(ypr[:, 1]) < np.radians(89.9)  # away from gimbal lock
    q = _wxyz(r1)
    e = qm.euler(q)  # 3.15–3.17: (roll θ, pitch φ, yaw ψ)
    np.testing.assert_allclose(e[keep], ypr[keep][:, ::-1], atol=1e-9)
    # 3.9: q = q_yaw ⊗ q_pitch ⊗ q_roll
    _same_rotation(qm.from_euler(e[:, 0], e[:, 1], e[:, 2]), q, atol=1e-9)
    # a pure +90° yaw (the thesis's own example after 3.12) turns x into y
    q90 = qm.rot(np.pi / 2, [0, 0, 1])
    np.testing.assert_allclose(qm.rotate(q90, [0, 1, 1]), [-1, 0, 1], atol=1e-15)


def test_rot_exp_log_and_steps(rots):
    r1, _, rng = rots
    rv = rng.normal(size=(N, 3)) * rng.uniform(0, 3.0, (N, 1))
    _same_rotation(qm.exp_rotvec(rv), _wxyz(Rotation.from_rotvec(rv)))  # 3.25–3.28
    ang = np.linalg.norm(rv, axis=1)
    _same_rotation(qm.rot(ang, rv), _wxyz(Rotation.from_rotvec(rv)))  # 3.7–3.8
    np.testing.assert_allclose(qm.log(qm.exp_rotvec(rv)), Rotation.from_rotvec(rv).as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(qm.exp_rotvec(np.zeros((1, 3))), [[1, 0, 0, 0]])
    q = _wxyz(r1)
    w = rng.normal(size=(N, 3))
    dt = 0.02
    exact = qm.step_exact(q, w, dt)  # 3.24: q ⊗ r
    _same_rotation(exact, _wxyz(r1 * Rotation.from_rotvec(w * dt)))
    # 3.29–3.30: the same step as M(σ) q with M = cos(σ/2) I + sin(σ/2)/σ · Ω Δt
    s = np.linalg.norm(w * dt, axis=1)
    M = (np.cos(s / 2)[:, None, None] * np.eye(4) + (np.sin(s / 2) / s)[:, None, None] * qm.omega(w) * dt)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", M, q), exact, atol=1e-12)
    # 3.20: Ω(w) q = q ⊗ (0, w) — body rates
    wq = np.concatenate([np.zeros((N, 1)), w], axis=1)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", qm.omega(w), q), qm.mul(q, wq), atol=1e-12)
    # 3.37: the first-order step differs from the exact one at second order in σ = |w|Δt
    first = qm.step_first_order(q, w, dt)
    err = np.linalg.norm(first - exact, axis=1)
    assert np.all(err <= s**2 / 8 * 1.01 + 1e-15)
    assert np.all(err >= s**2 / 8 * 0.99 - 1e-15)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gimbal_lock_formulas(pitch):
    rng = np.random.default_rng(1)
    for _ in range(50):
        roll, yaw = rng.uniform(-np.pi, np.pi, 2)
        c = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        r_est, y_est = qm.euler_near_gimbal_lock(c, yaw, "yaw")  # ψ frozen at its true value
        assert abs(qm.wrap(r_est - roll)) < 1e-9 and y_est == yaw
        r_est, y_est = qm.euler_near_gimbal_lock(c, roll, "roll")
        assert abs(qm.wrap(y_est - yaw)) < 1e-9
        if pitch < 0:
            # the printed 3.19 is off by π (erratum documented in the module)
            printed = np.arctan2(c[1, 2] + c[0, 1], c[0, 2] - c[1, 1])
            assert abs(abs(qm.wrap(printed - (yaw + roll))) - np.pi) < 1e-9


def test_gimbal_lock_stream_is_continuous_and_consistent():
    # pitch sweeps through +90° and back while roll and yaw move slowly
    t = np.linspace(0, 1, 401)
    pitch = np.radians(80 + 10.5 * np.sin(np.pi * t))
    roll, yaw = np.radians(10 + 5 * t), np.radians(-30 + 8 * t)
    q = _wxyz(Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], 1)))
    helper = qm.GimbalLockEuler(threshold_rad=np.radians(1.0))
    out = np.array([helper(qi) for qi in q])
    # the output reproduces the attitude: exactly outside the band; inside it only ψ ∓ θ is
    # determined, so the frozen common mode costs at most ~2× the band's width (1°)
    back = qm.from_euler(out[:, 0], out[:, 1], out[:, 2])
    err = 2 * np.arccos(np.clip(np.abs(np.sum(back * q, axis=1)), 0, 1))
    inside = np.abs(pitch) > np.pi / 2 - np.radians(1.0)
    assert err[~inside].max() < 1e-6
    assert err.max() < np.radians(2.0)
    # and no angle jumps between samples (plain 3.15/3.17 flip by ~180° past φ = 90°)
    jumps = np.abs(qm.wrap(np.diff(out, axis=0))).max()
    assert jumps < np.radians(3.0)
    plain = qm.euler(q)
    assert np.abs(qm.wrap(np.diff(plain, axis=0))).max() > np.radians(90)


def test_omega_of_one_rate_is_the_skew_product_matrix():
    w = np.array([0.3, -1.2, 2.5])
    om = qm.omega(w)
    assert om.shape == (4, 4)
    np.testing.assert_array_equal(om, -om.T)  # (3.20) is skew
    q = qm.normalize(np.array([0.9, 0.1, -0.3, 0.2]))
    np.testing.assert_allclose(om @ q, qm.mul(q, np.r_[0.0, w]), atol=1e-15)
    np.testing.assert_array_equal(qm.omega(w[None, None]), om[None, None])
