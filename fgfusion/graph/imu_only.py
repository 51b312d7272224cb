"""The factor graph's IMU-only attitude, and the magnetometer calibrated with it.

The magnetometer's attitude fit (:func:`fgfusion.magnetometer.estimators.calibrate`) needs an
attitude; a recording without one gets the factor graph's IMU-only solution (gyro +
accelerometer, no magnetometer, no SLAM). It is here, not in :mod:`fgfusion.magnetometer`,
because the graph is the layer above that package (docs/architecture.md)."""

from __future__ import annotations

from ..magnetometer.estimators import calibrate, slice_sequence
from ..magnetometer.model import MagCalibration
from ..types import OrientationTrack, Sequence
from .params import SmootherParams
from .smoother import smooth

__all__ = ["imu_only_attitude", "calibrate_sequence"]

IMU_ONLY = "IMU-only factor graph (fg-batch, no magnetometer)"


def imu_only_attitude(seq: Sequence) -> OrientationTrack:
    """The factor graph's IMU-only solution (gyro + accelerometer; fg-batch without magnetometer or
    SLAM): tilt from gravity, heading from the gyro (a constant gauge and a slow drift, both
    estimated by :func:`~fgfusion.magnetometer.estimators.fit_attitude`)."""
    p = SmootherParams(use_mag=False, use_slam=False, covariance=False)
    return smooth(seq, p, mode="batch").track


def calibrate_sequence(seq: Sequence, *, method: str = "attitude", attitude: OrientationTrack | None = None,
                       t_from: float | None = None, t_to: float | None = None, **options) -> MagCalibration:
    """Calibrate a sequence's magnetometer (:func:`~fgfusion.magnetometer.estimators.calibrate`,
    its options), with the IMU-only factor graph's attitude of the span used when ``method`` is
    "attitude" and no ``attitude`` is given."""
    if method != "attitude" or attitude is not None:
        return calibrate(seq, method=method, attitude=attitude, t_from=t_from, t_to=t_to, **options)
    if not seq.has_mag:
        raise ValueError(f"{seq.name}: no magnetometer samples to calibrate")
    part = seq if (t_from is None and t_to is None) else slice_sequence(seq, t_from, t_to)
    return calibrate(part, method=method, attitude=imu_only_attitude(part), attitude_source=IMU_ONLY, **options)
