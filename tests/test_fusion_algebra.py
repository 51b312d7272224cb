"""The thesis's fusion algebra (4.3–4.12, MTF) on linear Gaussian systems, against independent
oracles: equivalences that hold exactly, Monte-Carlo covariances, the centralised filter."""

import numpy as np
import pytest

from kalman_baseline import fusion as fu

F = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 1.0]])
Q = np.diag([1e-4, 1e-3, 1e-2])
H1 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
H2 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
R1 = np.array([[0.04, 0.01], [0.01, 0.09]])
R2 = np.diag([0.2, 0.05])


def _spd(rng, n, scale=1.0):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + n * np.eye(n))


def test_augmented_equals_mmse_when_h1_equals_h2():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(size=4)
        P = _spd(rng, 4)
        H = rng.normal(size=(3, 4))
        Ra, Rb = _spd(rng, 3, 0.1), _spd(rng, 3, 0.3)
        z1, z2 = rng.normal(size=3), rng.normal(size=3)
        za, Ha, RA = fu.augment(z1, H, Ra, z2, H, Rb)
        xa, Pa, _ = fu.kf_update(x, P, za, Ha, RA)
        zm, Rm = fu.mmse_measurement(z1, Ra, z2, Rb)
        xm, Pm, _ = fu.kf_update(x, P, zm, H, Rm)
        np.testing.assert_allclose(xa, xm, rtol=0, atol=1e-9)
        np.testing.assert_allclose(Pa, Pm, rtol=0, atol=1e-9)
        # 4.6 against the information form
        np.testing.assert_allclose(Rm, np.linalg.inv(np.linalg.inv(Ra) + np.linalg.inv(Rb)), atol=1e-12)


def test_mmse_wraps_the_yaw_difference():
    R = np.eye(3) * 1e-2
    z1 = np.array([0.0, 0.0, np.pi - 0.01])
    z2 = np.array([0.0, 0.0, -np.pi + 0.03])
    z, _ = fu.mmse_measurement(z1, R, z2, R, wrap_indices=[2])
    # halfway across ±π (π + 0.01, wrapped), not near 0
    assert fu.wrap_angle(z[2] - (np.pi + 0.01)) == pytest.approx(0.0, abs=1e-12)
    assert abs(z[2]) > 3.1


def test_augmented_with_wrap_equals_mmse_with_wrap_across_pi():
    # H1 = H2 = I on an angle state; measurements on either side of ±π
    x = np.array([0.1, -0.2, 3.1])
    P = np.diag([0.01, 0.02, 0.03])
    H = np.eye(3)
    Ra, Rb = np.diag([1e-3, 2e-3, 4e-3]), np.diag([2e-3, 1e-3, 1e-3])
    z1 = np.array([0.11, -0.19, 3.13])
    z2 = np.array([0.09, -0.21, -3.12])
    za, Ha, RA = fu.augment(z1, H, Ra, z2, H, Rb)
    xa, Pa, _ = fu.kf_update(x, P, za, Ha, RA, h=np.concatenate([x, x]), wrap_indices=[2, 5])
    zm, Rm = fu.mmse_measurement(z1, Ra, z2, Rb, wrap_indices=[2])
    xm, Pm, _ = fu.kf_update(x, P, zm, H, Rm, h=x, wrap_indices=[2])
    np.testing.assert_allclose(fu.wrap_angle(xa - xm), 0, atol=1e-9)
    np.testing.assert_allclose(Pa, Pm, atol=1e-12)


