"""The fusion methods on a short simulated thesis experiment, checked against its ground truth
and the simulator's hidden values (alignment rotations, tracking losses)."""

import numpy as np
import pytest

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.methods import fusion as mf
from fgfusion.sim.thesis import simulate_thesis
from kalman_baseline import fusion as kf

MODELS = ["augmented", "mmse", "t2t", "t2t-exact", "convex", "mtf"]


@pytest.fixture(scope="module")
def seq():
    # 10 s rest, then roll, pitch, yaw in 8-s segments: 34 s at 50 Hz
    return simulate_thesis(1, rest_s=10.0, segment_s=8.0)


@pytest.fixture(scope="module")
def prepared(seq):
    return mf.prepare(seq)


@pytest.fixture(scope="module")
def runs(seq, prepared):
    a = prepared.ahrs_inputs
    out = {}
    for m in ["ahrs", "slam"] + MODELS:
        out[m] = kf.run_fusion(m, a["gyr_deg_s"], a["dt"], a["z"], a["params"], prepared.slam,
                               prepared.schedule.index)
    return out


def _score(seq, q, cov, trace):
    tr = metrics.OrientationTrack(seq.imu.t, q, cov, "NED", extras={"quat_cov_trace": trace})
    return metrics.score(tr, seq.truth)


def test_the_fusions_ahrs_filter_is_the_ahrs_ekf_method(seq, runs):
    ref = estimators.run("ahrs-ekf", seq)
    np.testing.assert_allclose(rot.angle_between(runs["ahrs"]["quat"], ref.quat_wxyz), 0, atol=1e-7)
    np.testing.assert_allclose(runs["ahrs"]["quat_cov_trace"], ref.extras["quat_cov_trace"], rtol=1e-6)


def test_alignment_recovers_the_hidden_rotations(seq, prepared):
    al = prepared.alignment
    sim = seq.meta["sim"]
    # the camera-to-IMU fit absorbs the SLAM's (camera-frame) drift over the window, the world fit
    # the AHRS's own error there: degree level, not the 120° / 90° the two frames differ by
    assert np.degrees(rot.angle_between(al.q_imu_cam_wxyz, sim["q_imu_cam_wxyz"])) < 2.0
    assert np.degrees(rot.angle_between(al.q_nav_slam_wxyz, sim["q_nav_slam_wxyz"])) < 3.0
    assert np.degrees(rot.angle_between(sim["q_nav_slam_wxyz"], [1, 0, 0, 0])) > 30.0


def test_covariance_ordering_of_the_thesis(runs):
    c = {m: float(np.mean(r["quat_cov_trace"])) for m, r in runs.items()}
    for m in MODELS:
        assert c[m] < c["ahrs"], m
    # measurement fusion ≡ when H1 = H2 (the thesis: within 1 %)
    assert c["augmented"] == pytest.approx(c["mmse"], rel=1e-6)
    assert c["mtf"] <= min(c["t2t"], c["convex"])


def test_slam_alone_covariance_is_the_reported_one(seq):
    tr = estimators.run("slam", seq)
    ahrs = estimators.run("ahrs-ekf", seq)
    assert metrics.mean_cov_trace(tr) > metrics.mean_cov_trace(ahrs)
    # the reported 3×3 covariance maps to the trace metric by /4 (table 5.2's 3.2344e-4 on average)
    assert metrics.mean_cov_trace(tr) == pytest.approx(3.2344e-4, rel=0.3)


def test_measurement_fusion_beats_both_inputs_against_truth(seq, runs, prepared):
    r = {m: _score(seq, runs[m]["quat"], runs[m]["rot_cov"], runs[m]["quat_cov_trace"]).total_rmse_deg
         for m in ("ahrs", "augmented", "mmse")}
    slam = metrics.score(estimators.run("slam", seq), seq.truth).total_rmse_deg
    for m in ("augmented", "mmse"):
        assert r[m] < min(r["ahrs"], slam), (m, r, slam)


def test_alignment_off_fails_as_the_thesis_says(seq):
    on = metrics.score(estimators.run("fuse-augmented", seq), seq.truth)
    off = metrics.score(estimators.run("fuse-augmented", seq, align=False), seq.truth)
    # the SLAM's world (its first camera frame) is tens of degrees from NED: the fused estimate
    # follows the SLAM's reference instead of the truth
    assert off.total_rmse_deg > 10.0 > 3 * on.total_rmse_deg


def test_no_slam_update_while_tracking_is_lost(seq, runs):
    t = seq.imu.t
    used = runs["augmented"]["slam_used"]
    lost_after_s = 0.5  # the default: a held sample older than this is not used
    for a, b in seq.meta["sim"]["slam_lost"]:
        inside = (t >= a + lost_after_s) & (t < b)
        assert inside.any() and not used[inside].any()


def test_hold_counts_a_sample_many_times_own_time_once(seq):
    hold = mf.prepare(seq, sync="hold").schedule
    own = mf.prepare(seq, sync="own-time").schedule
    n = len(seq.slam)
    assert own.uses_per_sample(n).max() == 1
    assert hold.uses_per_sample(n).max() >= 3  # 50 Hz IMU, 10–30 Hz SLAM
    assert hold.used.sum() > 1.5 * own.used.sum()
    a = mf.run_fuse_augmented(seq, sync="hold")
    b = mf.run_fuse_augmented(seq, sync="own-time")
    # repeats count as new information: the held variant claims a smaller covariance
    assert metrics.mean_cov_trace(a) < metrics.mean_cov_trace(b)


def test_known_camera_to_imu_uses_the_sequence_value(seq):
    p = mf.prepare(seq, camera_to_imu="known")
    assert p.alignment.camera_to_imu == "known"
    np.testing.assert_allclose(p.alignment.q_imu_cam_wxyz, seq.meta["sim"]["q_imu_cam_wxyz"])


def test_bad_options_are_reported(seq):
    with pytest.raises(ValueError, match="sync"):
        mf.run_fuse_mmse(seq, sync="nearest")
    with pytest.raises(ValueError, match="camera_to_imu"):
        mf.run_fuse_mmse(seq, camera_to_imu="guess")


def test_thesis_setup_without_failure_check_takes_the_slam_as_given(seq):
    # align=False, camera_to_imu=identity, no clock offset, no failure check: nothing is fitted,
    # so the SLAM stream the filters see is the recorded one, sample for sample (issue 23 item 11:
    # this combination crashed with UnboundLocalError)
    p = mf.prepare(seq, align_world=False, camera_to_imu="identity", time_offset="none", failures=False)
    assert p.alignment.world_to_nav == "identity" and p.alignment.camera_to_imu == "identity"
    np.testing.assert_array_equal(p.slam_nav.t, seq.slam.t)
    assert np.all(rot.angle_between(p.slam_nav.quat_wxyz, seq.slam.quat_wxyz) < 1e-6)  # arccos resolution
    np.testing.assert_array_equal(p.slam_nav.valid, seq.slam.valid)
