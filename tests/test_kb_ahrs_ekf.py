"""The thesis's AHRS EKF (3.36–3.42): Jacobians by finite differences, the transcription of the
printed A, the norm treatment, the covariance mappings, the two run backends, and the Must-show
bias behaviour at rest on the simulated thesis experiment (fig. 3.14)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalman_baseline import ahrs_ekf as E
from kalman_baseline import quaternion as qm
from kalman_baseline import sensors

K = np.pi / 180


def _states(n=25, seed=0, unit=True):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        if not unit:
            q *= rng.uniform(0.8, 1.2)
        x = np.concatenate([rng.normal(0, 3, 3), q])
        if abs(E.measurement(x / np.r_[1, 1, 1, [np.linalg.norm(q)] * 4])[1]) < np.radians(80):
            out.append(x)
    return out


def _fd(f, x, eps=1e-7):
    f0 = f(x)
    J = np.zeros((len(np.atleast_1d(f0)), len(x)))
    for j in range(len(x)):
        d = np.zeros(len(x))
        d[j] = eps
        J[:, j] = qm.wrap(f(x + d) - f(x - d)) / (2 * eps)  # wrap: angles near ±π
    return J


@pytest.mark.parametrize("invariant", [False, True])
@pytest.mark.parametrize("unit", [True, False])
def test_measurement_jacobian_matches_finite_differences(invariant, unit):
    for x in _states(unit=unit):
        if not invariant and abs(2 * (x[3] * x[5] - x[4] * x[6])) > 0.99:
            continue  # non-unit q: the plain asin's argument can leave [−1, 1] (the scale problem)
        H = E.measurement_jacobian(x, invariant)
        Hn = _fd(lambda v: E.measurement(v, invariant), x)
        np.testing.assert_allclose(H, Hn, atol=1e-6, rtol=1e-6)
        assert np.all(H[:, :3] == 0)


def test_printed_dpsi_dqx_is_a_typo():
    # 3.41 as printed: ∂ψ/∂qx = (2x5·c11 − 2x6·c21)/(c11² + c21²); the finite difference disagrees
    for x in _states(5, seed=3):
        x4, x5, x6, x7 = x[3:]
        c11 = x4**2 + x5**2 - x6**2 - x7**2
        c21 = 2 * (x5 * x6 + x4 * x7)
        printed = (2 * x5 * c11 - 2 * x6 * c21) / (c11**2 + c21**2)
        fd = _fd(lambda v: E.measurement(v), x)[2, 4]
        assert abs(E.measurement_jacobian(x)[2, 4] - fd) < 1e-6
        assert abs(printed - fd) > 1e-3


def test_h_is_the_thesis_euler_and_scipy():
    r = Rotation.random(200, random_state=4)
    for xyzw in r.as_quat():
        q = np.r_[xyzw[3], xyzw[:3]]
        ypr = Rotation.from_quat(xyzw).as_euler("ZYX")
        np.testing.assert_allclose(E.measurement(np.r_[0, 0, 0, q]), ypr[::-1], atol=1e-9)


@pytest.mark.parametrize("exact", [False, True])
def test_process_jacobian_matches_finite_differences(exact):
    rng = np.random.default_rng(1)
    for x in _states(unit=True, seed=2):
        w = rng.normal(0, 60, 3)  # °/s
        dt = 0.02
        A = E.process_jacobian(x, w, dt, exact)
        An = _fd(lambda v, w=w, dt=dt: E.predict_state(v, w, dt, exact), x, eps=1e-3)  # f is (bi)linear
        np.testing.assert_allclose(A[:, :3][:3], np.eye(3)[:, :3], atol=0)
        np.testing.assert_allclose(A[3:, 3:], An[3:, 3:], atol=1e-8)
        np.testing.assert_allclose(A[3:, :3], An[3:, :3], atol=1e-10)
    # the series branch of the exact step's Jacobian (tiny rates)
    x = _states(1, seed=9)[0]
    w = x[:3] + 1e-4
    np.testing.assert_allclose(E.process_jacobian(x, w, 0.02, exact)[3:, :3],
                               _fd(lambda v: E.predict_state(v, w, 0.02, exact), x, eps=1e-3)[3:, :3], atol=1e-10)


def test_process_jacobian_bias_block_as_printed():
    # the printed rows of A's bias block: ½kΔt·[x5,x6,x7], [−x4,x7,−x6], [−x7,−x4,x5], [x6,−x5,−x4]
    x = _states(1, seed=5)[0]
    x4, x5, x6, x7 = x[3:]
    dt = 0.02
    c = 0.5 * K * dt
    printed = c * np.array([[x5, x6, x7], [-x4, x7, -x6], [-x7, -x4, x5], [x6, -x5, -x4]])
    np.testing.assert_allclose(E.process_jacobian(x, [10.0, -5.0, 3.0], dt)[3:, :3], printed, atol=1e-15)


def test_predict_state_is_the_thesis_step():
    x = _states(1, seed=6)[0]
    w = np.array([20.0, -40.0, 90.0])
    dt = 0.02
    wr = K * (w - x[:3])
    np.testing.assert_allclose(E.predict_state(x, w, dt)[3:],
                               (np.eye(4) + 0.5 * qm.omega(wr) * dt) @ x[3:], atol=1e-15)  # 3.37
    np.testing.assert_allclose(E.predict_state(x, w, dt, exact=True)[3:],
                               qm.step_exact(x[3:], wr, dt), atol=1e-15)  # 3.24
    np.testing.assert_array_equal(E.predict_state(x, w, dt)[:3], x[:3])


def test_rotation_error_jacobian():
    # δθ = Log(q̂* ⊗ normalize(q̂ + δq)) ≈ G δq, and G q̂ = 0, G Gᵀ = 4 I
    for x in _states(10, seed=8):
        q = x[3:]
        G = E.rotation_error_jacobian(q)
        Jn = _fd(lambda d, q=q: qm.log(qm.mul(qm.conj(q), qm.normalize(q + d))), np.zeros(4), eps=1e-7)
        np.testing.assert_allclose(G, Jn, atol=1e-7)
        np.testing.assert_allclose(G @ q, 0, atol=1e-15)
        np.testing.assert_allclose(G @ G.T, 4 * np.eye(3), atol=1e-14)


def _static_run(n=1500, seed=0, **opts):
    """A board at rest at a known attitude with T2.4's gyro: synthetic, fgfusion-independent."""
    rng = np.random.default_rng(seed)
    eul = np.radians([5.0, -10.0, -120.0])
    bias = np.array(sensors.THESIS_GYRO_MEAN_DEG_S)
    gyr = bias + rng.normal(size=(n, 3)) * np.array(sensors.THESIS_GYRO_SIGMA_DEG_S)
    z = eul + rng.normal(size=(n, 3)) * np.sqrt(np.array(sensors.THESIS_R_DIAG))
    p = E.AhrsEkfParams.thesis(**opts)
    p.x0 = E.initial_state(z[0])
    return E.run(gyr, 0.02, z, p, backend="python"), eul, bias


