"""The slamfile dataset kind: an IMU synthesised from a ground-truth trajectory, checked against
that truth (gyro integrates to it, the accelerometer sees gravity, the compass the field), and the
frames of TUM RGB-D (camera optical frame in a z-up capture world)."""


import numpy as np
import pytest

from fgfusion import datasets
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io import slamfile
from fgfusion.io.trajectory import write_tum
from fgfusion.sim.thesis import nominal_q_imu_cam
from fgfusion.types import OrientationTrack
from kalman_baseline import sensors

FR2 = data_path("trajectories", "evo_testdata")


def _write_pair(tmp_path, q_world_cam_fn, duration=20.0, gt_rate=100.0, slam_rate=25.0):
    tg = np.arange(0, duration, 1 / gt_rate) + 1000.0
    ts = np.arange(0.2, duration - 0.2, 1 / slam_rate) + 1000.0
    gt = OrientationTrack(tg, q_world_cam_fn(tg - 1000.0), frame="world")
    q0 = q_world_cam_fn(np.array([0.2]))[0]
    slam = OrientationTrack(ts, rot.mul(rot.conj(q0), q_world_cam_fn(ts - 1000.0)), frame="slam")
    write_tum(tmp_path / "gt.txt", gt, np.zeros((len(tg), 3)))
    write_tum(tmp_path / "slam.txt", slam, np.zeros((len(ts), 3)))
    return tmp_path / "slam.txt", tmp_path / "gt.txt"


def _cam_looking_north_level():
    # camera z (forward) = world y (north in a z-up ENU-like world), x right = world x (east),
    # y down = world −z
    m = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    return rot.from_matrix(m)


def test_frames_a_level_camera_looking_along_world_y_is_level_north(tmp_path):
    q = _cam_looking_north_level()
    s, g = _write_pair(tmp_path, lambda t: np.repeat(q[None], len(t), axis=0))
    seq = slamfile.load(s, truth=g, prepend_rest_s=5.0)[0]
    # nav NED: north = world y; body FRD forward = camera z: identity attitude
    assert np.degrees(rot.angle_between(seq.truth.quat_wxyz, [1, 0, 0, 0])).max() < 1e-6
    # the accelerometer reads −g along body z (level), the compass the thesis's field heading
    acc = seq.imu.acc.mean(axis=0) - seq.meta["sim"]["acc_offset_m_s2"]  # T2.5's offset, 15–23 mG
    np.testing.assert_allclose(acc, [0.0, 0.0, -9.80665], atol=0.01)
    z = sensors.measure_angles(seq.imu.acc - seq.meta["sim"]["acc_offset_m_s2"], seq.imu.mag,
                               np.radians(seq.meta["mag_declination_deg"]))
    np.testing.assert_allclose(np.degrees(np.median(z, axis=0)), [0, 0, 0], atol=0.3)
    assert seq.meta["rest_s"] == 5.0 and seq.imu.t[0] < seq.slam.t[0] - 4.9


def test_gyro_integrates_to_the_truth(tmp_path):
    def q_fn(t):
        yaw = 0.8 * np.sin(0.5 * t)
        pitch = 0.3 * np.sin(0.7 * t + 1)
        roll = 0.2 * np.sin(0.9 * t)
        q_nb = rot.from_euler_zyx(roll, pitch, yaw)
        # q_world_cam = q_NED_world⁻¹ ⊗ q_nb ⊗ q_imu_cam
        return rot.mul(rot.mul(rot.conj(slamfile.Q_NED_FROM_ZUP), q_nb), nominal_q_imu_cam())
    s, g = _write_pair(tmp_path, q_fn)
    seq = slamfile.load(s, truth=g, prepend_rest_s=0.0, smooth_s=0.0)[0]
    w = seq.imu.gyr - seq.meta["sim"]["gyro_bias_series_rad_s"]
    q = seq.truth.quat_wxyz[0]
    err = []
    for k in range(len(seq.imu) - 1):
        q = rot.mul(q, rot.exp(w[k] * (seq.imu.t[k + 1] - seq.imu.t[k])))
        err.append(rot.angle_between(q, seq.truth.quat_wxyz[k + 1]))
    # gyro white noise only (T2.4 σ ≈ 0.3–0.6 °/s): a random walk of ~0.1° over 20 s
    assert np.degrees(np.max(err)) < 1.0
    # the truth's Euler angles are the ones put in (nav NED, body FRD)
    e = rot.euler_zyx(seq.truth.quat_wxyz)
    tt = seq.imu.t - 1000.0
    np.testing.assert_allclose(rot.wrap_angle(e[:, 2] - 0.8 * np.sin(0.5 * tt)), 0, atol=1e-3)


