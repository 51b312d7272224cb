"""The simulated thesis experiment: its sensors obey the models they claim (ch. 2, 5)."""

import numpy as np
import pytest

from fgfusion import metrics
from fgfusion import rotations as rot
from fgfusion.datasets import load
from fgfusion.sim.thesis import G, simulate_thesis
from fgfusion.types import OrientationTrack


@pytest.fixture(scope="module")
def seq():
    return simulate_thesis(seed=1)


def test_deterministic_per_seed_and_different_across_seeds():
    a, b, c = simulate_thesis(seed=2), simulate_thesis(seed=2), simulate_thesis(seed=3)
    assert np.array_equal(a.imu.gyr, b.imu.gyr) and np.array_equal(a.slam.quat_wxyz, b.slam.quat_wxyz)
    assert not np.allclose(a.imu.gyr, c.imu.gyr)


def test_motion_amplitudes_of_the_thesis_figures(seq):
    eul = np.degrees(rot.euler_zyx(seq.truth.quat_wxyz))
    rest = seq.imu.t < 20
    assert np.ptp(eul[rest], axis=0).max() < 1e-9
    assert eul[:, 0].min() == pytest.approx(-35, abs=0.5)
    assert eul[:, 1].min() == pytest.approx(-25, abs=0.5) and eul[:, 1].max() == pytest.approx(35, abs=0.5)
    yaw_rel = rot.wrap_angle(np.radians(eul[:, 2] - eul[0, 2]))
    assert np.degrees(yaw_rel).min() == pytest.approx(-130, abs=1)
    assert seq.duration_s == pytest.approx(65.0)


def test_noise_free_gyro_integrates_to_the_truth():
    s = simulate_thesis(seed=0, gyro_sigma_deg_s=(0, 0, 0), gyro_bias_spread_deg_s=0.0,
                        gyro_bias_mean_deg_s=(0, 0, 0), gyro_bias_walk_deg_s_per_sqrt_s=0.0)
    q = s.truth.quat_wxyz[0]
    dt = np.diff(s.imu.t)
    out = [q]
    for k in range(len(dt)):
        q = rot.mul(q, rot.exp(s.imu.gyr[k] * dt[k]))
        out.append(q)
    assert rot.angle_between(np.array(out), s.truth.quat_wxyz).max() < 1e-6  # arccos resolution


def test_rest_statistics_match_tables_2_4_to_2_6(seq):
    rest = seq.imu.t < 20
    sim = seq.meta["sim"]
    gyr_mean = seq.imu.gyr[rest].mean(axis=0)
    assert np.allclose(gyr_mean, sim["gyro_bias_rad_s"], atol=np.radians(0.05))
    assert np.allclose(np.degrees(seq.imu.gyr[rest].std(axis=0)), [0.3006, 0.6319, 0.4386], rtol=0.1)
    # specific force at level rest: -g along body z (FRD: z down), plus the offset
    assert np.allclose(seq.imu.acc[rest].mean(axis=0), [0, 0, -G] + sim["acc_offset_m_s2"], atol=0.01)
    mag_b = rot.rotate(rot.conj(seq.truth.quat_wxyz[rest]), sim["mag_field_nav_uT"])
    assert np.allclose((seq.imu.mag[rest] - mag_b).std(axis=0), [0.337, 0.354, 0.405], rtol=0.1)


def test_slam_stream_frames_rate_losses_and_reported_covariance(seq):
    sim = seq.meta["sim"]
    slam = seq.slam
    assert slam.frame == "slam"
    gaps = np.diff(slam.t)
    assert gaps.min() >= 1 / 30 - 1e-9
    long_gaps = gaps[gaps > 0.1 + 1e-9]
    assert len(long_gaps) <= len(sim["slam_lost"]) and (long_gaps >= 0.4).all()
    # the world frame is the camera at its first frame
    assert rot.angle_between(slam.quat_wxyz[0], np.array([1.0, 0, 0, 0])) < np.radians(0.5)
    q_nb = rot.mul(rot.mul(sim["q_nav_slam_wxyz"], slam.quat_wxyz), rot.conj(sim["q_imu_cam_wxyz"]))
    err = metrics.total_error(*[q_nb, metrics.resample(seq.truth, slam.t)[0]])
    assert np.degrees(np.sqrt(np.mean(err**2))) < 2.0
    # reported covariance: the thesis's size (T5.2), far above the jitter (T5.1)
    assert metrics.mean_cov_trace(slam) == pytest.approx(3.2344e-4, rel=1e-6)
    jitter_var = np.radians(0.1788) ** 2
    assert np.mean(slam.cov[:, 0, 0]) > 10 * jitter_var
    track = OrientationTrack(slam.t, q_nb, cov=slam.cov, frame="NED")
    assert metrics.score(track, seq.truth).nees_mean < 3.0  # conservative, as ch. 5 explains


def test_dataset_spec_seeds_and_errors():
    seqs = load("sim:thesis:seeds=0-2,duration_s=30")
    assert [s.name for s in seqs] == [f"sim:thesis:seed={i}" for i in range(3)]
    assert seqs[0].duration_s == pytest.approx(30.0)
    with pytest.raises(ValueError, match="unknown option"):
        load("sim:thesis:bogus=1")
    with pytest.raises(ValueError, match="need camera=1"):
        load("sim:thesis:width=640")


def test_long_recording_repeats_the_motion():
    s = simulate_thesis(seed=0, duration_s=200, rate_hz=100)
    assert len(s.imu) == 20001
    eul = np.degrees(rot.euler_zyx(s.truth.quat_wxyz))
    assert (eul[:, 0] < -30).sum() > 2 * (eul[s.imu.t < 65, 0] < -30).sum()


def test_random_motion_moves_all_axes_at_once_with_the_same_sensor_noise():
    thesis, random = simulate_thesis(seed=4), load("sim:random:seed=4")[0]
    eul = np.degrees(rot.euler_zyx(random.truth.quat_wxyz))
    moving = random.imu.t > 25
    assert (np.ptp(eul[moving], axis=0) > 10).all()
    # simultaneous: within 5 s windows, roll and pitch both move
    win = (random.imu.t > 30) & (random.imu.t < 35)
    assert (np.ptp(eul[win, :2], axis=0) > 1).all()
    assert np.abs(eul[:, :2]).max() < 60  # far from the ±90° pitch singularity of Euler measurements
    # the rest, and so the characterisation, is the thesis scenario's
    rest = random.imu.t < 20
    assert np.array_equal(random.imu.gyr[rest], thesis.imu.gyr[rest])
    with pytest.raises(ValueError, match="motion="):
        simulate_thesis(seed=0, motion="zigzag")