def test_norm_treatments():
    out, _, _ = _static_run(600)
    q = out["x"][:, 3:]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)
    # P on the tangent: trace(Σ_δθ) = 4 trace(P_q) exactly
    np.testing.assert_allclose(np.trace(out["rot_cov"], axis1=1, axis2=2), 4 * out["quat_cov_trace"], rtol=1e-9)
    # the thesis literally (norm="none"): the variance along q is left to grow with Q
    out_none, _, _ = _static_run(600, norm="none")
    assert np.linalg.norm(out_none["x"][-1, 3:]) != pytest.approx(1.0, abs=1e-9)
    assert out_none["quat_cov_trace"][-1] > out["quat_cov_trace"][-1]
    out_inv, _, _ = _static_run(600, norm="renormalize", invariant_pitch=True)
    np.testing.assert_allclose(np.linalg.norm(out_inv["x"][:, 3:], axis=1), 1, atol=1e-12)


def test_static_estimate_and_bias_converge():
    out, eul, bias = _static_run(1500, bias_walk="characterised", bias_walk_deg_s_sqrt_s=0.02)
    e = qm.wrap(E.measurement(out["x"][-1]) - eul)
    assert np.all(np.abs(e) < np.radians(0.3))
    err = out["bias_deg_s"][-1] - bias
    sig = np.sqrt(out["bias_var"][-1])
    assert np.all(np.abs(err) < 3 * sig + 1e-9) and np.all(np.abs(err) < 0.1)