def test_options_are_checked(tmp_path):
    q = _cam_looking_north_level()
    s, g = _write_pair(tmp_path, lambda t: np.repeat(q[None], len(t), axis=0))
    with pytest.raises(ValueError, match="accel"):
        slamfile.load(s, truth=g, accel="magic")


@pytest.mark.needs_data(FR2 / "fr2_desk_groundtruth.txt", FR2 / "fr2_desk_ORB.txt")
def test_fr2_desk_loads_as_a_dataset_spec():
    seqs = datasets.load(f"slamfile:{FR2}/fr2_desk_ORB.txt:truth=fr2_desk_groundtruth.txt")
    seq = seqs[0]
    assert seq.nav_frame == "NED" and seq.slam.frame == "slam" and len(seq.slam) == 2893
    # the capture's dropouts are marked invalid, the rest of the truth is valid
    assert 0.05 < (~seq.truth.valid).mean() < 0.3
    # hand-held: accelerations from the positions stay below 2 m/s² after smoothing
    assert 0.1 < seq.meta["acc_from_positions_max_m_s2"] < 2.0
    # the camera looks down at the desk: pitch between −50° and −10° throughout
    pitch = np.degrees(rot.euler_zyx(seq.truth.quat_wxyz)[:, 1])
    assert -50 < pitch.min() and pitch.max() < -10


@pytest.mark.needs_data(FR2 / "fr2_desk_groundtruth.txt", FR2 / "fr2_desk_ORB.txt")
def test_slam_noise_floor_follows_the_ahrs_it_is_weighed_against():
    """Without a rest window the SLAM's jitter R is floored relative to the AHRS's inclinometer σ
    (issue 31). Failed with the fixed 1.5° floor: fr2/desk's AHRS is the thesis's (0.16°), and every
    model followed it (fuse-mtf 2.39° against the AHRS's 2.44° and the SLAM's 1.30°)."""
    from fgfusion import estimators, metrics
    from fgfusion.methods import fusion as mf
    seq = datasets.load(f"slamfile:{FR2}/fr2_desk_ORB.txt:truth=fr2_desk_groundtruth.txt,seed=0")[0]
    inp = mf.prepare(seq)
    assert inp.R_rest_source.startswith("jitter (no rest window)")
    sigma_ahrs = np.sqrt(np.mean(np.diag(inp.ahrs_inputs["params"].R)[:2]))
    assert np.sqrt(np.diag(inp.R_rest)).min() >= mf.SLAM_SIGMA_FLOOR_OF_AHRS * sigma_ahrs * (1 - 1e-12)
    # an AHRS told its inclinometer is 10x noisier: the floor moves with it
    loose = mf.prepare(seq, ahrs_r_sigma_deg=(5.0, 5.0, 10.0))
    np.testing.assert_allclose(np.degrees(np.sqrt(np.diag(loose.R_rest))), 1.5, rtol=1e-9)
    err = {m: metrics.score(estimators.run(m, seq), seq.truth).total_rmse_deg for m in ("ahrs-ekf", "fuse-mtf")}
    assert err["fuse-mtf"] < 0.75 * err["ahrs-ekf"], err
