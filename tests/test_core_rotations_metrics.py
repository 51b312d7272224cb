"""Rotation helpers against scipy, and the metrics against their definitions."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import metrics
from fgfusion import rotations as rot
from fgfusion.types import OrientationTrack

RNG = np.random.default_rng(42)


def test_mul_rotate_exp_log_match_scipy():
    a, b = Rotation.random(500, random_state=1), Rotation.random(500, random_state=2)
    qa, qb = rot.from_rotation(a), rot.from_rotation(b)
    assert np.allclose(rot.to_rotation(rot.mul(qa, qb)).as_matrix(), (a * b).as_matrix(), atol=1e-12)
    v = RNG.normal(size=(500, 3))
    assert np.allclose(rot.rotate(qa, v), a.apply(v), atol=1e-12)
    rv = a.as_rotvec()
    assert np.allclose(rot.to_rotation(rot.exp(rv)).as_matrix(), a.as_matrix(), atol=1e-12)
    assert np.allclose(rot.log(qa), rv, atol=1e-9)


def test_angle_between_matrices_is_scipys_magnitude_down_to_round_off():
    """rot.angle_between_matrices against scipy's magnitude of aᵀb, from 1e-10 rad to near π."""
    rng = np.random.default_rng(3)
    a = Rotation.random(60, random_state=4)
    angles = np.concatenate([np.logspace(-10, 0, 40), rng.uniform(1.0, 3.1, 20)])
    axes = rng.normal(size=(60, 3))
    turn = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None])
    got = rot.angle_between_matrices(a.as_matrix(), (a * turn).as_matrix())
    np.testing.assert_allclose(got, angles, rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(got, (a.inv() * (a * turn)).magnitude(), rtol=1e-6, atol=1e-15)


@pytest.mark.parametrize("angle", [1e-9, 1e-4, 1.0, 3.1])
def test_angle_errors_total_is_scipys_magnitude_at_tiny_and_large_angles(angle):
    """metrics.angle_errors's total (score()'s) against scipy's magnitude of the error rotation
    and metrics.total_error: the one-pass 2·acos|w| it was read 4e-8 rad (2e-6°) for a 1e-9 rad
    error (and 2e-7 relative at 1e-4): 2·atan2(|v|, |w|) (rotations.rotation_angle) now."""
    rng = np.random.default_rng(5)
    ref = Rotation.random(200, random_state=6)
    axes = rng.normal(size=(200, 3))
    turn = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angle)
    q_est, q_ref = rot.from_rotation(turn * ref), rot.from_rotation(ref)
    total, heading, incl = metrics.angle_errors(q_est, q_ref)
    want = (turn * ref * ref.inv()).magnitude()
    np.testing.assert_allclose(total, want, rtol=1e-6, atol=0)
    np.testing.assert_allclose(total, metrics.total_error(q_est, q_ref), rtol=1e-9, atol=1e-15)  # (it normalises)
    np.testing.assert_array_equal(metrics.angle_errors(-q_est, q_ref)[0], total)  # q and -q alike
    # the heading and inclination as their own functions (unchanged)
    np.testing.assert_allclose(heading, metrics.heading_error(q_est, q_ref), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(incl, metrics.inclination_error(q_est, q_ref), rtol=1e-12, atol=1e-300)
    # rotations.relative_parts is p ⊗ q* as the Hamilton product gives it
    np.testing.assert_allclose(np.stack(rot.relative_parts(q_est, q_ref), axis=-1),
                               rot.mul(q_est, rot.conj(q_ref)), rtol=0, atol=1e-15)


@pytest.mark.parametrize("angle", [1e-9, 1e-6, 1e-4, 1.0, 3.1])
def test_inclination_is_the_tilt_of_the_vertical_at_tiny_and_large_angles(angle):
    """metrics.inclination_error and angle_errors's inclination against an independent formula: the
    angle by which the error rotation (scipy) tilts the vertical, atan2(|z × e z|, z · e z). The
    2·acos √(e_w² + e_z²) of before read 0 or 2e-8 rad for a 1e-9 rad tilt (blind below ~1e-6°);
    2·atan2(√(e_x² + e_y²), √(e_w² + e_z²)) (rotations.rotation_angle) now."""
    rng = np.random.default_rng(7)
    ref = Rotation.random(200, random_state=8)
    axes = rng.normal(size=(200, 3))
    axes[:100, 2] = 0.0  # half of them pure tilts (a horizontal axis), half with heading too
    turn = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angle)
    q_est, q_ref = rot.from_rotation(turn * ref), rot.from_rotation(ref)
    up = turn.apply([0.0, 0.0, 1.0])  # the vertical as the error rotation carries it
    want = np.arctan2(np.hypot(up[:, 0], up[:, 1]), up[:, 2])
    np.testing.assert_allclose(want[:100], angle, rtol=1e-9)  # (the reference itself, for pure tilts)
    # (to the round-off of composing q_est and q_ref: ~3e-16 rad, 4e-7 of a 1e-9 rad tilt)
    np.testing.assert_allclose(metrics.inclination_error(q_est, q_ref), want, rtol=1e-6, atol=0)
    np.testing.assert_allclose(metrics.angle_errors(q_est, q_ref)[2], want, rtol=1e-6, atol=0)
    np.testing.assert_array_equal(metrics.inclination_error(-q_est, q_ref), metrics.inclination_error(q_est, q_ref))


