"""The factor graph live (``fgfusion record --live fg-isam2 | fg-fixed-lag``, issue 30 item 6): a
thin user of the online modes' loop, so over the same samples it gives the offline fg-isam2 /
fg-fixed-lag estimates — pushed sample by sample, and through the emulated board and the recorder
against the offline run on the log it wrote; it keeps up with the board at 400 Hz (nearly every
sample recorded, an estimate for nearly every one, the latency printed)."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from conftest import record_until

from fgfusion import datasets
from fgfusion import rotations as rot
from fgfusion.cli import main
from fgfusion.device import live, protocol
from fgfusion.device.emulator import InemoEmulator
from fgfusion.graph.params import SmootherParams
from fgfusion.graph.smoother import smooth
from fgfusion.magnetometer.supervisor import MagDelayEstimate, estimate_mag_delay
from fgfusion.sim.thesis import simulate_thesis
from fgfusion.types import ImuData, Sequence

MODES = {"fg-isam2": "isam2", "fg-fixed-lag": "fixed_lag"}
# the same estimates to round-off (angle_between's atan2: ~1e-14°; its former arccos saw 1e-6°)
ROUND_OFF_DEG = 1e-9


@pytest.fixture(scope="module")
def sim400():
    return simulate_thesis(1, duration_s=20.0, rate_hz=400.0, rest_s=3.0)


def _push_all(est, imu):
    out = []
    for k in range(len(imu)):
        out.extend(est.push(live.LiveSample(float(imu.t[k]), imu.gyr[k], imu.acc[k], imu.mag[k])))
    out.extend(est.finish())
    return out


def _offline(imu, mode, rest_s, declination_deg, **options):
    seq = Sequence(ImuData(imu.t - imu.t[0], imu.gyr, imu.acc, imu.mag, frame="FRD"), name="live",
                   nav_frame="NED", meta={"rest_s": rest_s})
    return smooth(seq, SmootherParams(rest_s=rest_s, mag_declination_rad=np.radians(declination_deg),
                                      profile="real", **options), mode=mode)


@pytest.mark.parametrize("method", list(MODES))
def test_live_graph_equals_the_offline_mode_on_the_same_samples(sim400, method):
    imu = sim400.imu.slice(0, 4800)  # 12 s: the rest, the motion, the magnetometer delay estimated
    est = live.make_estimator(f"{method}:rest_s=3,declination_deg=4.5", rate_hz=400)
    got = _push_all(est, imu)
    t = np.array([e.t for e in got])
    np.testing.assert_array_equal(t, imu.t)  # every sample once, in order, at its own stamp
    ref = _offline(imu, MODES[method], 3.0, 4.5)
    q = np.array([e.quat_wxyz for e in got])
    d = np.degrees(rot.angle_between(q, ref.track.quat_wxyz))
    assert d.max() < ROUND_OFF_DEG, (method, d.max(), imu.t[np.argmax(d)])
    cov = np.array([e.cov for e in got])
    np.testing.assert_allclose(cov, ref.track.cov, rtol=1e-6, atol=1e-14)
    # the keyframes' prepared measurements (a problem on the rest and the last seconds each) are
    # the whole recording's, and so is what the solver did
    assert len(est.update_ms) == ref.info["updates"]
    assert np.array_equal(est.kf.kf_t, ref.keyframe_t)
    # the gravity window from the recording's running sums (graph.problem.GravitySums, extended by
    # each keyframe's problem): the offline numbers to the bit (a sum over each problem's last
    # seconds was not: round-off apart)
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params
    seq = Sequence(ImuData(imu.t - imu.t[0], imu.gyr, imu.acc, imu.mag, frame="FRD"), name="live",
                   nav_frame="NED", meta={"rest_s": 3.0})
    p, look, _ = mode_params(seq, SmootherParams(rest_s=3.0, mag_declination_rad=np.radians(4.5), profile="real"),
                             MODES[method])
    off = Problem(seq, p, lookahead_s=look)
    K = est.kf.n_kf
    assert np.array_equal(est.kf.kf_grav[:K], off.kf_grav) and np.array_equal(est.kf.grav_sigma[:K], off.grav_sigma)
    if method == "fg-fixed-lag":
        assert est.lookahead_s == pytest.approx(ref.track.lookahead_s)  # (the delay estimate's reach inside it)


def test_live_graph_on_an_attached_magnet_runs_the_online_iron_as_offline(data):
    """BROAD 33 (a magnet taped to the board at ~40.5 s): live fg-isam2 estimates the magnetometer's
    delay (``mag_delay_s=estimate``) and the hard/soft iron online (graph/iron_online.OnlineIron) as the
    offline mode does — the same calibration in use from the same time, the same estimates."""
    from fgfusion.bench import cut_sequence
    from fgfusion.io.broad import load
    seq = cut_sequence(load(data("broad", "33_disturbed_attached_magnet_2cm.hdf5"))[0], 56.0)
    imu = seq.imu
    rest = 40.0
    # the delay estimated (mag_delay_s="estimate": an option, off by default)
    est = live.make_estimator(f"fg-isam2:rest_s={rest},mag_delay_s=estimate", rate_hz=286)
    got = _push_all(est, imu)
    ref = _offline(imu, "isam2", rest, 0.0, mag_delay_s="estimate")
    assert est.delay.last > 0.005  # the delay estimated (BROAD: 13-15 ms)
    live_iron, off_iron = est.graph.result["iron"], ref.mag_calibration
    assert off_iron["applied"] == live_iron["applied"] == "estimated online"
    assert live_iron["in_use_from_s"] == pytest.approx(off_iron["in_use_from_s"], abs=1e-9)
    q = np.array([e.quat_wxyz for e in got])
    d = np.degrees(rot.angle_between(q, ref.track.quat_wxyz))
    assert d.max() < ROUND_OFF_DEG, (d.max(), imu.t[np.argmax(d)])


def test_live_graph_through_the_emulator_equals_the_offline_run_on_its_log(tmp_path, sim400):
    """Board -> pty -> recorder -> live fg-isam2: the offline fg-isam2 on the log it wrote gives the
    same estimates. The log holds the samples as streamed (FRD, SI: bit for bit); its clock is the
    host-time median plus index / rate, the board's index / rate: they agree to 1e-15 s, so where a
    window's edge falls exactly on a sample (400 Hz and 10 Hz keyframes: the 2 s gravity window's
    every 0.1 s) that sample may be on one side in one and on the other in the other — the
    estimates on the log's stamps differ by that (< 1e-3°), on the board's they are the same."""
    path = str(tmp_path / "live.log")
    est = live.make_estimator("fg-isam2:rest_s=1.5,declination_deg=4.5", rate_hz=400)
    runner = live.LiveRunner(est, [])
    got = []
    runner.sinks.append(lambda name, e: got.append(e))
    with InemoEmulator(sim400.imu, seed=0, speed=2) as emu:
        _, summary = record_until(emu, path, 6.0, mode=protocol.OutputMode(raw=False, rate_hz=400, mag=True),
                                  on_sample=runner.on_sample, stall_timeout_s=1.0)
    runner.finish()
    assert runner.failed is None and summary.gaps == 0
    assert len(got) == summary.samples > 1500
    logged = datasets.load(f"inemo:{path}:body=frd")[0]
    t = np.array([e.t for e in got])
    np.testing.assert_allclose(t - t[0], logged.imu.t, rtol=0, atol=1e-12)
    q = np.array([e.quat_wxyz for e in got])
    params = SmootherParams(rest_s=1.5, mag_declination_rad=np.radians(4.5), profile="real")
    on_log = smooth(logged, params, mode="isam2")
    d_log = np.degrees(rot.angle_between(q, on_log.track.quat_wxyz))
    assert d_log.max() < 1e-3, d_log.max()
    board = replace(logged, imu=replace(logged.imu, t=t - t[0]))
    on_board = smooth(board, params, mode="isam2")
    d = np.degrees(rot.angle_between(q, on_board.track.quat_wxyz))
    assert d.max() < ROUND_OFF_DEG, (d.max(), t[np.argmax(d)])


@pytest.mark.parametrize("method", list(MODES))
def test_record_live_graph_at_400_hz_keeps_up_with_the_board(capsys, tmp_path, sim400, method):
    log, rrd = tmp_path / "r.log", tmp_path / "live.rrd"
    with InemoEmulator(sim400.imu, speed=2) as emu:  # ~8 s of board time
        rc = main(["record", "--port", emu.port, "--out", str(log), "--duration", "4", "--quiet", "--rate", "400",
                   "--live", f"{method}:rest_s=1.5,declination_deg=4.5", "--rerun", str(rrd)])
    out = capsys.readouterr().out
    assert rc == 0, out
    line = next(s for s in out.splitlines() if s.startswith(f"live {method}"))
    if method == "fg-fixed-lag":
        assert "(lag " in line  # its look-ahead named
    est_pct = float(re.search(r"\(([\d.]+) %\); recorded", line).group(1))
    rec_pct = float(re.search(r"recorded \d+ of \d+ \(([\d.]+) %\)", line).group(1))
    p50, p99 = map(float, re.search(r"p50 ([\d.]+) ms, p99 ([\d.]+) ms", line).groups())
    n = int(re.search(r"for (\d+) samples", line).group(1))
    assert n > 1500  # 400 Hz for seconds
    assert rec_pct >= 97.0 and est_pct >= 90.0, line
    assert 0 < p50 <= p99
    assert "failed" not in line, line


def test_live_graph_tracks_the_truth_and_emits_each_sample_once(sim400):
    imu = sim400.imu
    for spec in ("fg-isam2:rest_s=3,declination_deg=4.5", "fg-fixed-lag:rest_s=3,declination_deg=4.5"):
        est = live.make_estimator(spec, rate_hz=400)
        out = _push_all(est, imu)
        t = np.array([e.t for e in out])
        assert np.array_equal(t, imu.t), spec  # every sample once, in order
        q = np.array([e.quat_wxyz for e in out])
        err = np.degrees(rot.angle_between(q, sim400.truth.quat_wxyz))
        # a wrong frame, unit or sign is tens of degrees off
        assert np.median(err) < 2.5 and err.max() < 5.0, (spec, np.median(err), err.max())
        assert est.update_ms and np.median(est.update_ms) < 50.0


def test_the_running_magnetometer_delay_fed_in_pieces_is_the_whole_recordings(data):
    """MagDelayEstimate (live) over chunks of any size equals estimate_mag_delay on the whole
    (BROAD 06: fast rotations, the delay estimated from 40 s on)."""
    from fgfusion.io.broad import load
    from fgfusion.sequence_setup import gyro_rates
    seq = load(data("broad", "06_undisturbed_fast_rotation_A.mat"))[0]
    n = 20000  # 70 s
    t, gyr, mag = seq.imu.t[:n], gyro_rates(seq, "forward")[:n], seq.imu.mag[:n]
    dt = np.append(np.diff(t), np.median(np.diff(t)))
    ref = estimate_mag_delay(t, gyr, dt, mag)
    assert np.count_nonzero(ref) > 5000 and 0.005 < ref[-1] < 0.02  # the estimate moves (BROAD: 13-15 ms)
    est, out, done = MagDelayEstimate(), [], 0
    rng = np.random.default_rng(0)
    while done < n:
        upto = min(done + int(rng.integers(1, 400)), n)
        lo, hi = max(0, est.done - 40), min(n, upto + 8)  # 140 ms before, 28 ms after (286 Hz)
        out.append(est.update(t[lo:hi], gyr[lo:hi], dt[lo:hi], mag[lo:hi], None, upto, first=lo))
        done = upto
    np.testing.assert_allclose(np.concatenate(out), ref, atol=1e-12)


def test_live_graph_calibrates_an_iron_on_the_board_from_the_start_and_warns_until_then(caplog):
    """A raw board with a 30 µT hard iron (sim:thesis): live fg-isam2 warns, from what has arrived,
    while no online calibration can pay (the old code warned only at the end of an offline run, and
    never live), takes the warning back once the calibration with the Earth's field unknown is in
    use (graph/iron_online.OnlineIron), and gives the offline estimates — the records turned back from the
    graph's heading frame included."""
    import logging

    from fgfusion.bench import cut_sequence
    full = datasets.load("sim:thesis", mag_hard_iron_uT=(30.0, 0.0, 0.0))[0]
    rest = 15.0
    for t_cut, calibrated in ((42.0, False), (65.0, True)):
        imu = cut_sequence(full, t_cut).imu
        est = live.make_estimator(f"fg-isam2:rest_s={rest},declination_deg=4.5", rate_hz=50)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="fgfusion.device.live_graph"):
            pushed = []
            for k in range(len(imu)):
                pushed.extend(est.push(live.LiveSample(float(imu.t[k]), imu.gyr[k], imu.acc[k], imu.mag[k])))
            said_live = [r.getMessage() for r in caplog.records if "calibrate --mag" in r.getMessage()]
            got = pushed + est.finish()
        assert len(said_live) == 1 and "norm varies by" in said_live[0]  # before the end
        assert 36.0 < est.mag_warning_t < 43.0
        ref = _offline(imu, "isam2", rest, 4.5)
        live_iron = est.graph.result["iron"]
        assert live_iron["applied"] == ref.mag_calibration["applied"]
        if calibrated:
            assert est.mag_warning is None and any("pays from" in r.getMessage() for r in caplog.records)
            assert live_iron["from_start"] and live_iron["in_use_from_s"] == pytest.approx(
                ref.mag_calibration["in_use_from_s"], abs=1e-9)
        else:
            assert est.mag_warning == said_live[0] and "warning" in ref.mag_calibration
        q = np.array([e.quat_wxyz for e in got])
        d = np.degrees(rot.angle_between(q, ref.track.quat_wxyz))
        assert d.max() < ROUND_OFF_DEG, (t_cut, d.max(), imu.t[np.argmax(d)])
