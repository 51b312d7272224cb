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