def test_innovation_wrapping_and_missing_yaw():
    p = E.AhrsEkfParams.thesis()
    p.x0 = E.initial_state([0.0, 0.0, np.radians(179.0)])
    ekf = E.AhrsEkf(p)
    nu = ekf.update([0.0, 0.0, np.radians(-179.0)])
    assert nu[2] == pytest.approx(np.radians(2.0), abs=1e-9)  # not −358°
    ekf.update([0.01, 0.0, np.nan])
    assert np.isnan(ekf.last_innovation[2]) and np.isfinite(ekf.last_innovation[0])
    # roll near ±180° (a z-up body in NED) wraps as well
    p.x0 = E.initial_state([np.radians(179.5), 0.0, 0.0])
    ekf = E.AhrsEkf(p)
    nu = ekf.update([np.radians(-179.5), 0.0, 0.0])
    assert nu[0] == pytest.approx(np.radians(1.0), abs=1e-9)


def test_update_general_stacked_equals_two_sequential_updates_linear_case():
    # the fusion models stack H = [H_AHRS; H_AHRS]: one stacked update with block-diagonal R must
    # equal two sequential updates when h is linear to first order (tiny innovations)
    # (norm="none" and a linearised h for the second update: the plain linear Kalman identity)
    p = E.AhrsEkfParams.thesis(norm="none")
    a, b = E.AhrsEkf(p), E.AhrsEkf(p)
    a.predict([1.0, 2.0, 3.0], 0.02)
    b.predict([1.0, 2.0, 3.0], 0.02)
    x_prior = a.x.copy()
    z1 = E.measurement(a.x) + 1e-3
    z2 = E.measurement(a.x) - 2e-3
    R1, R2 = np.diag(sensors.THESIS_R_DIAG), 4 * np.diag(sensors.THESIS_R_DIAG)
    h, H = E.measurement(a.x), E.measurement_jacobian(a.x)
    a.update_general(np.r_[z1, z2], np.r_[h, h], np.vstack([H, H]), np.block([[R1, 0 * R1], [0 * R1, R2]]),
                     [0, 2, 3, 5])
    b.update_general(z1, h, H, R1, [0, 2])
    b.update_general(z2, h + H @ (b.x - x_prior), H, R2, [0, 2])
    np.testing.assert_allclose(a.P, b.P, rtol=1e-7, atol=1e-15)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)


def test_params_validation():
    with pytest.raises(ValueError, match="Q: expected shape"):
        E.AhrsEkfParams(Q=np.eye(6), R=np.eye(3))
    with pytest.raises(ValueError, match="norm"):
        E.AhrsEkfParams.thesis(norm="sometimes")
    with pytest.raises(ValueError, match="bias_walk"):
        E.AhrsEkfParams.thesis(bias_walk="large")
    p = E.AhrsEkfParams.thesis()
    np.testing.assert_array_equal(np.diag(p.Q), sensors.THESIS_Q_DIAG)
    np.testing.assert_array_equal(np.diag(p.R), sensors.THESIS_R_DIAG)
    pc = E.AhrsEkfParams.thesis(bias_walk="characterised", bias_walk_deg_s_sqrt_s=0.02, dt=0.02)
    np.testing.assert_allclose(np.diag(pc.Q)[:3], 0.02**2 * 0.02)
    with pytest.raises(ValueError, match="gyr_deg_s non-finite at sample 3"):
        g = np.zeros((5, 3))
        g[3, 1] = np.nan
        E.run(g, 0.02, np.zeros((5, 3)), p)


# -- Must show: fig. 3.14 on the simulated thesis experiment ----------------------------------
SEEDS = range(6)


def _rest_runs(**opts):
    from fgfusion import estimators
    from fgfusion.sim.thesis import simulate_thesis
    rows = []
    for s in SEEDS:
        seq = simulate_thesis(s, duration_s=20.0)
        tr = estimators.run("ahrs-ekf", seq, acc_offset="level", **opts)
        k = len(seq.imu.t) - 1  # t = 20 s
        true = seq.meta["sim"]["gyro_bias_series_rad_s"][k]
        rows.append((np.degrees(tr.extras["gyro_bias"][k] - true), np.degrees(tr.extras["gyro_bias_sigma"][k]),
                     tr.extras["quat_cov_trace"][k]))
    err = np.array([r[0] for r in rows])
    sig = np.array([r[1] for r in rows])
    tr = np.array([r[2] for r in rows])
    return err, sig, tr


def test_bias_at_rest_thesis_Q_within_3_sigma_and_sigma_as_riccati_predicts():
    err, sig, tr = _rest_runs()
    assert np.all(np.abs(err) < 3 * sig)
    # with the thesis's Q (bias walk per step = the gyro's variance) the steady bias σ is ≈ 3 °/s
    assert np.all((sig > 1.5) & (sig < 6.0)), sig
    # and the estimate is still good to better than 1.5 °/s (the filter is pessimistic)
    assert np.abs(err).max() < 1.5


