"""The compiled kernels (kalman_baseline.kernels, the implementation) against the numpy reference
(ahrs_ekf.AhrsEkf's methods, fusion.run_fusion's reference path) on non-uniform time steps, gaps,
missing components and every option; the dense algebra against numpy's LAPACK.

Equal means to rounding: the kernels solve S by Cholesky where the reference uses LU, so the
states agree to ~1e-13 relative, far below any modelling effect (a swapped sign, a missing Δt or
a factor of two moves them by whole percent)."""

import numpy as np
import pytest

from fgfusion.sim.thesis import simulate_thesis
from kalman_baseline import _build, kernels
from kalman_baseline import ahrs_ekf as E
from kalman_baseline import fusion as kf

# no skip without the kernels: gcc is part of the supported setup, so a missing library fails here
RTOL = 1e-12


def _dts(rng, n, base=0.02):
    """Jittered steps (±25 %) with two gaps: 0.5 s and 2 s without samples."""
    dts = base * rng.uniform(0.75, 1.25, n - 1)
    dts[n // 3] = 0.5
    dts[2 * n // 3] = 2.0
    return dts


EKF_OPTIONS = [{}, {"exact_step": True}, {"quat_noise": "gyro"}, {"exact_step": True, "quat_noise": "gyro"},
               {"norm": "renormalize"}, {"norm": "none", "invariant_pitch": True},
               {"invariant_pitch": True}, {"nis_gate": 2.0},
               {"nis_gate": 2.0, "nis_mode": "reject"},
               {"nis_gate": 1.0, "nis_mode": "reject", "nis_gate_reset_samples": 3},
               {"bias_walk": "characterised", "quat_noise": "gyro", "nis_gate": 0.5}]


def _close(actual, desired, what):
    scale = max(1.0, float(np.nanmax(np.abs(desired))))
    np.testing.assert_allclose(actual, desired, rtol=RTOL, atol=1e-12 * scale, err_msg=what)


@pytest.mark.parametrize("opts", EKF_OPTIONS, ids=lambda o: "-".join(f"{k}={v}" for k, v in o.items()) or "thesis")
def test_compiled_loop_equals_numpy_steps_on_irregular_time(opts):
    rng = np.random.default_rng(2)
    n = 400
    gyr = rng.normal(0, 30, (n, 3))
    z = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    z[::7, 2] = np.nan  # no compass
    z[::23] = np.nan  # nothing measured
    z[50:60, 0] = np.nan  # no inclinometer roll for a while
    p = E.AhrsEkfParams.thesis(**opts)
    dts = _dts(rng, n)
    a = E.run(gyr, dts, z, p, backend="compiled")
    b = E.run(gyr, dts, z, p, backend="python")
    for key in ("x", "bias_var", "quat_cov_trace", "rot_cov"):
        _close(a[key], b[key], key)
    np.testing.assert_array_equal(a["accepted"], b["accepted"])
    np.testing.assert_array_equal(np.isnan(a["nis"]), np.isnan(b["nis"]))
    _close(np.nan_to_num(a["nis"]), np.nan_to_num(b["nis"]), "nis")
    np.testing.assert_array_equal(np.isnan(a["innovation"]), np.isnan(b["innovation"]))
    _close(np.nan_to_num(a["innovation"]), np.nan_to_num(b["innovation"]), "innovation")
    if "nis_gate" in opts:  # the gate really acted on this input
        assert (b["nis"] > opts["nis_gate"] * 3).any()


@pytest.mark.parametrize("opts", EKF_OPTIONS, ids=lambda o: "-".join(f"{k}={v}" for k, v in o.items()) or "thesis")
def test_compiled_steps_equal_the_numpy_steps(opts):
    """AhrsEkf(backend="compiled").predict/update against the numpy methods, step by step, with
    missing components, a caller-supplied R, irregular steps and a caller-written state."""
    rng = np.random.default_rng(5)
    n = 200
    gyr = rng.normal(0, 30, (n, 3))
    z = np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0)
    z[::6, 2] = np.nan
    z[::17] = np.nan
    dts = _dts(rng, n + 1)
    p = E.AhrsEkfParams.thesis(**opts)
    a, b = E.AhrsEkf(p, backend="python"), E.AhrsEkf(p, backend="compiled")
    R2 = np.diag([1e-4, 2e-4, 5e-4])
    for k in range(n):
        a.predict(gyr[k], dts[k])
        b.predict(gyr[k], dts[k])
        R = R2 if k % 3 == 0 else None
        nu_a, nu_b = a.update(z[k], R), b.update(z[k], R)
        np.testing.assert_array_equal(np.isnan(nu_b), np.isnan(nu_a))
        _close(np.nan_to_num(nu_b), np.nan_to_num(nu_a), "innovation")
        assert (a.last_accepted, a._rejects) == (b.last_accepted, b._rejects)
        if np.isfinite(a.last_nis):
            np.testing.assert_allclose(b.last_nis, a.last_nis, rtol=1e-9)
        _close(b.x, a.x, "x")
        _close(b.P, a.P, "P")
        if k == n // 2:  # the state is public: a caller may overwrite it
            a.x = b.x = [0.1, -0.2, 0.3, 0.9, 0.1, 0.0, 0.2]


# the fusion loop against its reference on irregular steps and gaps: tests/test_fusion_fast.py


# -- the dense algebra against LAPACK (numpy) --------------------------------------------------
def _spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 3, 6, 7])
def test_cholesky_solve_and_jacobi_eigh_match_lapack(n):
    rng = np.random.default_rng(n)
    S = _spd(rng, n)
    L = kernels.cholesky(S, n)
    assert L is not None
    np.testing.assert_allclose(L[:n, :n], np.linalg.cholesky(S), rtol=1e-12, atol=1e-12)
    B = rng.normal(size=(4, n))
    X = kernels.chol_solve_rows(L, B)
    np.testing.assert_allclose(X, np.linalg.solve(S, B.T).T, rtol=1e-10, atol=1e-12)
    assert kernels.cholesky(-S, n) is None
    # a rank-deficient, indefinite symmetric matrix for the eigendecomposition
    U = np.linalg.qr(rng.normal(size=(n, n)))[0]
    lam = np.linspace(-2.0, 3.0, n)
    lam[: n // 3] = 0.0
    M = (U * lam) @ U.T
    w, V = kernels.eigh_jacobi(M)
    np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(M), atol=1e-12)
    np.testing.assert_allclose((V * w) @ V.T, M, atol=1e-12)
    np.testing.assert_allclose(V.T @ V, np.eye(n), atol=1e-12)
    Pi = kernels.pinv_sym(M, 1e-12)
    np.testing.assert_allclose(Pi, np.linalg.pinv(M, rcond=1e-12, hermitian=True), atol=1e-10)


