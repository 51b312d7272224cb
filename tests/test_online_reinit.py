"""The windowed online modes on a SLAM stream split into segments (a re-initialised SLAM: each
segment a world of its own, its A_j new and its C_j linked to the last): sim:thesis read as a
recording (its simulator meta removed: the clock offset, the mount and the failure check are
then the recordings', and the check splits its stream into eight segments). On the old code
fg-fixed-lag raised in GTSAM — first an "indeterminate system" at c0 (the mount link of zero
drift, σ = 0), then "Requested to eliminate a key that is not in the factors" (the C chain
marginalised, borglab/gtsam#1752)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion.graph import SmootherParams
from fgfusion.graph.problem import Problem
from fgfusion.graph.smoother import mode_params


@pytest.fixture(scope="module")
def as_recording():
    seq = datasets.load("sim:thesis")[0]
    return replace(seq, meta={k: v for k, v in seq.meta.items() if k != "sim"})


def test_the_stream_is_split_into_segments(as_recording):
    p, lookahead, _ = mode_params(as_recording, SmootherParams(), "fixed_lag")
    prob = Problem(as_recording, p, lookahead_s=lookahead)
    assert p.slam_drift_rad_per_sqrt_s == 0.0  # the windowed modes' default: no drift chain
    assert len(np.unique(prob.slam_reinit)) > 1  # (what makes this case: new worlds, C_j linked)


def test_fixed_lag_runs_through_a_re_initialised_slam(as_recording):
    r = estimators.run("fg-fixed-lag", as_recording, full=True)
    t = as_recording.truth.t - as_recording.truth.t[0]
    joined = t >= 53.5  # (the SLAM joins at 53.2 s here)
    err = metrics.score(r.track, as_recording.truth, mask=joined).total_rmse_deg
    assert np.all(np.isfinite(r.track.quat_wxyz))
    assert err < 3.0, err  # (2.10°; fg-isam2 0.79°: fixed-lag trails before the SLAM already)

