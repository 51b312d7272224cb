"""The thesis's covariance metric is taken over the scored samples only, like the RMSE; score()
refuses swapped or mistyped arguments."""

import numpy as np
import pytest

from fgfusion import metrics
from fgfusion import rotations as rot
from fgfusion.types import ImuData, OrientationTrack, Sequence


def _truth(t, valid=None):
    return OrientationTrack(t, rot.from_euler_zyx(0 * t, 0 * t, 0.1 * t), frame="NED", valid=valid, name="truth")


def _est(t, sig_rad):
    q = rot.from_euler_zyx(0 * t, 0 * t, 0.1 * t + 0.01)
    cov = (np.asarray(sig_rad, float) ** 2)[:, None, None] * np.eye(3)
    return OrientationTrack(t, q, cov=cov, frame="NED", name="est")


def test_cov_trace_leaves_out_masked_and_invalid_truth_samples():
    t = np.arange(0, 10, 0.01)
    rest = t < 3.0                       # unscored (BROAD's rest phases)
    lost = (t > 6.0) & (t < 7.0)         # truth invalid (optical tracking lost)
    small, big = np.radians(0.5), np.radians(20.0)
    sig = np.where(rest | lost, big, small)  # a filter that is unsure exactly where nothing is scored
    s = metrics.score(_est(t, sig), _truth(t, valid=~lost), mask=~rest)
    # trace(P_q) = trace(Σ)/4 = 3σ²/4 over the scored samples, where σ is the small one throughout
    assert s.mean_cov_trace_rad2 == pytest.approx(0.75 * small**2, rel=1e-12)
    assert s.samples == int((~rest & ~lost).sum())
    # the old figure (every sample) would be dominated by the unscored ones
    assert metrics.mean_cov_trace(_est(t, sig)) > 50 * s.mean_cov_trace_rad2


def test_cov_trace_of_a_slower_estimate_uses_its_own_samples_at_scored_times():
    t = np.arange(0, 10, 0.01)
    te = t[::4]                          # e.g. a SLAM stream at a quarter of the truth's rate
    small, big = np.radians(1.0), np.radians(30.0)
    sig = np.where(te < 4.0, big, small)
    s = metrics.score(_est(te, sig), _truth(t), mask=t >= 4.0)
    assert s.mean_cov_trace_rad2 == pytest.approx(0.75 * small**2, rel=1e-12)
    # and the thesis EKF's exact 4x4 trace in extras follows the same rule
    est = _est(te, sig)
    est.extras["quat_cov_trace"] = np.where(te < 4.0, 1.0, 2e-4)
    assert metrics.score(est, _truth(t), mask=t >= 4.0).mean_cov_trace_rad2 == pytest.approx(2e-4, rel=1e-12)


def test_no_mask_all_valid_keeps_every_sample():
    t = np.arange(0, 5, 0.01)
    sig = np.linspace(0.01, 0.02, len(t))
    s = metrics.score(_est(t, sig), _truth(t))
    assert s.mean_cov_trace_rad2 == pytest.approx(np.mean(0.75 * sig**2), rel=1e-12)


def test_score_refuses_swapped_and_mistyped_arguments():
    t = np.arange(0, 5, 0.01)
    est, truth = _est(t, np.full(len(t), 0.01)), _truth(t)
    with pytest.raises(ValueError, match=r"first argument is a truth track \('truth'\).*estimate comes first"):
        metrics.score(truth, est)
    seq = Sequence(ImuData(t, np.zeros((len(t), 3)), np.tile([0, 0, -9.81], (len(t), 1))), truth=truth)
    with pytest.raises(TypeError, match="truth must be an OrientationTrack, got Sequence"):
        metrics.score(est, seq)
    with pytest.raises(TypeError, match="est must be an OrientationTrack, got ndarray"):
        metrics.score(est.quat_wxyz, truth)


def test_sequence_names_its_truth_so_a_swap_is_caught():
    t = np.arange(0, 5, 0.01)
    tr = OrientationTrack(t, rot.from_euler_zyx(0 * t, 0 * t, 0.1 * t), frame="NED", name="V102")
    seq = Sequence(ImuData(t, np.zeros((len(t), 3)), np.tile([0, 0, -9.81], (len(t), 1))), truth=tr)
    assert seq.truth.name == "V102:truth"
    with pytest.raises(ValueError, match="estimate comes first"):
        metrics.score(seq.truth, _est(t, np.full(len(t), 0.01)))
