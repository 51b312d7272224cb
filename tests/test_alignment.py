"""Alignment fits against known rotations (with noise), checked against truth and scipy."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import alignment as al
from fgfusion import rotations as rot
from fgfusion.types import OrientationTrack


def _motion(n=1500, rate=50.0):
    t = np.arange(n) / rate
    # roll, pitch and yaw swings at different frequencies: two+ axes excited
    roll = 0.5 * np.sin(2 * np.pi * 0.2 * t)
    pitch = 0.4 * np.sin(2 * np.pi * 0.13 * t + 1.0)
    yaw = -2.0 + 1.0 * np.sin(2 * np.pi * 0.07 * t)
    return t, rot.from_euler_zyx(roll, pitch, yaw)


def _noisy(q, sigma, rng):
    return rot.normalize(rot.mul(q, rot.exp(rng.normal(0, sigma, (len(q), 3)))))


def test_fit_rotation_recovers_known_rotation_and_matches_scipy():
    rng = np.random.default_rng(1)
    r_true = Rotation.random(random_state=3)
    b = rng.normal(size=(50, 3))
    a = r_true.apply(b) + rng.normal(0, 1e-3, b.shape)
    q, rms = al.fit_rotation(a, b)
    assert np.degrees(rot.angle_between(q, rot.from_rotation(r_true))) < 0.05
    assert 0.5e-3 < rms < 3e-3  # ≈ √3·σ of the added noise
    # exact data: exact answer
    q0, rms0 = al.fit_rotation(r_true.apply(b), b)
    assert rot.angle_between(q0, rot.from_rotation(r_true)) < 1e-7 and rms0 < 1e-9


def test_relative_rotation_pairs_are_scipys_for_the_pairs_the_camera_turns():
    """Each pair (i, the first sample >= lag after it) whose camera rotation is at least the
    minimum angle, and only those: both rotation vectors as scipy's relative rotation of the pair
    (the body's computed for the kept pairs alone)."""
    rng = np.random.default_rng(7)
    n = 400
    t = np.cumsum(rng.uniform(0.02, 0.1, n))
    w = np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0)
    q_a = rot.exp(w)
    q_b = rot.mul(rot.exp(w + rng.normal(0.0, 0.01, (n, 3))), rot.exp(np.array([0.3, -1.0, 2.0])))
    lag, min_angle = 1.0, np.radians(8.0)
    va, vb = al.relative_rotation_pairs(q_a, q_b, t, lag, min_angle)
    ra, rb = (Rotation.from_quat(rot.wxyz_to_xyzw(q)) for q in (q_a, q_b))
    ea, eb = [], []
    for i in range(n):
        j = int(np.searchsorted(t, t[i] + lag))
        if j < n and (rb[i].inv() * rb[j]).magnitude() >= min_angle:
            ea.append((ra[i].inv() * ra[j]).as_rotvec())
            eb.append((rb[i].inv() * rb[j]).as_rotvec())
    assert 50 < len(ea) < n - 50  # (some pairs left out, most kept)
    assert va.shape == vb.shape == (len(ea), 3)
    assert np.allclose(va, ea, atol=1e-12) and np.allclose(vb, eb, atol=1e-12)


def test_fit_rotation_rejects_bad_shapes():
    with pytest.raises(ValueError, match="fit_rotation"):
        al.fit_rotation(np.zeros((3, 3)), np.zeros((4, 3)))


@pytest.mark.parametrize("known_mount", [False, True])
def test_align_recovers_world_and_mount_rotations(known_mount):
    rng = np.random.default_rng(7)
    t, q_nb = _motion()
    q_ns = rot.from_rotation(Rotation.random(random_state=11))
    q_ic = rot.from_rotation(Rotation.random(random_state=12))
    # SLAM: camera -> SLAM world, with 0.1° jitter, at 20 Hz
    ts = t[::2] + 0.003
    q_nb_s = rot.from_rotation(Rotation.from_quat(rot.wxyz_to_xyzw(q_nb))[::2])
    q_sc = rot.mul(rot.mul(rot.conj(q_ns), q_nb_s), q_ic)
    q_sc = _noisy(q_sc, np.radians(0.1), rng)
    slam = OrientationTrack(ts, q_sc, frame="slam")
    # reference (AHRS-like): 0.5° noise
    ref = OrientationTrack(t, _noisy(q_nb, np.radians(0.5), rng), frame="NED")
    a = al.align(ref, slam, window_s=25.0,
                 q_imu_cam_wxyz=q_ic if known_mount else None)
    assert a.camera_to_imu == ("known" if known_mount else "estimated")
    err_ns = np.degrees(rot.angle_between(a.q_nav_slam_wxyz, q_ns))
    err_ic = np.degrees(rot.angle_between(a.q_imu_cam_wxyz, q_ic))
    assert err_ns < 0.3, err_ns
    assert err_ic < 0.3, err_ic
    # applying it maps the SLAM stream onto the body's truth to the jitter level
    nav = al.apply_alignment(slam, a, "NED")
    e = np.degrees(rot.angle_between(nav.quat_wxyz, q_nb_s))
    assert np.sqrt(np.mean(e**2)) < 0.5


