"""The compiled fusion loop (``run_fusion(backend="compiled")``) against the readable reference
(``backend="python"``, step by step on AhrsEkf objects): same numbers for every model and the
option paths (exact step, gyro noise, norm modes, invariant pitch, ρ modes, a missing compass,
nothing measured, tracking lost), on a short simulated thesis experiment with irregular time
steps and gaps."""

import numpy as np
import pytest

from fgfusion.methods import fusion as mf
from fgfusion.sim.thesis import simulate_thesis
from kalman_baseline import fusion as kf

# no skip without the kernels: gcc is part of the supported setup (kalman_baseline.kernels)


@pytest.fixture(scope="module")
def inputs():
    # 3 s rest, then roll, pitch, yaw in 3-s segments: 12 s at 50 Hz
    seq = simulate_thesis(2, rest_s=3.0, segment_s=3.0)
    prep = mf.prepare(seq)
    a = prep.ahrs_inputs
    z = a["z"].copy()
    z[::5, 2] = np.nan  # no compass at every fifth sample: the partial-measurement paths
    z[::31] = np.nan  # nothing measured
    idx = prep.schedule.index.copy()
    idx[300:340] = -1  # tracking lost for 0.8 s
    # irregular steps (±25 %) and two gaps (0.5 s, 2 s) without IMU samples
    n = len(z)
    dts = 0.02 * np.random.default_rng(7).uniform(0.75, 1.25, n - 1)
    dts[n // 3], dts[2 * n // 3] = 0.5, 2.0
    return a["gyr_deg_s"], dts, z, a["params"], prep.slam, idx


CASES = [(m, {}, {}) for m in kf.MODELS] + [
    ("t2t", {}, {"rho_mode": "diagonal"}),
    ("t2t", {}, {"rho_mode": "matrix", "rho": 0.3}),
    # one ρ per step (rho="estimate", kalman_baseline.fusion.matched_rho)
    ("t2t", {}, {"rho_mode": "matrix", "rho": "ramp"}),
    # ρ as a function of t2t's two filters' tracks (rho="estimate": one run of them for both)
    ("t2t", {}, {"rho_mode": "matrix", "rho": "matched", "heading_noise": "gyro"}),
    ("t2t-exact", {"exact_step": True, "quat_noise": "gyro"}, {}),
    ("mtf", {"exact_step": True, "quat_noise": "gyro"}, {}),
    ("augmented", {"norm": "renormalize", "invariant_pitch": True}, {}),
    ("mmse", {"norm": "none"}, {}),
    ("convex", {"invariant_pitch": True, "quat_noise": "gyro"}, {}),
    ("slam", {"exact_step": True}, {}),
    # the heading noise of an AHRS without a compass (issue 31): filter 1 of ahrs / t2t / convex
    ("t2t", {}, {"rho_mode": "matrix", "heading_noise": "gyro"}),
    ("t2t-exact", {}, {"heading_noise": "gyro"}),
    ("convex", {"quat_noise": "gyro"}, {"heading_noise": "gyro"}),
    ("ahrs", {}, {"heading_noise": "gyro"}),
    ("mtf", {}, {"heading_noise": "gyro"}),
]


@pytest.mark.parametrize("model,param_changes,options", CASES,
                         ids=[f"{m}-{'-'.join(map(str, {**p, **o}.values())) or 'default'}" for m, p, o in CASES])
def test_compiled_fusion_equals_reference(inputs, model, param_changes, options):
    gyr, dt, z, params, slam, idx = inputs
    p = params.replace(**param_changes)
    if options.get("heading_noise") == "gyro":
        options = {**options, "heading_noise": kf.open_loop_heading_noise(np.r_[0.0, np.cumsum(dt)], p)}
    if options.get("rho") == "ramp":
        options = {**options, "rho": np.linspace(0.0, 0.9, len(z))}
    if isinstance(options.get("rho"), str) and options["rho"] == "matched":
        # the ρ each backend's own filters give (their tracks differ by rounding): the fixed ramp
        # where those filters' covariances agree, so the two runs fuse with the same ρ
        options = {**options, "rho": lambda t1, t2: np.linspace(0.0, 0.9, len(z)) * (
            np.isfinite(t1["rot_cov"]).all() and np.isfinite(t2["rot_cov"]).all())}
    ref = kf.run_fusion(model, gyr, dt, z, p, slam, idx, backend="python", **options)
    out = kf.run_fusion(model, gyr, dt, z, p, slam, idx, backend="compiled", **options)
    # to rounding, amplified after a gap: the first update after 2 s of prediction has a gain near
    # H⁻¹ (P ≫ R), where the kernels' Cholesky and the reference's LU differ by ~1e-9 relative
    np.testing.assert_allclose(out["x"], ref["x"], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(out["quat"], ref["quat"], rtol=0, atol=1e-9)
    for key in ("P", "rot_cov", "quat_cov_trace"):
        scale = np.abs(ref[key]).max()
        np.testing.assert_allclose(out[key], ref[key], rtol=1e-7, atol=1e-9 * scale, err_msg=key)
    np.testing.assert_array_equal(out["cov_clipped"], ref["cov_clipped"])
    np.testing.assert_array_equal(out["slam_used"], ref["slam_used"])


def test_backend_and_rho_mode_are_checked(inputs):
    gyr, dt, z, params, slam, idx = inputs
    with pytest.raises(ValueError, match="backend"):
        kf.run_fusion("mtf", gyr, dt, z, params, slam, idx, backend="fortran")
    for backend in ("python", "compiled"):
        with pytest.raises(ValueError, match="rho_mode"):
            kf.run_fusion("t2t", gyr, dt, z, params, slam, idx, rho_mode="cubic", backend=backend)
        for bad in (1.5, np.zeros(3), np.full(len(z), np.nan)):
            with pytest.raises(ValueError, match="rho"):
                kf.run_fusion("t2t", gyr, dt, z, params, slam, idx, rho=bad, backend=backend)


def test_euler_covariance_broadcasts_as_per_sample():
    rng = np.random.default_rng(4)
    roll, pitch = rng.uniform(-3, 3, 20), rng.uniform(-1.4, 1.4, 20)
    a = rng.normal(size=(20, 3, 3))
    cov = a @ np.swapaxes(a, 1, 2)
    batch = kf.euler_cov_from_rotation_cov(cov, roll, pitch)
    for i in range(20):
        J = kf.euler_rate_jacobian(roll[i], pitch[i])
        assert J.shape == (3, 3)
        np.testing.assert_allclose(batch[i], J @ cov[i] @ J.T, rtol=1e-12, atol=1e-14)
