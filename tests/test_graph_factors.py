"""The graph's factor math against finite differences, scipy and GTSAM's own conventions."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from fgfusion import rotations as rot
from fgfusion.graph import factors as fx

RNG = np.random.default_rng(42)


def _rand_R(n=None, scale=np.pi):
    v = RNG.normal(size=(3,) if n is None else (n, 3))
    v *= scale / np.linalg.norm(v, axis=-1, keepdims=True) * RNG.uniform(0.1, 1.0, size=v.shape[:-1] + (1,))
    return Rotation.from_rotvec(v).as_matrix()


def _exp(v):
    return Rotation.from_rotvec(v).as_matrix()


def test_skew_exp_matrix_and_right_jacobian_inverse_against_scipy():
    a, b = RNG.normal(size=(2, 5, 3))
    assert np.allclose(rot.skew(a) @ b[..., None], np.cross(a, b)[..., None])
    v = RNG.normal(size=(5, 3))
    assert np.allclose(rot.exp_matrix(v), _exp(v), atol=1e-14)
    for x in v:
        assert np.allclose(rot.exp_matrix(x), _exp(x), atol=1e-14)
    # J_r⁻¹: Log(Exp(φ) Exp(δ)) ≈ φ + J_r⁻¹(φ) δ
    eps = 1e-7
    for phi in RNG.normal(size=(5, 3)):
        J = np.column_stack([(Rotation.from_matrix(_exp(phi) @ _exp(eps * e)).as_rotvec() - phi) / eps
                             for e in np.eye(3)])
        assert np.allclose(rot.right_jacobian_inv(phi), J, atol=1e-5)
        # J_r: Exp(φ + δ) ≈ Exp(φ) Exp(J_r(φ) δ), also near zero (the series branch)
        for ph in (phi, 1e-6 * phi):
            Jr = np.column_stack([Rotation.from_matrix(_exp(ph).T @ _exp(ph + eps * e)).as_rotvec() / eps
                                  for e in np.eye(3)])
            assert np.allclose(rot.right_jacobian(ph), Jr, atol=1e-6)
    batch = RNG.normal(size=(4, 2, 3))  # any leading shape
    assert np.allclose(rot.right_jacobian(batch)[1, 0], rot.right_jacobian(batch[1, 0]), atol=1e-15)


def _fd(f, R, eps=1e-7):
    """Numerical Jacobian of f(R) w.r.t. the right perturbation R·Exp(δ)."""
    f0 = np.atleast_1d(f(R))
    return np.column_stack([(np.atleast_1d(f(R @ _exp(eps * e))) - f0) / eps for e in np.eye(3)])


@pytest.mark.parametrize("trial", range(5))
def test_slam_residual_jacobians_against_finite_differences(trial):
    Xk, dR, A, C = _rand_R(), _rand_R(scale=0.2), _rand_R(), _rand_R()
    # a measurement near the prediction (residual ~ 0.1 rad), as in use
    Z = A.T @ Xk @ dR @ C @ _exp(RNG.normal(scale=0.05, size=3))

    def r(Xk_, A_, C_):
        return Rotation.from_matrix(Z.T @ A_.T @ Xk_ @ dR @ C_).as_rotvec()

    r0, JX, JA, JC = fx.slam_residual_jacobians(Xk[None], dR[None], A, C, Z[None])
    assert np.allclose(r0[0], r(Xk, A, C))
    assert np.allclose(JX[0], _fd(lambda R: r(R, A, C), Xk), atol=2e-6)
    assert np.allclose(JA[0], _fd(lambda R: r(Xk, R, C), A), atol=2e-6)
    assert np.allclose(JC[0], _fd(lambda R: r(Xk, A, R), C), atol=2e-6)


def test_slam_residual_jacobians_batched_path_as_the_smoother_calls_it():
    # the smoother passes M SLAM samples at once, each with its own alignment segment's A_j and
    # C_j (drift chain), so A and C are (M, 3, 3) too; every sample must match its own
    # finite differences and the one-sample (3, 3) call
    M = 7
    Xk, dR, A, C = _rand_R(M), _rand_R(M, scale=0.2), _rand_R(M), _rand_R(M)
    Z = np.swapaxes(A, -1, -2) @ Xk @ dR @ C @ _exp(RNG.normal(scale=0.05, size=(M, 3)))
    r0, JX, JA, JC = fx.slam_residual_jacobians(Xk, dR, A, C, Z)
    assert r0.shape == (M, 3) and JX.shape == JA.shape == JC.shape == (M, 3, 3)
    for i in range(M):
        Xi, Ai, Ci, Zi, dRi = Xk[i], A[i], C[i], Z[i], dR[i]

        def r(Xk_, A_, C_, Zi=Zi, dRi=dRi):
            return Rotation.from_matrix(Zi.T @ A_.T @ Xk_ @ dRi @ C_).as_rotvec()

        assert np.allclose(r0[i], r(Xi, Ai, Ci), atol=1e-12)
        assert np.allclose(JX[i], _fd(lambda R, Ai=Ai, Ci=Ci: r(R, Ai, Ci), Xi), atol=2e-6)
        assert np.allclose(JA[i], _fd(lambda R, Xi=Xi, Ci=Ci: r(Xi, R, Ci), Ai), atol=2e-6)
        assert np.allclose(JC[i], _fd(lambda R, Xi=Xi, Ai=Ai: r(Xi, Ai, R), Ci), atol=2e-6)
        one = fx.slam_residual_jacobians(Xk[i][None], dR[i][None], A[i], C[i], Z[i][None])
        for a_, b_ in zip(one, (r0, JX, JA, JC)):
            np.testing.assert_allclose(a_[0], b_[i], atol=1e-12)
    # shared (3, 3) A and C broadcast against M samples as well
    r0s, JXs, JAs, JCs = fx.slam_residual_jacobians(Xk, dR, A[0], C[0], Z)
    r0b, JXb, JAb, JCb = fx.slam_residual_jacobians(Xk, dR, np.repeat(A[:1], M, 0), np.repeat(C[:1], M, 0), Z)
    for a_, b_ in ((r0s, r0b), (JXs, JXb), (JAs, JAb), (JCs, JCb)):
        np.testing.assert_allclose(a_, b_, atol=1e-12)


def test_slam_whitened_system_is_the_whitened_jacobians_and_the_keys_are_gtsams():
    """The SLAM factors' one-pass system (slam_whitened_system: (W J_r⁻¹) Qᵀ, the Huber weight in
    W, J_r⁻¹ entry by entry) equals whitening slam_residual_jacobians' Jacobians sample by sample
    with the kernel's weight (the path before) to 1e-12; J_r⁻¹ equals I + ½[φ]× + c[φ]×² as a
    matrix product; GraphBuilder.slam_keys equals gtsam's symbols."""
    M = 9
    Xk, dR, A, C = _rand_R(M), _rand_R(M, scale=0.2), _rand_R(M), _rand_R(M)
    Z = np.swapaxes(A, -1, -2) @ Xk @ dR @ C @ _exp(RNG.normal(scale=0.05, size=(M, 3)))
    L = np.linalg.cholesky(np.einsum("mij,mkj->mik", G := RNG.normal(scale=0.02, size=(M, 3, 3)), G)
                           + 1e-4 * np.eye(3))
    W = np.linalg.inv(L)
    for A_, C_ in ((A, C), (A[0], C[0])):  # per sample, and one shared (a single drift key)
        r0o, JX, JA, JC = fx.slam_residual_jacobians(Xk, dR, A_, C_, Z)
        e = np.linalg.norm(np.einsum("mij,mj->mi", W, r0o), axis=1)
        k = float(np.median(e))  # (half the samples each side of the kernel's corner)
        r0, (BX, BA, BC), b = fx.slam_whitened_system(Xk, dR, A_, C_, Z, W, k)
        w = np.sqrt(fx.huber_weight(e, k))
        assert np.any(w < 1.0) and np.any(w == 1.0)  # both sides of the kernel
        Ww = w[:, None, None] * W
        np.testing.assert_allclose(r0, r0o, rtol=0, atol=1e-12)
        for got, J in ((BX, JX), (BA, JA), (BC, JC)):
            np.testing.assert_allclose(got, Ww @ J, rtol=0, atol=1e-12 * np.abs(Ww @ J).max())
        np.testing.assert_allclose(b, -np.einsum("mij,mj->mi", Ww, r0o), rtol=0, atol=1e-12 * np.abs(b).max())
    phi = RNG.normal(size=(50, 3)) * np.repeat([1e-7, 1e-3, 0.3, 1.0, 2.5], 10)[:, None]
    k = rot.skew(phi)
    th = np.linalg.norm(phi, axis=1)[:, None, None]
    c = np.where(th > 1e-5, 1 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(np.maximum(th, 1e-5))), 1 / 12)
    np.testing.assert_allclose(rot.right_jacobian_inv(phi), np.eye(3) + 0.5 * k + c * (k @ k), rtol=0, atol=1e-12)
    from fgfusion.graph.builder import GraphBuilder, akey, ckey
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    prob = Problem(simulate_thesis(0, rest_s=4.0, segment_s=4.0), SmootherParams(slam_drift_rad_per_sqrt_s=0.05))
    assert len(np.unique(prob.slam_drift_key)) > 1
    want = [[X(int(k_)), akey(int(j)), ckey(int(j))] for k_, j in zip(prob.slam_kf, prob.slam_drift_key)]
    assert GraphBuilder(prob).slam_keys.tolist() == want


