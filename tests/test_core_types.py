"""Data model validation: bad input names the field and the first bad index."""

import numpy as np
import pytest

from fgfusion.types import ImuData, OrientationTrack, Sequence


def _imu(n=5, **kw):
    t = np.arange(n) * 0.02
    args = dict(t=t, gyr=np.zeros((n, 3)), acc=np.tile([0, 0, -9.8], (n, 1)), mag=None)
    args.update(kw)
    return ImuData(**args)


def test_valid_imu_keeps_everything_in_order():
    imu = _imu(7)
    assert len(imu) == 7 and imu.rate_hz == pytest.approx(50.0)


@pytest.mark.parametrize("t, msg", [
    ([0.0, 0.1, 0.1, 0.3], "repeats at index 2"),
    ([0.0, 0.2, 0.1, 0.3], "goes backwards at index 2"),
    ([0.0, np.nan, 0.2, 0.3], "non-finite value at index 1"),
])
def test_bad_time_stamps_name_the_index(t, msg):
    with pytest.raises(ValueError, match="imu.t") as err:
        ImuData(np.array(t), np.zeros((4, 3)), np.zeros((4, 3)))
    assert msg in str(err.value)


def test_non_finite_sample_names_field_and_index():
    gyr = np.zeros((5, 3))
    gyr[3, 1] = np.inf
    with pytest.raises(ValueError, match=r"imu.gyr: non-finite value at index 3"):
        _imu(5, gyr=gyr)


def test_wrong_shapes_are_reported():
    with pytest.raises(ValueError, match=r"imu.acc: expected shape \(N, 3\), got \(5, 2\)"):
        _imu(5, acc=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="imu.mag: expected 5 rows"):
        _imu(5, mag=np.zeros((4, 3)))


def test_track_rejects_non_unit_quaternion_and_bad_cov():
    t = np.arange(3.0)
    q = np.tile([1.0, 0, 0, 0], (3, 1))
    q[2] = [2.0, 0, 0, 0]
    with pytest.raises(ValueError, match="not a unit quaternion at index 2"):
        OrientationTrack(t, q)
    cov = np.tile(np.eye(3), (3, 1, 1))
    cov[1, 0, 1] = 0.5
    with pytest.raises(ValueError, match="cov: not symmetric at index 1"):
        OrientationTrack(t, np.tile([1.0, 0, 0, 0], (3, 1)), cov=cov)


def test_sequence_truth_frame_must_match():
    imu = _imu(3)
    truth = OrientationTrack(imu.t, np.tile([1.0, 0, 0, 0], (3, 1)), frame="ENU")
    with pytest.raises(ValueError, match="truth is in frame 'ENU'"):
        Sequence(imu, nav_frame="NED", truth=truth)


def test_a_track_of_unit_quaternions_keeps_them_bit_for_bit():
    """A track normalises its quaternions once: a subset of it (an online consumer's prefix, the
    causal tests' cut stream), or a new track of its quaternions, holds the same numbers. Dividing
    by a norm computed as 1 ± 1 ulp moved them by an ulp (normalisation is not idempotent in
    floating point): sim:thesis's SLAM stream cut at T gave the running clock offset 2.8e-15 s
    apart from the uncut one's, and test_online_reinit's exact causality check failed on an
    AVX-512 machine."""
    rng = np.random.default_rng(7)
    q = rng.normal(size=(20000, 4))
    q[::3] *= 1.0 + rng.uniform(-1e-7, 1e-7, size=(len(q[::3]), 1))  # near-unit input, normalised too
    tr = OrientationTrack(np.arange(len(q)) * 0.01, q / np.linalg.norm(q, axis=1, keepdims=True))
    assert np.allclose(np.linalg.norm(tr.quat_wxyz, axis=1), 1.0, atol=1e-15)
    keep = np.arange(len(q)) < 15000
    assert np.array_equal(tr.subset(keep).quat_wxyz, tr.quat_wxyz[keep])
    assert np.array_equal(OrientationTrack(tr.t, tr.quat_wxyz).quat_wxyz, tr.quat_wxyz)
    # a quaternion off unit by more than round-off is still normalised (to round-off)
    off = OrientationTrack(np.arange(3.0), np.tile([1.0 + 1e-9, 0, 0, 0], (3, 1)))
    assert np.array_equal(off.quat_wxyz, np.tile([1.0, 0, 0, 0], (3, 1)))