def test_hand_eye_needs_two_axes():
    t = np.arange(1000) / 50.0
    q_nb = rot.from_euler_zyx(np.zeros_like(t), np.zeros_like(t), np.sin(t))  # yaw only
    q_ic = rot.from_rotation(Rotation.random(random_state=5))
    q_sc = rot.mul(q_nb, q_ic)
    with pytest.raises(ValueError, match="two axes"):
        al.estimate_camera_to_imu(q_nb, q_sc, t)


def test_apply_alignment_rotates_the_covariance_into_the_body():
    q_ic = rot.from_euler_zyx(0.0, 0.0, np.pi / 2)  # camera x -> body y
    cov = np.diag([4.0, 1.0, 1.0])[None] * 1e-4
    slam = OrientationTrack(np.array([0.0]), np.array([[1.0, 0, 0, 0]]), cov=cov, frame="slam")
    nav = al.apply_alignment(slam, al.Alignment(np.array([1.0, 0, 0, 0]), q_ic), "NED")
    np.testing.assert_allclose(np.diag(nav.cov[0]), [1e-4, 4e-4, 1e-4], atol=1e-15)
    # and the perturbation identity behind it: q_sc Exp(d) q_ic⁻¹ = q_nb Exp(R_ic d)
    d = np.array([0.01, -0.02, 0.005])
    q_sc = rot.from_rotation(Rotation.random(random_state=2))
    lhs = rot.mul(rot.mul(q_sc, rot.exp(d)), rot.conj(q_ic))
    rhs = rot.mul(rot.mul(q_sc, rot.conj(q_ic)), rot.exp(rot.to_matrix(q_ic) @ d))
    assert rot.angle_between(lhs, rhs) < 1e-10


def test_auto_window_waits_for_two_axes():
    t = np.arange(0, 60, 0.02)
    roll = np.where(t > 20, 0.4 * np.sin(t - 20), 0.0)
    pitch = np.where(t > 35, 0.4 * np.sin(t - 35), 0.0)
    q = rot.from_euler_zyx(roll, pitch, np.zeros_like(t))
    tr = OrientationTrack(t, q, frame="slam")
    w = al.auto_window(tr, tr)
    assert 35.0 < w < 50.0