@pytest.mark.parametrize("trial", range(5))
def test_heading_residual_jacobian_against_finite_differences(trial):
    R = _rand_R(scale=0.8)
    m = RNG.normal(size=3)
    psi_ref = RNG.uniform(-np.pi, np.pi)
    r0, J = fx.heading_residual_jacobian_full(R[None], m[None], psi_ref)
    Jn = _fd(lambda R_: rot.wrap_angle(fx.heading_of(R_, m) - psi_ref), R)
    assert np.allclose(J[0], Jn, atol=1e-5)
    # the factor's projected Jacobian keeps exactly the derivative about the nav vertical ...
    r0p, Jp = fx.heading_residual_jacobian(R[None], m[None], psi_ref)
    u = R.T @ np.array([0, 0, 1.0])
    assert r0p[0] == pytest.approx(r0[0])
    assert (Jp[0] @ u).item() == pytest.approx((Jn @ u).item(), abs=1e-5)
    assert (Jn @ u).item() == pytest.approx(1.0, abs=1e-5)  # heading moves 1:1 with a turn about the vertical
    # ... and is blind to tilt: rotations about horizontal nav axes do not change it
    for e in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        assert abs((Jp[0] @ (R.T @ e)).item()) < 1e-12


def test_heading_reference_ned_and_enu_agree_on_the_same_field():
    D = np.radians(4.5)
    I = np.radians(46.5)
    m_ned = np.array([np.cos(I) * np.cos(D), np.cos(I) * np.sin(D), np.sin(I)])
    m_enu = rot.rotate(rot.conj(rot.Q_NED_FROM_ENU), m_ned)  # the same vector in ENU coordinates
    assert np.arctan2(m_ned[1], m_ned[0]) == pytest.approx(fx.heading_reference("NED", D))
    assert np.arctan2(m_enu[1], m_enu[0]) == pytest.approx(fx.heading_reference("ENU", D))
    assert np.allclose(fx.up_vector("NED"), [0, 0, -1]) and np.allclose(fx.up_vector("ENU"), [0, 0, 1])
    with pytest.raises(ValueError, match="nav_frame"):
        fx.up_vector("NWU")