@pytest.mark.parametrize("angle", [1e-9, 1e-6, 1e-4, 1.0, 3.1])
def test_angle_between_vectors_at_tiny_and_large_angles(angle):
    """rotations.angle_between_vectors (atan2(|a × b|, a · b)) against the angle scipy turned a
    vector by about an axis perpendicular to it (any lengths), and its users at a tilt that small:
    alignment.world_tilt read 0 for a 1e-9 rad tilt with the arccos of the dot product (failed
    before), ahrs-ekf's levelled body frame (mount='level') left the specific force 1e-9 rad off
    its pole at a 1e-7 rad tilt."""
    from fgfusion import alignment
    from fgfusion.methods.baseline import _level_mount
    from fgfusion.sim.thesis import simulate_thesis

    rng = np.random.default_rng(9)
    a = rng.normal(size=(100, 3))
    perp = np.cross(a, rng.normal(size=(100, 3)))
    turn = Rotation.from_rotvec(perp / np.linalg.norm(perp, axis=1, keepdims=True) * angle)
    b = turn.apply(a) * rng.uniform(0.1, 10.0, (100, 1))
    np.testing.assert_allclose(rot.angle_between_vectors(a, b), angle, rtol=1e-6, atol=0)
    np.testing.assert_allclose(rot.angle_between_vectors(b, a), angle, rtol=1e-6, atol=0)
    if angle < 1.0:
        for flip, sign in ((np.array([1.0, 0, 0, 0]), 1), (np.array([0.0, 1.0, 0, 0]), -1)):  # z-up in z-down too
            tilt, got_sign = alignment.world_tilt(rot.mul(rot.exp(np.array([angle, 0.0, 0.0])), flip))
            assert got_sign == sign and tilt == pytest.approx(angle, rel=1e-6)
        seq = simulate_thesis(2, duration_s=2.0, rest_s=1.0)
        n = len(seq.imu)
        up = Rotation.from_rotvec([angle, 0.0, 0.0]).apply([0.0, 0.0, 9.81])
        q = _level_mount(_with_acc(seq, np.tile(up, (n, 1))), "level")
        np.testing.assert_allclose(rot.rotate(q, up / 9.81), [0.0, 0.0, 1.0], rtol=0, atol=2e-16 if angle < 1e-6 else 1e-15)


def _with_acc(seq, acc):
    from dataclasses import replace
    return replace(seq, imu=replace(seq.imu, acc=acc))


