"""Gyro units (issue 23 item 7): taken from the header when it says (``gx_dps``, ``gyr_x[deg/s]``,
``gyro_x_rad_s``), else decided from the motion — the gyro integrated under each unit against the
accelerometer's tilt change — so a slow deg/s log is not read as rad/s, a fast rad/s log not as
deg/s, and ``check_units`` warns about a unit the motion contradicts. The logs are simulated with
scipy's Rotation (the body rate from consecutive orientations, the specific force from gravity)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion.io import csvfile
from fgfusion.io.repair import check_units


def _log(amp_deg, freq_hz, n=3000, rate=100.0, bias_dps=(0.0, 0.0, 0.0), seed=0):
    """(t, body rate rad/s, specific force m/s^2) of a board rocking in roll and pitch and turning in yaw."""
    rng = np.random.default_rng(seed)
    t = np.arange(n + 1) / rate
    w = 2 * np.pi * freq_hz
    euler = np.column_stack([amp_deg * np.sin(w * t), 0.7 * amp_deg * np.sin(0.8 * w * t + 1.0),
                             1.5 * amp_deg * np.sin(0.5 * w * t)])
    R = Rotation.from_euler("xyz", euler, degrees=True)  # body -> ENU
    gyr = (R[:-1].inv() * R[1:]).as_rotvec() * rate  # the body rate over each step
    acc = R[:-1].inv().apply([0.0, 0.0, 9.81]) + rng.normal(0, 0.05, (n, 3))
    gyr = gyr + np.radians(bias_dps) + rng.normal(0, np.radians(0.1), (n, 3))
    return t[:-1], gyr, acc


def _write(path, header, t, g, a):
    np.savetxt(path, np.column_stack([t, g, a]), delimiter=",", header=",".join(header), comments="")


H = ["time", "gx", "gy", "gz", "ax", "ay", "az"]


def test_slow_deg_s_log_is_read_as_deg_s(tmp_path):
    t, gyr, acc = _log(8.0, 0.3, bias_dps=(4.0, -5.0, 3.0))  # the thesis board's ~5 deg/s offset
    raw = np.degrees(gyr)
    assert np.percentile(np.linalg.norm(raw, axis=1), 99) < 35.0  # the old rule's threshold: read as rad/s
    p = tmp_path / "slow.csv"
    _write(p, H, t, raw, acc)
    s = csvfile.load(p)[0]
    assert s.meta["units"]["gyr"] == "deg/s (data)"
    np.testing.assert_allclose(s.imu.gyr, np.radians(raw), rtol=1e-9)
    assert not any("gyro" in w for w in s.meta["unit_warnings"])
    # stated wrong: the motion says so
    w = csvfile.load(p, gyr="rad/s")[0].meta["unit_warnings"]
    assert any("deg/s read as rad/s" in x for x in w), w


def test_fast_rad_s_log_is_read_as_rad_s(tmp_path):
    t, gyr, acc = _log(60.0, 1.2)
    p = tmp_path / "fast.csv"
    _write(p, H, t, gyr, acc)
    s = csvfile.load(p)[0]
    assert s.meta["units"]["gyr"] == "rad/s (data)"
    np.testing.assert_allclose(s.imu.gyr, gyr, rtol=1e-9)
    w = csvfile.load(p, gyr="deg/s")[0].meta["unit_warnings"]
    assert any("rad/s read as deg/s" in x for x in w), w


@pytest.mark.parametrize("names, unit", [
    (["t", "gx_dps", "gy_dps", "gz_dps"], "deg/s"),
    (["t", "gyr_x[deg/s]", "gyr_y[deg/s]", "gyr_z[deg/s]"], "deg/s"),
    (["t", "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s"], "rad/s"),
    (["t", "gyro_x_deg_s", "gyro_y_deg_s", "gyro_z_deg_s"], "deg/s"),
])
def test_header_unit_is_used(tmp_path, names, unit):
    t, gyr, acc = _log(8.0, 0.3)
    raw = np.degrees(gyr) if unit == "deg/s" else gyr
    p = tmp_path / "h.csv"
    _write(p, [*names, "acc_x_mps2", "acc_y_mps2", "acc_z_mps2"], t, raw, acc)
    s = csvfile.load(p)[0]
    assert s.meta["units"]["gyr"] == f"{unit} (header)" and s.meta["units"]["acc"] == "m/s2 (header)"
    np.testing.assert_allclose(s.imu.gyr, gyr, rtol=1e-9)


def test_check_units_at_rest_says_nothing_it_cannot_know():
    t, gyr, acc = _log(0.0, 0.3)  # no motion: the unit is not decidable from the data
    assert check_units("rest.csv", gyr, acc, t=t) == []
