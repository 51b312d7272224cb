"""The fast paths of the graph's construction against the per-sample references they replace:
the vectorised gyro preintegration against GTSAM's own ``integrateMeasurement`` (same
``AHRSFactor`` errors and Jacobians, also away from the bias linearisation point), keyframes placed
by time, and the batch linearised factors built against one shared ``Values``."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, X

from fgfusion.graph import SmootherParams
from fgfusion.graph.builder import GraphBuilder
from fgfusion.graph.preintegration import preintegrate
from fgfusion.graph.problem import Problem, keyframe_indices
from fgfusion.sequence_setup import G
from fgfusion.sim.thesis import simulate_thesis


def _per_sample(gyr, dt, i0, n, bias_hat, cov_ct):
    pp = gtsam.PreintegratedRotationParams()
    pp.setGyroscopeCovariance(cov_ct)
    pim = gtsam.PreintegratedAhrsMeasurements(pp, bias_hat)
    for i in range(i0, i0 + n):
        pim.integrateMeasurement(gyr[i], float(dt[i]))
    return pp, pim


def _random_values(rng, k0, k1, b):
    v = gtsam.Values()
    v.insert(X(k0), gtsam.Rot3.Expmap(rng.normal(size=3)))
    v.insert(X(k1), gtsam.Rot3.Expmap(rng.normal(size=3)))
    v.insert(B(b), rng.normal(scale=0.05, size=3))
    return v


@pytest.mark.parametrize("density", ["per-interval", "diagonal-scaled", "full"])
def test_vectorised_preintegration_equals_gtsam_per_sample(density):
    """One density per interval (K, 3, 3); the builder's diagonal density with per-interval
    scales (one product per sample); a full (non-diagonal) density."""
    rng = np.random.default_rng(3)
    N = 400
    gyr = rng.normal(scale=6.0, size=(N, 3))  # up to ~15 rad/s: large steps, where Exp/J_r are not linear
    dt = 1 / 286 * (1 + 0.2 * rng.uniform(-1, 1, N))
    bias_hat = np.array([0.01, -0.02, 0.005])
    start = np.array([0, 7, 8, 40, 100, 250])  # lengths 7, 1, 32, 60, 150, 150
    length = np.diff(np.append(start, N))
    cov_ct = np.diag([1e-4, 2e-4, 3e-4])
    if density == "full":
        cov_ct = cov_ct + 0.5e-4 * (np.ones((3, 3)) - np.eye(3))
    scale = 1 + rng.uniform(0, 2, len(start))  # one density per interval (the gyro scale bins)
    if density == "per-interval":
        pre = preintegrate(gyr, dt, start, length, bias_hat, cov_ct * scale[:, None, None])
    else:
        pre = preintegrate(gyr, dt, start, length, bias_hat, cov_ct, cov_scale=scale)
    for k in range(len(start)):
        pp, ref = _per_sample(gyr, dt, start[k], length[k], bias_hat, cov_ct * scale[k])
        assert pre.delta_t[k] == pytest.approx(ref.deltaTij(), abs=1e-14)
        assert np.allclose(pre.delta_R[k], ref.deltaRij().matrix(), atol=1e-12)
        assert np.allclose(pre.cov[k], ref.preintMeasCov(), rtol=1e-10, atol=1e-18)
        fast = pre.measurement(k, pp, bias_hat)
        f_ref = gtsam.AHRSFactor(X(0), X(1), B(0), ref)
        f_new = gtsam.AHRSFactor(X(0), X(1), B(0), fast)
        for _ in range(5):  # away from the bias linearisation point: tests ∂ΔR/∂b too
            v = _random_values(rng, 0, 1, 0)
            assert np.allclose(f_new.unwhitenedError(v), f_ref.unwhitenedError(v), atol=1e-10)
            assert f_new.error(v) == pytest.approx(f_ref.error(v), rel=1e-9)
            A_new, b_new = f_new.linearize(v).jacobian()
            A_ref, b_ref = f_ref.linearize(v).jacobian()
            assert np.allclose(A_new, A_ref, rtol=1e-8, atol=1e-8)
            assert np.allclose(b_new, b_ref, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("profile", ["sim", "real"])
def test_builder_factors_equal_the_per_sample_ones(profile):
    seq = simulate_thesis(0, rest_s=4.0, segment_s=3.0)
    prob = Problem(seq, SmootherParams(profile=profile, keyframe_rate_hz=7.0))
    gb = GraphBuilder(prob)
    rng = np.random.default_rng(0)
    if profile == "real":
        assert len(np.unique(gb.pre_bin)) > 1  # the gyro-scale bins are exercised
    ks = np.arange(0, prob.n_kf - 1, 7)
    for k, f in zip(ks.tolist(), gb.ahrs_factors(ks)):
        g = gb.ahrs_per_sample(k)
        v = _random_values(rng, k, k + 1, int(prob.bias_of_kf[k]))
        assert f.error(v) == pytest.approx(g.error(v), rel=1e-9)


@pytest.mark.parametrize("profile", ["sim", "real"])
def test_the_builders_factor_lists_are_its_per_keyframe_factors(profile):
    """GraphBuilder.ahrs_factors / gravity_factors (lists read once, keys by arithmetic, rotations
    from floats) against each keyframe's factor built from the arrays one at a time (GTSAM's
    Symbol keys, the keyframe's preintegrated measurement, its σ and direction): the same keys,
    errors and linearisations, bit for bit, at random values; fx.insert_rot3s the same rotations
    as insert_rot3."""
    from fgfusion.graph import factors as fx
    seq = simulate_thesis(0, rest_s=4.0, segment_s=3.0)
    prob = Problem(seq, SmootherParams(profile=profile, keyframe_rate_hz=7.0))
    gb = GraphBuilder(prob)
    rng = np.random.default_rng(1)
    K = prob.n_kf
    R = np.array([gtsam.Rot3.Expmap(rng.normal(size=3)).matrix() for _ in range(K)])
    v, v1 = gtsam.Values(), gtsam.Values()
    fx.insert_rot3s(v, [X(k) for k in range(K)], R)
    for k in range(K):
        fx.insert_rot3(v1, X(k), R[k])
        assert np.array_equal(v.atRot3(X(k)).matrix(), v1.atRot3(X(k)).matrix())
    for j in np.unique(prob.bias_of_kf):
        v.insert(B(int(j)), rng.normal(scale=0.05, size=3))
    ks = np.arange(0, K - 1, 3)
    aid = np.flatnonzero(prob.aiding)
    assert len(aid) > 3
    def ahrs(k):
        pim = gb.preint.measurement(k, gb._pre(int(gb.pre_bin[k])), prob.bias_rest)
        return gtsam.AHRSFactor(X(k), X(k + 1), B(int(prob.bias_of_kf[k])), pim)

    def gravity(k):
        model = gtsam.noiseModel.Robust.Create(gb.huber_g, gtsam.noiseModel.Isotropic.Sigma(2, prob.grav_sigma[k]))
        return gtsam.AttitudeFactorRot3(X(k), gtsam.Unit3(prob.up), model, gtsam.Unit3(prob.kf_grav[k]))

    pairs = list(zip(gb.ahrs_factors(ks), [ahrs(int(k)) for k in ks]))
    pairs += list(zip(gb.gravity_factors(aid), [gravity(int(k)) for k in aid]))
    for f, g in pairs:
        assert list(f.keys()) == list(g.keys())
        assert f.error(v) == g.error(v)
        lf, lg = f.linearize(v), g.linearize(v)
        assert np.array_equal(lf.jacobian()[0], lg.jacobian()[0]) and np.array_equal(lf.jacobian()[1], lg.jacobian()[1])


@pytest.mark.parametrize("profile", ["sim", "real"])
def test_builder_preintegration_reuses_the_problems_interval_rotations_exactly(profile):
    """The builder hands the problem's running rotations (the same samples and bias) to the
    preintegration instead of integrating them again: the same numbers, bit for bit."""
    seq = simulate_thesis(0, rest_s=4.0, segment_s=3.0)
    prob = Problem(seq, SmootherParams(profile=profile, keyframe_rate_hz=7.0))
    gb = GraphBuilder(prob)
    K = prob.n_kf
    own = preintegrate(prob.gyr, prob.dt, prob.kf_idx[:-1], prob.interval_len[:-1], prob.bias_rest,
                       prob.gyro_cov_ct, cov_scale=np.exp(0.02 * gb.pre_bin[:K - 1]))
    for name in ("delta_t", "delta_R", "dR_dbias", "cov"):
        assert np.array_equal(getattr(gb.preint, name), getattr(own, name)), name


def test_keyframes_placed_by_time():
    t = np.arange(0, 10.0, 0.02)  # 50 Hz
    assert np.array_equal(keyframe_indices(t, None, 10.0), np.arange(0, 500, 5))
    assert np.array_equal(keyframe_indices(t, 3, 10.0), np.arange(0, 500, 3))
    t = np.arange(0, 10.0, 1 / 286)
    idx = keyframe_indices(t, None, 10.0)
    grid = np.arange(len(idx)) / 10.0
    assert np.all(np.abs(t[idx] - grid) <= 0.5 / 286 + 1e-12)  # the sample nearest each grid time
    # a 1.05 s gap: no keyframe in it; the first sample after it is one, then the grid resumes
    t = np.concatenate([np.arange(0, 2.0, 0.01), np.arange(3.05, 5.0, 0.01)])
    idx = keyframe_indices(t, None, 10.0)
    assert np.all(np.diff(idx) > 0)
    assert t[idx][19:23] == pytest.approx([1.9, 3.05, 3.1, 3.2])


def test_batch_linearised_factors_need_no_values_of_their_own():
    """The heading and SLAM factors built against the solver's Values equal those built with
    their own per-factor Values (each LinearContainerFactor copies only its keys)."""
    seq = simulate_thesis(0, rest_s=4.0, segment_s=3.0)
    prob = Problem(seq, SmootherParams())
    gb = GraphBuilder(prob)
    R0 = prob.initial_guess()
    values = gtsam.Values()
    for k in range(prob.n_kf):
        values.insert(X(k), gtsam.Rot3(R0[k]))
    ka = np.flatnonzero(prob.aiding)
    own = gb.mag_factors(ka, R0[ka])
    shared = gb.mag_factors(ka, R0[ka], lin_values=values)
    delta = gtsam.VectorValues()
    for k in range(prob.n_kf):
        delta.insert(X(k), np.array([1e-3, -2e-3, 3e-3]))
    pert = values.retract(delta)
    errs = [(f.error(pert), g.error(pert)) for f, g in zip(own, shared)]
    assert np.allclose(*np.array(errs).T, rtol=1e-12)
    assert np.array(errs).max() > 0  # the perturbation moves the heading residuals


@pytest.mark.parametrize("mode", ["batch", "isam2", "fixed_lag"])
def test_result_carries_the_resolved_parameters(mode):
    from fgfusion.graph import smooth
    from fgfusion.graph.params import PROFILES

    seq = simulate_thesis(0, rest_s=4.0, segment_s=3.0)
    res = smooth(seq, SmootherParams(mag_floor_rad=0.02, covariance=False), mode)
    p = res.params
    assert p.profile == "sim"  # "auto" on a simulated sequence
    for k, v in PROFILES["sim"].items():
        if k == "mag_floor_rad":
            assert p.mag_floor_rad == 0.02  # given: wins over the profile
        elif k == "mag_delay_s":
            assert p.mag_delay_s == 0.0
        else:
            assert getattr(p, k) == v, k
    assert p.slam_drift_rad_per_sqrt_s is not None
    assert p.acc_offset in ("level", "none")
    assert p.aiding_every >= 1 and p.rest_s == res.characterisation.window_s
    assert p.mag_declination_rad is not None
    if mode == "fixed_lag":
        assert p.lookahead_s == pytest.approx(min(1.0, 0.5 * p.lag_s))
    if mode != "batch":
        assert p.update_every >= 1
    # the resolved parameters reproduce the result
    again = smooth(seq, p, mode)
    assert np.allclose(again.keyframe_quat_wxyz, res.keyframe_quat_wxyz, atol=1e-9)


def test_keyframe_averages_equal_a_per_sample_reference():
    """kf_acc / kf_mag (vectorised over all samples) against a plain loop with scipy rotations:
    the samples of (t_{k-1}, t_k] turned into X_k's frame by the gyro and averaged."""
    from scipy.spatial.transform import Rotation

    seq = simulate_thesis(2, rest_s=3.0, segment_s=2.0)
    prob = Problem(seq, SmootherParams(profile="sim", keyframe_rate_hz=7.0, aiding_every=1))
    b = prob.bias_rest
    steps = Rotation.from_rotvec((prob.gyr - b) * prob.dt[:, None])  # sample i: [t_i, t_i+1]
    for k in (1, 2, prob.n_kf // 2, prob.n_kf - 1):
        i0, i1 = prob.kf_idx[k - 1], prob.kf_idx[k]
        acc, mag = [], []
        for i in range(i0 + 1, i1 + 1):
            turn = Rotation.identity()  # body at t_i -> body at t_k: the steps i .. i1-1, inverted
            for j in range(i, i1):
                turn = turn * steps[j]
            acc.append(turn.inv().apply(prob.acc[i]))
            mag.append(turn.inv().apply(prob.mag[i]))
        assert prob.kf_count[k] == i1 - i0
        assert np.allclose(prob.kf_acc[k], np.mean(acc, axis=0), atol=1e-9)
        assert np.allclose(prob.kf_mag[k], np.mean(mag, axis=0), atol=1e-9)


@pytest.mark.parametrize("options", [dict(profile="real"), dict(profile="real", keyframe_rate_hz=50.0),
                                     dict(profile="sim", use_mag=False)])
def test_initial_guess_equals_the_filter_with_both_corrections_in_turn(options):
    """The initial guess (a tilt-only pass, then a scalar heading recursion: the magnetometer's
    turns about the vertical commute with the tilt corrections) against the complementary filter
    written out: per keyframe the gyro step, the accelerometer's tilt correction, then the
    magnetometer's heading correction, with scipy rotations (the gate's reference dip from a
    tilt-only run of the same loop)."""
    from scipy.spatial.transform import Rotation

    seq = simulate_thesis(1, rest_s=3.0, segment_s=2.0)
    prob = Problem(seq, SmootherParams(**options))
    got = prob.initial_guess()
    up, g, every = prob.up, prob.p.init_gain, prob.aid_every
    dR = Rotation.from_quat(prob.kf_step_q[:, [1, 2, 3, 0]])

    def reference(use_mag, gate):
        R = Rotation.from_matrix(prob.initial_orientation(prob.kf_grav[0], None))
        k_m = int(np.argmax(prob.kf_mag_count > 0)) if use_mag else 0
        if use_mag and prob.kf_mag_count[k_m]:
            h = R.apply(prob.kf_mag[k_m])
            R = Rotation.from_rotvec([0.0, 0.0, prob.psi_ref - np.arctan2(h[1], h[0])]) * R
        out = [R.as_matrix()]
        for k in range(1, prob.n_kf):
            R = R * dR[k - 1]
            if k % every == 0:
                if abs(prob.kf_acc_norm[k] - G) < 0.1 * G:
                    a = R.apply(prob.kf_grav[k] / np.linalg.norm(prob.kf_grav[k]))
                    ax = np.cross(a, up)
                    s = np.linalg.norm(ax)
                    if s > 1e-12:
                        R = Rotation.from_rotvec(ax / s * g * np.arctan2(s, a @ up)) * R
                if use_mag and prob.mag_aiding[k] and (gate is None or gate[k]):
                    h = R.apply(prob.kf_mag[k])
                    e = (prob.psi_ref - np.arctan2(h[1], h[0]) + np.pi) % (2 * np.pi) - np.pi
                    R = Rotation.from_rotvec([0.0, 0.0, g * e]) * R
            out.append(R.as_matrix())
        return np.array(out)

    gate = None
    if prob.use_mag and (prob.p.mag_gate_norm or prob.p.mag_gate_dip_rad):
        tilt = reference(False, None)
        ka = np.flatnonzero(prob.mag_aiding)
        assert prob.mag_dip_ref == pytest.approx(np.median(prob.mag_dip(tilt[ka], ka)), abs=1e-12)
        gate = np.zeros(prob.n_kf, bool)
        gate[ka] = prob.mag_gate(tilt[ka], ka)
        assert 0 < gate[ka].sum()
    want = reference(prob.use_mag, gate)
    assert np.abs(got - want).max() < 1e-9
    assert np.abs(got - got[0]).max() > 0.5  # the filter turned
