"""Every online method is causal, its preparation included (issue 30 item 1): the recording cut
right after a disturbance starts gives, before the cut (less the look-ahead the method declares on
its track), the estimates of the uncut recording. On BROAD 33 (a magnet attached to the board at
rest, ~40.5 s: inside the protocol's 45.6 s rest; a two-regime magnetometer calibration applied, as
``--mag-calib`` does, the cut 0.2 s after its regime switch) and on the all-real case (EuRoC
V1_01's IMU and a real VI-SLAM, both cut)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_all_real

from fgfusion import estimators
from fgfusion import rotations as rot
from fgfusion.bench import cut_sequence as cut
from fgfusion.bench import future_cut_change
from fgfusion.magnetometer import model as magcal
from fgfusion.magnetometer.regimes import regimes

BROAD33 = ("broad", "33_disturbed_attached_magnet_2cm.hdf5")
VISLAM = "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt"
ONLINE = ["vqf", "madgwick", "mahony", "ahrs-ekf", "fg-isam2", "fg-fixed-lag",
          "madgwick-ahrs", "mahony-ahrs", "fusion", "ahrs-ekf-robust"]  # every method declared causal


@pytest.fixture(scope="module")
def broad33(data):
    """BROAD 33's first 50 s (the rest, the magnet attached, 4 s of motion), a two-regime
    calibration (made beforehand, as a calibration file is) and the time its regime
    switches on the whole (the cut goes 0.2 s after it: within the decision's old look-ahead)."""
    from fgfusion.io.broad import load
    whole = load(data(*BROAD33))[0]
    seq = cut(whole, 50.0)
    # the magnet's hard iron from the two rests (before and after it came: the body does not turn,
    # so the difference is the body-fixed field it adds), the field without it as the reference
    t = seq.imu.t - seq.imu.t[0]
    mag = seq.imu.mag
    before, after = mag[(t > 30.0) & (t < 39.5)], mag[(t > 42.5) & (t < 44.0)]
    clean = float(np.median(np.linalg.norm(before, axis=1)))
    cal = magcal.MagCalibration(np.median(after, 0) - np.median(before, 0), np.eye(3), method="attitude",
                                field_uT=clean, raw_norm_uT=clean, source="BROAD 33's rests")
    assert np.linalg.norm(cal.hard_iron_uT) > 10.0  # µT: the magnet
    on = np.flatnonzero(np.linalg.norm(magcal.apply_to_sequence(seq, cal, only_if_pays=False, decision="smoothed")
                                       .imu.mag - seq.imu.mag, axis=1) > 0)
    t_switch = float(t[on[0]])
    assert 40.0 < t_switch < 43.0  # the magnet comes from ~40.5 s (the field settles at ~42 s)
    return seq, cal, t_switch


@pytest.mark.parametrize("method", ONLINE)
def test_online_estimates_before_a_cut_after_a_magnet_attaches_do_not_change(broad33, method):
    seq, cal, t_switch = broad33
    t_cut = t_switch + 0.2
    d, full = future_cut_change(method, seq, t_cut, lambda s: magcal.apply_to_sequence(s, cal, only_if_pays=False))
    assert d < 1e-4, (method, d)  # round-off only: the leaks were 0.01-2.4°
    assert full.causal is (full.lookahead_s == 0.0)
    if method in ("ahrs-ekf", "ahrs-ekf-robust", "fg-isam2", "fg-fixed-lag"):  # they characterise the rest
        assert full.preparation_s is not None and full.preparation_s < t_cut  # decided before the cut


def test_the_forward_regime_decision_is_that_of_every_prefix_and_lags_the_smoothed_one(broad33):
    """The two-regime decision fed to online methods is the Viterbi's filtering pass: a prefix
    gives the same decisions; the backtracked (offline) one changed 0.2 s after its switch."""
    seq, cal, t_switch = broad33
    mag, rate = seq.imu.mag, seq.imu.rate_hz
    mc = np.linalg.solve(cal.soft_iron, (mag - cal.hard_iron_uT).T).T
    t = seq.imu.t - seq.imu.t[0]
    args = (cal.field_uT, cal.raw_norm_uT, rate)
    fwd, smo = regimes(mag, mc, *args, decision="forward"), regimes(mag, mc, *args, decision="smoothed")
    n = int(np.searchsorted(t, t_switch + 0.2, side="right"))
    assert (regimes(mag[:n], mc[:n], *args, decision="smoothed") != smo[:n]).sum() > 10  # the leak
    for m in (n, n + 7, n + 300):
        assert np.array_equal(regimes(mag[:m], mc[:m], *args, decision="forward"), fwd[:m])
    t_fwd = t[np.flatnonzero(fwd)[0]]
    assert t_switch <= t_fwd <= t_switch + 1.5  # seen late (here 1.1 s: the mismatch is not full as the magnet comes)
    assert fwd[-1] and smo[-1] and 0.9 < np.mean(fwd == smo)
    with pytest.raises(ValueError, match="decision"):
        regimes(mag, mc, *args, decision="backward")


@pytest.fixture(scope="module")
def euroc(data_root, data):
    return load_all_real(data_root, data, VISLAM)


@pytest.mark.parametrize("method", ONLINE)
def test_online_estimates_before_a_cut_of_imu_and_slam_do_not_change(euroc, method):
    d, full = future_cut_change(method, euroc, 110.0)  # the SLAM joined the online graph before it
    if method.startswith("fg-"):
        assert full.alignment.world_to_nav == "graph variable"
    assert d < 1e-4, (method, d)


def test_offline_methods_say_they_read_the_whole_recording(broad33):
    seq = broad33[0]
    short = cut(seq, 40.0)
    for method in ("fg-batch", "vqf-offline"):
        tr = estimators.run(method, short)
        assert tr.causal is False and tr.lookahead_s == np.inf, method


FAST = ("broad", "07_undisturbed_fast_rotation_B.hdf5")
CUT_AT_KEYFRAME = [("fg-isam2", {}), ("fg-isam2", {"mag_delay_s": "estimate"}), ("fg-fixed-lag", {}),
                   ("fg-fixed-lag", {"mag_delay_s": "estimate"})] + [(m, {}) for m in ONLINE if not m.startswith("fg-")]


@pytest.fixture(scope="module")
def fast_rotation(data):
    """BROAD 07's first 35 s (its fast rotation, ~1000 °/s, from 27 s; a backward gyro: sample
    i + 1 drives the integrator's step from t_i) and the samples of six consecutive fg-isam2
    keyframes at ~30 s (two of them solved, the others predicted; three a sample before their grid
    time, the others on or after it)."""
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params
    from fgfusion.io.broad import load
    seq = cut(load(data(*FAST))[0], 35.0)
    p, look, _ = mode_params(seq, SmootherParams.from_options(profile="real"), "isam2")
    prob = Problem(seq, p, lookahead_s=look)
    ks = np.flatnonzero(prob.kf_t - seq.imu.t[0] > 29.95)[:6]
    assert np.all(np.linalg.norm(seq.imu.gyr[prob.kf_idx[ks]], axis=1) > 4.0)  # rad/s: in fast motion
    return seq, prob.kf_t[ks]


@pytest.mark.parametrize(("method", "options"), CUT_AT_KEYFRAME)
def test_the_estimate_at_a_keyframe_reads_no_sample_after_it(fast_rotation, method, options):
    """Cut right after keyframe k's sample (fixed-lag: the sample at t_k + its declared look-ahead),
    the estimates up to it (less the look-ahead) are the uncut recording's, to round-off. Before:
    fg-isam2 0.95° and 0.20° at two keyframes a sample before their grid time (whether the sample
    was a keyframe depended on the next), 5e-5° at a solved keyframe (its |ω| read the next sample:
    the backward gyro shifted for the integrator); with the magnetometer delay estimated its
    negative delays read the gyro 20 ms ahead (BROAD 02 at 60 s: 4e-13°; here hidden by the rest)."""
    seq, kf_t = fast_rotation
    t, t0 = seq.imu.t, seq.imu.t[0]
    full = estimators.run(method, seq, **options)
    assert full.causal is (method != "fg-fixed-lag")
    worst = 0.0
    for tk in kf_t:
        i = int(np.searchsorted(t, tk + full.lookahead_s - 1e-9, side="left"))  # the sample at t_k (+ look-ahead)
        t_cut = 0.5 * (t[i] + t[i + 1]) - t0  # right after sample i
        part = estimators.run(method, cut(seq, t_cut), **options)
        assert len(part.t) == i + 1
        sel = part.t - t0 <= t_cut - full.lookahead_s
        assert part.t[sel][-1] >= tk  # keyframe k's own estimate compared
        d = np.degrees(rot.angle_between(full.quat_wxyz[:i + 1][sel], part.quat_wxyz[sel]))
        worst = max(worst, float(d.max()))
    assert worst < 1e-9, (method, options, worst)
