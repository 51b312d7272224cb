"""The attitude factor graph on sim:thesis: solver equivalence, consistency, accuracy against the
simulator's hidden truth, causality, variants, frame conventions. Small configurations: seconds."""

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams, online, smooth
from fgfusion.graph.problem import Problem
from fgfusion.sim.thesis import simulate_thesis
from fgfusion.types import ImuData, OrientationTrack, Sequence

DEG = np.pi / 180


def _short(seed=1, **kw):
    return simulate_thesis(seed, rest_s=4.0, segment_s=4.0, **kw)


def _without(seq, slam=False, mag=False):
    imu = seq.imu if not mag else ImuData(seq.imu.t, seq.imu.gyr, seq.imu.acc, None, seq.imu.frame)
    return Sequence(imu, seq.name, seq.nav_frame, None if slam else seq.slam, seq.truth, seq.meta)


@pytest.fixture(scope="module")
def thesis0():
    seq = simulate_thesis(0)
    return seq, smooth(seq, SmootherParams(), "batch")


def test_isam2_final_estimate_equals_batch():
    seq = _short(1)
    # (the same graph in both: the batch's default heading walk of the SLAM world set alike)
    p = SmootherParams(isam2_final_relinearize=True, n_outer=5, isam2_relinearize_threshold=1e-5,
                       slam_heading_walk_rad_per_sqrt_s=0.0)
    b = smooth(seq, p, "batch")
    i = smooth(seq, p, "isam2")
    d = np.degrees(rot.angle_between(b.final_keyframe_quat_wxyz, i.final_keyframe_quat_wxyz))
    assert d.max() <= 0.01
    assert np.degrees(rot.angle_between(b.q_nav_slam_wxyz, i.q_nav_slam_wxyz)) <= 0.01
    assert np.degrees(rot.angle_between(b.q_imu_cam_wxyz, i.q_imu_cam_wxyz)) <= 0.01
    assert np.degrees(np.abs(b.final_bias_rad_s - i.final_bias_rad_s).max()) <= 1e-3
    # and the causal track is not the smoothed one (it must not see the future)
    assert np.degrees(rot.angle_between(b.final_keyframe_quat_wxyz, i.keyframe_quat_wxyz)).max() > 0.01


def test_covariance_matches_the_spread_of_errors_over_seeds():
    """NEES over 20 seeds with the noise model the simulator uses (white noise only: no hand
    accelerations, no SLAM; floors off; the bias walk at the simulator's): mean near 3."""
    p = SmootherParams(gravity_floor_rad=0.0, mag_floor_rad=0.0, gravity_dyn_gain=0.0,
                       bias_walk_rad_s_per_sqrt_s=5e-4 * DEG)
    per_seed = []
    for seed in range(20):
        s = simulate_thesis(seed, rest_s=6.0, segment_s=4.0, hand_translation_m=0.0)
        r = smooth(_without(s, slam=True), p, "batch")
        ne = metrics.nees(r.keyframe_quat_wxyz, r.keyframe_cov,
                          s.truth.quat_wxyz[np.searchsorted(s.truth.t, r.keyframe_t)])
        per_seed.append(ne.mean())
    m = float(np.mean(per_seed))
    # a covariance off by a factor 1.5 in σ gives 1.3 or 6.8; chi²(60)/20's 99 % band is [1.9, 4.4]
    assert 2.0 < m < 4.2, m


