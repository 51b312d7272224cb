"""The thesis's fusion models on a real camera-rate stream (issue 31.3): EuRoC V1_01's real IMU with a
20 Hz monocular VI-SLAM run whose clock lags the IMU's by ~50 ms. Every model applies the clock
offset the preparation found and the sync it chose, both named on the ``slam:`` line; so shifting
the SLAM's stamps by ±50 ms moves the found offset by the shift and the fused error by < 0.1°."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import load_all_real

from fgfusion import estimators, metrics

CAMERA_RUN = "trajectories/rpg_euroc_v101_vislam_rp/stamped_traj_estimate1.txt"
# fuse-t2t with the thesis's fixed ρ = 0.4 was above the SLAM alone here (1.40° vs 1.26°): its
# default without a magnetometer estimates ρ (rho=auto, issue 31)
MODELS = ["fuse-mtf", "fuse-t2t-exact", "fuse-convex", "fuse-t2t"]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def camera(data_root, data):
    return load_all_real(data_root, data, CAMERA_RUN)


def _run(seq, method):
    track = estimators.run(method, seq)
    ts = seq.slam.t[seq.slam.valid]
    span = (seq.truth.t >= ts[0]) & (seq.truth.t <= ts[-1])  # where the SLAM reports
    return track, metrics.score(track, seq.truth, span, align_heading=True).total_rmse_deg


def test_slam_stamps_shifted_50_ms_change_the_fused_error_by_less_than_0_1_deg(camera):
    slam_err = _run(camera, "slam")[1]
    base = {m: _run(camera, m) for m in MODELS}
    for m, (track, err) in base.items():
        line = track.alignment.summary()
        assert "time offset" in line and "sync own-time" in line, line
        if m == "fuse-t2t":
            assert "rho estimated (auto: no magnetometer)" in line, line
        assert err < slam_err, (m, err, slam_err)  # below the SLAM alone
        # no step flagged: 4.9 is exact, and the rounding of 4.8 at the first step (P1 − P12 = 0)
        # is not an indefinite covariance (flagged, with a warning, before: 1 of 29120 steps)
        assert not track.extras["cov_clipped"].any(), m
    off0 = base[MODELS[0]][0].alignment.time_offset_s
    assert -0.07 < off0 < -0.03  # the stream lags the IMU by ~50 ms
    for shift in (-0.05, 0.05):
        moved = replace(camera, slam=replace(camera.slam, t=camera.slam.t + shift))
        for m in MODELS:
            track, err = _run(moved, m)
            # the SLAM stamped `shift` later: the offset found moves by -shift
            assert abs(track.alignment.time_offset_s - (off0 - shift)) < 0.002, (m, shift)
            assert abs(err - base[m][1]) < 0.1, (m, shift, err, base[m][1])
    assert np.isfinite(slam_err)
