"""Counted repairs (fgfusion.io.repair) and the estimators' bridging of masked IMU samples."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import estimators
from fgfusion.io.repair import repair_imu
from fgfusion.types import ImuData, Sequence


def _stream(n=400, rate=100.0):
    t = 1000.0 + np.arange(n) / rate
    gyr = np.column_stack([np.sin(t), np.cos(2 * t), 0.1 * t - 100.0])
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + 0.01 * gyr
    mag = np.tile([20.0, 0.0, -40.0], (n, 1))
    return t, gyr, acc, mag


def test_short_nan_run_masked_and_interpolated():
    t, gyr, acc, mag = _stream()
    g = gyr.copy()
    g[100:104] = np.nan
    a = acc.copy()
    a[250, 1] = np.inf
    t2, f, mask, rep = repair_imu("x.csv", t, {"gyr": g, "acc": a, "mag": mag}, rows=np.arange(n := len(t)) + 2,
                                  row_word="line")
    assert t2.shape == (n,) and rep.masked == 5 and rep.rows["masked"] == [102, 103, 104, 105, 252]
    assert np.flatnonzero(~mask).tolist() == [100, 101, 102, 103, 250]
    # linear interpolation in time between the neighbours (independent: the straight line)
    w = (t[100:104] - t[99]) / (t[104] - t[99])
    np.testing.assert_allclose(f["gyr"][100:104], gyr[99] + w[:, None] * (gyr[104] - gyr[99]), rtol=1e-12)
    np.testing.assert_allclose(f["acc"][250], 0.5 * (acc[249] + acc[251]), rtol=1e-12)
    assert np.isfinite(f["gyr"]).all() and np.array_equal(f["gyr"][mask], gyr[mask])


def test_long_run_refused_unless_dropped_and_error_mode_names_field_and_row():
    """At 100 Hz a 20-sample run (0.21 s bridged) is masked; a 40-sample one (0.41 s) is refused."""
    t, gyr, acc, mag = _stream()
    g = gyr.copy()
    g[100:120] = np.nan
    assert repair_imu("x.csv", t, {"gyr": g, "acc": acc})[3].masked == 20
    g[100:140] = np.nan
    with pytest.raises(ValueError, match=r"x.csv: lines 102-141: a run of 40 non-finite samples \(0.41 s\) is longer "
                                         r"than max_mask_s=0.25; pass on_invalid=drop"):
        repair_imu("x.csv", t, {"gyr": g, "acc": acc}, rows=np.arange(len(t)) + 2, row_word="line")
    t2, f, mask, rep = repair_imu("x.csv", t, {"gyr": g, "acc": acc}, on_invalid="drop")
    assert rep.dropped_invalid == 40 and len(t2) == len(t) - 40 and mask.all()
    assert np.array_equal(t2, np.delete(t, np.arange(100, 140)))
    with pytest.raises(ValueError, match=r"x.csv: sample 100: gyr is not finite \(\[nan, nan, nan\]\)"):
        repair_imu("x.csv", t, {"gyr": g, "acc": acc}, on_invalid="error", row_word="sample")
    with pytest.raises(ValueError, match="on_invalid='fix'"):
        repair_imu("x.csv", t, {"gyr": g, "acc": acc}, on_invalid="fix")


def test_repeats_dropped_swaps_sorted_scrambled_refused_gaps_reported():
    t, gyr, acc, _ = _stream()
    td = t.copy()
    td[51] = td[50]
    t2, f, _, rep = repair_imu("b", td, {"gyr": gyr, "acc": acc})
    assert rep.dropped_repeated == 1 and rep.rows["dropped_repeated"] == [51] and len(t2) == len(t) - 1
    np.testing.assert_array_equal(f["gyr"][50], gyr[50])  # the first row of a repeated stamp is kept
    ts, gs = t.copy(), gyr.copy()
    ts[[200, 201]], gs[[200, 201]] = ts[[201, 200]], gs[[201, 200]]
    t3, f3, _, rep3 = repair_imu("b", ts, {"gyr": gs, "acc": acc})
    assert rep3.reordered == 2 and np.array_equal(t3, t) and np.array_equal(f3["gyr"], gyr)
    with pytest.raises(ValueError, match=r"b: row 1: time goes backwards .* the file looks scrambled"):
        repair_imu("b", t[::-1].copy(), {"gyr": gyr, "acc": acc})
    with pytest.raises(ValueError, match="b: row 201: time goes backwards"):
        repair_imu("b", ts, {"gyr": gs, "acc": acc}, on_invalid="error")
    tg = t.copy()
    tg[300:] += 5.0
    _, _, _, rep4 = repair_imu("b", tg, {"gyr": gyr, "acc": acc})
    assert rep4.gaps == 1 and rep4.rows["gaps"][0][0] == 300 and abs(rep4.rows["gaps"][0][1] - 5.01) < 1e-9


def test_imudata_mask_validated_and_sliced():
    t, gyr, acc, _ = _stream(10)
    m = np.ones(10, bool)
    m[3] = False
    imu = ImuData(t, gyr, acc, mask=m)
    assert imu.slice(2, 5).mask.tolist() == [True, False, True]
    assert ImuData(t, gyr, acc, mask=np.ones(10, bool)).mask is None  # all measured = no mask
    with pytest.raises(ValueError, match=r"imu.mask: expected a bool array of shape \(10,\)"):
        ImuData(t, gyr, acc, mask=np.ones(9, bool))


def _broad_slice(data, n_seconds=40):
    from fgfusion.io import broad

    seq = broad.load_trial(data("broad", "06_undisturbed_fast_rotation_A.mat"))
    n = int(n_seconds * seq.meta["sampling_rate_hz"])
    return seq, n


def test_estimators_bridge_masked_samples(data, tmp_path):
    """A BROAD trial with 2 % of its samples NaN in 4-sample runs: loaded (masked, counted), and
    the estimators bridge them: VQF gets no acc/mag there (zeros, which it skips), its estimate stays
    within 0.5 deg of the clean recording's, and the thesis EKF is told (interpolated values)."""
    import h5py

    from fgfusion.io import broad

    seq, n = _broad_slice(data)
    gyr, acc, mag = seq.imu.gyr[:n].copy(), seq.imu.acc[:n].copy(), seq.imu.mag[:n].copy()
    bad = np.zeros(n, bool)
    for s in range(9000, n - 10, 200):
        bad[s:s + 4] = True
    acc[bad] = np.nan
    mag[bad] = np.nan
    gyr[bad] = np.nan
    p = tmp_path / "06_nan.hdf5"
    with h5py.File(p, "w") as fh:
        fh["imu_gyr"], fh["imu_acc"], fh["imu_mag"] = gyr, acc, mag
        fh["opt_quat"] = seq.truth.quat_wxyz[:n]
        fh["movement"] = seq.meta["score_mask"][:n]
        fh.attrs["sampling_rate"] = seq.meta["sampling_rate_hz"]
    with pytest.raises(ValueError, match=r"06_nan.hdf5: sample 9000: imu_gyr is not finite"):
        broad.load_trial(p, on_invalid="error")
    masked = broad.load_trial(p)
    assert masked.meta["repairs"]["imu"]["masked"] == int(bad.sum())
    assert np.array_equal(~masked.imu.mask, bad)
    seen = masked.imu.acc[bad]
    bridged = estimators.bridge_masked("vqf", masked)
    assert (bridged.imu.acc[bad] == 0).all() and (bridged.imu.mag[bad] == 0).all()
    assert np.array_equal(bridged.imu.acc[~bad], seq.imu.acc[:n][~bad])
    assert np.array_equal(masked.imu.acc[bad], seen)  # the loader's sequence is left as it was
    assert estimators.bridge_masked("ahrs-ekf", masked) is masked
    clean = Sequence(seq.imu.slice(0, n), "clean", "ENU", meta={})
    a = estimators.run("vqf", clean)
    b = estimators.run("vqf", masked)
    from fgfusion import rotations as rot

    assert float(np.degrees(rot.angle_between(a.quat_wxyz, b.quat_wxyz)).max()) < 0.5
    assert np.array_equal(b.extras["imu_masked"], bad)
