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