def test_batch_on_sim_thesis_recovers_hidden_parameters(thesis0):
    seq, r = thesis0
    sim = seq.meta["sim"]
    sc = metrics.score(r.track, seq.truth)
    assert sc.total_rmse_deg < 0.35
    assert np.degrees(rot.angle_between(r.q_nav_slam_wxyz, sim["q_nav_slam_wxyz"])) < 0.5
    assert np.degrees(rot.angle_between(r.q_imu_cam_wxyz, sim["q_imu_cam_wxyz"])) < 0.5
    assert np.abs(np.degrees(r.final_bias_rad_s.mean(axis=0) - sim["gyro_bias_rad_s"])).max() < 0.05
    true_incl = np.arcsin(sim["mag_field_nav_uT"][2] / np.linalg.norm(sim["mag_field_nav_uT"]))
    assert abs(np.degrees(r.mag_inclination_rad - true_incl)) < 0.5
    # the track: IMU rate, nav frame, covariance and extras per sample
    assert np.array_equal(r.track.t, seq.imu.t) and r.track.frame == "NED"
    assert r.track.cov.shape == (len(seq.imu), 3, 3)
    assert r.track.extras["gyro_bias"].shape == (len(seq.imu), 3)
    assert not r.heading_free
    # between keyframes the gyro integration holds: a sample 2 steps after a keyframe is within
    # a few hundredths of a degree of truth as much as the keyframes are
    err = metrics.total_error(r.track.quat_wxyz, seq.truth.quat_wxyz)
    on_kf = np.zeros(len(err), bool)
    on_kf[::5] = True
    assert np.degrees(metrics.rmse(err[~on_kf]) - metrics.rmse(err[on_kf])) < 0.02


def test_online_modes_between_batch_and_the_unsmoothed_initial_guess(thesis0):
    seq, rb = thesis0
    e_b = metrics.score(rb.track, seq.truth).total_rmse_deg
    for mode in ("isam2", "fixed_lag"):
        r = smooth(seq, SmootherParams(), mode)
        e = metrics.score(r.track, seq.truth).total_rmse_deg
        assert e_b <= e < 0.5, (mode, e_b, e)
        assert r.info["updates"] > 0 and r.track.cov is not None


def test_fixed_lag_covariances_of_a_span_are_taken_at_its_first_departure():
    """covariance_every_s: the marginals of the keyframes leaving the window within it all come from
    the solver's state at the first one's departure (the tree's cached marginals make the later
    ones cheap): the estimates are untouched, each covariance is that of less data (never smaller
    than at its own departure, a few per cent larger where the last updates brought information)."""
    seq = _short(1)
    own = smooth(seq, SmootherParams(covariance_every_s=0.0), "fixed_lag")
    span = smooth(seq, SmootherParams(covariance_every_s=0.3), "fixed_lag")
    assert np.array_equal(own.keyframe_quat_wxyz, span.keyframe_quat_wxyz)
    rel = np.trace(span.keyframe_cov, axis1=1, axis2=2) / np.trace(own.keyframe_cov, axis1=1, axis2=2) - 1.0
    assert rel.min() > -1e-6, rel.min()
    assert np.median(rel) < 0.01 and rel.max() < 0.5, (np.median(rel), rel.max())
    assert rel.max() > 1e-3  # the later keyframes of a span do miss what came after the first's departure
    with pytest.raises(ValueError, match="covariance_every_s"):
        SmootherParams(covariance_every_s=-1.0)


def _cut(seq, n):
    imu = seq.imu.slice(0, n)
    keep = seq.slam.t <= imu.t[-1]
    slam = OrientationTrack(seq.slam.t[keep], seq.slam.quat_wxyz[keep], seq.slam.cov[keep], "slam")
    return Sequence(imu, seq.name, "NED", slam, seq.truth.subset(np.arange(n)), seq.meta)