def test_whitened_linear_factor_error_is_the_linearised_residual():
    Xk, A, C = _rand_R(), _rand_R(), _rand_R()
    lin = gtsam.Values()
    keys = [X(0), gtsam.symbol("a", 0), gtsam.symbol("c", 0)]
    for k, R in zip(keys, (Xk, A, C)):
        lin.insert(k, gtsam.Rot3(R))
    Js = [RNG.normal(size=(3, 3)) for _ in range(3)]
    r0 = RNG.normal(size=3) * 0.01
    W = np.linalg.cholesky(np.linalg.inv(np.diag([1e-4, 2e-4, 4e-4]))).T
    f = fx.whitened_linear_factor(keys, Js, r0, W, lin)
    d = [RNG.normal(size=3) * 1e-3 for _ in range(3)]
    v = gtsam.Values()
    for k, R, di in zip(keys, (Xk, A, C), d):
        v.insert(k, gtsam.Rot3(R @ _exp(di)))
    e = W @ (r0 + sum(J @ di for J, di in zip(Js, d)))
    assert f.error(v) == pytest.approx(0.5 * e @ e, rel=1e-9)
    assert f.error(lin) == pytest.approx(0.5 * (W @ r0) @ (W @ r0), rel=1e-9)


def test_attitude_factor_convention_level_ned_reads_up():
    # level at rest in NED: specific force [0, 0, -g]; AttitudeFactorRot3(nRef=up, bMeasured=f/|f|)
    model = gtsam.noiseModel.Isotropic.Sigma(2, 0.01)
    f = gtsam.AttitudeFactorRot3(X(0), gtsam.Unit3(fx.up_vector("NED")), model, gtsam.Unit3(np.array([0, 0, -9.8])))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Rot3())
    assert np.linalg.norm(f.unwhitenedError(v)) < 1e-12
    v2 = gtsam.Values()
    v2.insert(X(0), gtsam.Rot3(_exp([np.radians(10), 0, 0])))
    assert np.linalg.norm(f.unwhitenedError(v2)) == pytest.approx(np.radians(10), rel=0.02)


