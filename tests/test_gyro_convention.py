"""One gyro-interval convention (docs/conventions.md, time), applied by every method that integrates
the gyro: a recording whose gyro sample k is the mean rate over (t_k−1, t_k] ("backward", as BROAD
and the iNEMO board log it) and a simulated one over [t_k, t_k+1) ("forward") give the same
orientation. Fed unshifted, an integrator of the other convention runs one IMU period late (or
early): here a 1 Hz yaw swing of ±90° at 100 Hz, so one period is up to 5.6° of yaw."""

import numpy as np
import pytest

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.sequence_setup import G, gyro_rates
from fgfusion.types import ImuData, OrientationTrack, Sequence

RATE_HZ, REST_S, DURATION_S = 100.0, 5.0, 25.0


def _yaw(t):
    """Yaw (rad): 0 over the rest, then a ±90° swing at 1 Hz (smooth start)."""
    u = np.clip(t - REST_S, 0.0, None)
    return np.radians(90.0) * np.sin(2 * np.pi * 1.0 * u) * (1 - np.exp(-u / 0.5))


def _recording(interval: str) -> Sequence:
    t = np.arange(0.0, DURATION_S, 1.0 / RATE_HZ)
    th = _yaw(t)
    w = np.zeros((len(t), 3))
    if interval == "backward":  # sample k: the mean rate over (t_k-1, t_k]
        w[1:, 2] = np.diff(th) * RATE_HZ
    else:  # forward: over [t_k, t_k+1)
        w[:-1, 2] = np.diff(th) * RATE_HZ
    acc = np.tile([0.0, 0.0, -G], (len(t), 1))  # level, FRD: the specific force is up
    q = rot.exp(np.column_stack([np.zeros_like(th), np.zeros_like(th), th]))
    truth = OrientationTrack(t, q, frame="NED", name="truth")
    meta = {"gyro_interval": interval, "rest_s": REST_S, "rest_calibration": False}
    return Sequence(ImuData(t, w, acc, None, frame="FRD"), f"yaw-{interval}", "NED", truth=truth, meta=meta)


def _heading_error_deg(name, seq, **params) -> float:
    track = estimators.run(name, seq, **params)
    return metrics.score(track, seq.truth, align_heading=True).heading_rmse_deg


@pytest.mark.parametrize("interval", ["backward", "forward"])
def test_gyro_rates_give_a_forward_and_a_backward_integrator_the_truth(interval):
    seq = _recording(interval)
    th = _yaw(seq.imu.t)
    fwd = gyro_rates(seq, "forward")[:-1, 2] / RATE_HZ  # step k: [t_k, t_k+1]
    bwd = gyro_rates(seq, "backward")[1:, 2] / RATE_HZ  # step k: (t_k-1, t_k]
    np.testing.assert_allclose(np.cumsum(fwd), th[1:] - th[0], atol=1e-12)
    np.testing.assert_allclose(np.cumsum(bwd), th[1:] - th[0], atol=1e-12)


# the thesis's EKF (a forward integrator) without a compass, its inclinometer level: the heading
# is the integrated gyro; Madgwick with beta = 0 (a backward integrator): the gyro alone
@pytest.mark.parametrize("name, params", [("ahrs-ekf", {}), ("madgwick", {"beta": 0.0, "use_mag": False})])
def test_both_conventions_give_the_same_heading(name, params):
    """Before the fix, ahrs-ekf ignored the convention (3.1° heading RMSE on the backward recording,
    0.0° on the forward one) and Madgwick too (the other way round): failed before."""
    errs = {i: _heading_error_deg(name, _recording(i), **params) for i in ("backward", "forward")}
    assert max(errs.values()) < 0.1, errs
