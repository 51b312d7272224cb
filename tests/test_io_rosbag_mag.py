"""A ROS bag's MagneticField topic onto the IMU stamps (issue 23 item 6): what was not measured
(a slower topic between its messages, lost messages, non-finite ones, before/after the topic's
span) is marked not measured and counted, never silently interpolated; the gyro and accelerometer
stay as measured; a MagneticField in another frame than the Imu messages is refused (or taken as
the IMU's axes when the user says so). Bags are written with rosbags' own writers."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import datasets
from fgfusion.types import ImuData, Sequence

pytest.importorskip("rosbags")
from fgfusion.io import rosbag  # noqa: E402


def _seq(n=1000, rate=100.0):
    t = 50.0 + np.arange(n) / rate
    gyr = np.column_stack([0.3 * np.sin(t), 0.2 * np.cos(2 * t), 0.1 * np.sin(0.5 * t)])
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + 0.05 * gyr
    mag = np.column_stack([20.0 + 5 * np.sin(t), 5 * np.cos(t), np.full(n, -40.0)])
    return Sequence(ImuData(t, gyr, acc, mag, frame="imu_link"), "m", "ENU", meta={})


def test_lost_nonfinite_and_out_of_span_magnetometer_marked_and_counted(tmp_path):
    seq = _seq()
    n = len(seq.imu)
    i = np.arange(n)
    sent = (i % 2 == 0) & ~((i >= 400) & (i < 500)) & (i < 900)  # 50 Hz, 1 s lost, ends 1 s early
    bad = sent & np.isin(i, [100, 102, 104])  # three messages with NaN fields
    mag = seq.imu.mag.copy()
    mag[bad] = np.nan
    p = rosbag.write_sequence(tmp_path / "mag.bag", seq, version=1, mag_select=sent, mag_values=mag)
    s = datasets.load(f"rosbag:{p}")[0]
    np.testing.assert_array_equal(s.imu.gyr, seq.imu.gyr)  # the inertial samples as measured
    np.testing.assert_array_equal(s.imu.acc, seq.imu.acc)
    assert s.imu.mask is None
    measured = sent & ~bad
    np.testing.assert_array_equal(s.imu.mag_mask, measured)  # not measured: between, lost, NaN, after
    np.testing.assert_allclose(s.imu.mag[measured], seq.imu.mag[measured], rtol=1e-12)
    rep = s.meta["repairs"]
    assert rep["imu"]["not_measured"]["mag"] == int((~measured).sum())
    assert rep["mag"]["messages"] == int(sent.sum()) and rep["mag"]["dropped_nonfinite"] == 3
    assert rep["mag"]["after_span"] == int((i > 898).sum()) and rep["mag"]["before_span"] == 0
    # the lost second is reported as a gap of the topic (its first missing stamp, its length)
    assert rep["mag"]["gaps"] == 1 and rep["mag"]["rows"]["gaps"][0][1] == pytest.approx(1.02)


def test_magnetometer_in_another_frame_refused_unless_said(tmp_path):
    seq = _seq(400)
    p = rosbag.write_sequence(tmp_path / "frames.bag", seq, version=1, mag_frame_id="mag_link")
    with pytest.raises(ValueError, match=r"frames.bag: /imu/mag: MagneticField frame_id 'mag_link' is not the "
                                         r"Imu messages' 'imu_link'.*mag_frame=imu"):
        datasets.load(f"rosbag:{p}")
    s = datasets.load(f"rosbag:{p}:mag_frame=imu")[0]  # the user says its axes are the IMU's
    np.testing.assert_allclose(s.imu.mag, seq.imu.mag, rtol=1e-12)
    assert s.meta["mag_frame"] == "mag_link (taken as imu_link: mag_frame=imu)"
    same = rosbag.write_sequence(tmp_path / "same.bag", seq, version=1)
    assert datasets.load(f"rosbag:{same}")[0].meta["mag_frame"] == "imu_link"