@pytest.mark.parametrize("trial", range(4))
def test_calibrated_field_residual_jacobians_against_finite_differences(trial):
    """The joint hard/soft-iron factor: its t and c Jacobians exact (the residual is linear in
    them), its X Jacobian the exact one's component about the nav vertical (for which it is the
    derivative: rotating X about e_z), the tilt part dropped on purpose."""
    M = 3
    R = _rand_R(M)
    dR = _rand_R(M, scale=0.2)  # the samples' rotations into X_k's frame (two samples per keyframe)
    m = RNG.normal(scale=40.0, size=(M, 2, 3))
    G = 0.5 * (fx.soft_iron_design(m[:, 0]) + np.einsum("kij,kjl->kil", dR, fx.soft_iron_design(m[:, 1])))
    P = 0.5 * (np.eye(3) + dR)
    t6 = np.array([1.05, 0.98, 0.95, 0.02, -0.01, 0.03])
    c = np.array([20.0, -5.0, 8.0])
    m_n = np.array([15.0, 2.0, 40.0])
    T = np.array([[t6[0], t6[3], t6[4]], [t6[3], t6[1], t6[5]], [t6[4], t6[5], t6[2]]])

    def r(R_, t_, c_):  # from the samples directly: the average of their calibrated fields in X_k's frame
        T_ = np.array([[t_[0], t_[3], t_[4]], [t_[3], t_[1], t_[5]], [t_[4], t_[5], t_[2]]])
        return np.array([R_[k] @ (0.5 * (T_ @ m[k, 0] - c_) + 0.5 * dR[k] @ (T_ @ m[k, 1] - c_)) - m_n
                         for k in range(M)])

    r0, JX, Jt, Jc = fx.calibrated_field_residual_jacobians(R, G, P, t6, c, m_n)
    assert np.allclose(r0, r(R, t6, c))
    assert np.allclose(fx.soft_iron_design(m[0, 0]) @ t6, T @ m[0, 0])
    eps = 1e-6
    for k in range(M):
        Jt_fd = np.column_stack([(r(R, t6 + eps * e, c)[k] - r0[k]) / eps for e in np.eye(6)])
        Jc_fd = np.column_stack([(r(R, t6, c + eps * e)[k] - r0[k]) / eps for e in np.eye(3)])
        assert np.allclose(Jt[k], Jt_fd, atol=1e-4) and np.allclose(Jc[k], Jc_fd, atol=1e-5)
        full = _fd(lambda Rk, k=k: Rk @ (G[k] @ t6 - P[k] @ c) - m_n, R[k])
        u = R[k][2, :]
        # along u (a rotation about the nav vertical): the exact derivative
        assert np.allclose(JX[k] @ u, full @ u, atol=1e-4)
        # and nothing across it (tilt is not informed by the field)
        for v in np.linalg.svd(u[None])[2][1:]:
            assert np.allclose(JX[k] @ v, 0.0, atol=1e-12)
        # the rotation about the vertical moves the residual horizontally only
        assert abs((JX[k] @ u)[2]) < 1e-12


