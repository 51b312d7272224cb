"""Inclinometer and compass (3.31–3.35) at known attitudes, and the characterisation (3.38, 3.42)
against the thesis's own numbers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalman_baseline import sensors
from kalman_baseline.quaternion import wrap

G = 9.80665


def _field(total=41.0, inc_deg=46.5, dec_deg=4.5):
    i, d = np.radians(inc_deg), np.radians(dec_deg)
    return total * np.array([np.cos(i) * np.cos(d), np.cos(i) * np.sin(d), np.sin(i)])


def test_level_rest_reads_minus_g_and_zero_angles():
    roll, pitch = sensors.inclinometer(np.array([0.0, 0.0, -G]))
    assert roll == 0.0 and pitch == 0.0


@pytest.mark.parametrize("dec_deg", [0.0, 4.5, -12.0])
def test_measured_angles_equal_true_ones_on_a_grid(dec_deg):
    rolls = np.radians(np.arange(-170, 171, 17.0))
    pitches = np.radians(np.arange(-80, 81, 10.0))
    yaws = np.radians(np.arange(-180, 180, 15.0))
    R, P, Y = np.meshgrid(rolls, pitches, yaws, indexing="ij")
    r = Rotation.from_euler("ZYX", np.stack([Y.ravel(), P.ravel(), R.ravel()], 1))  # C_nb
    m_n = _field(dec_deg=dec_deg)
    # specific force at rest f_b = C_nbᵀ (0 − g_n), g_n = [0, 0, +g] (NED); field m_b = C_nbᵀ m_n
    acc = r.inv().apply(np.array([0.0, 0.0, -G]))
    mag = r.inv().apply(m_n)
    z = sensors.measure_angles(acc, mag, np.radians(dec_deg))
    np.testing.assert_allclose(wrap(z[:, 0] - R.ravel()), 0, atol=1e-9)
    np.testing.assert_allclose(z[:, 1], P.ravel(), atol=1e-9)
    np.testing.assert_allclose(wrap(z[:, 2] - Y.ravel()), 0, atol=1e-9)
    # without the declination the compass gives magnetic heading: off by exactly D
    z0 = sensors.measure_angles(acc, mag)
    np.testing.assert_allclose(wrap(z[:, 2] - z0[:, 2]), np.radians(dec_deg), atol=1e-9)
    # the literal atan(Ay/Az) of 3.31 agrees within |roll| < 90°
    small = np.abs(R.ravel()) < np.pi / 2
    np.testing.assert_allclose(np.arctan(acc[small, 1] / acc[small, 2]), R.ravel()[small], atol=1e-9)
    # units do not matter (mG and gauss work as well as m/s² and µT)
    z_units = sensors.measure_angles(acc / (G * 1e-3), mag * 10.0, np.radians(dec_deg))
    np.testing.assert_allclose(wrap(z_units - z), 0, atol=1e-12)


def test_no_magnetometer_gives_nan_yaw():
    z = sensors.measure_angles(np.array([[0.0, 0.0, -G]]))
    assert np.isnan(z[0, 2]) and np.all(np.isfinite(z[0, :2]))


def test_thesis_Q_from_T24_to_4_significant_digits():
    q = sensors.process_noise_diag(sensors.THESIS_GYRO_SIGMA_DEG_S, round_decimals=4)
    expected = np.array(sensors.THESIS_Q_DIAG)
    # to 4 significant digits: |q − expected| ≤ half a unit of the 4th digit
    half_ulp = 0.5 * 10.0 ** (np.floor(np.log10(expected)) - 3)
    assert np.all(np.abs(q - expected) <= half_ulp), (q, expected)
    # its intermediate 1/σ²g = 18.7638 (s/°)² (3.38)
    var = np.round(np.array(sensors.THESIS_GYRO_SIGMA_DEG_S) ** 2, 4)
    assert abs(np.sum(1 / var) - 18.7638) < 5e-5
    # without the thesis's intermediate rounding the quaternion term is 1.6229e-5, not 1.6236e-5
    q_raw = sensors.process_noise_diag(sensors.THESIS_GYRO_SIGMA_DEG_S)
    np.testing.assert_allclose(q_raw[:3], expected[:3], rtol=6e-4)
    assert abs(q_raw[3] - 1.6229e-5) < 1e-9


def test_thesis_R_from_T31():
    r = sensors.measurement_noise_diag(sensors.THESIS_ANGLE_SIGMA_DEG)
    expected = np.array(sensors.THESIS_R_DIAG)
    # T3.1 prints σ to 4 decimals (0.0640° is 3 significant digits), so R is fixed only to the
    # rounding interval σ ± 0.00005°: the thesis's R must lie inside it (and does), and the
    # recomputed value agrees to 0.2 % (1.2477e-6 vs 1.2461e-6; 1.8061e-6 vs 1.8057e-6; 5.4575e-4
    # vs 5.4578e-4): the thesis computed R from its unrounded σ's.
    s = np.array(sensors.THESIS_ANGLE_SIGMA_DEG)
    lo = sensors.measurement_noise_diag(s - 0.00005)
    hi = sensors.measurement_noise_diag(s + 0.00005)
    assert np.all((lo <= expected) & (expected <= hi))
    np.testing.assert_allclose(r, expected, rtol=2e-3)
    # σ's back-computed from the thesis's R round to T3.1's printed σ's
    back = np.sqrt(expected) / sensors.DEG
    np.testing.assert_array_equal(np.round(back, 4), s)


def _rest(n=20000, seed=0, dt=0.02):
    rng = np.random.default_rng(seed)
    bias = np.array(sensors.THESIS_GYRO_MEAN_DEG_S)
    sig = np.array(sensors.THESIS_GYRO_SIGMA_DEG_S)
    gyr = bias + rng.normal(size=(n, 3)) * sig
    off_mg = np.array([15.369, -22.838, 16.975])
    acc_sig = np.array([2.6448, 2.2104, 3.6952])
    acc = np.array([0.0, 0.0, -1000.0]) + off_mg + rng.normal(size=(n, 3)) * acc_sig  # level, mG
    m_n = _field()
    yaw = np.radians(-120.0)
    r = Rotation.from_euler("Z", yaw)
    mag = r.inv().apply(m_n) + rng.normal(size=(n, 3)) * 0.35
    return gyr, acc, mag, dict(bias=bias, sig=sig, off=off_mg, acc_sig=acc_sig, yaw=yaw, m_n=m_n)


def test_characterise_rest_recovers_the_simulated_statistics():
    gyr, acc, mag, truth = _rest()
    n = gyr.shape[0]
    ch = sensors.characterise_rest(gyr, acc, mag, dt=0.02, declination_rad=np.radians(4.5))
    se = truth["sig"] / np.sqrt(n)
    assert np.all(np.abs(np.array(ch["gyro_bias_deg_s"]) - truth["bias"]) < 4 * se)
    np.testing.assert_allclose(ch["gyro_sigma_deg_s"], truth["sig"], rtol=0.03)
    np.testing.assert_allclose(ch["acc_offset"], truth["off"], atol=4 * truth["acc_sig"].max() / np.sqrt(n))
    # Q from the measured σ's by 3.38
    np.testing.assert_allclose(ch["Q_diag"], sensors.process_noise_diag(ch["gyro_sigma_deg_s"]))
    # angles at rest: means ≈ truth; σ's ≈ the accelerometer's noise over g (small-angle)
    np.testing.assert_allclose(ch["angle_mean_deg"][:2], [0.0, 0.0], atol=0.01)
    assert abs(wrap(np.radians(ch["angle_mean_deg"][2]) - truth["yaw"])) < np.radians(0.05)
    expect_sig = np.degrees([truth["acc_sig"][1] / 1000.0, truth["acc_sig"][0] / 1000.0])
    np.testing.assert_allclose(ch["angle_sigma_deg"][:2], expect_sig, rtol=0.05)
    np.testing.assert_allclose(ch["R_diag"], (np.radians(ch["angle_sigma_deg"])) ** 2)
    # the bias-walk bound: white noise only, so K ≈ σ √(3Δt)/τ at τ = T/3
    tau = (n - 1) // 3 * 0.02
    np.testing.assert_allclose(ch["bias_walk_deg_s_sqrt_s"], truth["sig"] * np.sqrt(3 * 0.02) / tau, rtol=0.6)


def test_allan_deviation_of_white_noise():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200000, 1)) * 0.5
    for m in (1, 10, 100):
        ad = sensors.allan_deviation(x, 0.01, m)[0]
        assert abs(ad / (0.5 / np.sqrt(m)) - 1) < 0.05
    with pytest.raises(ValueError, match="cluster size"):
        sensors.allan_deviation(x[:10], 0.01, 6)


def test_characterise_rejects_bad_input():
    with pytest.raises(ValueError, match="gyr must be"):
        sensors.characterise_rest(np.zeros((100, 2)), np.zeros((100, 3)))
    with pytest.raises(ValueError, match="at least 10"):
        sensors.characterise_rest(np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="acc_offset"):
        sensors.characterise_rest(np.zeros((20, 3)), np.ones((20, 3)), acc_offset="tilted")


def test_characterise_rest_angles_near_180_deg():
    # a z-up board (roll ≈ 180° in NED) and a heading near ±180°: the statistics must not split
    gyr, acc, mag, truth = _rest(4000, seed=4)
    r = Rotation.from_euler("ZYX", [np.pi, 0.0, np.pi])
    acc = r.inv().apply(np.array([0.0, 0.0, -1000.0])) + (acc - acc.mean(0))
    mag = r.inv().apply(truth["m_n"]) + np.random.default_rng(5).normal(size=mag.shape) * 0.35
    ch = sensors.characterise_rest(gyr, acc, mag, acc_offset="none")
    assert ch["angle_sigma_deg"][0] < 0.5 and ch["angle_sigma_deg"][2] < 2.0
    assert abs(wrap(np.radians(ch["angle_mean_deg"][0]) - np.pi)) < np.radians(0.05)
