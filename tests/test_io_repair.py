"""Counted repairs (fgfusion.io.repair) and the estimators' bridging of masked IMU samples."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import estimators
from fgfusion import rotations as rot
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
    with pytest.raises(ValueError, match=r"x.csv: lines 102-141: a run of 40 non-finite gyr samples \(0.41 s\) is longer "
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


def _mixed_rate_csv(path, n=2000, every=10):
    """A 100 Hz CSV whose magnetometer is logged at 10 Hz: empty mag cells between its samples."""
    t, gyr, acc, mag = _stream(n)
    mag = mag + np.column_stack([np.sin(t), np.cos(t), 0 * t])  # a field that changes, to check resampling
    lines = ["time,gx,gy,gz,ax,ay,az,mx,my,mz"]
    for i in range(n):
        m = ",".join(f"{v:.9g}" for v in mag[i]) if i % every == 0 else ",,"
        lines.append(",".join(f"{v:.9g}" for v in (t[i], *gyr[i], *acc[i])) + "," + m)
    path.write_text("\n".join(lines) + "\n")
    read = lambda x: np.array([[float(f"{v:.9g}") for v in r] for r in x])  # noqa: E731 — the file's values
    return t, read(gyr), read(acc), read(mag)


def test_slower_magnetometer_leaves_gyro_and_accelerometer_as_measured(tmp_path):
    """Issue 23 item 1: a 100 Hz CSV with a 10 Hz magnetometer had 1 800 of its 2 000 gyro and
    accelerometer rows replaced by interpolation ("1800 malformed rows")."""
    from fgfusion.io import csvfile

    p = tmp_path / "mixed.csv"
    t, gyr, acc, mag = _mixed_rate_csv(p)
    s = csvfile.load(p, gyr="rad/s", acc="m/s2", mag="uT")[0]
    assert len(s.imu) == 2000 and s.meta["malformed"] == 0  # an empty cell is a value not logged
    np.testing.assert_array_equal(s.imu.gyr, gyr)  # every gyro row as measured
    np.testing.assert_array_equal(s.imu.acc, acc)
    assert s.imu.mask is None  # no inertial sample was filled in
    measured = np.arange(2000) % 10 == 0
    np.testing.assert_array_equal(s.imu.mag_mask, measured)  # the magnetometer is measured at its own rows
    np.testing.assert_array_equal(s.imu.mag[measured], mag[measured])
    # between its samples: linear in time between them (said: resampled), held after the last
    i = np.flatnonzero(~measured & (np.arange(2000) < 1990))
    a, b = (i // 10) * 10, (i // 10) * 10 + 10
    w = ((t[i] - t[a]) / (t[b] - t[a]))[:, None]
    np.testing.assert_allclose(s.imu.mag[i], mag[a] + w * (mag[b] - mag[a]), rtol=1e-9)
    rep = s.meta["repairs"]["imu"]
    assert rep["masked"] == 0 and rep["not_measured"] == {"mag": 1800}
    assert rep["slower"]["mag"] == pytest.approx({"every_rows": 10, "rate_hz": 10.0})


def test_each_field_repaired_on_its_own():
    t, gyr, acc, mag = _stream()
    a = acc.copy()
    a[100:103] = np.nan
    m = mag.copy()
    m[200:205] = np.nan
    t2, f, mask, rep = repair_imu("x", t, {"gyr": gyr, "acc": a, "mag": m})
    np.testing.assert_array_equal(f["gyr"], gyr)  # neither gap touches the gyro
    np.testing.assert_array_equal(f["acc"][200:205], acc[200:205])  # the mag gap does not touch the acc
    assert np.flatnonzero(~mask).tolist() == [100, 101, 102]  # no acc update where acc was not measured
    assert rep.masked == 3 and rep.not_measured == {"acc": 3, "mag": 5}
    assert np.flatnonzero(~rep.field_masks["mag"]).tolist() == [200, 201, 202, 203, 204]
    # drop: only the rows whose inertial sample is missing go; a missing mag never drops a row
    t3, f3, mask3, rep3 = repair_imu("x", t, {"gyr": gyr, "acc": a, "mag": m}, on_invalid="drop")
    assert len(t3) == len(t) - 3 and rep3.dropped_invalid == 3 and rep3.not_measured == {"mag": 5}


def test_gyro_scale_residuals_are_exact_to_round_off_on_a_consistent_log():
    """The gyro-unit check's residuals (the gravity direction carried by the gyro against the measured
    one) as rotations.angle_between_vectors (atan2), exact to round-off: on a noise-free log whose gyro
    integrates to the accelerometer's tilt exactly, 'as read' leaves ~1e-14°. Failed before: the
    arccos of the unit vectors' dot product read 1.5e-6° there (blind below ~1e-6°)."""
    from fgfusion.io.repair import gyro_scale_from_motion

    rate, L, nw = 100.0, 50, 12
    n = 10 + nw * L + 70
    gyr = np.zeros((n, 3))
    rng = np.random.default_rng(1)
    for w in range(nw):  # a tilt in the middle of each 0.5 s window, still at its ends
        s = 10 + w * L
        ax = np.append(rng.normal(size=2), 0.0)
        gyr[s + 10:s + 40] = ax / np.linalg.norm(ax) * np.radians(rng.uniform(20, 40)) * (1 if w % 2 else -1)
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    for i in range(n - 1):  # (the check's own integration: exp steps, forward)
        q[i + 1] = rot.mul(q[i], rot.exp(gyr[i] / rate))
    acc = rot.rotate(rot.conj(q), np.array([0.0, 0.0, 9.81]))
    r = gyro_scale_from_motion(np.arange(n) / rate, gyr, acc)
    assert r["scale"] == "as read" and r["windows"] == nw
    assert r["residual_deg"]["as read"] < 1e-9, r["residual_deg"]
    assert r["residual_deg"]["deg/s read as rad/s"] > 1.0