@pytest.mark.parametrize("profile", ["sim", "real"])
def test_heading_factors_of_a_few_keyframes_equal_the_vectorised_ones(profile, monkeypatch):
    """GraphBuilder.mag_factors in plain floats (an online update's 1-8 keyframes) gives the
    vectorised path's factors: residual, Jacobian, σ (disturbance gates, gyro gain, extra σ, a
    replaced field), the kernel's weight (sim: Huber, real: Cauchy)."""
    from dataclasses import replace

    from fgfusion.graph import builder
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(3, rest_s=4.0, segment_s=4.0)
    p = SmootherParams(profile=profile, mag_delay_s=0.0)
    prob = Problem(seq, replace(p, rest_s=4.0), lookahead_s=0.0)
    gb = builder.GraphBuilder(prob)
    ks = np.array([3, 17, 40, 41, 90])
    R = _rand_R(len(ks))
    R[1] = prob.initial_guess()[17]  # one near the truth (a residual inside the kernel's k)
    field = prob.kf_mag[ks] * RNG.uniform(0.8, 1.2, size=(len(ks), 1))
    cases = [dict(), dict(gate=[True, False, True, True, False], extra_sigma=RNG.uniform(0, 0.2, len(ks)),
                          field=field), dict(weights=False)]
    for kw in cases:
        few = gb.mag_factors(ks, R, **kw)
        monkeypatch.setattr(builder, "FEW_MAG_FACTORS", 0)
        vec = gb.mag_factors(ks, R, **kw)
        monkeypatch.setattr(builder, "FEW_MAG_FACTORS", 8)
        lin = gtsam.Values()
        for k, Rk in zip(ks, R):
            lin.insert(X(int(k)), gtsam.Rot3(Rk))
        for a, b in zip(few, vec):
            ja, jb = a.linearize(lin), b.linearize(lin)
            assert list(ja.keys()) == list(jb.keys())
            np.testing.assert_allclose(ja.jacobian()[0], jb.jacobian()[0], rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(ja.jacobian()[1], jb.jacobian()[1], rtol=1e-12, atol=1e-15)


def _same_gaussian(factors_a, factors_b, keys, points, rtol, atol):
    """The two sets of linearised factors carry the same Gaussian over ``keys``: equal augmented
    Hessians when linearised at each Values of ``points`` (the containers' re-linearisation)."""
    order = gtsam.Ordering()
    for key in keys:
        order.push_back(key)
    for at in points:
        ga, gb = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
        for f in factors_a:
            ga.push_back(f.linearize(at))
        for f in factors_b:
            gb.push_back(f.linearize(at))
        np.testing.assert_allclose(gb.augmentedHessian(order), ga.augmentedHessian(order), rtol=rtol, atol=atol)


def test_stacked_heading_rows_are_the_per_keyframe_factors():
    """mag_factors(stacked=True): each three consecutive keyframes' heading rows in one factor
    carry the same Gaussian as their factors one by one (the same augmented Hessian over the
    keys, at the linearisation point and away from it: the containers' re-linearisation too)."""
    from fgfusion.graph import builder
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(3, rest_s=4.0, segment_s=4.0)
    prob = Problem(seq, SmootherParams(rest_s=4.0, mag_delay_s=0.0), lookahead_s=0.0)
    gb = builder.GraphBuilder(prob)
    for ks in ([5], [7, 8], [20, 21, 22], [30, 31, 32, 33, 34]):
        R = _rand_R(len(ks))
        lin = gtsam.Values()
        for k, Rk in zip(ks, R):
            lin.insert(X(k), gtsam.Rot3(Rk))
        one = gb.mag_factors(ks, R, lin_values=lin)
        stacked = gb.mag_factors(ks, R, lin_values=lin, stacked=True)
        assert len(one) == len(ks) and len(stacked) == -(-len(ks) // 3)
        away = gtsam.Values()
        for k, Rk in zip(ks, R):
            away.insert(X(k), gtsam.Rot3(Rk @ _exp(RNG.normal(scale=0.05, size=3))))
        _same_gaussian(one, stacked, [X(k) for k in ks], (lin, away), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="stacked"):
        gb.mag_factors(list(range(40, 40 + builder.FEW_MAG_FACTORS + 1)), _rand_R(builder.FEW_MAG_FACTORS + 1),
                       stacked=True)


def test_block_rows_factor_is_the_block_diagonal_factor():
    """block_rows_factor (its blocks from a flat list of floats) builds exactly the factor
    block_diagonal_factors builds for one group: the same keys and augmented Jacobian, bit for bit."""
    for n in (1, 2, 3):
        rows = [(X(10 + j), tuple(RNG.normal(size=3).tolist()), float(RNG.normal())) for j in range(n)]
        got = fx.block_rows_factor(rows)
        ref, = fx.block_diagonal_factors([[r[0] for r in rows]], [r[1] for r in rows], [[r[2] for r in rows]])
        assert list(got.keys()) == list(ref.keys())
        assert np.array_equal(got.augmentedJacobian(), ref.augmentedJacobian())
    with pytest.raises(ValueError, match="1 to 3"):
        fx.block_rows_factor([])


def test_insert_rot3_holds_the_matrix_rot3_holds():
    """insert_rot3 (the Rot3 from nine floats) holds exactly the matrix Rot3(m) holds."""
    R = _rand_R(5)
    v = gtsam.Values()
    for j, Rj in enumerate(R):
        fx.insert_rot3(v, X(j), Rj)
        assert np.array_equal(v.atRot3(X(j)).matrix(), gtsam.Rot3(Rj).matrix())


def test_paired_heading_rows_are_the_per_keyframe_factors():
    """mag_factors(pairs=True) (the batch's): the rows of consecutive keyframes two by two in one
    factor, a keyframe without a consecutive neighbour alone; the same Gaussian as the factors one
    by one (the same augmented Hessian to round-off, at the linearisation point and away from it)."""
    from fgfusion.graph import builder
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(3, rest_s=4.0, segment_s=4.0)
    prob = Problem(seq, SmootherParams(rest_s=4.0, mag_delay_s=0.0), lookahead_s=0.0)
    gb = builder.GraphBuilder(prob)
    ks = np.array([3, 4, 5, 9, 11, 12, 13, 14, 20, 22, 23, 30])  # runs of 3, 1, 4, 1, 2, 1
    R = _rand_R(len(ks))
    lin = gtsam.Values()
    for k, Rk in zip(ks, R):
        lin.insert(X(int(k)), gtsam.Rot3(Rk))
    one = gb.mag_factors(ks, R, lin_values=lin)
    paired = gb.mag_factors(ks, R, lin_values=lin, pairs=True)
    assert len(one) == len(ks) and len(paired) == 2 + 1 + 2 + 1 + 1 + 1
    assert [len(f.keys()) for f in paired] == [2, 1, 1, 2, 2, 1, 2, 1]
    assert all(int(f.keys()[-1]) - int(f.keys()[0]) <= 1 for f in paired)  # consecutive keyframes only
    away = gtsam.Values()
    for k, Rk in zip(ks, R):
        away.insert(X(int(k)), gtsam.Rot3(Rk @ _exp(RNG.normal(scale=0.05, size=3))))
    _same_gaussian(one, paired, [X(int(k)) for k in ks], (lin, away), rtol=1e-14, atol=1e-13)
    for at in (lin, away):
        assert sum(f.error(at) for f in paired) == pytest.approx(sum(f.error(at) for f in one), rel=1e-14)


def test_stacked_slam_rows_are_the_per_sample_factors():
    """slam_factors(runs=slam_runs(ss)): the samples of one keyframe and drift segment in one
    factor carry the same Gaussian as a factor per sample (the same augmented Hessian over every
    key, at the linearisation point and away from it), one factor per run of shared keys."""
    from fgfusion.graph import builder
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(0)
    prob = Problem(seq, SmootherParams(mag_delay_s=0.0, slam_drift_rad_per_sqrt_s=1e-3), lookahead_s=0.0)
    gb = builder.GraphBuilder(prob)
    kf, dk = prob.slam_kf, prob.slam_drift_key
    # a span with keyframes holding one, two and three samples, across a drift segment's end
    j = int(np.flatnonzero(np.diff(dk) > 0)[2])
    ss = np.arange(j - 12, j + 12)
    runs = gb.slam_runs(ss)
    assert len(runs) == len({(int(a), int(b)) for a, b in zip(kf[ss], dk[ss])}) < len(ss)
    assert np.bincount(np.diff(np.r_[runs, len(ss)])).nonzero()[0].tolist()[-1] >= 2
    segs = np.unique(dk[ss]).tolist()
    Xk, As, Cs = _rand_R(len(ss)), {s: _rand_R() for s in segs}, {s: _rand_R() for s in segs}
    Xk = Xk[np.searchsorted(kf[ss], kf[ss])]  # one orientation per keyframe
    one = gb.slam_factors(ss, Xk, As, Cs)
    stacked = gb.slam_factors(ss, Xk, As, Cs, runs=runs)
    assert len(one) == len(ss) and len(stacked) == len(runs)
    lin, away = gtsam.Values(), gtsam.Values()
    keys = [X(int(k)) for k in np.unique(kf[ss])] + [builder.akey(s) for s in segs] + [builder.ckey(s) for s in segs]
    for i in np.unique(kf[ss], return_index=True)[1]:
        lin.insert(X(int(kf[ss][i])), gtsam.Rot3(Xk[i]))
    for s in segs:
        lin.insert(builder.akey(s), gtsam.Rot3(As[s]))
        lin.insert(builder.ckey(s), gtsam.Rot3(Cs[s]))
    for key in keys:
        away.insert(key, lin.atRot3(key).compose(gtsam.Rot3.Expmap(RNG.normal(scale=0.05, size=3))))
    _same_gaussian(one, stacked, keys, (lin, away), rtol=1e-11, atol=1e-9)


def test_slam_factors_of_a_few_samples_equal_the_vectorised_ones(monkeypatch):
    """An online update's few SLAM samples in plain floats (slam_whitened_rows_few, up to
    FEW_SLAM_SAMPLES) give the numpy path's system to round-off: on random rotations and
    whitenings with the Huber kernel on both sides, and as GraphBuilder.slam_factors builds them
    (one factor per sample and per run, across a drift segment's end: the same keys, augmented
    Jacobians equal to 1e-12); a residual near π is left to the numpy path (None)."""
    from fgfusion.graph import builder
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    M = 9
    Xk, dR, A, C = _rand_R(M), _rand_R(M, scale=0.2), _rand_R(M), _rand_R(M)
    Z = np.swapaxes(A, -1, -2) @ Xk @ dR @ C @ _exp(RNG.normal(scale=0.05, size=(M, 3)))
    G = RNG.normal(scale=0.02, size=(M, 3, 3))
    W = np.linalg.inv(np.linalg.cholesky(np.einsum("mij,mkj->mik", G, G) + 1e-4 * np.eye(3)))
    r0, _, _, _ = fx.slam_residual_jacobians(Xk, dR, A, C, Z)
    k = float(np.median(np.linalg.norm(np.einsum("mij,mj->mi", W, r0), axis=1)))  # both sides of the kernel
    _, blocks, b = fx.slam_whitened_system(Xk, dR, A, C, Z, W, k)
    nine = [v.reshape(-1, 9).tolist() for v in (Xk, dR, A, C, Z, W)]
    few = fx.slam_whitened_rows_few(*nine, k)
    for m, (bx, ba, bc, bb) in enumerate(few):
        for got, want in zip((bx, ba, bc), blocks):
            np.testing.assert_allclose(np.reshape(got, (3, 3)), want[m], rtol=0, atol=1e-12 * np.abs(want[m]).max())
        np.testing.assert_allclose(bb, b[m], rtol=0, atol=1e-12 * np.abs(b[m]).max())
    near_pi = Z.copy()
    near_pi[0] = np.swapaxes(A[0], 0, 1) @ Xk[0] @ dR[0] @ C[0] @ _exp(np.array([0.0, 0.0, np.pi - 1e-4]))
    assert fx.slam_whitened_rows_few(*[v.reshape(-1, 9).tolist() for v in (Xk, dR, A, C, near_pi, W)], k) is None

    seq = simulate_thesis(0)
    prob = Problem(seq, SmootherParams(mag_delay_s=0.0, slam_drift_rad_per_sqrt_s=1e-3), lookahead_s=0.0)
    gb = builder.GraphBuilder(prob)
    kf, dk = prob.slam_kf, prob.slam_drift_key
    j = int(np.flatnonzero(np.diff(dk) > 0)[2])
    for ss in (np.arange(j, j + 1), np.arange(j - 2, j + 3), np.arange(j - 6, j + builder.FEW_SLAM_SAMPLES - 6)):
        assert len(ss) <= builder.FEW_SLAM_SAMPLES
        segs = np.unique(dk[ss]).tolist()
        mounts = np.unique(prob.slam_mount_key[ss]).tolist()
        Xs = _rand_R(len(ss))[np.searchsorted(kf[ss], kf[ss])]  # one orientation per keyframe
        As, Cs = {s_: _rand_R() for s_ in segs}, {m_: _rand_R() for m_ in mounts}
        for runs in (None, gb.slam_runs(ss)):
            got = gb.slam_factors(ss, Xs, As, Cs, runs=runs)
            with monkeypatch.context() as mp:
                mp.setattr(builder, "FEW_SLAM_SAMPLES", 0)
                want = gb.slam_factors(ss, Xs, As, Cs, runs=runs)
            assert len(got) == len(want) == (len(ss) if runs is None else len(runs))
            away = gtsam.Values()  # (the factors' linearisation points: their error away from them)
            for key in {int(x) for f in want for x in f.keys()}:
                away.insert(key, gtsam.Rot3.Expmap(RNG.normal(size=3)))
            for fg, fw in zip(got, want):
                assert list(fg.keys()) == list(fw.keys())
                for jg, jw in ((fg.toJacobian(), fw.toJacobian()), (fg.linearize(away), fw.linearize(away))):
                    aw = jw.augmentedJacobian()
                    np.testing.assert_allclose(jg.augmentedJacobian(), aw, rtol=0, atol=1e-12 * np.abs(aw).max())


def test_field_dip_of_a_few_keyframes_equals_the_vectorised_one(monkeypatch):
    """Problem.mag_dip in plain floats (an online update's 1-8 keyframes) gives the vectorised
    path's dips, and both the angle of R·m below the horizontal computed independently."""
    from fgfusion.graph import problem as problem_mod
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(3, rest_s=4.0, segment_s=4.0)
    prob = Problem(seq, SmootherParams(rest_s=4.0, mag_delay_s=0.0), lookahead_s=0.0)
    for ks in (np.array([5]), np.array([3, 17, 40]), np.arange(60, 68)):
        R = _rand_R(len(ks))
        few = prob.mag_dip(R, ks)
        monkeypatch.setattr(problem_mod, "FEW_KEYFRAMES", 0)
        vec = prob.mag_dip(R, ks)
        monkeypatch.setattr(problem_mod, "FEW_KEYFRAMES", 8)
        np.testing.assert_allclose(few, vec, rtol=1e-12, atol=1e-15)
        h = Rotation.from_matrix(R).apply(prob.kf_mag[ks])
        down = -prob.up
        ref = np.arctan2(h @ down, np.linalg.norm(np.cross(h, down), axis=1))
        np.testing.assert_allclose(few, ref, atol=1e-12)


def test_norms_ahead_are_the_extremes_of_the_norms_the_supervisor_reads():
    """graph/online._norms_ahead (every keyframe at once) against the per-keyframe selection the
    online loop made before: the norms of keyframes i+1 .. due[i] with a field and at most the
    span after t_i; their lowest and highest, or none."""
    from fgfusion.graph.online import _norms_ahead
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.rest import TIME_TOL_S
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(3, rest_s=4.0, segment_s=4.0)
    prob = Problem(seq, SmootherParams(rest_s=4.0, mag_delay_s=0.0), lookahead_s=1.0)
    prob.kf_mag_count = prob.kf_mag_count.copy()
    prob.kf_mag_count[RNG.random(prob.n_kf) < 0.3] = 0  # keyframes without a field sample
    prob.mag_norm = prob.mag_norm * RNG.uniform(0.9, 1.1, prob.n_kf)
    due = prob.aiding_due()
    due[-30:] = prob.n_kf - 1  # the end of the recording: due at the last keyframe
    span = 0.5
    lo, hi = _norms_ahead(prob, due, span)
    t = prob.kf_t
    n_some = 0
    for i in range(prob.n_kf):
        top = min(t[i] + span, t[due[i]])
        sel = np.arange(i + 1, due[i] + 1)
        sel = sel[prob.kf_mag_count[sel] > 0]
        ahead = prob.mag_norm[sel[t[sel] <= top + TIME_TOL_S]]  # (a keyframe on t_i + span: in, whatever the clock's start)
        if len(ahead):
            n_some += 1
            assert lo[i] == ahead.min() and hi[i] == ahead.max(), i
        else:
            assert lo[i] > hi[i], i
    assert 0.5 * prob.n_kf < n_some < prob.n_kf


def test_slam_whitening_is_the_inverse_cholesky_factor_bit_for_bit_where_diagonal():
    """The SLAM poses' whitening W (W Σ Wᵀ = I): where every Σ is diagonal the per-element
    1/√σ² (no LAPACK call per matrix) equals LAPACK's inverse Cholesky factor exactly; a stream
    with one full Σ (a clock-offset term) takes LAPACK's for all, and W Σ Wᵀ = I either way."""
    from fgfusion.graph.problem import whitening

    rng = np.random.default_rng(3)
    var = 10.0 ** rng.uniform(-9, -3, (500, 3))
    diag = np.einsum("ni,ij->nij", var, np.eye(3))
    W = whitening(diag)
    assert np.array_equal(W, np.linalg.inv(np.linalg.cholesky(diag)))
    full = diag.copy()
    w = rng.normal(0.0, 1e-3, 3)
    full[7] += np.outer(w, w)
    Wf = whitening(full)
    assert np.array_equal(Wf, np.linalg.inv(np.linalg.cholesky(full)))
    for Ws, S in ((W, diag), (Wf, full)):
        assert np.allclose(Ws @ S @ np.swapaxes(Ws, 1, 2), np.eye(3), atol=1e-10)


def test_slam_whitening_refuses_a_covariance_that_is_not_positive_definite():
    """A Σ with an exactly-zero variance (or a singular full Σ) has no whitening: a clear error naming
    what and the sample, where the diagonal path gave inf (and LAPACK's Cholesky an unnamed error)
    before; failed before."""
    from fgfusion.graph.problem import whitening

    diag = np.broadcast_to(np.diag([1e-6, 2e-6, 3e-6]), (5, 3, 3)).copy()
    diag[3, 1, 1] = 0.0
    with pytest.raises(ValueError, match=r"SLAM pose covariance: not positive definite at sample 13: variances \[1e-06, 0\.0, 3e-06\]"):
        whitening(diag, label="SLAM pose covariance", index=np.arange(10, 15))
    full = np.broadcast_to(np.diag([1e-6, 2e-6, 3e-6]), (5, 3, 3)).copy()
    full[2] = np.outer([1e-3, 2e-3, 0.0], [1e-3, 2e-3, 0.0]) + np.diag([0.0, 0.0, 1e-6])  # rank 2
    with pytest.raises(ValueError, match="Σ: not positive definite at sample 2: "):
        whitening(full, label="Σ")


def test_a_slam_pose_reported_exact_with_no_floor_is_refused_naming_the_sample():
    """slam_floor_rad=0 and a reported variance of exactly 0: smooth says which field and which pose
    (it solved with an infinite weight before: failed before); the default floor makes it finite."""
    from fgfusion.graph import SmootherParams, smooth
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(5, rest_s=4.0, segment_s=4.0)
    cov = seq.slam.cov.copy()
    cov[40, 2, 2] = 0.0
    seq.slam.cov = cov
    with pytest.raises(ValueError, match=r"slam\.cov .*slam_floor_rad.*sample 40 \(t = "):
        smooth(seq, SmootherParams(keyframe_every=10, covariance=False, slam_floor_rad=0.0), "batch")
    r = smooth(seq, SmootherParams(keyframe_every=10, covariance=False), "batch")
    assert np.isfinite(r.track.quat_wxyz).all()
