"""iSAM2's stacked rows (``online_stacked_rows``, on by default: the heading rows of an update's
three keyframes in one factor, the SLAM samples of one keyframe and drift segment in one factor)
give the estimates of a factor per row (``online_stacked_rows=False``): on sim:thesis (with its
SLAM stream) and on a BROAD trial (no SLAM).

The same Gaussian in fewer factors changes the Bayes tree's cliques, and iSAM2's back-substitution
stops where a change falls under its wildfire threshold (1e-3 rad by default): the estimates of
keys away from the newest (the final estimate of old keyframes, the first drift segment's A and C
reported with each sample) then depend on the tree's shape to within that threshold, whichever
factors built it. So: the causal track (each keyframe as first solved, at the root; its
covariance) with the default threshold, and everything with the threshold at 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion.bench import cut_sequence


def _angle(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (rad), exact near 0 (no arccos)."""
    return 2.0 * np.minimum(np.linalg.norm(qa - qb, axis=-1), np.linalg.norm(qa + qb, axis=-1))


def _both(seq, **options):
    """fg-isam2 with a factor per row (the reference) and with the rows stacked (the default)."""
    per_row = estimators.run("fg-isam2", seq, full=True, online_stacked_rows=False, **options)
    return per_row, estimators.run("fg-isam2", seq, full=True, **options)