def _run_mc(n_runs=4000, steps=40, seed=3):
    """Two local filters on one linear Gaussian system (common process noise), vectorised over
    Monte-Carlo runs; returns the errors and the filters' covariances at the last step."""
    rng = np.random.default_rng(seed)
    n = 3
    P0 = np.eye(n) * 0.5
    x = rng.multivariate_normal(np.zeros(n), P0, n_runs)
    x1 = np.zeros((n_runs, n))
    x2 = np.zeros((n_runs, n))
    xc = np.zeros((n_runs, n))
    P1 = P0.copy()
    P2 = P0.copy()
    Pc = P0.copy()
    P12 = P0.copy()  # both start from the same prior: fully correlated errors
    Hc = np.vstack([H1, H2])
    Rc = np.zeros((4, 4))
    Rc[:2, :2], Rc[2:, 2:] = R1, R2
    for _ in range(steps):
        x = x @ F.T + rng.multivariate_normal(np.zeros(n), Q, n_runs)
        z1 = x @ H1.T + rng.multivariate_normal(np.zeros(2), R1, n_runs)
        z2 = x @ H2.T + rng.multivariate_normal(np.zeros(2), R2, n_runs)
        x1, x2, xc = x1 @ F.T, x2 @ F.T, xc @ F.T
        P1, P2, Pc = F @ P1 @ F.T + Q, F @ P2 @ F.T + Q, F @ Pc @ F.T + Q
        K1, K2 = fu.kalman_gain(P1, H1, R1), fu.kalman_gain(P2, H2, R2)
        Kc = fu.kalman_gain(Pc, Hc, Rc)
        A1, A2 = np.eye(n) - K1 @ H1, np.eye(n) - K2 @ H2
        P12 = fu.cross_covariance_step(P12, F, Q, A1, A2)
        x1 = x1 + (z1 - x1 @ H1.T) @ K1.T
        x2 = x2 + (z2 - x2 @ H2.T) @ K2.T
        xc = xc + (np.hstack([z1, z2]) - xc @ Hc.T) @ Kc.T
        P1, P2, Pc = A1 @ P1, A2 @ P2, (np.eye(n) - Kc @ Hc) @ Pc
    return x, x1, x2, xc, P1, P2, P12, Pc


def test_recursive_cross_covariance_matches_monte_carlo():
    x, x1, x2, _, P1, P2, P12, _ = _run_mc()
    e1, e2 = x1 - x, x2 - x
    C12 = e1.T @ e2 / len(x)
    C1 = e1.T @ e1 / len(x)
    scale = np.sqrt(np.outer(np.diag(P1), np.diag(P2)))
    # 4000 runs: sampling error of a covariance element ≈ 1/√4000 ≈ 1.6 % of the scale
    assert np.max(np.abs(C12 - P12) / scale) < 0.08
    assert np.max(np.abs(C1 - P1) / np.sqrt(np.outer(np.diag(P1), np.diag(P1)))) < 0.08
    assert np.max(np.abs(P12) / scale) > 0.2  # the cross-covariance is far from negligible here


def test_t2t_exact_is_consistent_and_between_centralised_and_local():
    x, x1, x2, xc, P1, P2, P12, Pc = _run_mc()
    xf, Pf = fu.t2t_fuse(x1.T, P1, x2.T, P2, P12)
    ef = xf.T - x
    Cf = ef.T @ ef / len(x)
    # 4.8's covariance is the fused error's covariance (4.7 is the BLUE given the two tracks)
    np.testing.assert_allclose(np.diag(Cf), np.diag(Pf), rtol=0.08)
    # the centralised filter (one filter, augmented measurement) is the optimum: Pc ≤ Pf ≤ P1, P2
    for P in (Pf - Pc, P1 - Pf, P2 - Pf):
        assert np.linalg.eigvalsh(P).min() > -1e-12
    # ... and the exact track-to-track fusion comes close to it (within 10 % per diagonal term)
    np.testing.assert_allclose(np.diag(Pf), np.diag(Pc), rtol=0.10)
    # the convex combination (P12 = 0) claims less than the centralised optimum: overconfident
    _, Pconv = fu.t2t_fuse(x1.T, P1, x2.T, P2, None)
    ec = fu.t2t_fuse(x1.T, P1, x2.T, P2, None)[0].T - x
    assert np.trace(Pconv) < np.trace(Pc) < np.trace(ec.T @ ec / len(x))