def test_bias_sigma_at_rest_is_the_riccati_steady_state():
    # At rest the EKF is a time-invariant Kalman filter, so its bias σ must converge to the
    # stabilising solution of the discrete algebraic Riccati equation of (F, H, Q, R) — solved
    # here by scipy, on the error state the "project" norm treatment keeps: the bias (3) and the
    # quaternion's tangent at the estimate (3; the norm direction is projected out every step).
    import scipy.linalg as sl

    from fgfusion import estimators
    from fgfusion.methods import baseline
    from fgfusion.sim.thesis import simulate_thesis

    for s in (0, 3):
        seq = simulate_thesis(s, duration_s=20.0)
        inp = baseline.thesis_inputs(seq, acc_offset="level")
        p = inp["params"]
        assert p.norm == "project"
        tr = estimators.run("ahrs-ekf", seq, acc_offset="level")
        k = len(seq.imu.t) - 1
        assert seq.nav_frame == "NED"  # the filter's own frame: the track's quaternion is its state's
        x = np.concatenate([np.zeros(3), tr.quat_wxyz[k]])
        dt = float(np.median(inp["dt"]))
        F = E.process_jacobian(x, np.zeros(3), dt, p.exact_step)
        H = E.measurement_jacobian(x, p.invariant_pitch)
        T = np.zeros((6, 7))
        T[:3, :3] = np.eye(3)
        T[3:, 3:] = sl.null_space(x[3:][None]).T  # an orthonormal basis of the tangent at q
        Fr, Hr, Qr = T @ F @ T.T, H @ T.T, T @ p.Q @ T.T
        P_prior = sl.solve_discrete_are(Fr.T, Hr.T, Qr, p.R)
        S = Hr @ P_prior @ Hr.T + p.R
        P_post = P_prior - P_prior @ Hr.T @ np.linalg.solve(S, Hr @ P_prior)  # after the update
        predicted = np.sqrt(np.diag(P_post)[:3])  # °/s (the bias states' unit)
        reported = np.degrees(tr.extras["gyro_bias_sigma"][k])
        np.testing.assert_allclose(reported, predicted, rtol=1e-3)
        # the three axes differ (R differs per angle), so a swapped axis would show
        assert np.ptp(predicted) > 0.3


def test_bias_at_rest_characterised_walk_within_0p1_deg_s():
    err, sig, tr = _rest_runs(bias_walk="characterised")
    assert np.abs(err).max() < 0.1, err
    assert np.all(np.abs(err) < 3 * sig)


def test_bias_at_rest_consistent_noise_model():
    # characterised bias walk + the gyro's own noise on the quaternion: σ is now tight (≈0.03 °/s)
    # and the errors must match it (within 3σ, and the normalised squares not far from 1)
    err, sig, tr = _rest_runs(bias_walk="characterised", quat_noise="gyro")
    assert np.all(np.abs(err) < 3 * sig), (err, sig)
    assert np.all(sig < 0.1)
    assert 0.1 < np.mean((err / sig) ** 2) < 3.0


def test_nis_gate_downweights_an_outlier_and_rejects_in_reject_mode():
    base = E.AhrsEkfParams.thesis(quat_noise="gyro", bias_walk="characterised")
    outlier = np.radians([30.0, 0.0, 0.0])
    moved = {}
    for mode, gate in (("none", None), ("inflate", 5.0), ("reject", 5.0)):
        p = base.replace(nis_gate=gate, nis_mode="inflate" if mode == "none" else mode)
        ekf = E.AhrsEkf(p)
        for _ in range(200):  # settle at identity
            ekf.step([0.0, 0.0, 0.0], 0.02, [0.0, 0.0, 0.0])
        ekf.predict([0.0, 0.0, 0.0], 0.02)
        ekf.update(outlier)
        moved[mode] = abs(ekf.euler()[0])
        if mode == "reject":
            assert not ekf.last_accepted
        else:
            assert ekf.last_accepted
        assert ekf.last_nis > 5.0 * 3
    assert moved["reject"] == 0.0
    # inflating R by NIS/(gate·m) moves the estimate far less than the plain update
    assert moved["inflate"] < 0.05 * moved["none"]
    with pytest.raises(ValueError, match="nis_mode"):
        base.replace(nis_mode="maybe")


def test_backend_is_checked():
    with pytest.raises(ValueError, match="backend"):
        E.AhrsEkf(E.AhrsEkfParams.thesis(), backend="cuda")
