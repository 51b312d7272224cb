"""Live estimation: the step-by-step EKF equals the batch method on the same samples; through the
emulator and the recorder it tracks the simulated truth; windowed methods and error isolation."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import record_until

from fgfusion import datasets, metrics
from fgfusion.device import live
from fgfusion.device.emulator import InemoEmulator
from fgfusion.methods.baseline import run_ahrs_ekf
from fgfusion.sim.thesis import simulate_thesis
from fgfusion.types import Sequence


@pytest.fixture(scope="module")
def sim():
    return simulate_thesis(1, duration_s=15.0, rate_hz=50.0, rest_s=5.0)


def _stream(est, seq: Sequence, session=None):
    out = []
    imu = seq.imu
    for k in range(len(imu)):
        out.extend(est.push(live.LiveSample(float(imu.t[k]), imu.gyr[k], imu.acc[k], imu.mag[k],
                                            1 if session is None else int(session[k]))))
    out.extend(est.finish())
    return out


@pytest.mark.parametrize("noise", ["characterised", "thesis"])
def test_live_ekf_equals_the_batch_method(sim, noise):
    # a simulated stream: its gyro sample covers the interval after it (the board's: before it)
    est = live.make_estimator(f"ahrs-ekf:rest_s=5,noise={noise},declination_deg=1.5,gyro_interval=forward")
    got = _stream(est, sim)
    batch = run_ahrs_ekf(sim, rest_s=5.0, noise=noise, acc_offset="none", declination_deg=1.5,
                         backend="python")
    assert len(got) == len(batch)
    t = np.array([e.t for e in got])
    np.testing.assert_array_equal(t, batch.t)
    q = np.array([e.quat_wxyz for e in got])
    sign = np.sign(np.sum(q * batch.quat_wxyz, axis=1))[:, None]
    np.testing.assert_allclose(q * sign, batch.quat_wxyz, atol=1e-10)
    cov = np.array([e.cov for e in got])
    np.testing.assert_allclose(cov, batch.cov, rtol=1e-6, atol=1e-15)


def test_live_through_emulator_and_recorder(tmp_path):
    """Board -> pty -> recorder -> live EKF: the same as the batch method on the log it wrote,
    and close to the simulated truth (a wrong axis remap or unit would be tens of degrees off)."""
    seq = simulate_thesis(2, duration_s=30.0, rate_hz=50.0, rest_s=6.0)
    path = str(tmp_path / "live.log")
    est = live.make_estimator("ahrs-ekf:rest_s=6,noise=characterised")
    runner = live.LiveRunner(est, [])
    got = []
    runner.sinks.append(lambda name, e: got.append(e))
    # speed 10: the step-by-step numpy EKF takes ~1 ms a sample, the host must keep up
    with InemoEmulator(seq.imu, seed=0, speed=10) as emu:
        _, summary = record_until(emu, path, 24.0, on_sample=runner.on_sample, stall_timeout_s=1.0)
    runner.finish()
    assert runner.failed is None and summary.gaps == 0
    assert len(got) == summary.samples > 1000
    # the batch method on the log (FRD, as the live runner feeds it) gives the same track
    logged = datasets.load(f"inemo:{path}:body=frd")[0]
    batch = run_ahrs_ekf(logged, rest_s=6.0, acc_offset="none", declination_deg=0.0, backend="python")
    q = np.array([e.quat_wxyz for e in got])
    sign = np.sign(np.sum(q * batch.quat_wxyz, axis=1))[:, None]
    np.testing.assert_allclose(q * sign, batch.quat_wxyz, atol=1e-9)
    # against the truth: board time index/rate -> emulator slot -> simulated truth sample
    s0 = emu.sent[0].slot
    idx = np.rint(np.array([e.t for e in got]) * 50).astype(int)
    k = (s0 + idx - 1) % len(seq.imu)
    err = np.degrees(metrics.total_error(q, seq.truth.quat_wxyz[k]))
    after_rest = np.array([e.t for e in got]) > 9
    # the batch method on the simulator's own samples (no quantisation, no transport): the live
    # pipeline must do as well; a wrong axis remap or unit would be tens of degrees off
    src = Sequence(seq.imu.slice(int(k[0]), int(k[-1]) + 1), name="src", nav_frame="NED")
    ref = run_ahrs_ekf(src, rest_s=6.0, acc_offset="none", declination_deg=0.0, backend="python")
    ref_err = np.degrees(metrics.total_error(ref.quat_wxyz, seq.truth.quat_wxyz[int(k[0]):int(k[-1]) + 1]))
    ref_after = ref.t > ref.t[0] + 9 - idx[0] / 50
    assert abs(np.median(err[after_rest]) - np.median(ref_err[ref_after])) < 0.5, \
        (np.median(err[after_rest]), np.median(ref_err[ref_after]))
    assert np.median(err[after_rest]) < 10.0


def test_windowed_batch_method_emits_each_sample_once(sim):
    seq = Sequence(sim.imu.slice(0, 300), name="w", nav_frame="NED")
    est = live.make_estimator("window:ahrs-ekf:window_s=3,every_s=2,noise=thesis,rest_s=0.5,backend=python")
    got = _stream(est, seq)
    t = np.array([e.t for e in got])
    assert np.all(np.diff(t) > 0)
    assert t[-1] == seq.imu.t[-1] and len(t) >= 0.95 * len(seq.imu)


def test_unknown_estimator_and_failures_are_contained():
    with pytest.raises(ValueError, match="unknown online estimator"):
        live.make_estimator("nope")

    class Broken:
        name = "broken"

        def push(self, s):
            raise RuntimeError("boom")

        def finish(self):
            return []

    r = live.LiveRunner(Broken())

    class S:
        t, gyr, acc, mag, session = 0.0, np.zeros(3), np.array([0, 0, 9.8]), None, 1

    r.on_sample(S())
    r.on_sample(S())  # disabled, no exception
    assert r.failed == "RuntimeError: boom"
