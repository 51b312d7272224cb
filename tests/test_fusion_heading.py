"""The heading of an AHRS without a compass in the track-to-track models (issue 31.2): its variance
grows as the gyro's integrated bias says, on the rotation about the navigation vertical only, so
4.7–4.8 hand the heading to the SLAM; with a compass nothing changes (the thesis's set-up)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import estimators
from fgfusion.methods import fusion as mf
from fgfusion.sim import simulate_thesis
from kalman_baseline import fusion as kf
from kalman_baseline.ahrs_ekf import AhrsEkf, AhrsEkfParams


def test_open_loop_heading_variance_matches_an_integrated_random_bias():
    """v(t) = σ_b0² t² + σ_bw² t³/3: Monte Carlo of ∫ b dt with b(0) ~ N(0, σ_b0²) and a random walk."""
    p = AhrsEkfParams.thesis(bias_walk="characterised", bias_walk_deg_s_sqrt_s=0.5, dt=0.01)
    p = p.replace(P0=np.diag([0.3**2] * 3 + [1e-3] * 4))
    t = np.arange(0, 20.0 + 1e-9, 0.01)
    v = np.r_[0.0, np.cumsum(kf.open_loop_heading_noise(t, p))]
    rng = np.random.default_rng(2)
    m = 4000
    sb0, sbw = np.radians(0.3), np.radians(0.5)
    b = sb0 * rng.normal(size=(m, 1)) + np.cumsum(sbw * np.sqrt(0.01) * rng.normal(size=(m, len(t))), axis=1)
    psi = np.concatenate([np.zeros((m, 1)), np.cumsum(b * 0.01, axis=1)[:, :-1]], axis=1)  # ∫₀ᵗ b, left sums
    for k in (500, 1000, 2000):
        assert v[k] == pytest.approx(np.var(psi[:, k]), rel=0.08)


def test_heading_noise_is_added_about_the_navigation_vertical_only():
    p = AhrsEkfParams.thesis()
    f = AhrsEkf(p, backend="python")
    q = Rotation.from_euler("ZYX", [0.7, 0.4, -0.3])
    f.x[3:] = np.roll(q.as_quat(), 1)
    f.P = np.zeros((7, 7))
    kf._add_heading_noise(f, 0.01)
    out = kf._fusion_outputs(f.x[None], f.P[None], np.zeros(1, bool), np.zeros(1, bool), "python")
    R = q.as_matrix()
    nav = R @ out["rot_cov"][0] @ R.T  # body-frame (right) perturbation -> navigation frame
    np.testing.assert_allclose(nav, np.diag([0.0, 0.0, 0.01]), atol=1e-12)
    assert abs(f.P[3:, 3:] @ f.x[3:]).max() < 1e-15  # stays on the unit sphere's tangent


@pytest.fixture(scope="module")
def no_compass():
    """sim:thesis seed 1 without its magnetometer, the AHRS inputs with a gyro bias step of 0.3 °/s
    after the rest (which the SLAM filter corrects through the SLAM's yaw and the AHRS filter cannot
    see in its heading), and the AHRS's bias prior at 1 °/s."""
    seq = simulate_thesis(1)
    seq = replace(seq, imu=replace(seq.imu, mag=None))
    inp = mf.prepare(seq)
    a = inp.ahrs_inputs
    gyr = np.array(a["gyr_deg_s"], dtype=float)
    gyr[seq.imu.t > seq.imu.t[0] + 25.0] += 0.3
    P0 = np.array(a["params"].P0, dtype=float)
    P0[:3, :3] = np.eye(3)
    return seq, inp, gyr, a["params"].replace(P0=P0)


def _heading(q):
    from fgfusion import rotations as rot
    return np.unwrap(rot.euler_zyx(q)[:, 2])


def _nav_heading_var(out, late):
    from kalman_baseline import quaternion as qm
    R = np.array([qm.dcm(q) for q in out["quat"][late]])  # C_nb: its third row is e_z in the body
    return np.einsum("ni,nij,nj->n", R[:, 2, :], out["rot_cov"][late], R[:, 2, :])


@pytest.mark.parametrize("model", ["t2t", "t2t-exact", "convex"])
def test_without_a_compass_the_track_models_hand_the_heading_to_the_slam(no_compass, model):
    """heading="gyro": the AHRS filter's heading variance grown by its gyro's bias uncertainty, so
    4.7–4.8 take the SLAM's heading; the faithful filter's own tilt updates shrink its heading
    variance far below that growth (they read the vertical bias through the tilt), which is why
    the extension exists."""
    seq, inp, gyr, params = no_compass
    a = inp.ahrs_inputs
    hq = kf.open_loop_heading_noise(seq.imu.t, params)
    run = lambda m, h: kf.run_fusion(m, gyr, a["dt"], a["z"], params, inp.slam, inp.schedule.index,  # noqa: E731
                                     rho_mode="matrix", heading_noise=h)
    ahrs = run("ahrs", hq)
    slam_filter, ahrs_filter = _heading(run("slam", None)["quat"]), _heading(ahrs["quat"])
    fused = _heading(run(model, hq)["quat"])
    late = seq.imu.t > seq.imu.t[-1] - 10.0
    gap = np.degrees(np.abs(ahrs_filter - slam_filter)[late]).mean()
    assert gap > 2.0  # the AHRS filter's heading has drifted away from the SLAM filter's
    assert np.degrees(np.abs(fused - slam_filter)[late]).mean() < 0.05 * gap  # the fused heading is the SLAM's
    v = np.r_[0.0, np.cumsum(hq)][late]  # the open-loop growth σ_b0² t² + σ_bw² t³/3
    faithful = _nav_heading_var(run("ahrs", None), late)
    assert np.all(faithful < 0.1 * v)
    assert np.all(_nav_heading_var(ahrs, late) > 3.0 * faithful)


def test_with_a_compass_nothing_changes():
    seq = simulate_thesis(0)
    a = estimators.run("fuse-convex", seq)
    b = estimators.run("fuse-convex", seq, heading="faithful")
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    assert "heading: faithful (auto: magnetometer)" in a.alignment.summary()
    hq, how = mf.resolve_heading(seq, "auto", "mtf", None)
    assert hq is None and how == ""
