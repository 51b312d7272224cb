"""fgfusion.calibration (characterisation, JSON, `fgfusion calibrate`) and the ahrs-ekf adapter
(units, NED/ENU boundary, no magnetometer, calibration files, errors)."""

import json

import numpy as np
import pytest

from fgfusion import calibration, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.cli import main
from fgfusion.methods import baseline
from fgfusion.sim.thesis import simulate_thesis
from fgfusion.types import ImuData, OrientationTrack, Sequence


@pytest.fixture(scope="module")
def seq():
    return simulate_thesis(1)


@pytest.fixture(scope="module")
def rest_seq():
    return simulate_thesis(2, duration_s=20.0)


def test_characterise_sequence_recovers_hidden_values(rest_seq):
    cal = calibration.characterise_sequence(rest_seq)
    sim = rest_seq.meta["sim"]
    n = len(rest_seq.imu)
    sig = np.array(cal["gyro_sigma_rad_s"])
    # gyro biases = the rest's means (T2.4); the true bias walks a little, so compare with its mean
    assert np.all(np.abs(np.array(cal["gyro_bias_rad_s"]) - sim["gyro_bias_series_rad_s"].mean(0))
                  < 4 * sig / np.sqrt(n))
    # the rest is level, so the level offset is the simulated accelerometer offset (T2.5)
    acc_sig = np.array(cal["acc_sigma_m_s2"])
    assert np.all(np.abs(np.array(cal["acc_offset_m_s2"]) - sim["acc_offset_m_s2"]) < 4 * acc_sig / np.sqrt(n))
    assert cal["rest_s"] == pytest.approx(20.0, abs=0.03)
    assert len(cal["Q_diag"]) == 7 and len(cal["R_diag"]) == 3


def test_detect_rest_on_the_thesis_experiment(seq):
    rest = calibration.detect_rest(seq.imu)
    assert 18.0 < rest < 22.5, rest