def _offset_case(true_offset_s, seed, sigma_deg=0.5, rate_hz=20.0, duration_s=60.0):
    """A body turning about all three axes (truth at 200 Hz) and a SLAM at ``rate_hz`` whose stamp
    t is the body's pose at t + δ, with ``sigma_deg`` of pose noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration_s, 0.005)
    ref = OrientationTrack(t, _offset_motion(t), frame="gyro")
    ts = np.arange(1.0, duration_s - 1.0, 1.0 / rate_hz)
    slam = OrientationTrack(ts, _noisy(_offset_motion(ts + true_offset_s), np.radians(sigma_deg), rng), frame="slam")
    return ref, slam


def _offset_motion(tt):
    return rot.from_euler_zyx(0.5 * np.sin(2 * np.pi * 0.31 * tt), 0.4 * np.sin(2 * np.pi * 0.23 * tt + 1.0),
                              1.2 * np.sin(2 * np.pi * 0.11 * tt))


@pytest.mark.parametrize("true_offset_s", [0.10, 0.24])
def test_time_offset_unbiased_within_its_sigma(true_offset_s):
    """0.5° pose noise at 20 Hz: the estimate is within 2σ of the truth, σ as reported (the trim at
    δ = 0 kept the pairs whose noise cancelled the offset: 0.10 → 0.085, 0.24 → 0.215 s)."""
    errs, sigmas = [], []
    for seed in range(3):
        ref, slam = _offset_case(true_offset_s, seed)
        est = al.estimate_time_offset(ref, slam, np.array([1.0, 0, 0, 0]), max_offset_s=0.3)
        errs.append(est["offset_s"] - true_offset_s)
        sigmas.append(est["sigma_s"])
        assert abs(errs[-1]) < 2 * est["sigma_s"], (errs[-1], est["sigma_s"])
    assert abs(np.mean(errs)) < 2 * np.mean(sigmas) / np.sqrt(3)  # no bias left across seeds


def test_time_offset_respects_max_offset():
    """The true offset beyond the search bound: the answer stays inside ±max_offset_s and says it
    hit the bound (the parabola step used to leave the interval without a word)."""
    ref, slam = _offset_case(0.30, 0)
    est = al.estimate_time_offset(ref, slam, np.array([1.0, 0, 0, 0]), max_offset_s=0.2)
    assert abs(est["offset_s"]) <= 0.2 + 1e-12
    assert est["at_bound"]


def test_an_interpolated_track_carries_nothing_and_is_read_afresh():
    """A track's behaviour does not depend on whether something interpolated it before: it pickles
    (a Dask worker returns it) and compares the same, and a track changed afterwards is read as it is
    now. Before, the slerp was cached on the track (``_slerp_cache``, a closure): the track no longer
    pickled, and the offset search on the changed track used its old rotations (failed before)."""
    import copy
    import pickle

    ref, slam = _offset_case(0.10, 0)
    before = dict(vars(ref))
    first = al.estimate_time_offset(ref, slam, np.array([1.0, 0, 0, 0]), max_offset_s=0.3)
    assert vars(ref).keys() == before.keys()
    again = pickle.loads(pickle.dumps(ref))
    np.testing.assert_array_equal(again.quat_wxyz, ref.quat_wxyz)
    copy.deepcopy(ref)
    # the same track object, its motion replaced by one 0.05 s later: the SLAM's stamp t is then
    # this reference at t + 0.15, and the estimate follows
    ref.quat_wxyz = _offset_motion(ref.t - 0.05)
    moved = al.estimate_time_offset(ref, slam, np.array([1.0, 0, 0, 0]), max_offset_s=0.3)
    assert abs(moved["offset_s"] - first["offset_s"] - 0.05) < 3 * first["sigma_s"]


def test_an_interpolator_is_its_own_copy_of_the_track():
    """:class:`TrackInterpolator`: the slerp of the track (scipy's, clamped to its span), unchanged by
    later writes into the track's arrays; one built by the caller gives the same residuals as the
    track itself."""
    from scipy.spatial.transform import Slerp

    ref, slam = _offset_case(0.10, 0)
    at = al.TrackInterpolator(ref)
    ts = np.array([ref.t[0] - 1.0, 0.3337, 5.01, ref.t[-1] + 2.0])
    want = Slerp(ref.t, Rotation.from_quat(rot.wxyz_to_xyzw(ref.quat_wxyz)))(np.clip(ts, ref.t[0], ref.t[-1]))
    assert np.all(rot.angle_between(at(ts), rot.from_rotation(want)) < 1e-12)
    kept = at(ts)
    ref.quat_wxyz[:] = (1.0, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(at(ts), kept)
    i0, i1 = np.arange(0, 50), np.arange(1, 51)
    np.testing.assert_array_equal(al.pair_residuals(at, slam.t, slam.quat_wxyz, np.array([1.0, 0, 0, 0]), 0.1, i0, i1),
                                  al.pair_residuals(_offset_case(0.10, 0)[0], slam.t, slam.quat_wxyz,
                                                    np.array([1.0, 0, 0, 0]), 0.1, i0, i1))


def test_the_offset_search_grid_in_one_pass_equals_one_offset_at_a_time():
    """:meth:`TrackInterpolator.many` (numpy, any shape of times) is scipy's slerp to round-off, and
    :func:`pair_residuals_at_offsets` (a grid of offsets in one pass, the offset search's) is
    :func:`pair_residuals` called once per offset."""
    from fgfusion.alignment.association import pair_residuals_at_offsets

    ref, slam = _offset_case(0.10, 1)
    at = al.TrackInterpolator(ref)
    ts = np.concatenate([[ref.t[0] - 1.0, ref.t[0], ref.t[-1], ref.t[-1] + 2.0], np.linspace(0.0, 59.0, 997)])
    many = at.many(np.stack([ts, ts[::-1]]))
    assert many.shape == (2, len(ts), 4)
    for got, want in ((many[0], at(ts)), (many[1], at(ts[::-1]))):  # (componentwise: q and −q alike)
        assert np.max(np.abs(got * np.sign(np.sum(got * want, axis=1))[:, None] - want)) < 1e-14
    i0, i1 = np.arange(20, 600), np.arange(21, 601)
    offsets = np.linspace(-0.25, 0.25, 41)
    # a noisy SLAM seen through a mount, and a noise-free one at its true offset (residuals ~1e-7 rad:
    # the grid's arccos of the dot product was ~1e-8 rad off pair_residuals' 2·atan2(|v|, |w|) there)
    exact = _offset_case(0.10, 1, sigma_deg=0.0)[1]
    for seq, q_ic, grid_at in ((slam, rot.from_rotation(Rotation.random(random_state=5)), offsets),
                               (exact, np.array([1.0, 0, 0, 0]), np.append(offsets, 0.10))):
        grid = pair_residuals_at_offsets(at, seq.t, seq.quat_wxyz, q_ic, grid_at, i0, i1, block=7)
        one = np.array([al.pair_residuals(at, seq.t, seq.quat_wxyz, q_ic, d, i0, i1) for d in grid_at])
        assert grid.shape == one.shape and np.max(np.abs(grid - one)) < 1e-12


def test_the_running_offset_reuses_what_it_computed_and_gives_the_same_estimates():
    """The running offset's re-runs on growing prefixes (one interpolator viewed ``upto`` each T,
    the pairs' coarse-grid residuals kept in a memo across them, per mount) give each prefix's
    estimate from scratch (its own track's interpolator, no memo) — to round-off."""
    from fgfusion.alignment.clock import estimate_time_offset, running_time_offset

    ref, slam = _offset_case(0.08, 2, duration_s=40.0)
    at = al.TrackInterpolator(ref)
    memo: dict = {}
    q_a, q_b = np.array([1.0, 0, 0, 0]), rot.exp(np.array([0.0, 0.0, 0.02]))
    for T, q_ic in ((8.0, q_a), (12.0, q_a), (20.0, q_b), (30.0, q_a), (39.0, q_b)):
        past = slam.t <= T - 0.25
        fresh = estimate_time_offset(ref.subset(ref.t <= T), slam.subset(past), q_ic, warn=False)
        reused = estimate_time_offset(at.upto(T), slam.subset(past), q_ic, warn=False, memo=memo)
        # (σ: a second difference of the cost at a 31 µs step, whose round-off is ~1e-5 of it)
        assert abs(fresh.offset_s - reused.offset_s) < 1e-9 and abs(fresh.sigma_s / reused.sigma_s - 1) < 1e-4
        assert fresh.pairs == reused.pairs
        assert at.upto(T).t1 == ref.t[ref.t <= T][-1]
    assert len(memo) == 2  # one coarse grid per mount
    ro = running_time_offset(ref, slam, q_a)
    assert len(ro.offset_s) >= 1 and abs(ro.offset_s[-1] - 0.08) < 3 * ro.sigma_s[-1]


def test_gravity_auto_is_the_sources_word_not_the_first_frames_tilt():
    """A visual SLAM whose world happens to be 3° from level: 'auto' fits it on three axes (it
    was levelled, the 3° becoming a permanent roll bias); a VI-SLAM's (body poses) is levelled."""
    rng = np.random.default_rng(4)
    t, q_nb = _motion()
    q_ns = rot.mul(rot.z_rotation(0.8), rot.exp(np.array([np.radians(3.0), 0.0, 0.0])))
    q_ic = rot.from_rotation(Rotation.random(random_state=12))
    ts = t[::2]
    q_sc = _noisy(rot.mul(rot.mul(rot.conj(q_ns), q_nb[::2]), q_ic), np.radians(0.1), rng)
    ref = OrientationTrack(t, _noisy(q_nb, np.radians(0.3), rng), frame="NED")
    slam = OrientationTrack(ts, q_sc, frame="slam")
    a = al.align(ref, slam, window_s=25.0, q_imu_cam_wxyz=q_ic, gravity="auto")
    assert a.info["world_gravity"] == "free"
    assert np.degrees(rot.angle_between(a.q_nav_slam_wxyz, q_ns)) < 0.3

    from fgfusion.alignment import resolve_gravity
    from fgfusion.types import ImuData, Sequence
    imu = ImuData(t, np.zeros((len(t), 3)), np.zeros((len(t), 3)))
    seq = Sequence(imu=imu, name="s", nav_frame="NED", slam=slam, meta={})
    assert resolve_gravity(seq) == "free"                         # unknown source: visual SLAM
    seq.meta["slam_pose"] = "camera"
    assert resolve_gravity(seq) == "free"
    seq.meta["slam_pose"] = "body"                               # a VIO's poses: its world is levelled
    assert resolve_gravity(seq) == "aligned"
    seq.meta["slam_gravity"] = "free"                            # the loader's / user's word wins
    assert resolve_gravity(seq) == "free" and resolve_gravity(seq, "aligned") == "aligned"
    with pytest.raises(ValueError, match="gravity"):
        resolve_gravity(seq, "level")


def test_fusion_methods_decide_gravity_by_the_source():
    """Through a method: the simulator's monocular SLAM with its world turned to 3° from level is
    fitted on three axes (the tilt rule levelled it)."""
    from dataclasses import replace

    from fgfusion import datasets, estimators
    seq = datasets.load("sim:thesis:seed=1")[0]
    tilt3 = rot.exp(np.array([np.radians(3.0), 0.0, 0.0]))
    q_x = rot.mul(rot.conj(tilt3), seq.meta["sim"]["q_nav_slam_wxyz"])
    s = seq.slam
    turned = OrientationTrack(s.t, rot.mul(np.broadcast_to(q_x, s.quat_wxyz.shape), s.quat_wxyz), s.cov,
                              s.frame, s.valid, dict(s.extras), s.name)
    track = estimators.run("slam", replace(seq, slam=turned))
    assert track.alignment.info["world_gravity"] == "free"


def test_gyro_track_follows_the_recordings_interval_so_the_offset_is_not_one_period_off():
    """A recording's gyro sample k is the rate over (t_k−1, t_k]. The simulator's stream re-stamped
    so (the same motion, the same SLAM lagging by a known 40 ms) must give the graph the offset
    it gives on the simulator's own stream (integrated forward it absorbed one IMU period: +20 ms)."""
    from dataclasses import replace

    from fgfusion import datasets
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.types import ImuData

    seq = datasets.load("sim:thesis:seed=1")[0]
    sim = seq.meta["sim"]
    delta = 0.04
    s = seq.slam
    slam = OrientationTrack(s.t - delta, s.quat_wxyz, s.cov, s.frame, s.valid, dict(s.extras), s.name)
    p = SmootherParams(slam_time_offset="estimate", camera_to_imu="known")
    native = Problem(replace(seq, slam=slam), p).slam_alignment  # the simulator's convention: forward
    g = seq.imu.gyr.copy()
    g[1:] = seq.imu.gyr[:-1]  # backward stamping: sample k carries the rate over (t_k-1, t_k]
    imu = ImuData(seq.imu.t, g, seq.imu.acc, seq.imu.mag, frame=seq.imu.frame, mag_unit=seq.imu.mag_unit)
    meta = {k: v for k, v in seq.meta.items() if k != "sim"}  # a recording: the real profile
    meta.update(q_imu_cam_wxyz=sim["q_imu_cam_wxyz"], slam_pose="camera")
    rec = Problem(replace(seq, imu=imu, slam=slam, meta=meta), p).slam_alignment
    dt = float(np.median(np.diff(seq.imu.t)))
    err = rec.time_offset_s - native.time_offset_s
    sig = np.hypot(rec.info["time_offset_sigma_s"], native.info["time_offset_sigma_s"])
    assert abs(native.time_offset_s - delta) < 0.5 * dt  # the lag is found at all
    assert abs(err) < 0.2 * dt and abs(err) < 2 * sig, (err, dt, sig)


def _world_warnings(caplog, seq):
    import logging

    from fgfusion import estimators
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fgfusion.alignment.rotation_fit"):
        estimators.run("slam", seq)
    return [r.getMessage() for r in caplog.records if "alignment residual" in r.getMessage()]


def test_the_world_residual_names_the_magnetometer_when_the_gyro_agrees(caplog):
    """fit_world's residual warning (the fusion models' and ``slam``'s alignment, against the AHRS
    EKF): 30 µT of hard iron bends the EKF's magnetometer heading as the body turns, so the world fit
    on it leaves 53°, while the SLAM agrees with the gyro (0.5° on its rotations carried from the
    EKF's start). It said "check the quaternion order (wxyz vs xyzw), whether the poses are of the
    camera or the IMU body" (failed on the old code); a stream that no IMU orientation explains
    (turned 20°/s about its world's z) keeps that advice, with the gyro's residual."""
    from dataclasses import replace

    from fgfusion.sim.thesis import simulate_thesis

    iron = simulate_thesis(0, rest_s=4.0, segment_s=4.0, mag_hard_iron_uT=(30.0, 0.0, 0.0))
    msgs = _world_warnings(caplog, iron)
    assert len(msgs) == 1 and "disagrees with the gyro and the SLAM" in msgs[0], msgs
    assert "quaternion order" not in msgs[0] and "ahrs-ekf" in msgs[0]
    seq = simulate_thesis(0, rest_s=4.0, segment_s=4.0)
    assert _world_warnings(caplog, seq) == []  # without the iron: no warning
    a = np.radians(20.0) * (seq.slam.t - seq.slam.t[0])
    qz = np.stack([np.cos(a / 2), 0 * a, 0 * a, np.sin(a / 2)], axis=1)
    turned = replace(seq, slam=replace(seq.slam, quat_wxyz=rot.mul(qz, seq.slam.quat_wxyz)))
    msgs = _world_warnings(caplog, turned)
    assert len(msgs) == 1 and "quaternion order" in msgs[0] and "against the gyro's rotations alone" in msgs[0], msgs


def test_lag_pairs_and_the_hand_eye_do_not_depend_on_where_the_clock_started():
    """A stream on a grid (EuRoC's 50 ms, stamped in ns) has a sample exactly ``lag_s`` after each: its
    pair is that sample whatever the counter's start (lag_pairs: up to rest.TIME_TOL_S), and so the
    hand-eye on a noise-free 20 Hz stream is the same to round-off. Failed before: float round-off put
    t_i + lag either side of the sample, and the hand-eye moved by ~0.1° between clock starts."""
    from fgfusion.alignment.association import lag_pairs
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(0)
    q_true = np.asarray(seq.meta["sim"]["q_imu_cam_wxyz"], float)
    k = np.arange(760)
    n_imu = int(np.searchsorted(seq.imu.t, 38.2))
    pairs, he = [], []
    for start_ns in (0, 113_000_000, 1_403_636_579_758_555_392, 12_345_678_900_000_000):
        ts = (start_ns + k * 50_000_000) / 1e9
        t_imu = (start_ns + np.arange(n_imu) * 20_000_000) / 1e9
        truth = OrientationTrack(t_imu, seq.truth.quat_wxyz[:n_imu], frame=seq.truth.frame)
        q_nb = al.TrackInterpolator(truth)(ts)
        q_sc = rot.mul(q_nb, q_true)
        pairs.append(lag_pairs(ts, 0.5)[1] - np.arange(len(lag_pairs(ts, 0.5)[1])))
        he.append(al.estimate_camera_to_imu(q_nb, q_sc, ts, lag_s=(0.5, 1.0, 2.0, 4.0))["q_imu_cam_wxyz"])
    for p, q in zip(pairs[1:], he[1:]):
        assert np.array_equal(p, pairs[0])
        assert np.degrees(rot.angle_between(q, he[0])) < 1e-6
    assert np.all(pairs[0] == 10)  # (0.5 s at 20 Hz: ten samples on)


def test_the_online_hand_eye_does_not_depend_on_where_the_clock_started():
    """align_causal's hand-eye is fitted on the poses stamped up to its time less ``max_offset_s``, the
    window preparation_time accepted: on a 20 Hz grid stream that bound lands on a sample, kept up to
    rest.TIME_TOL_S in both (and in _choose_mount's prefix). Failed before: one of three clock starts
    left the sample out, its hand-eye 0.05° from the others'."""
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(0)
    q_true = np.asarray(seq.meta["sim"]["q_imu_cam_wxyz"], float)
    k = np.arange(1280)
    he = []
    for start_ns in np.random.default_rng(0).integers(0, 2**62, 3):
        ts = (int(start_ns) + k * 50_000_000) / 1e9
        t_imu = (int(start_ns) + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        q_nb = al.TrackInterpolator(OrientationTrack(t_imu, seq.truth.quat_wxyz, frame=seq.truth.frame))(ts)
        slam = OrientationTrack(ts, rot.mul(q_nb, q_true), frame="slam", name="slam")
        rel = al.gyro_track(t_imu, seq.imu.gyr, np.zeros(3), "gyro")
        out = al.align_causal(rel, slam, fallback_q_imu_cam_wxyz=q_true)
        assert out.info["hand_eye_at_s"] - ts[0] == pytest.approx(38.0, abs=1e-6)
        he.append(out.info["q_imu_cam_hand_eye_wxyz"])
    for q in he[1:]:
        assert np.degrees(rot.angle_between(q, he[0])) < 1e-4


def _grid_streams(start_ns: int, n_slam: int = 1280):
    """sim:thesis seed 0's truth and gyro restamped from ``start_ns`` (ns, 50 Hz) and a noise-free
    camera stream at EuRoC's 20 Hz grid from the same start (stamps in ns, read as seconds)."""
    from fgfusion.sim.thesis import simulate_thesis

    seq = simulate_thesis(0)
    q_true = np.asarray(seq.meta["sim"]["q_imu_cam_wxyz"], float)
    ts = (int(start_ns) + np.arange(n_slam) * 50_000_000) / 1e9
    t_imu = (int(start_ns) + np.arange(len(seq.imu)) * 20_000_000) / 1e9
    truth = OrientationTrack(t_imu, seq.truth.quat_wxyz, frame=seq.truth.frame)
    q_nb = al.TrackInterpolator(truth)(ts)
    slam = OrientationTrack(ts, rot.mul(q_nb, q_true), frame="slam", name="slam")
    return seq, q_true, truth, slam, al.gyro_track(t_imu, seq.imu.gyr, np.zeros(3), "gyro")


# a counter a few seconds after boot, in ns: these starts put t0 + 10/12/20/40 s (float) short of the
# sample stamped there (found by a scan; ~1 start in 100 does it), the others on it
_STARTS_NS = (0, 113_000_000, 2_255_555_533, 4_122_222_181, 8_244_444_362, 1_403_636_579_758_555_392)


def test_the_alignment_window_ends_on_its_boundary_whatever_the_clock_start():
    """align()'s hand-eye window (``window_s`` from the SLAM's first sample) holds the sample on its
    end up to rest.TIME_TOL_S: 801 poses of a 40 s window at 20 Hz, and so the same hand-eye, whatever
    the counter's start. Failed before: a bare ``slam.t <= t0 + window_s`` kept 801 or 800."""
    counts, he = [], []
    for start in _STARTS_NS:
        _, _, truth, slam, _ = _grid_streams(start)
        out = al.align(truth, slam, window_s=40.0, world=False, failures=False)
        counts.append(out.info["window_samples"])
        he.append(out.q_imu_cam_wxyz)
    assert counts == [801] * len(_STARTS_NS), counts
    for q in he[1:]:
        assert np.degrees(rot.angle_between(q, he[0])) < 1e-6


def test_auto_window_takes_the_sample_on_its_boundary_whatever_the_clock_start():
    """auto_window's prefixes end at t0 + w up to rest.TIME_TOL_S: a camera that turns about x at 5 s
    and about y only at the sample 12 s after the first is conditioned by the 12 s window whatever the
    counter's start. Failed before: ``searchsorted(ts, t0 + w, "right")`` left that sample out at
    some starts (14 s)."""
    k = np.arange(400)
    qx = Rotation.from_rotvec([np.radians(10.0), 0, 0])
    qy = Rotation.from_rotvec([0, np.radians(30.0), 0])
    r = [Rotation.identity() if i < 100 else (qx if i < 240 else qx * qy) for i in k]
    q = np.array([x.as_quat(scalar_first=True) for x in r])
    windows = []
    for start in _STARTS_NS:
        ts = (int(start) + k * 50_000_000) / 1e9
        track = OrientationTrack(ts, q, frame="slam", name="slam")
        windows.append(al.auto_window(track, track))
    assert windows == [12.0] * len(_STARTS_NS), windows


def test_the_heading_window_does_not_depend_on_where_the_clock_started():
    """fit_world's heading window (``heading_window_s`` from a segment's first pose) holds the pose on
    its end up to rest.TIME_TOL_S, as rest.samples_within: with the camera's poses noisy, the world
    rotation is the same whatever the counter's start. Failed before: a bare ``ts <= ts[0] + w``
    kept that pose or not."""
    qn = []
    for start in _STARTS_NS:
        _, q_true, truth, slam, _ = _grid_streams(start)
        out = al.align(truth, _with_pose_noise(slam, 0.5), q_imu_cam_wxyz=q_true, failures=False, heading_window_s=10.0)
        qn.append(out.q_nav_slam_wxyz)
    for q in qn[1:]:
        assert np.degrees(rot.angle_between(q, qn[0])) < 1e-9


def test_the_running_clock_offset_does_not_depend_on_where_the_clock_started():
    """running_time_offset's re-run at T reads the gyro up to T (TrackInterpolator.upto): T = the
    SLAM's end + max_offset_s lands on a gyro sample of a grid stream, which has arrived up to
    rest.TIME_TOL_S, so with noisy 20 Hz poses the estimates' pair counts and offsets are the same
    whatever the counter's start. Failed before: a bare ``searchsorted(t, T, "right")`` left the
    gyro's last sample out at the EuRoC-like start, and with it the SLAM's last interval (528 vs 529
    pairs)."""
    _assert_the_running_offset_is_the_same_at_every_start(0.2, 1)


def _with_pose_noise(slam, sigma_deg):
    """``slam`` with one fixed draw of rotation noise (σ per axis, deg) on its poses."""
    noise = Rotation.from_rotvec(np.random.default_rng(3).normal(0, np.radians(sigma_deg), (len(slam), 3)))
    return replace(slam, quat_wxyz=rot.mul(slam.quat_wxyz, noise.as_quat(scalar_first=True)))


def _assert_the_running_offset_is_the_same_at_every_start(sigma_deg, min_estimates, **options):
    """running_time_offset on the grid streams (poses with ``sigma_deg`` noise) at every start of
    _STARTS_NS: the same pairs per estimate, its times (from the first pose) and offsets to 1 µs."""
    from fgfusion.alignment.clock import running_time_offset

    outs = []
    for start in _STARTS_NS:
        _, q_true, truth, slam, _ = _grid_streams(start)
        run = running_time_offset(truth, _with_pose_noise(slam, sigma_deg), q_true, **options)
        outs.append((run.t_known - slam.t[0], run.offset_s, run.pairs))
    assert len(outs[0][2]) >= min_estimates, outs[0]
    for tk, off, n in outs[1:]:
        assert np.array_equal(n, outs[0][2]), (n, outs[0][2])
        np.testing.assert_allclose(tk, outs[0][0], atol=1e-6)
        np.testing.assert_allclose(off, outs[0][1], atol=1e-6)


def test_the_offset_searchs_intervals_do_not_depend_on_where_the_clock_started():
    """estimate_time_offset compares the SLAM samples stamped within [t0 + max_offset_s, t1 −
    max_offset_s] of the gyro's span (every interval shifted by up to ±max_offset_s inside it), both
    ends included up to rest.TIME_TOL_S: with the gyro from the sample 23.6 s on to the one 55.8 s on
    (50 Hz) and 20 Hz poses, a pose lies on each end, and the pairs and the offset are the same
    whatever the counter's start. Failed before: bare ``>=``/``<=`` left 379 of the 381 pairs at
    start 8244444362 ns."""
    from fgfusion.alignment.clock import estimate_time_offset

    outs = []
    for start in _STARTS_NS:
        _, q_true, truth, slam, _ = _grid_streams(start)
        est = estimate_time_offset(truth.subset(np.arange(1180, 2791)), _with_pose_noise(slam, 0.2), q_true, warn=False)
        outs.append((est.pairs, est.offset_s))
    for n, off in outs[1:]:
        assert n == outs[0][0], [o[0] for o in outs]
        assert abs(off - outs[0][1]) < 1e-6, [o[1] for o in outs]


def test_the_running_offsets_poses_do_not_depend_on_where_the_clock_started():
    """running_time_offset's estimate at T reads the SLAM samples stamped up to T − max_offset_s, the
    pose on that bound included up to rest.TIME_TOL_S: with T − max_offset_s on a 20 Hz pose (first_s
    30.05 s, growth 2: and T on a 50 Hz gyro sample), each estimate's pairs are the same whatever the
    counter's start. Failed before (with the search's interval window already tolerant): a bare
    ``t <= T - max_offset_s`` left that pose out at the EuRoC-like start (82 vs 83 pairs at 30.3 s)."""
    _assert_the_running_offset_is_the_same_at_every_start(0.02, 2, first_s=30.05, growth=2.0)


def test_the_online_hand_eyes_gyro_prefix_does_not_depend_on_where_the_clock_started():
    """align_causal fits the hand-eye on the gyro up to its time t_he (and the poses up to t_he −
    max_offset_s), the sample on t_he included up to rest.TIME_TOL_S as in rel_at.upto(t_he): with
    ``max_offset_s=0`` the last pose is the one on t_he, inside the gyro's span, whatever the
    counter's start. Failed before: a bare ``rel.t <= t_he`` left the gyro's sample on t_he out at
    start 2255555533 ns, so align()'s overlap (poses up to the gyro's last) dropped the pose there: a
    hand-eye 0.49° from the other starts' (with the default 0.25 s the poses end before the gyro's
    last sample: it cannot matter)."""
    he = []
    for start in _STARTS_NS:
        _, q_true, _, slam, rel = _grid_streams(start)
        noisy = _with_pose_noise(slam, 0.2).subset(np.arange(364, len(slam)))  # (the SLAM from 18.2 s: t_he 18 s later)
        out = al.align_causal(rel, noisy, fallback_q_imu_cam_wxyz=q_true, max_offset_s=0.0)
        assert out.info["hand_eye_at_s"] - noisy.t[0] == pytest.approx(18.0, abs=1e-6)
        he.append(out.info["q_imu_cam_hand_eye_wxyz"])
    for q in he[1:]:
        assert np.degrees(rot.angle_between(q, he[0])) < 1e-4


def test_the_last_growing_window_does_not_depend_on_where_the_clock_started():
    """growing_window tries every window ``w`` with t0 + w up to the data's end, that end included up
    to rest.TIME_TOL_S: a camera turning about x from 5 s and about y only in its last poses (20 Hz,
    the last at 19.75 s: the data's end for the preparation, + max_offset_s, is t0 + 20 s) is prepared
    at 20 s whatever the counter's start. Failed before: a bare ``t0 + w <= t_end`` skipped that last
    window at the EuRoC-like start, so preparation_time gave the gyro's end (29.98 s: no SLAM)."""
    from fgfusion.alignment.pipeline import preparation_time

    k = np.arange(396)
    qx = Rotation.from_rotvec([np.radians(10.0), 0, 0])
    qy = Rotation.from_rotvec([0, np.radians(30.0), 0])
    q = np.array([(Rotation.identity() if i < 100 else (qx if i < 390 else qx * qy)).as_quat(scalar_first=True)
                  for i in k])
    for start in _STARTS_NS:
        ts = (int(start) + k * 50_000_000) / 1e9
        tg = (int(start) + np.arange(1500) * 20_000_000) / 1e9
        slam = OrientationTrack(ts, q, frame="slam", name="slam")
        rel = OrientationTrack(tg, np.tile([1.0, 0.0, 0.0, 0.0], (len(tg), 1)), frame="nav")
        t_prep = preparation_time(rel, slam, offset=False, hand_eye=True)
        assert t_prep - ts[0] == pytest.approx(20.0, abs=1e-6), start


def _camera_rate_stream(q_ic: np.ndarray, cam_hz: float = 20.0, seconds: float = 30.0):
    """A body swinging about three axes (≤ 2.2° between 20 Hz poses), its exact gyro at
    200 Hz (forward intervals) and its camera's poses at ``cam_hz`` through the mount ``q_ic``."""
    t_imu = np.arange(int(seconds * 200)) / 200.0
    roll = 0.5 * np.sin(2 * np.pi * 0.2 * t_imu)
    pitch = 0.4 * np.sin(2 * np.pi * 0.13 * t_imu + 1.0)
    yaw = -2.0 + 1.0 * np.sin(2 * np.pi * 0.07 * t_imu)
    q_nb = rot.from_euler_zyx(roll, pitch, yaw)
    gyr = rot.log(rot.mul(rot.conj(q_nb[:-1]), q_nb[1:])) * 200.0
    gyr = np.vstack([gyr, gyr[-1:]])
    rel = al.gyro_track(t_imu, gyr, np.zeros(3), "gyro")
    ts = np.arange(0.1, seconds - 1.0, 1.0 / cam_hz)
    q_b = al.TrackInterpolator(OrientationTrack(t_imu, q_nb, frame="nav"))(ts)
    return rel, OrientationTrack(ts, rot.mul(q_b, q_ic), frame="slam", name="slam")


@pytest.mark.parametrize("true_first", [False, True])
def test_the_gyro_chooses_the_mount_of_camera_rate_poses(true_first):
    """Poses at a camera's rate (20 Hz) whose kind is not said: the provisional mount is the
    calibration or identity, whichever the gyro agrees with. Old code: it judged single steps
    turning ≥ 3°, and no 50 ms step turns that far here (nor on EuRoC V1_01's camera-rate runs), so
    nothing was chosen (the end of the data, unchecked). Now intervals of a few steps that turn 3°
    (within 1 s): the true mount, checked, in the first seconds — whichever candidate comes first."""
    from fgfusion.alignment.pipeline import _choose_mount, turning_intervals
    q_true = rot.normalize(np.array([0.9, 0.2, -0.3, 0.25]))
    q_cal = rot.mul(q_true, rot.exp(np.array([np.pi / 2, 0.0, 0.0])))  # 90° off, as body poses read with the camera's
    rel, slam = _camera_rate_stream(q_true)
    steps = rot.angle_between(slam.quat_wxyz[:-1], slam.quat_wxyz[1:])
    assert steps.max() < np.radians(2.5)  # (the case: no single step turns 3°)
    i0, i1 = turning_intervals(slam.t, slam.quat_wxyz, slam.valid, np.radians(3.0), 1.0)
    turned = rot.angle_between(slam.quat_wxyz[i0], slam.quat_wxyz[i1])
    assert len(i0) > 50 and np.all(turned >= np.radians(3.0)) and np.all(slam.t[i1] - slam.t[i0] <= 1.0 + 1e-9)
    assert np.all(i0[1:] >= i1[:-1])  # end to end, in time order
    cands = [q_true, q_cal] if true_first else [q_cal, q_true]
    T, q, checked = _choose_mount(al.TrackInterpolator(rel), slam, cands, 0.25)
    assert checked and np.degrees(rot.angle_between(q, q_true)) < 1e-9
    assert T - slam.t[0] < 5.0
    # causal: the stream cut at T (poses and gyro up to then) makes the same choice at the same time
    cut = slam.subset(slam.t <= T)
    T_cut, q_cut, checked_cut = _choose_mount(al.TrackInterpolator(rel.subset(rel.t <= T)), cut, cands, 0.25)
    assert (T_cut, checked_cut) == (T, True) and np.array_equal(q_cut, q)


def test_the_turning_intervals_do_not_depend_on_where_the_clock_started():
    """At EuRoC's 20 Hz, stamped in ns, two steps span exactly max_span_s (0.1 s): whether they may
    form one interval must not depend on the counter's start (up to rest.TIME_TOL_S). Failed before:
    float round-off put t_b − t_a either side of 0.1 s, and the intervals the gyro judges the mount
    on changed with the clock's start."""
    from fgfusion.alignment.pipeline import turning_intervals
    q_true = rot.normalize(np.array([0.9, 0.2, -0.3, 0.25]))
    _, slam = _camera_rate_stream(q_true)
    k = np.arange(len(slam))
    got = []
    for start_ns in (0, 113_000_000, 1_403_636_579_758_555_392, 12_345_678_900_000_000, 4_122_222_181):
        ts = (start_ns + k * 50_000_000) / 1e9
        got.append(turning_intervals(ts, slam.quat_wxyz, slam.valid, np.radians(3.0), 0.1))
    spans = np.diff(np.stack(got[0]), axis=0)[0]
    assert (spans == 2).sum() > 20  # (the case: intervals of two steps, spanning 0.1 s)
    for i0, i1 in got[1:]:
        assert np.array_equal(i0, got[0][0]) and np.array_equal(i1, got[0][1])
