"""The windowed modes' camera mount C where it is estimated (the hand-eye on what is known at the
join): the poses before the join cannot be attached (their keyframes are marginalised), so C's
prior carries what the hand-eye fitted on them (``slam_hand_eye_mount_sigma_rad``). With the loose
prior alone, motion about one body axis after the join (sim:thesis: the yaw turns from ~51 s on)
left C's component about that axis held by nothing but A's heading: fg-fixed-lag's C went
16° off the simulator's mount on seed 2 by the end (3-5° on seeds 0, 1, 4), the attitude unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import metrics
from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams, smooth
from fgfusion.graph.problem import Problem
from fgfusion.sim.thesis import simulate_thesis


@pytest.fixture(scope="module")
def seed2():
    return simulate_thesis(2)


def _mount_error_deg(seq, track):
    qt = np.asarray(seq.meta["sim"]["q_imu_cam_wxyz"], float)
    qc = track.extras["q_imu_cam_wxyz"]
    joined = ~np.isnan(qc[:, 0])
    assert joined.any()
    return np.degrees(metrics.total_error(qc[joined], np.tile(qt, (int(joined.sum()), 1))))


def test_fixed_lag_mount_stays_near_the_hand_eye_after_the_join(seed2):
    """Failed before: C 16.0° off at the end (about the body's z, the axis of the turns after the
    join: the rest of the error is the hand-eye's at the join, ~1°), the attitude error the same."""
    r = smooth(seed2, SmootherParams(), "fixed_lag")
    err = _mount_error_deg(seed2, r.track)
    assert err.max() < 3.0, err.max()
    loose = smooth(seed2, SmootherParams(slam_hand_eye_mount_sigma_rad=0.0), "fixed_lag")
    # (0: the loose prior alone, as before: 16° off at the end when the poses joined at the hand-eye,
    # 7.5° since they join at the gyro's choice, the simulator's exact calibration)
    assert _mount_error_deg(seed2, loose.track)[-1] > 5.0
    qc = loose.track.extras["q_imu_cam_wxyz"][-1]
    drift = rot.log(rot.mul(qc, rot.conj(np.asarray(seed2.meta["sim"]["q_imu_cam_wxyz"], float))))
    assert abs(drift[2]) > 0.9 * np.linalg.norm(drift)  # (the loose C's error: about the body's z)
    e_loose, e_new = (metrics.score(x.track, seed2.truth).total_rmse_deg for x in (loose, r))
    assert e_new == pytest.approx(e_loose, abs=0.005)


def test_the_hand_eye_mount_prior_by_mode():
    seq = simulate_thesis(0, rest_s=4.0, segment_s=4.0)
    p = SmootherParams(covariance=False)
    assert Problem(seq, p, lookahead_s=1.0).p.slam_hand_eye_mount_sigma_rad == pytest.approx(np.radians(5.0))
    assert Problem(seq, p).p.slam_hand_eye_mount_sigma_rad == 0.0  # batch: every pose attached
    assert Problem(seq, p, lookahead_s=0.0).p.slam_hand_eye_mount_sigma_rad == 0.0  # full-history iSAM2
    assert Problem(seq, SmootherParams(isam2_history_s=5.0), lookahead_s=0.0).p.slam_hand_eye_mount_sigma_rad > 0
    with pytest.raises(ValueError, match="slam_hand_eye_mount_sigma_rad"):
        SmootherParams(slam_hand_eye_mount_sigma_rad=-1.0)