def _assert_track_equal(a, b):
    assert _angle(a.track.quat_wxyz, b.track.quat_wxyz).max() < 1e-9
    assert _angle(a.keyframe_quat_wxyz, b.keyframe_quat_wxyz).max() < 1e-9
    np.testing.assert_allclose(b.track.cov, a.track.cov, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(b.keyframe_bias_rad_s, a.keyframe_bias_rad_s, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def thesis():
    return datasets.load("sim:thesis")[0]


@pytest.fixture(scope="module")
def broad(data):
    from fgfusion.io.broad import load
    return cut_sequence(load(data("broad", "02_undisturbed_slow_rotation_B.hdf5"))[0], 60.0)


@pytest.mark.parametrize("wildfire", [None, 0.0])
def test_stacked_rows_give_the_per_row_estimates_with_a_slam_stream(thesis, wildfire):
    a, b = _both(thesis, **({} if wildfire is None else {"isam2_wildfire_threshold": wildfire}))
    assert a.info["updates"] == b.info["updates"] and a.q_nav_slam_wxyz is not None
    assert b.info["factors"] < 0.8 * a.info["factors"]  # (the rows are stacked: fewer factors)
    _assert_track_equal(a, b)
    ea, eb = a.track.extras, b.track.extras
    on = ~np.isnan(ea["q_nav_slam_wxyz"][:, 0])
    assert on.any() and np.array_equal(on, ~np.isnan(eb["q_nav_slam_wxyz"][:, 0]))
    tol = 1e-9 if wildfire == 0.0 else 2e-3  # (the wildfire threshold, 1e-3 rad, and its sum over a few keys)
    for name in ("q_nav_slam_wxyz", "q_imu_cam_wxyz"):
        assert _angle(ea[name][on], eb[name][on]).max() < tol
    assert _angle(a.final_keyframe_quat_wxyz, b.final_keyframe_quat_wxyz).max() < (1e-9 if wildfire == 0.0 else 5e-3)


def test_stacked_heading_rows_give_the_per_row_estimates_on_broad(broad):
    a, b = _both(broad)
    assert b.info["factors"] < 0.8 * a.info["factors"]
    _assert_track_equal(a, b)
    a0, b0 = _both(broad, isam2_wildfire_threshold=0.0)
    assert _angle(a0.final_keyframe_quat_wxyz, b0.final_keyframe_quat_wxyz).max() < 1e-9


def test_stacked_rows_are_re_linearised_as_they_joined(thesis):
    """The SLAM factors re-linearised as the mount estimate moves, and every linearised factor
    at the end (isam2_final_relinearize), rebuilt with the rows stacked as they joined."""
    opts = dict(online_slam_relinearize_rad=0.002, isam2_final_relinearize=True, isam2_wildfire_threshold=0.0)
    a, b = _both(thesis, **opts)
    assert len(a.info["slam_relinearized_at_s"]) > 0
    assert a.info["slam_relinearized_at_s"] == b.info["slam_relinearized_at_s"]
    _assert_track_equal(a, b)
    assert _angle(a.final_keyframe_quat_wxyz, b.final_keyframe_quat_wxyz).max() < 1e-9


@pytest.fixture(scope="module")
def camera_rate_whole(data_root, data):
    """EuRoC V1_01 with the real camera-rate VI-SLAM run 1 (the SLAM from ~38 s to ~139 s)."""
    from fgfusion.bench import load_sequences
    rel = "trajectories/rpg_euroc_v101_vislam_rp/stamped_traj_estimate1.txt"
    for f in ("euroc_v101_micro/mav0/imu0/data.csv", rel):
        data(f)
    return load_sequences([f"euroc:{data_root / 'euroc_v101_micro'}:truth_tilt_fix=true"],
                          slam_file=str(data_root / rel), slam_pose="body")[0]


@pytest.fixture(scope="module")
def camera_rate(camera_rate_whole):
    """The same cut at 110 s (by then the default partial check's stacked and per-row runs are
    0.011 rad apart)."""
    return cut_sequence(camera_rate_whole, 110.0)


def test_stacked_rows_give_the_per_row_run_with_relinearisation_on_a_real_slam_stream(camera_rate):
    """The relinearisation keys chosen by every variable's own change (the full check) and every
    change back-substituted (wildfire 0): the same run whichever factors hold the rows, with
    relinearisation on. (The default partial check looks only at the cliques an update touched,
    so which keys are relinearised follows the tree's shape: that is where the EuRoC camera runs'
    stacked and per-row paths parted, not round-off; docs/smoother.md.) The SLAM factors held where
    they joined (online_slam_follow_rad 0): following the keys an update marked, they follow a set
    that includes the tree's fluid cliques, i.e. its shape (0.0017 rad apart at 110 s)."""
    opts = dict(isam2_partial_relinearize_check=False, isam2_wildfire_threshold=0.0, covariance=False,
                online_slam_follow_rad=0.0)
    a, b = _both(camera_rate, **opts)
    assert a.q_nav_slam_wxyz is not None
    assert _angle(a.track.quat_wxyz, b.track.quat_wxyz).max() < 1e-9
    assert _angle(a.final_keyframe_quat_wxyz, b.final_keyframe_quat_wxyz).max() < 1e-9
    np.testing.assert_allclose(b.keyframe_bias_rad_s, a.keyframe_bias_rad_s, rtol=0, atol=1e-12)
    # relinearisation did act: without it the run is another
    off = estimators.run("fg-isam2", camera_rate, full=True, isam2_relinearize_threshold=1e6, **opts)
    assert _angle(off.track.quat_wxyz, b.track.quat_wxyz).max() > 1e-4


def test_slam_factors_relinearised_at_a_cadence_follow_the_relinearised_keyframes(camera_rate_whole):
    """With every key relinearised when it moves (full check, wildfire 0) the keyframes' AHRS and
    gravity factors follow the estimate but the SLAM factors stay linearised where they joined;
    fg-isam2's heading then leaves the SLAM's over the run's last 30 s (1.94 deg over the SLAM's
    span). The SLAM factors linearised again every 2 s of keyframes (online_slam_relinearize_every_s;
    old code: no such parameter, and a known mount is never relinearised) keep the solve consistent:
    1.26 deg, the SLAM's own 1.259. Scored against the truth, best constant heading. (The SLAM
    factors otherwise held where they joined: online_slam_follow_rad 0, and the heading walk and
    bias walk of before this camera-rate regime's, 0.45 deg/√s and the profile's.)"""
    seq = camera_rate_whole
    opts = dict(isam2_partial_relinearize_check=False, isam2_wildfire_threshold=0.0, covariance=False,
                online_slam_follow_rad=0.0, slam_heading_walk_rad_per_sqrt_s=0.45 * np.pi / 180,
                bias_walk_camera_rate_rad_s_per_sqrt_s=None)
    slam = estimators.run("slam", seq, sync="own-time")
    span = (seq.truth.t >= slam.t[0]) & (seq.truth.t <= slam.t[-1])

    def err(r):
        return metrics.score(r.track, seq.truth, span, align_heading=True).total_rmse_deg

    stale = estimators.run("fg-isam2", seq, full=True, **opts)
    assert stale.info["slam_relinearized_at_s"] == []  # (a known mount: never, as before)
    fresh = estimators.run("fg-isam2", seq, full=True, online_slam_relinearize_every_s=2.0, **opts)
    at = np.array(fresh.info["slam_relinearized_at_s"])
    assert len(at) >= 40 and np.diff(at).min() >= 2.0 - 1e-9 and at[0] >= slam.t[0]
    assert err(fresh) < err(stale) - 0.4
    assert err(fresh) < 1.05 * metrics.score(slam, seq.truth, span, align_heading=True).total_rmse_deg


def test_a_negative_slam_relinearisation_cadence_is_refused():
    from fgfusion.graph import SmootherParams
    with pytest.raises(ValueError, match="online_slam_relinearize_every_s: expected >= 0"):
        SmootherParams(online_slam_relinearize_every_s=-1.0).validate()