def test_ned_enu_and_euler_pins():
    # identity body in ENU (x east, y north, z up) seen from NED: x->E, y->N, z->up
    q_ned = rot.ned_from_enu(np.array([1.0, 0, 0, 0]))
    assert np.allclose(rot.rotate(q_ned, [1, 0, 0]), [0, 1, 0], atol=1e-12)  # body x points east
    assert np.allclose(rot.rotate(q_ned, [0, 0, 1]), [0, 0, -1], atol=1e-12)  # body z points up
    q = rot.from_euler_zyx(0.1, -0.2, 0.3)
    assert np.allclose(rot.euler_zyx(q), [0.1, -0.2, 0.3])
    # +90° yaw: body x -> nav y
    assert np.allclose(rot.rotate(rot.from_euler_zyx(0, 0, np.pi / 2), [1, 0, 0]), [0, 1, 0], atol=1e-12)


def test_error_definitions_separate_heading_and_inclination():
    ref = rot.from_rotation(Rotation.random(200, random_state=3))
    yaw_err = np.radians(7.0)
    est = rot.mul(rot.exp(np.array([0, 0, yaw_err])), ref)  # a heading error in the nav frame
    assert np.allclose(metrics.heading_error(est, ref), yaw_err)
    assert np.allclose(metrics.inclination_error(est, ref), 0, atol=1e-15)
    tilt = np.radians(3.0)
    est2 = rot.mul(rot.exp(np.array([tilt, 0, 0])), ref)
    assert np.allclose(metrics.inclination_error(est2, ref), tilt)
    assert np.allclose(metrics.heading_error(est2, ref), 0, atol=1e-7)
    assert np.allclose(metrics.total_error(-est2, ref), tilt)  # q and -q compare equal


def test_quaternion_trace_mapping_matches_sampled_quaternion_covariance():
    q0 = rot.from_rotation(Rotation.random(random_state=4))
    sig = np.radians([1.0, 2.0, 0.5])
    d = RNG.normal(size=(200_000, 3)) * sig
    q = rot.mul(q0, rot.exp(d))
    q *= np.sign(q @ q0)[:, None]
    emp = np.trace(np.cov(q.T))
    assert metrics.quat_trace_from_rotcov(np.diag(sig**2)) == pytest.approx(emp, rel=0.02)


def test_nees_is_three_for_consistent_errors():
    n = 20_000
    truth = rot.from_rotation(Rotation.random(n, random_state=5))
    a = RNG.normal(size=(3, 3)) * 0.01
    cov = a @ a.T + np.eye(3) * 1e-5
    d = RNG.multivariate_normal(np.zeros(3), cov, size=n)
    est = rot.mul(truth, rot.exp(-d))  # truth = est ⊗ Exp(d) to first order
    val = metrics.nees(est, np.broadcast_to(cov, (n, 3, 3)), truth)
    assert np.mean(val) == pytest.approx(3.0, rel=0.05)


def test_score_resamples_and_respects_masks():
    t = np.arange(0, 10, 0.1)
    yaw = 0.1 * t
    truth = OrientationTrack(t, rot.from_euler_zyx(0 * t, 0 * t, yaw), frame="NED")
    t2 = np.arange(0, 10, 0.25)
    est = OrientationTrack(t2, rot.from_euler_zyx(0 * t2, 0 * t2, 0.1 * t2 + 0.01), frame="NED")
    s = metrics.score(est, truth)
    assert s.heading_rmse_deg == pytest.approx(np.degrees(0.01), rel=1e-6)
    assert s.samples == int(np.sum(t <= t2[-1]))
    mask = t < 5
    assert metrics.score(est, truth, mask).samples == int(mask.sum())
    with pytest.raises(ValueError, match="frame"):
        metrics.score(OrientationTrack(t2, est.quat_wxyz, frame="ENU"), truth)