@pytest.mark.parametrize("profile", ["sim", "real"])
def test_online_modes_use_no_sample_past_their_lookahead(profile):
    """iSAM2's keyframe estimates do not change when the sequence is cut after them (causal); the
    fixed-lag mode's not while the cut lies beyond t_k + lag. The real profile exercises the
    trailing/centred gravity windows, the magnetometer's delay estimate and disturbance supervisor."""
    seq = _short(2)
    p = SmootherParams(profile=profile, mag_delay_s="estimate", covariance=False)
    n = int(0.8 * len(seq.imu))
    cut_seq = _cut(seq, n)
    for mode, reach_s, every in (("isam2", 0.0, 1), ("isam2", 0.0, 4), ("fixed_lag", p.lag_s, 1),
                                 ("fixed_lag", p.lag_s, 4)):
        # iSAM2 every 4 keyframes: the 3 between its updates predicted with the gyro (recorded at
        # their solve, they had read up to 3 keyframes ahead: failed before)
        # fixed-lag with covariances: a span's are taken at its first keyframe's departure (no later)
        pm = replace(p, update_every=every, covariance=mode == "fixed_lag")
        full, cut = smooth(seq, pm, mode), smooth(cut_seq, pm, mode)
        tk = cut.keyframe_t
        k = int(np.searchsorted(tk, tk[-1] - reach_s - 0.05)) - 1
        if mode == "isam2":  # all but the cut's last keyframe (solved there, predicted in the full run)
            k = len(tk) - 1
        d = np.degrees(rot.angle_between(full.keyframe_quat_wxyz[:k], cut.keyframe_quat_wxyz[:k]))
        assert d.max() < 1e-4, (mode, profile, d.max())  # round-off only; a leak would be >> 1e-3 deg
        if pm.covariance:
            np.testing.assert_allclose(full.keyframe_cov[:k], cut.keyframe_cov[:k], rtol=1e-4, atol=1e-12)
        if mode == "isam2":
            assert full.track.causal and full.track.lookahead_s == 0.0 and full.info["update_every"] == every
        if mode == "fixed_lag":  # it does use what lies within the lag: the cut changes those states
            late = np.degrees(rot.angle_between(full.keyframe_quat_wxyz[k + 5:len(tk) - 5], cut.keyframe_quat_wxyz[k + 5:-5]))
            assert late.max() > 1e-3, late.max()


def test_isam2_track_is_causal():
    seq = _short(2)
    full = smooth(seq, SmootherParams(), "isam2")
    n = int(0.8 * len(seq.imu))
    imu = seq.imu.slice(0, n)
    t_end = imu.t[-1]
    keep = seq.slam.t <= t_end
    slam = OrientationTrack(seq.slam.t[keep], seq.slam.quat_wxyz[keep], seq.slam.cov[keep], "slam")
    truth = seq.truth.subset(np.arange(n))
    cut = smooth(Sequence(imu, seq.name, "NED", slam, truth, seq.meta), SmootherParams(), "isam2")
    k = len(cut.keyframe_t) - 2
    d = np.degrees(rot.angle_between(full.keyframe_quat_wxyz[:k], cut.keyframe_quat_wxyz[:k]))
    assert d.max() < 1e-4  # float round-off only (a leak of future data would be ≫ 1e-3°)


@pytest.mark.parametrize("mode", ["batch", "fixed_lag"])
def test_variants_without_slam_and_without_magnetometer(mode):
    seq = _short(3)
    no_slam = smooth(_without(seq, slam=True), SmootherParams(), mode)
    assert no_slam.q_nav_slam_wxyz is None and not no_slam.heading_free
    assert metrics.score(no_slam.track, seq.truth).total_rmse_deg < 1.0
    no_mag = smooth(_without(seq, mag=True), SmootherParams(), mode)
    assert no_mag.heading_free and no_mag.track.extras["heading_free"].all()
    assert no_mag.mag_inclination_rad is None
    # the heading is a gauge freedom then (fixed at the initial guess); tilt is still observed
    assert metrics.score(no_mag.track, seq.truth).inclination_rmse_deg < 0.5
    neither = smooth(_without(seq, slam=True, mag=True), SmootherParams(), mode)
    assert metrics.score(neither.track, seq.truth).inclination_rmse_deg < 0.5


def test_enu_sequence_gives_the_ned_solution():
    seq = _short(4)
    t = seq.truth
    truth_enu = OrientationTrack(t.t, rot.enu_from_ned(t.quat_wxyz), frame="ENU", name="truth")
    enu = Sequence(seq.imu, seq.name, "ENU", seq.slam, truth_enu, seq.meta)
    r_ned = smooth(seq, SmootherParams(), "batch")
    r_enu = smooth(enu, SmootherParams(), "batch")
    assert r_enu.track.frame == "ENU"
    d = np.degrees(rot.angle_between(rot.ned_from_enu(r_enu.track.quat_wxyz), r_ned.track.quat_wxyz))
    assert d.max() < 1e-3
    # the SLAM alignment is nav <- slam, so it turns with the nav frame
    assert np.degrees(rot.angle_between(rot.ned_from_enu(r_enu.q_nav_slam_wxyz), r_ned.q_nav_slam_wxyz)) < 1e-3


