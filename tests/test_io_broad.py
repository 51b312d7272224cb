"""BROAD loader: both formats, truth validity, movement mask, groups, rest, frames, errors."""

import shutil

import numpy as np
import pytest

from fgfusion import datasets
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io import broad

BROAD = data_path("broad")
MAT = BROAD / "01_undisturbed_slow_rotation_A.mat"
H5 = BROAD / "02_undisturbed_slow_rotation_B.hdf5"

pytestmark = pytest.mark.needs_data(MAT, H5)


def _raw_h5(path):
    import h5py

    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in f}, dict(f.attrs)


def test_hdf5_fields_and_truth_validity():
    s = broad.load_trial(H5)
    raw, attrs = _raw_h5(H5)
    n = raw["imu_gyr"].shape[0]
    assert len(s.imu) == n and s.imu.rate_hz == pytest.approx(attrs["sampling_rate"])
    np.testing.assert_array_equal(s.imu.gyr, raw["imu_gyr"])
    np.testing.assert_array_equal(s.imu.mag, raw["imu_mag"])
    nan = np.isnan(raw["opt_quat"]).any(axis=1)
    assert nan.any()  # this trial has tracking gaps, some at the start
    np.testing.assert_array_equal(s.truth.valid, ~nan)
    np.testing.assert_allclose(s.truth.quat_wxyz[~nan], raw["opt_quat"][~nan], atol=1e-12)
    # placeholders: the previous valid sample (the first valid one for a leading gap)
    i = int(np.flatnonzero(nan & (np.arange(n) > np.argmax(~nan)))[0])
    j = int(np.flatnonzero(~nan[:i])[-1])
    np.testing.assert_array_equal(s.truth.quat_wxyz[i], s.truth.quat_wxyz[j])
    np.testing.assert_array_equal(s.meta["score_mask"], raw["movement"].astype(bool))
    assert s.meta["truth_invalid"] == int(nan.sum())


def test_mat_and_hdf5_load_alike(tmp_path):
    import h5py
    import scipy.io as sio

    m = sio.loadmat(MAT)
    k = 3000
    f = tmp_path / "01_undisturbed_slow_rotation_A.hdf5"
    with h5py.File(f, "w") as h:
        for key in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "opt_pos"):
            h[key] = m[key][:k]
        h["movement"] = m["movement"][:k, 0].astype(bool)
        h.attrs["sampling_rate"] = float(m["sampling_rate"].item())
    g = tmp_path / "01_undisturbed_slow_rotation_A.mat"
    sio.savemat(g, {key: m[key][:k] for key in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "opt_pos",
                                                 "movement", "sampling_rate")})
    shutil.copy(BROAD / "trials.json", tmp_path / "trials.json")
    a, b = broad.load_trial(f), broad.load_trial(g)
    assert (a.meta["format"], b.meta["format"]) == ("hdf5", "mat")
    for x, y in ((a.imu.acc, b.imu.acc), (a.truth.quat_wxyz, b.truth.quat_wxyz), (a.imu.t, b.imu.t),
                 (a.meta["score_mask"], b.meta["score_mask"]), (a.truth.valid, b.truth.valid)):
        np.testing.assert_array_equal(x, y)
    assert a.meta["groups"] == b.meta["groups"] == ["all_trials", "undisturbed", "rotation", "slow", "no_breaks"]
    # a folder holding both formats of one trial loads it once (HDF5 preferred)
    seqs = broad.load(tmp_path)
    assert [s.meta["format"] for s in seqs] == ["hdf5"]


def test_folder_groups_rest_and_frames():
    seqs = datasets.load(f"broad:{BROAD}:trials=01+24+32")
    assert [s.name[:2] for s in seqs] == ["01", "24", "32"]
    assert "tapping" in seqs[1].meta["groups"] and "disturbed" in seqs[1].meta["groups"]
    assert "attached_magnet" in seqs[2].meta["groups"]
    for s in seqs:
        assert s.nav_frame == "ENU" == s.truth.frame and s.imu.frame == broad.BODY_FRAME
        rest = s.meta["rest_mask"]
        assert 20.0 < s.meta["rest_s"] < 50.0 and rest.sum() > 20 * 285
        # rest: the IMU is still (gyro ≈ bias) and not in the scored movement phase
        assert np.linalg.norm(s.imu.gyr[rest], axis=1).max() < 0.05
        assert not (rest & s.meta["score_mask"]).any()
        use = rest & s.truth.valid
        # frames: truth (body -> ENU) turns the specific force to +z (up) and the magnetic field
        # to north (+y) and down, with Berlin's ≈ 68° inclination
        a = rot.rotate(s.truth.quat_wxyz[use], s.imu.acc[use]).mean(axis=0)
        np.testing.assert_allclose(a / np.linalg.norm(a), [0, 0, 1], atol=0.01)
        m = rot.rotate(s.truth.quat_wxyz[use], s.imu.mag[use]).mean(axis=0)
        assert abs(np.degrees(np.arctan2(m[0], m[1]))) < 5.0
        assert 60 < np.degrees(np.arctan2(-m[2], np.hypot(m[0], m[1]))) < 75
        assert 40 < np.linalg.norm(m) < 50  # µT


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere"):
        broad.load(tmp_path / "nothere")
    with pytest.raises(ValueError, match="no .hdf5 or .mat"):
        broad.load(tmp_path)
    bad = tmp_path / "01_x.hdf5"
    bad.write_bytes(H5.read_bytes()[:200_000])  # truncated
    with pytest.raises(ValueError, match="01_x.hdf5"):
        broad.load_trial(bad)
    import h5py

    f = tmp_path / "02_y.hdf5"
    with h5py.File(f, "w") as h:
        h["imu_gyr"] = np.zeros((10, 3))
    with pytest.raises(ValueError, match=r"02_y.hdf5: missing field\(s\) imu_acc"):
        broad.load_trial(f)
    g = tmp_path / "03_z.hdf5"
    raw, attrs = _raw_h5(H5)
    with h5py.File(g, "w") as h:
        for k, v in raw.items():
            h[k] = v[:100] if k != "imu_acc" else v[:99]
        h.attrs["sampling_rate"] = attrs["sampling_rate"]
    with pytest.raises(ValueError, match="03_z.hdf5: imu_acc has 99 rows"):
        broad.load_trial(g)