def test_score_leaves_out_samples_the_estimate_marks_invalid():
    t = np.arange(0, 10, 0.1)
    truth = OrientationTrack(t, rot.from_euler_zyx(0 * t, 0 * t, 0.1 * t), frame="NED")
    q = rot.from_euler_zyx(0 * t, 0 * t, 0.1 * t + 0.01)
    q[50:60] = [1.0, 0, 0, 0]  # garbage where the estimator says it has nothing
    valid = np.ones(len(t), bool)
    valid[50:60] = False
    est = OrientationTrack(t, q, frame="NED", valid=valid)
    s = metrics.score(est, truth)
    assert s.samples == len(t) - 10 and s.heading_rmse_deg == pytest.approx(np.degrees(0.01), rel=1e-6)
    t2 = t[::2] + 0.05  # resampled: a truth time next to an invalid estimate is left out too
    est2 = OrientationTrack(t2, rot.from_euler_zyx(0 * t2, 0 * t2, 0.1 * t2 + 0.01), frame="NED",
                            valid=~((t2 > 5) & (t2 < 6)))
    s2 = metrics.score(est2, truth)
    assert s2.heading_rmse_deg == pytest.approx(np.degrees(0.01), rel=1e-4)
    assert s2.samples < metrics.score(OrientationTrack(t2, est2.quat_wxyz, frame="NED"), truth).samples


def test_z_rotation_matrix_matches_scipy_and_the_quaternion():
    a = np.array([-3.0, -0.4, 0.0, 1e-9, 0.7, 2.9])
    np.testing.assert_allclose(rot.z_rotation_matrix(a), Rotation.from_euler("z", a[:, None]).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(rot.z_rotation_matrix(0.7), rot.to_matrix(rot.z_rotation(0.7)), atol=1e-15)
    assert rot.z_rotation_matrix(0.7).shape == (3, 3)


def test_from_matrix_skips_scipys_checks_only_where_they_pass():
    """rot.from_matrix equals scipy's validated from_matrix bit for bit: on orthonormal matrices
    (where it skips the checks), on matrices off by more than scipy's tolerance (scipy orthonormalises
    them by an SVD: the fast path must not be taken), a lone matrix, none; and it still refuses a
    left-handed one as scipy does."""
    rng = np.random.default_rng(5)
    good = Rotation.random(50, random_state=rng).as_matrix()
    prods = good @ good[::-1] @ good  # products of rotations: round-off away from orthonormal
    off = good + 2e-11 * rng.standard_normal(good.shape)  # outside scipy's 1e-12: SVD'd
    near = good + 2e-15 * rng.standard_normal(good.shape)
    mixed = np.concatenate([good[:3], off[:1], good[3:5]])

    def scipy_q(m):
        return rot.canonical(rot.xyzw_to_wxyz(Rotation.from_matrix(m).as_quat()))

    unchecked = rot.canonical(rot.xyzw_to_wxyz(Rotation.from_matrix(off, assume_valid=True).as_quat()))
    assert not np.array_equal(unchecked, scipy_q(off))  # (where the checks fail, skipping them would differ)
    for m in (good, prods, off, near, mixed, good[0], good[:1]):
        assert np.array_equal(rot.from_matrix(m), scipy_q(m))
    assert rot._orthonormal(good) and rot._orthonormal(prods) and rot._orthonormal(near)
    assert not rot._orthonormal(off) and not rot._orthonormal(mixed)
    assert not rot._orthonormal(np.full((3, 3), np.nan)) and not rot._orthonormal(-good[:2])
    assert rot.from_matrix(np.zeros((0, 3, 3))).shape == (0, 4)
    with pytest.raises(ValueError, match="determinant"):
        rot.from_matrix(-good[0])
    with pytest.raises(ValueError, match="to have shape"):  # (scipy's message, not a reshape's)
        rot.from_matrix(np.zeros((2, 3)))