# -- an innovation covariance that is not positive definite (issue 23, item 8) -----------------
def _short_run(n=40, seed=3):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 20, (n, 3)), 0.02 * np.ones(n - 1), np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)


def test_an_indefinite_innovation_covariance_is_solved_as_numpy_does():
    """A negative variance in R makes S = H P Hᵀ + R indefinite: no Cholesky factor exists, the
    reference's np.linalg.solve still solves; the kernel must give the same numbers (it used the
    stale factor of an earlier step)."""
    gyr, dts, z = _short_run()
    p = E.AhrsEkfParams.thesis()
    p.R = np.diag([1e-4, -1.0, 1e-4])
    a = E.run(gyr, dts, z, p, backend="compiled")
    b = E.run(gyr, dts, z, p, backend="python")
    for key in ("x", "quat_cov_trace", "nis"):
        _close(a[key], b[key], key)
    # and the fusion's own solves (the MMSE's R1 + R2, the augmented stack) on such a SLAM noise
    m = len(z)
    R_bad = np.broadcast_to(np.diag([-2e-3, 1e-4, 1e-4]), (m, 3, 3)).copy()
    meas = kf.SlamMeasurements(z + 0.01, R_bad, R_bad.copy())
    idx = np.arange(m)
    q = E.AhrsEkfParams.thesis()
    for model in ("augmented", "mmse"):
        fa = kf.run_fusion(model, gyr, dts, z, q, meas, idx, backend="compiled")
        fb = kf.run_fusion(model, gyr, dts, z, q, meas, idx, backend="python")
        _close(fa["x"], fb["x"], model)


def test_a_singular_innovation_covariance_raises_as_numpy_does():
    gyr, dts, z = _short_run()
    p = E.AhrsEkfParams.thesis()
    p.R = np.zeros((3, 3))
    p.P0 = np.zeros((7, 7))  # S = H P Hᵀ + R = 0 at the first update
    with pytest.raises(np.linalg.LinAlgError):
        E.run(gyr, dts, z, p, backend="python")
    with pytest.raises(np.linalg.LinAlgError):
        E.run(gyr, dts, z, p, backend="compiled")


