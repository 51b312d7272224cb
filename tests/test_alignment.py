"""Alignment fits against known rotations (with noise), checked against truth and scipy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import alignment as al
from fgfusion import rotations as rot
from fgfusion.types import OrientationTrack


def _motion(n=1500, rate=50.0):
    t = np.arange(n) / rate
    # roll, pitch and yaw swings at different frequencies: two+ axes excited
    roll = 0.5 * np.sin(2 * np.pi * 0.2 * t)
    pitch = 0.4 * np.sin(2 * np.pi * 0.13 * t + 1.0)
    yaw = -2.0 + 1.0 * np.sin(2 * np.pi * 0.07 * t)
    return t, rot.from_euler_zyx(roll, pitch, yaw)


def _noisy(q, sigma, rng):
    return rot.normalize(rot.mul(q, rot.exp(rng.normal(0, sigma, (len(q), 3)))))


def test_fit_rotation_recovers_known_rotation_and_matches_scipy():
    rng = np.random.default_rng(1)
    r_true = Rotation.random(random_state=3)
    b = rng.normal(size=(50, 3))
    a = r_true.apply(b) + rng.normal(0, 1e-3, b.shape)
    q, rms = al.fit_rotation(a, b)
    assert np.degrees(rot.angle_between(q, rot.from_rotation(r_true))) < 0.05
    assert 0.5e-3 < rms < 3e-3  # ≈ √3·σ of the added noise
    # exact data: exact answer
    q0, rms0 = al.fit_rotation(r_true.apply(b), b)
    assert rot.angle_between(q0, rot.from_rotation(r_true)) < 1e-7 and rms0 < 1e-9


def test_fit_rotation_rejects_bad_shapes():
    with pytest.raises(ValueError, match="fit_rotation"):
        al.fit_rotation(np.zeros((3, 3)), np.zeros((4, 3)))


@pytest.mark.parametrize("known_mount", [False, True])
def test_align_recovers_world_and_mount_rotations(known_mount):
    rng = np.random.default_rng(7)
    t, q_nb = _motion()
    q_ns = rot.from_rotation(Rotation.random(random_state=11))
    q_ic = rot.from_rotation(Rotation.random(random_state=12))
    # SLAM: camera -> SLAM world, with 0.1° jitter, at 20 Hz
    ts = t[::2] + 0.003
    q_nb_s = rot.from_rotation(Rotation.from_quat(rot.wxyz_to_xyzw(q_nb))[::2])
    q_sc = rot.mul(rot.mul(rot.conj(q_ns), q_nb_s), q_ic)
    q_sc = _noisy(q_sc, np.radians(0.1), rng)
    slam = OrientationTrack(ts, q_sc, frame="slam")
    # reference (AHRS-like): 0.5° noise
    ref = OrientationTrack(t, _noisy(q_nb, np.radians(0.5), rng), frame="NED")
    a = al.align(ref, slam, window_s=25.0,
                 q_imu_cam_wxyz=q_ic if known_mount else None)
    assert a.camera_to_imu == ("known" if known_mount else "estimated")
    err_ns = np.degrees(rot.angle_between(a.q_nav_slam_wxyz, q_ns))
    err_ic = np.degrees(rot.angle_between(a.q_imu_cam_wxyz, q_ic))
    assert err_ns < 0.3, err_ns
    assert err_ic < 0.3, err_ic
    # applying it maps the SLAM stream onto the body's truth to the jitter level
    nav = al.apply_alignment(slam, a, "NED")
    e = np.degrees(rot.angle_between(nav.quat_wxyz, q_nb_s))
    assert np.sqrt(np.mean(e**2)) < 0.5


def test_hand_eye_needs_two_axes():
    t = np.arange(1000) / 50.0
    q_nb = rot.from_euler_zyx(np.zeros_like(t), np.zeros_like(t), np.sin(t))  # yaw only
    q_ic = rot.from_rotation(Rotation.random(random_state=5))
    q_sc = rot.mul(q_nb, q_ic)
    with pytest.raises(ValueError, match="two axes"):
        al.estimate_camera_to_imu(q_nb, q_sc, t)


def test_apply_alignment_rotates_the_covariance_into_the_body():
    q_ic = rot.from_euler_zyx(0.0, 0.0, np.pi / 2)  # camera x -> body y
    cov = np.diag([4.0, 1.0, 1.0])[None] * 1e-4
    slam = OrientationTrack(np.array([0.0]), np.array([[1.0, 0, 0, 0]]), cov=cov, frame="slam")
    nav = al.apply_alignment(slam, al.Alignment(np.array([1.0, 0, 0, 0]), q_ic), "NED")
    np.testing.assert_allclose(np.diag(nav.cov[0]), [1e-4, 4e-4, 1e-4], atol=1e-15)
    # and the perturbation identity behind it: q_sc Exp(d) q_ic⁻¹ = q_nb Exp(R_ic d)
    d = np.array([0.01, -0.02, 0.005])
    q_sc = rot.from_rotation(Rotation.random(random_state=2))
    lhs = rot.mul(rot.mul(q_sc, rot.exp(d)), rot.conj(q_ic))
    rhs = rot.mul(rot.mul(q_sc, rot.conj(q_ic)), rot.exp(rot.to_matrix(q_ic) @ d))
    assert rot.angle_between(lhs, rhs) < 1e-10


def test_auto_window_waits_for_two_axes():
    t = np.arange(0, 60, 0.02)
    roll = np.where(t > 20, 0.4 * np.sin(t - 20), 0.0)
    pitch = np.where(t > 35, 0.4 * np.sin(t - 35), 0.0)
    q = rot.from_euler_zyx(roll, pitch, np.zeros_like(t))
    tr = OrientationTrack(t, q, frame="slam")
    w = al.auto_window(tr, tr)
    assert 35.0 < w < 50.0