def test_t2t_equals_centralised_when_the_tracks_are_independent():
    """No process noise and independent (diffuse) priors: P12 stays 0 by 4.9, and fusing the two
    tracks adds their information exactly as the centralised filter does (to 1e-9)."""
    rng = np.random.default_rng(5)
    n = 3
    big = 1e9
    P1 = P2 = np.eye(n) * big
    Pc = np.eye(n) * big / 2  # the centralised filter holds both (diffuse) priors' information once
    P12 = np.zeros((n, n))
    xt = rng.normal(size=n)
    x1, x2, xc = np.zeros(n), np.zeros(n), np.zeros(n)
    Hc = np.vstack([H1, H2])
    Rc = np.zeros((4, 4))
    Rc[:2, :2], Rc[2:, 2:] = R1, R2
    for _ in range(10):
        xt = F @ xt
        z1 = H1 @ xt + rng.multivariate_normal(np.zeros(2), R1)
        z2 = H2 @ xt + rng.multivariate_normal(np.zeros(2), R2)
        x1, x2, xc = F @ x1, F @ x2, F @ xc
        P1, P2, Pc = F @ P1 @ F.T, F @ P2 @ F.T, F @ Pc @ F.T
        x1, P1n, K1 = fu.kf_update(x1, P1, z1, H1, R1)
        x2, P2n, K2 = fu.kf_update(x2, P2, z2, H2, R2)
        P12 = fu.cross_covariance_step(P12, F, 0 * Q, np.eye(n) - K1 @ H1, np.eye(n) - K2 @ H2)
        xc, Pc, _ = fu.kf_update(xc, Pc, np.concatenate([z1, z2]), Hc, Rc)
        P1, P2 = P1n, P2n
    assert np.abs(P12).max() == 0.0
    xf, Pf = fu.t2t_fuse(x1, P1, x2, P2, P12)
    np.testing.assert_allclose(Pf, Pc, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(xf, xc, rtol=1e-6, atol=1e-9)


def test_mtf_cross_covariance_and_fusion_on_common_prior():
    rng = np.random.default_rng(9)
    x = rng.normal(size=3)
    P = _spd(rng, 3, 0.05)
    z1, z2 = rng.normal(size=2), rng.normal(size=2)
    xf, Pf, (x1, P1, x2, P2, P12) = fu.mtf_correct(x, P, z1, H1, R1, z2, H2, R2)
    # P12 against the definition: the covariance of e1 = (I−K1H1)e⁻ − K1v1, e2 = ... (v1 ⟂ v2)
    K1, K2 = fu.kalman_gain(P, H1, R1), fu.kalman_gain(P, H2, R2)
    A1, A2 = np.eye(3) - K1 @ H1, np.eye(3) - K2 @ H2
    np.testing.assert_allclose(P12, A1 @ P @ A2.T, atol=1e-14)
    np.testing.assert_allclose(P1, A1 @ P @ A1.T + K1 @ R1 @ K1.T, atol=1e-12)  # Joseph = simple (optimal K)
    # the fused estimate is a valid fusion: no worse than either correction, no better than centralised
    Hc = np.vstack([H1, H2])
    Rc = np.zeros((4, 4))
    Rc[:2, :2], Rc[2:, 2:] = R1, R2
    _, Pc, _ = fu.kf_update(x, P, np.concatenate([z1, z2]), Hc, Rc)
    for D in (Pf - Pc, P1 - Pf, P2 - Pf):
        assert np.linalg.eigvalsh(D).min() > -1e-12


@pytest.mark.parametrize("missing", [(), (2,), (0, 2)], ids=["all", "no-yaw-1", "one-each"])
def test_mtf_in_the_measurement_space_equals_the_pseudo_inverse_form(missing):
    """The compiled fuse-mtf's algebra (mtf_correct_common_h: 3×3 solves) against 4.7–4.8 on the
    two n-D corrections with the pseudo-inverse of their rank-m S (mtf_correct), on a prior that
    is singular along one direction as the EKF's is along q after its unit-norm projection;
    components missing from one measurement (a compass-less sample) or one from each."""
    rng = np.random.default_rng(3)
    n = 7
    A = rng.normal(size=(n, n - 1)) * np.r_[np.full(3, 0.3), np.full(3, 0.02)][None, :]
    P = A @ A.T  # rank 6
    x = rng.normal(size=n)
    H = np.zeros((3, n))
    H[:, 3:] = rng.normal(size=(3, 4))
    R1, R2 = _spd(rng, 3, 1e-3), np.diag([2e-4, 1e-4, 5e-4])
    z1, z2 = H @ x + rng.normal(scale=0.05, size=3), H @ x + rng.normal(scale=0.02, size=3)
    z1[list(missing[:1])] = np.nan
    z2[list(missing[1:])] = np.nan
    use1, use2 = np.flatnonzero(np.isfinite(z1)), np.flatnonzero(np.isfinite(z2))
    xr, Pr, _ = fu.mtf_correct(x, P, z1[use1], H[use1], R1[np.ix_(use1, use1)], z2[use2], H[use2],
                               R2[np.ix_(use2, use2)])
    xm, Pm = fu.mtf_correct_common_h(x, P, H, z1, R1, z2, R2)
    np.testing.assert_allclose(xm, xr, rtol=0, atol=1e-10)
    np.testing.assert_allclose(Pm, Pr, rtol=0, atol=1e-10 * np.abs(Pr).max())
    assert np.abs(xm - x).max() > 1e-3 and np.abs(Pm - P).max() > 1e-3 * np.abs(P).max()  # not a no-op


def test_rho_cross_covariance_is_elementwise_geometric_mean():
    P1 = np.array([[4.0, -1.0], [-1.0, 9.0]])
    P2 = np.array([[1.0, 2.0], [2.0, 16.0]])
    P12 = fu.rho_cross_covariance(P1, P2, 0.4)
    np.testing.assert_allclose(P12, 0.4 * np.array([[2.0, -np.sqrt(2)], [-np.sqrt(2), 12.0]]))


def test_convex_combination_is_information_weighted():
    P1, P2 = np.diag([1.0, 4.0]), np.diag([3.0, 1.0])
    x1, x2 = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    x, P = fu.t2t_fuse(x1, P1, x2, P2)
    np.testing.assert_allclose(P, np.linalg.inv(np.linalg.inv(P1) + np.linalg.inv(P2)))
    np.testing.assert_allclose(x, P @ (np.linalg.inv(P1) @ x1 + np.linalg.inv(P2) @ x2))


def test_euler_rate_jacobian_against_finite_differences():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(2)
    for _ in range(10):
        e = np.array([rng.uniform(-1, 1), rng.uniform(-1.2, 1.2), rng.uniform(-3, 3)])
        r = Rotation.from_euler("ZYX", e[::-1])
        J = fu.euler_rate_jacobian(e[0], e[1])
        num = np.zeros((3, 3))
        h = 1e-6
        for i in range(3):
            d = np.zeros(3)
            d[i] = h
            ep = (r * Rotation.from_rotvec(d)).as_euler("ZYX")[::-1]
            em = (r * Rotation.from_rotvec(-d)).as_euler("ZYX")[::-1]
            num[:, i] = fu.wrap_angle(ep - em) / (2 * h)
        np.testing.assert_allclose(J, num, atol=1e-6)


def test_error_state_round_trip_and_trace():
    from fgfusion import rotations as rot
    rng = np.random.default_rng(4)
    q = rot.normalize(rng.normal(size=4))
    b = rng.normal(size=3)
    P6 = _spd(rng, 6, 1e-4)
    x7, P7 = fu.from_error_state(np.concatenate([b, np.zeros(3)]), P6, q)
    # the quaternion block's trace is the thesis's metric: trace(P_θθ)/4
    assert np.trace(P7[3:, 3:]) == pytest.approx(np.trace(P6[3:, 3:]) / 4, rel=1e-12)
    e, P6b, _ = fu.to_error_state(x7, P7, q)
    np.testing.assert_allclose(P6b, P6, atol=1e-15)
    np.testing.assert_allclose(e[3:], 0, atol=1e-15)
    # a perturbed state maps to its rotation vector
    d = np.array([0.01, -0.02, 0.03])
    x7[3:] = rot.mul(q, rot.exp(d))
    e, _, _ = fu.to_error_state(x7, P7, q)
    np.testing.assert_allclose(e[3:], d, atol=1e-12)
    # Ξ against the quaternion product
    v = rng.normal(size=3)
    np.testing.assert_allclose(fu.xi_matrix(q) @ v, rot.mul(q, np.concatenate([[0], v])), atol=1e-15)


def test_hold_and_own_time_schedules():
    t_imu = np.arange(0, 2.0, 0.02)  # 50 Hz
    t_slam = np.array([0.105, 0.2, 0.31, 1.505, 1.515])  # a gap 0.31 -> 1.505 s: tracking lost
    s = fu.hold_schedule(t_imu, t_slam, lost_after_s=0.5)
    assert (s.index[t_imu < 0.105] == -1).all()
    assert (s.index[(t_imu >= 0.2) & (t_imu < 0.31)] == 1).all()
    assert (s.index[(t_imu >= 0.82) & (t_imu < 1.505)] == -1).all()  # older than 0.5 s: lost
    assert s.uses_per_sample(5)[1] == 6  # 0.20 .. 0.30: held six IMU steps
    assert np.nanmax(s.age_s) <= 0.5
    o = fu.own_time_schedule(t_imu, t_slam)
    used = o.index[o.index >= 0]
    # each sample at most once; 1.505 and 1.515 fall into the same IMU period: the newest wins
    assert list(used) == [0, 1, 2, 4]
    assert (o.age_s[o.index >= 0] < 0.02).all()
    # invalid samples are never used, and end the previous sample's hold
    v = np.array([True, False, True, True, True])
    s2 = fu.hold_schedule(t_imu, t_slam, valid=v)
    assert 1 not in s2.index and (s2.index[(t_imu >= 0.2) & (t_imu < 0.31)] == -1).all()


def test_rho_matrix_form_is_4_10_on_diagonals_and_always_valid():
    rng = np.random.default_rng(11)
    D1, D2 = np.diag([4.0, 1.0, 0.25]), np.diag([1.0, 9.0, 4.0])
    np.testing.assert_allclose(fu.rho_cross_covariance_matrix(D1, D2, 0.4), fu.rho_cross_covariance(D1, D2, 0.4),
                               atol=1e-12)
    n_bad_elementwise = 0
    for _ in range(200):
        # strongly correlated states (like bias and attitude of one filter)
        A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        P1, P2 = A @ A.T + 1e-3 * np.eye(3), B @ B.T + 1e-3 * np.eye(3)
        for rho in (0.4, 0.9):
            C = fu.rho_cross_covariance_matrix(P1, P2, rho)
            joint = np.block([[P1, C], [C.T, P2]])
            assert np.linalg.eigvalsh(joint).min() > -1e-9
            _, P = fu.t2t_fuse(np.zeros(3), P1, np.zeros(3), P2, C)
            assert np.linalg.eigvalsh(P).min() > -1e-9
            Ce = fu.rho_cross_covariance(P1, P2, rho)
            n_bad_elementwise += np.linalg.eigvalsh(np.block([[P1, Ce], [Ce.T, P2]])).min() < -1e-9
    # the printed element-wise form does produce invalid joint covariances on such matrices
    assert n_bad_elementwise > 0