def test_gauss_solve_matches_lapack_on_an_indefinite_matrix():
    rng = np.random.default_rng(4)
    for n in (1, 3, 6, 7):
        S = rng.normal(size=(n, n))
        S = S + S.T  # symmetric, indefinite
        B = rng.normal(size=(5, n))
        X = kernels.gauss_solve_rows(S, B)
        np.testing.assert_allclose(X, np.linalg.solve(S, B.T).T, rtol=1e-10, atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        kernels.gauss_solve_rows(np.zeros((3, 3)), B[:, :3])


def test_a_gate_must_be_positive():
    with pytest.raises(ValueError, match="nis_gate"):
        E.AhrsEkfParams.thesis(nis_gate=0.0)




# -- where the compiled kernels come from (issue 32, items 4-5) ---------------------------------
def _source_copy(tmp_path):
    src = tmp_path / "src" / "_kernels.c"
    src.parent.mkdir()
    src.write_bytes(_build.SOURCE.read_bytes())
    return src


def test_a_source_tree_builds_its_library_once_and_finds_it_afterwards(tmp_path):
    src = _source_copy(tmp_path)
    first = kernels.load([tmp_path / "lib"], source=src)
    assert first.how == "built" and first.available and first.build_s > 0
    assert first.path.parent == tmp_path / "lib" and "built now" in first.describe()
    assert first.handle.fgk_work_size() == 12 * 49 + 6 * 7  # kernels.workspace's Work struct
    again = kernels.load([tmp_path / "lib"], source=src)
    assert (again.how, again.path, again.build_s) == ("found", first.path, 0.0)


def test_a_library_built_from_other_source_is_never_loaded(tmp_path):
    src = _source_copy(tmp_path)
    old = kernels.load([tmp_path / "lib"], source=src)
    src.write_text(src.read_text() + "\n/* changed */\n")
    stale = kernels.load([tmp_path / "lib"], build=False, source=src)
    assert not stale.available and "not built" in stale.reason
    new = kernels.load([tmp_path / "lib"], source=src)
    assert new.how == "built" and new.path != old.path
    assert old.path.exists()  # kept: another checkout of the old source may share the folder
    assert kernels.load([tmp_path / "lib"], source=src).path == new.path


def test_a_compiler_error_is_a_reason_not_a_crash(tmp_path):
    src = _source_copy(tmp_path)
    src.write_text(src.read_text() + "\nthis is not C;\n")
    lib = kernels.load([tmp_path / "lib"], source=src)
    assert not lib.available and "failed" in lib.reason and "numpy reference" in lib.describe()


def test_without_a_compiler_the_reference_runs_and_says_so_once(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(_build, "compiler", lambda: None)
    monkeypatch.setattr(kernels, "PACKAGE_DIR", tmp_path / "package")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(kernels, "_library", None)
    with caplog.at_level("WARNING", logger="kalman_baseline.kernels"):
        assert not kernels.available()
        gyr, dts, z = _short_run()
        out = E.run(gyr, dts, z, E.AhrsEkfParams.thesis())
        assert not kernels.available()
    assert out["backend"] == "python"
    told = [r for r in caplog.records if "no compiled kernels" in r.getMessage()]
    assert len(told) == 1 and "no C compiler" in told[0].getMessage()
    with pytest.raises(RuntimeError, match="no C compiler"):
        E.run(gyr, dts, z, E.AhrsEkfParams.thesis(), backend="compiled")


def test_numba_as_a_backend_is_refused_with_its_successor_named():
    gyr, dts, z = _short_run()
    with pytest.raises(ValueError, match="'compiled'"):
        E.run(gyr, dts, z, E.AhrsEkfParams.thesis(), backend="numba")


def test_setup_loads_what_the_runs_use(tmp_path, monkeypatch):
    """From a cold start (no library in this process, none on disk) the registry's one-time
    setup pays the build, so that the timed runs after it build nothing."""
    from fgfusion import estimators
    monkeypatch.setattr(kernels, "PACKAGE_DIR", tmp_path / "package")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(kernels, "_library", None)
    builds = []
    real_build = _build.build
    monkeypatch.setattr(_build, "build", lambda *a, **kw: builds.append(a) or real_build(*a, **kw))
    seq = simulate_thesis(1, rest_s=2.0, segment_s=1.0)
    for name in ("ahrs-ekf", "fuse-mtf"):
        estimators.METHODS[name].run_setup()
    # the setup itself built and loaded it: asked before anything else could (kernels.library()
    # here would build it too, and a setup that did nothing would pass: the review's (0, 0) == (0, 0))
    assert len(builds) == 1 and kernels._library is not None
    lib = kernels.library()
    assert lib.how == "built"
    assert lib.path.parent == tmp_path / "cache" / "fgfusion" / "kernels"  # never into the checkout
    for name in ("ahrs-ekf", "fuse-mtf"):
        estimators.run(name, seq)
    assert len(builds) == 1


def test_every_fusion_model_gives_the_same_rows_on_both_backends():
    """What the reference computes equals what the kernels compute, model by model, on the
    prepared thesis experiment (the path a run without the kernels takes)."""
    from fgfusion.methods import fusion as mf
    seq = simulate_thesis(3, rest_s=4.0, segment_s=3.0)
    inp = mf.prepare(seq)
    a = inp.ahrs_inputs
    ref = E.run(a["gyr_deg_s"], a["dt"], a["z"], a["params"], backend="python")
    np.testing.assert_allclose(inp.ahrs["x"], ref["x"], rtol=1e-10, atol=1e-12)
    for model in kf.MODELS:
        r = kf.run_fusion(model, a["gyr_deg_s"], a["dt"], a["z"], a["params"], inp.slam, inp.schedule.index,
                          backend="python")
        k = kf.run_fusion(model, a["gyr_deg_s"], a["dt"], a["z"], a["params"], inp.slam, inp.schedule.index,
                          backend="compiled")
        assert (r["backend"], k["backend"]) == ("python", "compiled")
        s = np.sign(np.sum(r["quat"] * k["quat"], axis=1))[:, None]
        assert np.degrees(2 * np.linalg.norm(r["quat"] - s * k["quat"], axis=1)).max() < 1e-9, model
        np.testing.assert_array_equal(r["cov_clipped"], k["cov_clipped"])


def test_a_new_build_prunes_the_libraries_of_older_sources(tmp_path, monkeypatch):
    """An editable install builds its library into the package's folder; once the C source changes,
    the new one is built into the user's cache and the package folder's older ones are its own past:
    removed. The shared cache keeps what another checkout may load (used within KEEP_UNUSED_DAYS: a
    load marks its library used) and drops what nobody loaded for longer. Before, every old
    `_kernels-<digest>.so` stayed in both folders (failed before)."""
    import os
    import time

    pkg, cache = tmp_path / "package", tmp_path / "cache" / "fgfusion" / "kernels"
    pkg.mkdir()
    cache.mkdir(parents=True)
    monkeypatch.setattr(kernels, "PACKAGE_DIR", pkg)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    old_here = pkg / f"{_build.PREFIX}0000000000000000{_build.SUFFIX}"  # the editable install's, older source
    in_use = cache / f"{_build.PREFIX}1111111111111111{_build.SUFFIX}"  # another checkout's, loaded yesterday
    stale = cache / f"{_build.PREFIX}2222222222222222{_build.SUFFIX}"  # loaded 30 days ago
    for p in (old_here, in_use, stale):
        p.write_bytes(b"not a library")
    day = 86400.0
    os.utime(in_use, (time.time() - day, time.time() - day))
    os.utime(stale, (time.time() - 30 * day, time.time() - 30 * day))
    lib = kernels.load()
    assert lib.how == "built" and lib.path.parent == cache
    assert not old_here.exists() and not stale.exists()
    assert in_use.exists()
    os.utime(lib.path, (time.time() - 30 * day, time.time() - 30 * day))
    again = kernels.load()
    assert again.how == "found" and time.time() - again.path.stat().st_mtime < day  # marked used


def test_loading_the_package_folders_library_leaves_the_tree_untouched(tmp_path, monkeypatch):
    """An editable install's library lives in the source tree (kalman_baseline/); loading it must
    not write there — the tree stays as the user checked it out (test_cli_files checks that a run
    writes only where told). Only a shared cache's libraries are marked used (their mtime is what
    _build.prune keeps them by); the package folder's are pruned by digest alone. Before, every
    load touched the tree's library (failed before: its mtime moved to the load's time, and the
    fresh-clone CI's test_cli_writes_only_where_told failed on it)."""
    import os
    import time

    pkg, cache = tmp_path / "package", tmp_path / "cache"
    built = _build.build(pkg, shared=False)  # as the editable install's build hook does
    monkeypatch.setattr(kernels, "PACKAGE_DIR", pkg)
    old = time.time() - 30 * 86400.0
    os.utime(built, (old, old))
    lib = kernels.load([pkg, cache])
    assert lib.how == "found" and lib.path == built
    assert abs(built.stat().st_mtime - old) < 1.0
    assert not cache.exists() or not any(cache.iterdir())
