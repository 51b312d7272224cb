"""RepoIMU loader: glitch rows masked and reported (not fixed), repeated stamps reported, irregular
steps kept, frames checked against the data, errors name the line."""


import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion.datapath import data_path
from fgfusion.io import repoimu

DATA = data_path()
PEND = DATA / "repoimu" / "ring_supplementary_pendulum"
SEG3 = PEND / "Pendulum_Test02a_Trial1_Segment_3.csv"
TSTICK = DATA / "repoimu" / "ahrs_tstick" / "repoIMU.csv"

pytestmark = pytest.mark.needs_data(SEG3)


def _raw(path):
    """Independent reading: line number -> (time, quaternion or None if a cell does not parse)."""
    out = {}
    for k, line in enumerate(path.read_text().splitlines(), start=1):
        if k <= 2 or not line.strip():
            continue
        c = line.split(";")
        try:
            q = np.array([float(x) for x in c[1:5]])
        except ValueError:
            q = None
        out[k] = (float(c[0]), q)
    return out


def test_glitch_rows_masked_and_reported():
    s = datasets.load(f"repoimu:{SEG3}")[0]
    raw = _raw(SEG3)
    masked = set(s.meta["masked_rows"])
    bad = {k for k, (_, q) in raw.items() if q is None or not np.isfinite(q).all()
           or abs(np.linalg.norm(q) - 1) > 1e-3}
    bad -= set(s.meta["dropped_rows"])
    assert masked == bad and len(masked) >= 20
    assert 3017 in masked and 3017 in s.meta["unparsable_rows"]  # the "-8,00E-05" cell
    assert int((~s.truth.valid).sum()) == len(masked)
    # not fixed: a masked sample holds the previous valid quaternion, the valid ones are the file's
    lines = [k for k in raw if k not in set(s.meta["dropped_rows"])]
    pos = {k: i for i, k in enumerate(lines)}
    i = pos[3579]
    assert not s.truth.valid[i]
    j = max(p for p in range(i) if s.truth.valid[p])
    np.testing.assert_array_equal(s.truth.quat_wxyz[i], s.truth.quat_wxyz[j])
    ok = pos[3000]
    np.testing.assert_allclose(s.truth.quat_wxyz[ok], raw[3000][1] / np.linalg.norm(raw[3000][1]))


def test_repeated_stamps_dropped_and_irregular_steps_kept():
    s = repoimu.load(SEG3)[0]
    raw = _raw(SEG3)
    for k in s.meta["dropped_rows"]:
        assert raw[k][0] == raw[k - 1][0]
    assert len(s.meta["dropped_rows"]) == 3
    kept = [raw[k][0] for k in raw if k not in set(s.meta["dropped_rows"])]
    np.testing.assert_array_equal(s.imu.t, kept)
    d = np.diff(s.imu.t)
    assert d.max() > 0.1 and s.meta["time_steps_s"]["irregular"] > 400
    # the pendulum's truth is not in an ENU/NED frame: named honestly
    assert s.nav_frame == "repoimu_vicon" and not s.meta["truth_body_is_imu"]


def test_tstick_frames_pinned_by_an_estimator():
    s = repoimu.load(TSTICK)[0]
    assert s.nav_frame == "ENU" and s.meta["truth_body_is_imu"] and s.imu.mag_unit == "normalised"
    assert s.truth.valid.all() and not s.meta["masked_rows"]
    # z-up world and body = IMU: a 6D VQF agrees with the truth in inclination
    tr = estimators.run("vqf", s, use_mag=False) if "vqf" in estimators.METHODS else None
    if tr is not None:
        assert metrics.score(tr, s.truth).inclination_rmse_deg < 3.0


def test_errors_name_the_line(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        repoimu.load(tmp_path / "nope.csv")
    f = tmp_path / "x.csv"
    f.write_text("a;b;c\n1;2;3\n")
    with pytest.raises(ValueError, match="two header lines"):
        repoimu.load(f)
    lines = TSTICK.read_text().splitlines()[:20]
    g = tmp_path / "trunc.csv"
    g.write_text("\n".join(lines) + "\n" + lines[-1][:25] + "\n")
    with pytest.raises(ValueError, match=r"trunc.csv:21: expected 14"):
        repoimu.load(g)
    h = tmp_path / "nanimu.csv"
    bad = lines[5].split(";")
    bad[6] = "x"
    h.write_text("\n".join(lines[:5] + [";".join(bad)] + lines[6:]) + "\n")
    with pytest.raises(ValueError, match=r"nanimu.csv: line 6: acc is not finite"):
        repoimu.load(h, on_invalid="error")
    # by default the one bad sample is bridged (masked, gyro interpolated) and counted
    s = repoimu.load(h)[0]
    assert s.meta["repairs"]["imu"]["masked"] == 1 and s.meta["repairs"]["imu"]["rows"]["masked"] == [6]
    assert s.imu.mask is not None and (~s.imu.mask).sum() == 1