def test_registry_methods_and_bad_parameters():
    seq = _short(5)
    tr = estimators.run("fg-batch", seq, keyframe_every=10, covariance=False)
    assert tr.name == "fg-batch" and tr.frame == "NED" and tr.cov is None and len(tr) == len(seq.imu)
    with pytest.raises(ValueError, match="unknown parameter"):
        estimators.run("fg-isam2", seq, keyframe_evry=3)
    with pytest.raises(ValueError, match="keyframe_every"):
        smooth(seq, {"keyframe_every": 0})
    with pytest.raises(ValueError, match="mode"):
        smooth(seq, None, mode="smoother")


def test_mode_names_and_the_windowed_modes_refuse_a_slam_drift():
    """The bench names select the same solver; fixed-lag keeps one constant camera mount, so an
    explicit drift density is refused there (naming the field) rather than silently zeroed."""
    seq = _short(5)
    p = SmootherParams(keyframe_every=10, covariance=False)
    a, b = smooth(seq, p, "fixed_lag"), smooth(seq, p, "fg-fixed-lag")
    assert b.mode == "fixed_lag" and np.array_equal(a.track.quat_wxyz, b.track.quat_wxyz)
    assert smooth(seq, p, "fixed-lag").mode == "fixed_lag"
    with pytest.raises(ValueError, match="slam_drift_rad_per_sqrt_s"):
        smooth(seq, SmootherParams(keyframe_every=10, slam_drift_rad_per_sqrt_s=0.001), "fixed_lag")
    with pytest.raises(ValueError, match="slam_drift_rad_per_sqrt_s"):
        smooth(seq, SmootherParams(keyframe_every=10, isam2_history_s=5.0, slam_drift_rad_per_sqrt_s=0.001), "isam2")
    with pytest.raises(ValueError, match="slam_drift_rad_per_sqrt_s"):
        SmootherParams.from_options(slam_drift_rad_per_sqrt_s=-1.0)
    # unset, batch uses the documented default density (not 0)
    q = {d: smooth(seq, SmootherParams(keyframe_every=10, covariance=False, slam_drift_rad_per_sqrt_s=d),
                   "batch").track.quat_wxyz for d in (None, 0.05 * DEG, 0.0)}
    assert np.array_equal(q[None], q[0.05 * DEG]) and not np.array_equal(q[None], q[0.0])


def _brisk_rotation(tau_s, rate_hz=286.0, seconds=12.0, sub=4, seed=0):
    """A hand-shaken sensor (body rates: sinusoids of 0.5-3 Hz, ~250 deg/s) integrated on a grid
    ``sub`` times finer than the samples: the gyro sample is the mean rate over [t_i, t_i+1)
    (forward), the magnetometer sample the field in the body at t_i - tau (plus noise)."""
    rng = np.random.default_rng(seed)
    h = 1.0 / (rate_hz * sub)
    tf = np.arange(int(seconds * rate_hz * sub) + sub + 1) * h
    f, a, ph = rng.uniform(0.5, 3.0, (4, 3)), rng.uniform(0.5, 2.0, (4, 3)), rng.uniform(0, 6.3, (4, 3))
    w = np.sum(a[:, None, :] * np.sin(2 * np.pi * f[:, None, :] * tf[None, :, None] + ph[:, None, :]), axis=0)
    q = np.empty((len(tf), 4))
    q[0] = [1.0, 0, 0, 0]
    steps = rot.exp(w[:-1] * h)
    for j in range(len(tf) - 1):
        q[j + 1] = rot.mul(q[j], steps[j])
    q = rot.normalize(q)
    i0 = int(round(tau_s / h)) + sub  # first sample late enough to have a field at t_i - tau
    idx = np.arange(i0, len(tf) - sub, sub)
    t = tf[idx]
    gyr = rot.log(rot.mul(rot.conj(q[idx]), q[idx + sub])) * rate_hz + rng.normal(0, 0.005, (len(idx), 3))
    field = np.array([20.0, 0.0, 40.0])
    mag = rot.rotate(rot.conj(q[idx - int(round(tau_s / h))]), np.broadcast_to(field, (len(idx), 3)))
    return t, gyr, mag + rng.normal(0, 0.3, mag.shape), q[idx], field, int(round(tau_s / h)) * h