def test_save_load_roundtrip_and_errors(tmp_path, rest_seq):
    cal = calibration.characterise_sequence(rest_seq)
    f = tmp_path / "cal.json"
    calibration.save(cal, f)
    back = calibration.load(f)
    assert back["Q_diag"] == cal["Q_diag"]
    with pytest.raises(FileNotFoundError, match="no such file"):
        calibration.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        calibration.load(tmp_path / "bad.json")
    d = dict(cal)
    del d["R_diag"]
    (tmp_path / "m.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="missing field.*R_diag"):
        calibration.load(tmp_path / "m.json")
    d = dict(cal, Q_diag=[1.0, 2.0])
    (tmp_path / "s.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="Q_diag must have 7 numbers"):
        calibration.load(tmp_path / "s.json")


def test_cli_calibrate_dataset_and_csv(tmp_path, capsys, rest_seq):
    out = tmp_path / "cal.json"
    assert main(["calibrate", "sim:rest:duration_s=20,seed=2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Q = diag(" in text and "R = diag(" in text
    cal = calibration.load(out)
    # the printed Q is the file's
    assert f"{cal['Q_diag'][0]:.4g}" in text
    # CSV of the same rest gives the same characterisation
    imu = rest_seq.imu
    csv = tmp_path / "rest.csv"
    np.savetxt(csv, np.column_stack([imu.t, imu.gyr, imu.acc, imu.mag]), delimiter=",",
               header="t,gx,gy,gz,ax,ay,az,mx,my,mz", comments="")
    out2 = tmp_path / "cal2.json"
    assert main(["calibrate", str(csv), "--rest-seconds", "20", "--out", str(out2)]) == 0
    np.testing.assert_allclose(calibration.load(out2)["Q_diag"], cal["Q_diag"], rtol=1e-9)
    # a bad file: one-line error, exit code 2
    bad = tmp_path / "bad.csv"
    bad.write_text("t,gx,gy\n0,1,2\n")
    capsys.readouterr()
    assert main(["calibrate", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fgfusion: error:") and "columns" in err and "\n" not in err


def test_adapter_output_units_and_extras(seq, tmp_path):
    tr = estimators.run("ahrs-ekf", seq, acc_offset="level")
    n = len(seq.imu)
    assert tr.frame == "NED" and tr.cov.shape == (n, 3, 3)
    for key, shape in (("quat_cov_trace", (n,)), ("gyro_bias", (n, 3)), ("innovation", (n, 3)), ("nis", (n,))):
        assert tr.extras[key].shape == shape
    # gyro_bias in rad/s: near the simulated bias after the rest
    k = int(np.searchsorted(seq.imu.t, 20.0))
    err = tr.extras["gyro_bias"][k] - seq.meta["sim"]["gyro_bias_series_rad_s"][k]
    assert np.all(np.abs(err) < 3 * tr.extras["gyro_bias_sigma"][k])
    assert np.abs(err).max() < np.radians(1.5)
    # and the thesis's metric: the exact 4x4 trace, a quarter of the 3x3 one here (tangent P)
    np.testing.assert_allclose(tr.extras["quat_cov_trace"], np.trace(tr.cov, axis1=1, axis2=2) / 4, rtol=1e-6)
    sc = metrics.score(tr, seq.truth)
    assert sc.total_rmse_deg < 3.0
    # a calibration file from a separate rest recording works too
    f = tmp_path / "c.json"
    calibration.save(calibration.characterise_sequence(simulate_thesis(9, duration_s=20.0)), f)
    tr2 = estimators.run("ahrs-ekf", seq, calibration=str(f))
    assert metrics.score(tr2, seq.truth).total_rmse_deg < 3.0


def test_adapter_enu_boundary(seq):
    # the same recording with an ENU navigation frame: body unchanged, the result is the NED
    # one turned by q_NED_ENU⁻¹ and scores the same
    truth_enu = OrientationTrack(seq.truth.t, rot.enu_from_ned(seq.truth.quat_wxyz), frame="ENU")
    enu = Sequence(imu=seq.imu, name="enu", nav_frame="ENU", truth=truth_enu, meta=dict(seq.meta))
    a = estimators.run("ahrs-ekf", seq)
    b = estimators.run("ahrs-ekf", enu)
    assert b.frame == "ENU"
    dot = np.abs(np.sum(rot.ned_from_enu(b.quat_wxyz) * a.quat_wxyz, axis=1))
    assert np.abs(dot - 1).max() < 1e-12
    np.testing.assert_allclose(b.cov, a.cov)
    assert metrics.score(b, truth_enu).total_rmse_deg == pytest.approx(metrics.score(a, seq.truth).total_rmse_deg)


def test_adapter_without_magnetometer(seq):
    imu = ImuData(seq.imu.t, seq.imu.gyr, seq.imu.acc, None, frame="FRD")
    nomag = Sequence(imu=imu, name="nomag", nav_frame="NED", truth=seq.truth, meta=dict(seq.meta))
    tr = estimators.run("ahrs-ekf", nomag, acc_offset="level", bias_walk="characterised")
    assert np.all(np.isnan(tr.extras["innovation"][:, 2]))
    q_est, _, _ = metrics.resample(tr, seq.truth.t)
    incl = np.degrees(metrics.inclination_error(q_est, seq.truth.quat_wxyz))
    assert metrics.rmse(incl) < 2.5
    # heading starts at 0 and is never measured: the yaw variance grows and dwarfs roll's
    assert tr.cov[-1, 2, 2] > 3 * tr.cov[0, 2, 2]
    assert tr.cov[-1, 2, 2] > 100 * tr.cov[-1, 0, 0]


def test_adapter_errors(seq):
    with pytest.raises(ValueError, match="noise must be"):
        estimators.run("ahrs-ekf", seq, noise="loud")
    with pytest.raises(ValueError, match="unknown parameter"):
        estimators.run("ahrs-ekf", seq, colour="red")
    with pytest.raises(FileNotFoundError, match="calibration"):
        estimators.run("ahrs-ekf", seq, calibration="/nonexistent/cal.json")
    odd = Sequence(imu=seq.imu, name="odd", nav_frame="NWU")
    with pytest.raises(ValueError, match="navigation frame 'NWU'"):
        estimators.run("ahrs-ekf", odd)


def test_adapter_gates(seq):
    tr = estimators.run("ahrs-ekf", seq, acc_gate_m_s2=0.05, mag_gate=0.002)
    used = tr.extras["measurement_used"]
    # the gate sees the accelerometer after the offset characterised at rest is removed
    inputs = baseline.thesis_inputs(seq)
    acc_dev = np.abs(np.linalg.norm(seq.imu.acc - inputs["acc_offset_m_s2"], axis=1) - calibration.G)
    # the accelerometer gate drops every component where | |f| − g | exceeds it
    assert not used[acc_dev > 0.05].any()
    assert used[acc_dev <= 0.05, :2].all()
    # the field-norm gate drops yaw only
    mn = np.linalg.norm(seq.imu.mag, axis=1)
    n_rest = int(np.searchsorted(seq.imu.t, 20.0, side="right"))  # the reference: the rest's median
    far = np.abs(mn / np.median(mn[:n_rest]) - 1) > 0.002
    assert not used[far, 2].any()
    # the gimbal gate (default 85°) never triggers on the thesis's motions (|pitch| < 40°)
    tr2 = estimators.run("ahrs-ekf", seq)
    assert tr2.extras["measurement_used"].all()


def test_robust_method(seq):
    tr = estimators.run("ahrs-ekf-robust", seq, acc_offset="level")
    assert tr.name == "ahrs-ekf-robust"
    assert metrics.score(tr, seq.truth).total_rmse_deg < 1.0
    with pytest.raises(ValueError, match="unknown parameter"):
        estimators.run("ahrs-ekf-robust", seq, colour="red")


def test_broad_trial_z_up_body_in_enu(data):
    # a real trial: ENU, a body whose z points up at rest (roll ≈ 180° in NED); at rest the
    # estimate must agree with the optical truth
    from fgfusion import datasets
    s = datasets.load(f"broad:{data('broad', '02_undisturbed_slow_rotation_B.hdf5')}")[0]
    tr = estimators.run("ahrs-ekf", s)
    assert tr.frame == "ENU"
    rest = (s.imu.t < s.imu.t[0] + s.meta["rest_s"] - 1.0) & s.truth.valid
    inc = np.degrees(metrics.inclination_error(tr.quat_wxyz[rest], s.truth.quat_wxyz[rest]))
    assert np.median(inc) < 1.0
    sc = metrics.score(tr, s.truth, s.meta.get("score_mask"))
    assert sc.total_rmse_deg < 10.0
