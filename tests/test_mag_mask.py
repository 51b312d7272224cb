"""A magnetometer slower than the IMU (``ImuData.mag_mask``): every calibration and the graph's
magnetometer factors use the measured samples only.

The case: the simulator's IMU at 200 Hz with a hard and soft iron, written to a CSV with the
magnetometer's cells empty except every 20th row (a 10 Hz magnetometer, as a phone or a
logger writing each sensor at its own rate). The loader resamples the field between its samples
and marks them not measured; ~95 % of the rows then hold interpolations (chords of the turning
field: shorter than the field and pointing between two orientations). Fitted or averaged as if
measured, they bias the calibration and the heading; used as what they are, the 10 Hz recording
gives what the 200 Hz one gives, within the noise of 20 times fewer samples.
"""

import numpy as np
import pytest

from fgfusion import datasets, estimators
from fgfusion import rotations as rot
from fgfusion.graph.imu_only import calibrate_sequence
from fgfusion.magnetometer import model as magcal

B_TRUE = np.array([30.0, -12.0, 8.0])
S_TRUE = np.diag([1.08, 1.0, 0.95])
FIELD = 41.0
EVERY = 20  # 200 Hz IMU, 10 Hz magnetometer


def _write_csv(seq, path, every=1):
    imu = seq.imu
    with open(path, "w") as fh:
        fh.write("t,gx,gy,gz,ax,ay,az,mx,my,mz\n")
        for i in range(len(imu.t)):
            cells = [f"{imu.t[i]:.6f}"] + [f"{v:.9g}" for v in imu.gyr[i]] + [f"{v:.9g}" for v in imu.acc[i]]
            cells += [f"{v:.9g}" for v in imu.mag[i]] if i % every == 0 else ["", "", ""]
            fh.write(",".join(cells) + "\n")


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(200 Hz sequence, 10 Hz-magnetometer sequence, truth sequence) from the same simulation."""
    sim = datasets.load("sim:random", duration_s=120.0, rate_hz=200.0, mag_hard_iron_uT=tuple(B_TRUE),
                        mag_soft_iron=tuple(S_TRUE.ravel()), roll_min_deg=-120.0, pitch_range_deg=(-60.0, 60.0),
                        yaw_swing_deg=540.0)[0]
    d = tmp_path_factory.mktemp("mixed")
    out = []
    for every in (1, EVERY):
        p = d / f"imu_every{every}.csv"
        _write_csv(sim, p, every)
        seq = datasets.load(f"csv:{p}:time=s,gyr=rad/s,acc=m/s2,mag=uT,nav=NED,rest_s={sim.meta['rest_s']}")[0]
        out.append(seq)
    return out[0], out[1], sim


def test_the_csv_marks_the_slow_magnetometer(pair):
    full, slow, _ = pair
    assert full.imu.mag_mask is None
    measured = np.zeros(len(slow.imu.t), bool)
    measured[::EVERY] = True
    np.testing.assert_array_equal(slow.imu.mag_mask, measured)


@pytest.mark.parametrize("method", ["attitude", "ellipsoid"])
def test_a_slow_magnetometer_is_calibrated_as_well_as_a_fast_one(pair, method):
    full, slow, _ = pair
    cal_full = calibrate_sequence(full, method=method, field_uT=FIELD)
    cal_slow = calibrate_sequence(slow, method=method, field_uT=FIELD)
    # the fit counts the measured samples only (moving ones: the rest is left out)
    assert cal_slow.fit["samples"] <= int(np.ceil(len(slow.imu.t) / EVERY))
    sig = cal_slow.sigma
    for cal in (cal_full, cal_slow):
        eb = np.abs(cal.hard_iron_uT - B_TRUE)
        es = np.abs(magcal.soft_iron_params(cal.soft_iron) - magcal.soft_iron_params(S_TRUE))
        # within the 10 Hz recording's own noise (its σ: 20 times fewer samples), and the
        # accuracy the calibration is for (0.3 µT, 0.3 %)
        assert np.all(eb < np.maximum(4 * sig[:3], 0.3)), (cal.source, eb, sig[:3])
        assert np.all(es < np.maximum(4 * sig[3:], 0.003)), (cal.source, es, sig[3:])
    # the calibrated norm is as constant as at 200 Hz (interpolated chords would spread it)
    assert cal_slow.fit["norm_spread_cal_pct"] < cal_full.fit["norm_spread_cal_pct"] + 0.2


@pytest.mark.parametrize("method", ["fg-batch", "fg-isam2"])
def test_the_graph_ignores_the_values_between_magnetometer_samples(pair, method):
    """What the loader filled in between the magnetometer's samples is not a measurement: held
    instead of interpolated, the graph's estimate is the same."""
    _, slow, _ = pair
    import dataclasses
    measured = slow.imu.mag_mask
    held = slow.imu.mag[np.maximum.accumulate(np.where(measured, np.arange(len(measured)), 0))]
    other = dataclasses.replace(slow, imu=dataclasses.replace(slow.imu, mag=held))
    a, b = estimators.run(method, slow), estimators.run(method, other)
    assert np.degrees(np.max(rot.angle_between(a.quat_wxyz, b.quat_wxyz))) < 1e-4  # the old code: 0.012 deg


def test_the_graph_with_a_slow_magnetometer_is_as_accurate(pair):
    full, slow, sim = pair
    cal = magcal.MagCalibration(B_TRUE, S_TRUE)  # the true calibration: only the rate differs
    errs = []
    for seq in (full, slow):
        seq = magcal.apply_to_sequence(seq, cal, only_if_pays=False)
        tr = estimators.run("fg-batch", seq, mag_declination_rad=np.radians(sim.meta["mag_declination_deg"]))
        e = rot.angle_between(tr.quat_wxyz, sim.truth.quat_wxyz)
        errs.append(np.degrees(np.sqrt(np.mean(e**2))))
    # heading from 20x fewer field samples: as good, within their noise
    assert errs[1] < errs[0] + 0.1, errs