@pytest.mark.parametrize("tau", [0.0, 0.0128, 0.025])
def test_magnetometer_delay_estimated_from_the_gyro_and_undone(tau):
    """The gyro/magnetometer consistency recovers a magnetometer delay without the truth, and the
    corrected samples give the field at the sample times (against the generating rotation). A
    hard iron on the board (58 µT: BROAD 32's magnet) changes the estimate by < 0.2 ms: it turns
    with the body, so the residual is taken at the best constant hard iron so far (before: 0 /
    13.1 / 25.3 ms came out as 2.3 / 13.9 / 25.8 ms with it, −0.2 / 12.3 / 24.4 ms without)."""
    from fgfusion.magnetometer.supervisor import delay_corrected_mag, estimate_mag_delay

    t, gyr, mag, q, field, tau = _brisk_rotation(tau)  # tau on the generating grid
    dt = np.append(np.diff(t), np.median(np.diff(t)))
    run = estimate_mag_delay(t, gyr, dt, mag)
    assert abs(run[-1] - tau) < 1e-3, (tau, run[-1])  # a 10 % delay error would show
    assert run[0] == 0.0 and abs(run[len(t) // 2] - tau) < 2e-3  # causal: from the motion so far
    with_iron = estimate_mag_delay(t, gyr, dt, mag + np.array([30.0, -20.0, 45.0]))
    assert np.abs(with_iron - run).max() < 2e-4, np.abs(with_iron - run).max()
    err = {k: np.sqrt(np.mean(np.sum((rot.rotate(q, m) - field) ** 2, axis=1)))
           for k, m in (("raw", mag), ("fixed", delay_corrected_mag(t, gyr, dt, mag, run[-1])))}
    assert err["fixed"] < 0.6, err  # the noise (0.3 µT per axis: 0.52 rms)
    if tau:
        assert err["raw"] > 3 * err["fixed"], err


def test_the_hand_eye_step_writes_nothing_into_the_problem(thesis0):
    """The hand-eye initialisation returns every segment's world rotation to its caller (the batch
    solver passes its own dict) instead of storing ``reinit_A`` on the Problem: before, a second
    call (the online modes call it at every keyframe until it succeeds) replaced what the first
    had left there (failed before the fix)."""
    from fgfusion.graph.problem import Problem

    prob = Problem(thesis0[0], SmootherParams(covariance=False))
    Xk = prob.initial_guess()
    before = set(vars(prob))
    worlds: dict = {}
    A, C, ok = prob.handeye(Xk, segments=worlds)
    assert ok and set(vars(prob)) == before
    first = int(prob.slam_reinit[0])
    np.testing.assert_array_equal(worlds[first], A)
    assert all(R.shape == (3, 3) for R in worlds.values())


def test_batch_re_linearises_at_each_step_while_the_point_converges_fast(monkeypatch):
    """Issue 32 item 1: single LM steps, each re-linearising the linearised factors, while each
    step shrinks fast; stopped once the point is estimated within STEP_TOL_RAD of the fixed point,
    which a run converged to the end (every step, then whole passes to outer_tol_rad = 0) confirms."""
    from fgfusion.graph import batch

    seq = _short(2)
    res = smooth(seq, SmootherParams(), "batch")
    it, ch = res.info["lm_iterations"], res.info["outer_change_rad"]
    assert it[:2] == [1, 1] and ch[1] < batch.STEP_RATIO_MAX * ch[0]  # Newton-fast: single steps
    tol = batch.STEP_TOL_RAD
    monkeypatch.setattr(batch, "STEP_TOL_RAD", 0.0)
    ref = smooth(seq, SmootherParams(n_outer=4, outer_tol_rad=0.0), "batch")
    assert len(ref.info["outer_change_rad"]) > len(ch) and ref.info["outer_change_rad"][-1] < 1e-6
    d = rot.angle_between(res.final_keyframe_quat_wxyz, ref.final_keyframe_quat_wxyz)
    assert d.max() < 3 * tol


def test_batch_whole_passes_stop_once_the_point_stops_moving(monkeypatch):
    """Once the steps converge slowly (here: at once), whole LM passes; they end when a pass moved
    no keyframe by more than outer_tol_rad (0: all n_outer passes), and the early stop costs
    nothing measurable."""
    from fgfusion.graph import batch

    monkeypatch.setattr(batch, "STEP_RATIO_MAX", -1.0)  # whole passes after the first two steps
    monkeypatch.setattr(batch, "STEP_TOL_RAD", 0.0)  # (and not the steps' own stop before them)
    seq = _short(2)
    full = smooth(seq, SmootherParams(n_outer=4, outer_tol_rad=0.0), "batch")
    ch = full.info["outer_change_rad"][2:]  # the whole passes'
    assert full.info["lm_iterations"][:2] == [1, 1] and len(ch) >= 3
    assert ch[0] > ch[1] > ch[2]  # the point converges pass by pass
    tol = 0.5 * (ch[0] + ch[1])  # between the first and second passes' moves
    early = smooth(seq, SmootherParams(n_outer=4, outer_tol_rad=tol), "batch")
    assert early.info["outer"] == 4 and early.info["outer_change_rad"][2:] == pytest.approx(ch[:2], rel=1e-9)
    d = np.degrees(rot.angle_between(early.final_keyframe_quat_wxyz, full.final_keyframe_quat_wxyz))
    assert d.max() < max(0.01, 10 * np.degrees(ch[1]))
    with pytest.raises(ValueError, match="outer_tol_rad"):
        SmootherParams(outer_tol_rad=-1.0).validate()


def test_fg_batchs_joint_iron_path_prepares_the_slam_stream_once(monkeypatch):
    """The joint iron path's IMU-only graph (graph/iron_joint.py) reuses the batch Problem's SLAM
    preparation and rest characterisation (it prepared the stream a second time), with or without
    the caller's cache; the caller sees the reuse flags of its own Problem only (none: no cache)."""
    from fgfusion import alignment
    from fgfusion.graph import problem
    from fgfusion.graph.params import characterise as real_char

    aligned, characterised = [], []
    real = alignment.align
    monkeypatch.setattr(alignment, "align", lambda *a, **k: aligned.append(1) or real(*a, **k))
    monkeypatch.setattr(problem, "characterise", lambda seq, p: characterised.append(seq) or real_char(seq, p))
    seq = _short(0, mag_hard_iron_uT=(30.0, -12.0, 8.0))
    res = smooth(seq, SmootherParams(covariance=False), mode="batch")
    assert res.mag_calibration["applied"] == "estimated"  # the joint path ran
    assert len(aligned) == 1  # (was 3: the IMU-only graph's and the field-calibrated start's)
    # the IMU-only graph's rest the batch's; the calibrated start's (iron throughout) its own field's
    assert len(characterised) == len({id(q) for q in characterised}) >= 1
    assert "slam_preparation_reused" not in res.info


def test_the_online_modes_share_one_slam_preparation_per_recording(monkeypatch):
    """With the caller's cache, fg-isam2 and fg-fixed-lag prepare a SLAM stream once (the causal
    preparation: hand-eye, provisional mount, failure check) and the second reuses it: the same
    track as prepared alone; fg-batch prepares its own (not causal); a stream with one pose changed
    is prepared anew (content-keyed, never a stale reuse)."""
    from fgfusion import alignment
    from fgfusion.fingerprints import ContentCache

    calls = []
    real = alignment.align_causal
    monkeypatch.setattr(alignment, "align_causal", lambda *a, **k: calls.append(1) or real(*a, **k))
    seq = _short(3)
    opts = dict(keyframe_every=10)
    cache = ContentCache()
    a = estimators.run("fg-isam2", seq, full=True, cache=cache, **opts)
    b = estimators.run("fg-fixed-lag", seq, full=True, cache=cache, **opts)
    c = estimators.run("fg-batch", seq, full=True, cache=cache, **opts)
    assert len(calls) == 1
    assert (a.info["slam_preparation_reused"], b.info["slam_preparation_reused"],
            c.info["slam_preparation_reused"]) == (False, True, False)
    assert a.info["slam_preparation_cpu_s"] > 10 * b.info["slam_preparation_cpu_s"]  # (what the reuse saves)
    alone = estimators.run("fg-fixed-lag", seq, full=True, **opts)
    assert len(calls) == 2 and "slam_preparation_reused" not in alone.info
    assert np.array_equal(b.track.quat_wxyz, alone.track.quat_wxyz) and np.array_equal(b.track.cov, alone.track.cov)
    q = seq.slam.quat_wxyz.copy()
    q[50] = rot.mul(q[50], rot.exp(np.array([0.0, 0.0, 1e-3])))
    slam = OrientationTrack(seq.slam.t, q, frame=seq.slam.frame)
    other = Sequence(seq.imu, seq.name, seq.nav_frame, slam, seq.truth, seq.meta)
    d = estimators.run("fg-fixed-lag", other, full=True, cache=cache, **opts)
    assert len(calls) == 3 and d.info["slam_preparation_reused"] is False


def test_the_modes_share_one_magnetometer_delay_estimate_per_recording(monkeypatch):
    """With the caller's cache (the bench's), the magnetometer's delay is estimated once per
    recording and every fg-* mode reuses it: the same track as computed alone; a recording with
    one sample changed is a new estimate (content-keyed, never a stale reuse)."""
    from fgfusion.fingerprints import ContentCache
    from fgfusion.graph import problem

    calls = []
    real = problem.estimate_mag_delay
    monkeypatch.setattr(problem, "estimate_mag_delay", lambda *a, **k: calls.append(1) or real(*a, **k))
    seq = _short(2)
    opts = dict(mag_delay_s="estimate", keyframe_every=10)
    cache = ContentCache()
    a = estimators.run("fg-isam2", seq, full=True, cache=cache, **opts)
    b = estimators.run("fg-fixed-lag", seq, full=True, cache=cache, **opts)
    c = estimators.run("fg-batch", seq, full=True, cache=cache, **opts)
    assert len(calls) == 1
    assert (a.info["mag_delay_reused"], b.info["mag_delay_reused"], c.info["mag_delay_reused"]) == (False, True, True)
    alone = estimators.run("fg-fixed-lag", seq, full=True, **opts)
    assert len(calls) == 2 and alone.info["mag_delay_reused"] is False
    assert np.array_equal(b.track.quat_wxyz, alone.track.quat_wxyz) and np.array_equal(b.track.cov, alone.track.cov)
    mag = seq.imu.mag.copy()
    mag[100, 0] += 1.0
    other = Sequence(ImuData(seq.imu.t, seq.imu.gyr, seq.imu.acc, mag, seq.imu.frame), seq.name, seq.nav_frame,
                     seq.slam, seq.truth, seq.meta)
    d = estimators.run("fg-fixed-lag", other, full=True, cache=cache, **opts)
    assert len(calls) == 3 and d.info["mag_delay_reused"] is False
    assert "mag_delay_reused" not in estimators.run("fg-batch", seq, full=True, cache=cache).info  # not estimated


def test_isam2_keyframes_between_its_solves_carry_the_gyro_prediction():
    """iSAM2 every 4 keyframes: the 3 between its solves are recorded with the last solve's bias,
    the orientation predicted with the gyro and the covariance propagated keyframe by keyframe,
    ``Σ_k = D_kᵀ·Σ_{k−1}·D_k + Δt_k·Σ_gyro`` (the records completed in bulk once the keyframes are
    handed out: each equals this per-keyframe recursion)."""
    from fgfusion.graph.problem import Problem

    seq = _short(1)
    res = smooth(seq, SmootherParams(update_every=4), "isam2")
    prob = Problem(seq, res.params, lookahead_s=0.0)
    K = prob.n_kf
    assert len(res.keyframe_t) == K and np.array_equal(res.keyframe_t, prob.kf_t)
    D = rot.to_matrix(prob.kf_step_q)
    R = rot.to_matrix(res.keyframe_quat_wxyz)
    cov, b = res.keyframe_cov, res.keyframe_bias_rad_s
    predicted = [k for k in range(1, K) if k % 4]
    assert len(predicted) > 50
    for k in predicted:
        k0 = k - k % 4  # the last solve
        np.testing.assert_array_equal(b[k], b[k0])
        dt = prob.kf_t[k] - prob.kf_t[k - 1]
        expect = D[k - 1].T @ cov[k - 1] @ D[k - 1] + dt * prob.gyro_cov_ct
        np.testing.assert_allclose(cov[k], expect, rtol=1e-12, atol=1e-18)
        R_pred = R[k - 1] @ D[k - 1] @ rot.exp_matrix(-(b[k0] - prob.bias_rest) * dt)
        assert np.degrees(rot.angle_between(rot.from_matrix(R_pred), res.keyframe_quat_wxyz[k])) < 1e-5  # (angle_between: arccos round-off)
    # and the solved ones are not (a marginal of their own: smaller than the prediction's)
    solved = [k for k in range(4, K - 1, 4)]
    grow = [np.trace(cov[k]) / np.trace(D[k - 1].T @ cov[k - 1] @ D[k - 1]) for k in solved]
    assert np.median(grow) < 1.0


def test_fixed_lag_with_no_look_ahead_is_windowed_in_problem_and_loop_alike():
    """Whether a run is windowed is decided once, from the mode (params.windowed_mode): fixed-lag with
    ``lookahead_s=0`` is windowed (no full-history SLAM follow) in what ``Problem`` reports as in what the
    online loop does; failed before (Problem decided it from the look-ahead, took the run for iSAM2 and
    reported the follow threshold the loop did not apply)."""
    seq = _short(5)
    p = SmootherParams(keyframe_every=10, covariance=False, lookahead_s=0.0, online_slam_follow_rad=0.01)
    r = smooth(seq, p, "fixed_lag")
    assert r.info["slam_regime"]["follow_rad"] == 0.0 and r.params.online_slam_follow_rad == 0.0
    assert smooth(seq, p, "isam2").info["slam_regime"]["follow_rad"] == 0.01  # full-history iSAM2 follows
    prob = Problem(seq, p.resolved(seq, online=True, windowed=True), lookahead_s=0.0, mode="fixed_lag")
    assert prob.mode == "fixed_lag" and prob.windowed
    assert Problem(seq, p, lookahead_s=0.0).mode == "isam2"  # (no mode given: from the look-ahead, as before)
    with pytest.raises(ValueError, match="mode"):
        online._online(prob, "isam2", {})  # a loop told another mode than its problem's
    with pytest.raises(ValueError, match="lookahead_s"):
        Problem(seq, p, lookahead_s=None, mode="fixed_lag")


def test_imu_rate_takes_the_keyframes_as_matrices_or_quaternions(thesis0):
    """smooth() converts its keyframe matrices to quaternions once and hands those to imu_rate
    (before, both converted the same matrices): the same numbers as from the matrices, bit for
    bit, for every sample and for a subset (the live graph's)."""
    from fgfusion.graph.builder import imu_rate
    from fgfusion.graph.smoother import mode_params

    seq, res = thesis0
    params, look, _ = mode_params(seq, SmootherParams(), "batch")
    prob = Problem(seq, params, lookahead_s=look, mode="batch")
    Rk = rot.to_matrix(res.keyframe_quat_wxyz)
    qk = rot.from_matrix(Rk)
    for samples in (None, np.arange(3, len(prob.t), 7)):
        by_matrix = imu_rate(prob, Rk, res.keyframe_cov, res.keyframe_bias_rad_s, samples=samples)
        by_quat = imu_rate(prob, qk, res.keyframe_cov, res.keyframe_bias_rad_s, samples=samples)
        for a, b in zip(by_matrix, by_quat):
            assert np.array_equal(a, b)
    # the result's keyframes are the ones its track starts each keyframe from
    k0 = prob.kf_idx
    assert np.allclose(np.abs(np.sum(res.track.quat_wxyz[k0] * res.keyframe_quat_wxyz, axis=1)), 1.0, atol=1e-12)
