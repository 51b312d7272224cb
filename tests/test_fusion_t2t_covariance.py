"""Why fuse-t2t's fused covariance went indefinite on the main job (issue 31.4), and that the default
no longer does.

4.8's fused covariance is the covariance of ``x1 + W (x2 − x1)``, which is positive semi-definite
whenever the joint covariance ``[[P1, P12], [P21, P2]]`` of the two tracks is. So an indefinite 4.8
means an invalid P12: here the thesis's element-wise approximation (4.10), ``ρ √(P1 ∘ P2)``, applied
to the AHRS filter's covariance, whose bias and attitude errors are strongly correlated (the thesis
found its covariances diagonal, ch. 5, where 4.10 is valid). The matrix form ``ρ P1^½ P2^½``
equals 4.10 for diagonal covariances and is always valid: the default of ``fuse-t2t``."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from fgfusion import estimators
from fgfusion.methods import fusion as mf
from fgfusion.sim import simulate_thesis
from kalman_baseline import fusion as kf


@pytest.fixture(scope="module")
def tracks():
    """The two independent filters of the track-to-track models on sim:thesis seed 0 (the README
    main job): the AHRS filter and the SLAM filter, with their 6-D error-state covariances."""
    seq = simulate_thesis(0)
    inp = mf.prepare(seq)
    a = inp.ahrs_inputs
    run = lambda m: kf.run_fusion(m, a["gyr_deg_s"], a["dt"], a["z"], a["params"], inp.slam,  # noqa: E731
                                  inp.schedule.index)
    o1, o2 = run("ahrs"), run("slam")
    P61 = np.array([kf.to_error_state(x, P, x[3:])[1] for x, P in zip(o1["x"], o1["P"], strict=True)])
    P62 = np.array([kf.to_error_state(x, P, x[3:])[1] for x, P in zip(o2["x"], o2["P"], strict=True)])
    return seq, P61[::7], P62[::7]


def _joint_min_eig(P1, P2, P12):
    J = np.block([[P1, P12], [P12.T, P2]])
    w = np.linalg.eigvalsh(0.5 * (J + J.T))
    return w.min() / w.max()


def _fused_min_eig(P1, P2, P12):
    _, P = kf.t2t_fuse(np.zeros(6), P1, np.zeros(6), P2, P12)
    w = np.linalg.eigvalsh(P)
    return w.min() / w.max()


def test_elementwise_4_10_is_an_invalid_cross_covariance_where_4_8_goes_indefinite(tracks):
    _, P61, P62 = tracks
    bad_fused = bad_joint_at_bad_fused = 0
    for P1, P2 in zip(P61, P62, strict=True):
        C = kf.rho_cross_covariance(P1, P2, 0.4)
        if _fused_min_eig(P1, P2, C) < -1e-9:
            bad_fused += 1
            bad_joint_at_bad_fused += _joint_min_eig(P1, P2, C) < -1e-12
    assert bad_fused > 0.05 * len(P61)  # the printed formula on this filter's P: often invalid
    assert bad_joint_at_bad_fused == bad_fused  # always because the joint covariance is invalid


def test_matrix_form_of_4_10_is_valid_and_equals_it_for_diagonal_covariances(tracks):
    _, P61, P62 = tracks
    for P1, P2 in zip(P61, P62, strict=True):
        C = kf.rho_cross_covariance_matrix(P1, P2, 0.4)
        assert _joint_min_eig(P1, P2, C) > -1e-12
        assert _fused_min_eig(P1, P2, C) > -1e-9
    rng = np.random.default_rng(5)
    D1, D2 = np.diag(rng.uniform(0.1, 2, 6)), np.diag(rng.uniform(0.1, 2, 6))
    np.testing.assert_allclose(kf.rho_cross_covariance_matrix(D1, D2, 0.4), kf.rho_cross_covariance(D1, D2, 0.4),
                               rtol=1e-12, atol=1e-15)


def test_fuse_t2t_default_clips_no_step_on_the_main_job(tracks, caplog):
    """Failed before the fix: 676 of 3251 steps clipped and the warning printed."""
    seq, _, _ = tracks
    with caplog.at_level(logging.WARNING, logger="fgfusion.methods.fusion"):
        track = estimators.run("fuse-t2t", seq)
    assert not track.extras["cov_clipped"].any()
    assert "indefinite" not in caplog.text
    # the printed formula stays one option away, flagged as before
    with caplog.at_level(logging.WARNING, logger="fgfusion.methods.fusion"):
        printed = estimators.run("fuse-t2t", seq, rho_mode="elementwise")
    assert printed.extras["cov_clipped"].sum() > 300 and "indefinite" in caplog.text


def _correlated_tracks(rho, scale2, n=40000, seed=3):
    """Two tracks' errors drawn jointly Gaussian with 4.10's matrix-form cross-covariance ρ P1^½ P2^½
    (an independent draw: numpy's multivariate normal), as run_fusion outputs (quat, rot_cov)."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    P1 = 1e-4 * (A @ A.T + np.eye(3))
    B = rng.normal(size=(3, 3))
    P2 = scale2 * 1e-4 * (B @ B.T + np.eye(3))
    C = rho * kf._sqrtm_psd(P1) @ kf._sqrtm_psd(P2)
    joint = np.block([[P1, C], [C.T, P2]])
    e = rng.multivariate_normal(np.zeros(6), joint, size=n)
    truth = Rotation.random(n, random_state=seed)

    def track(err, P):
        q = (truth * Rotation.from_rotvec(err)).as_quat()[:, [3, 0, 1, 2]]
        return {"quat": q, "rot_cov": np.broadcast_to(P, (n, 3, 3))}
    return track(e[:, :3], P1), track(e[:, 3:], P2)


@pytest.mark.parametrize("rho,scale2", [(0.0, 1.0), (0.3, 1.0), (0.6, 4.0), (0.85, 0.5)])
def test_matched_rho_recovers_the_correlation_of_two_tracks(rho, scale2):
    t1, t2 = _correlated_tracks(rho, scale2)
    used = np.zeros(len(t1["quat"]), bool)
    used[100:] = True
    r = kf.matched_rho(t1, t2, used, tau_steps=4000.0)
    assert (r[:100] == 0).all()  # before the SLAM filter's first correction: nothing to match
    tail = r[20000:]
    assert abs(np.median(tail) - rho) < 0.05, (np.median(tail), rho)
    assert (r >= 0).all() and (r <= kf.RHO_MAX).all()


def test_matched_rho_is_zero_for_tracks_more_apart_than_their_covariances_allow():
    t1, t2 = _correlated_tracks(0.0, 1.0)
    # both tracks claim a tenth of their real error variance (the all-real streams: 10-25x)
    t1["rot_cov"], t2["rot_cov"] = 0.1 * t1["rot_cov"], 0.1 * t2["rot_cov"]
    r = kf.matched_rho(t1, t2, np.ones(len(t1["quat"]), bool), tau_steps=2000.0)
    assert (r[2000:] == 0).all()


def test_matched_rho_is_causal():
    t1, t2 = _correlated_tracks(0.3, 1.0, n=6000)
    used = np.ones(6000, bool)
    full = kf.matched_rho(t1, t2, used, tau_steps=500.0)
    cut = kf.matched_rho({k: v[:3000] for k, v in t1.items()}, {k: v[:3000] for k, v in t2.items()},
                         used[:3000], tau_steps=500.0)
    np.testing.assert_array_equal(full[:3000], cut)


def test_rho_auto_keeps_the_thesis_value_with_a_magnetometer_and_names_it(tracks):
    seq, _, _ = tracks
    auto = estimators.run("fuse-t2t", seq)
    assert "rho 0.4, the thesis's (auto: magnetometer)" in auto.alignment.summary()
    given = estimators.run("fuse-t2t", seq, rho=0.4)
    np.testing.assert_array_equal(auto.quat_wxyz, given.quat_wxyz)
    assert "rho 0.4 (given)" in given.alignment.summary()
    est = estimators.run("fuse-t2t", seq, rho="estimate")
    assert "rho estimated (given)" in est.alignment.summary()
    with pytest.raises(ValueError, match="rho must be"):
        estimators.run("fuse-t2t", seq, rho="guess")


def test_an_estimated_rho_runs_the_two_filters_once_for_it_and_the_fusion(tracks, monkeypatch):
    """rho="estimate": matched_rho reads t2t's two filters (the ahrs and slam models), and the
    fusion reuses them: two filter loops per run, not four (issue 32: the ρ pass and the fusion
    each ran both), with the result of the two-pass form (ρ from the filters' tracks, then t2t
    with that ρ per step) bit for bit."""
    from kalman_baseline import kernels
    seq, _, _ = tracks
    inp = mf.prepare(seq)
    a = inp.ahrs_inputs
    hq = kf.open_loop_heading_noise(seq.imu.t, a["params"])
    used = inp.schedule.index >= 0
    run = lambda m, **kw: kf.run_fusion(m, a["gyr_deg_s"], a["dt"], a["z"], a["params"], inp.slam,  # noqa: E731
                                        inp.schedule.index, rho_mode="matrix", **kw)
    rho = kf.matched_rho(run("ahrs", heading_noise=hq), run("slam"), used, 500.0)
    assert rho.max() > 0.1  # a ρ that matters: the fixed-ρ path below differs from ρ = 0
    two_pass = run("t2t", rho=rho, heading_noise=hq)
    loops = []
    real = kernels.fusion_loop
    monkeypatch.setattr(kernels, "fusion_loop", lambda model, *args: (loops.append(model), real(model, *args))[1])
    one_pass = run("t2t", rho=lambda t1, t2: kf.matched_rho(t1, t2, used, 500.0), heading_noise=hq)
    assert loops == [kf.MODELS.index("ahrs"), kf.MODELS.index("slam")]
    np.testing.assert_array_equal(one_pass["rho"], rho)
    for key in ("x", "P", "rot_cov", "cov_clipped"):
        np.testing.assert_array_equal(one_pass[key], two_pass[key], err_msg=key)
    assert np.abs(one_pass["x"] - run("t2t", rho=0.0, heading_noise=hq)["x"]).max() > 1e-9
    # the method: its ρ named with the summary of what the run estimated
    est = estimators.run("fuse-t2t", seq, rho="estimate")
    assert "rho estimated (given): median" in est.alignment.summary()
