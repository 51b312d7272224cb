"""The online graph modes use a SLAM stream from its first poses, with a running clock offset
(issue 30 items 2 and 3), on the real camera-rate VI-SLAM of EuRoC V1_01 (20 Hz, ~52 ms behind
the IMU) and a keyframe-rate one whose poses' kind is not said."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_all_real

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams
from fgfusion.graph.problem import Problem

CAMERA_RATE = "trajectories/rpg_euroc_v101_vislam_rp/stamped_traj_estimate1.txt"
KEYFRAME_RATE = "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt"


def _load(data_root, data, rel, pose):
    from fgfusion.bench import load_sequences
    for f in ("euroc_v101_micro/mav0/imu0/data.csv", rel):
        data(f)
    return load_sequences([f"euroc:{data_root / 'euroc_v101_micro'}:truth_tilt_fix=true"],
                          slam_file=str(data_root / rel), slam_pose=pose)[0]


@pytest.fixture(scope="module")
def camera_rate(data_root, data):
    return _load(data_root, data, CAMERA_RATE, "body")


def test_running_offset_is_batchs_within_5_ms_after_30_s(camera_rate):
    """Old code: one offset fitted at a preparation time 10 s after the first pose, every sample
    waiting for it; now a running estimate, reported over time, each sample with the one known
    at its stamp."""
    p = SmootherParams(covariance=False)
    online = Problem(camera_rate, p, lookahead_s=0.0).slam_alignment
    batch = Problem(camera_rate, p).slam_alignment.time_offset_s
    assert -0.06 < batch < -0.045  # the stream's ~52 ms lag (ORIGIN.md)
    hist = online.info["time_offset_history"]
    t0 = float(camera_rate.slam.t[0])
    assert len(hist) >= 5 and hist[0][0] - t0 < 5.0  # refined as poses come, the first within 5 s
    late = [d for tk, d, _, _ in hist if tk - t0 >= 30.0]
    assert late and max(abs(d - batch) for d in late) < 0.005
    # per sample: the estimate known at its stamp (never a later one), σ the prior's before any
    track, sig = online.time_offset_track, online.time_offset_sigma_track
    tk = np.array([h[0] for h in hist])
    j = np.searchsorted(tk, camera_rate.slam.t, side="right") - 1
    assert np.all(track[j < 0] == 0.0) and np.all(sig[j < 0] == 0.05)
    assert np.allclose(track[j >= 0], np.array([h[1] for h in hist])[j[j >= 0]])
    assert np.all(online.known_t[j >= 0] >= tk[j[j >= 0]])


def test_poses_join_from_the_first_seconds(camera_rate):
    """Old code: no sample usable before the preparation time (10 s of SLAM); now a sample is
    usable once it has arrived and been judged (a few poses later), its offset's uncertainty in
    its noise."""
    al = Problem(camera_rate, SmootherParams(covariance=False), lookahead_s=0.0).slam_alignment
    t = camera_rate.slam.t
    first = t <= t[0] + 5.0
    usable = np.isfinite(al.known_t) & (al.known_t <= t + 1.0)
    assert usable[first].mean() > 0.9


def test_mount_of_unsaid_poses_chosen_from_the_first_turns(data_root, data):
    """Poses whose kind is not said: the EuRoC calibration (the camera's mount) is the fallback, but
    these are the IMU body's poses; the gyro tells within seconds (old code: the SLAM waited for a
    hand-eye fit, which this flight determines only after ~100 s)."""
    seq = _load(data_root, data, KEYFRAME_RATE, "unknown")
    al = Problem(seq, SmootherParams(covariance=False), lookahead_s=0.0).slam_alignment
    assert al.camera_to_imu == "estimated"
    assert np.degrees(2 * np.arccos(min(1.0, abs(al.q_imu_cam_wxyz[0])))) < 1e-6  # identity chosen
    assert al.info["provisional_mount_at_s"] - seq.slam.t[0] < 10.0
    assert al.info["provisional_mount_checked"]  # (chosen by the gyro: the windowed modes join at it)
    assert al.outlier.sum() <= 2  # the check with the right mount flags (almost) nothing


def _slam_world_heading_spread_deg(track) -> float:
    """Peak to peak of the reported SLAM world's (A's) heading over the keyframes it is known at
    (asserting the SLAM joined for more than half the recording)."""
    qA = track.extras["q_nav_slam_wxyz"]
    ok = np.isfinite(qA[:, 0])
    assert ok.mean() > 0.5  # the SLAM joined
    R = rot.to_matrix(qA[ok])
    return float(np.ptp(np.degrees(np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0])))))


def test_isam2_heading_gauge_stays_on_the_slam_world(data_root, data):
    """Without a magnetometer the heading is a gauge. Once the SLAM joins, iSAM2 drops X_0's
    heading prior; with only A's loose (0.5 rad) prior left, the solver let the near-null
    heading direction wander: A's heading moved by degrees as the bias was learnt and each
    keyframe was reported in a different gauge (old code: keyframe-rate run 0, A's heading spread
    11.2°, total 1.86° after the best constant heading). The gauge now passes to a prior on A's
    heading, so the reported SLAM world keeps its heading."""
    seq = load_all_real(data_root, data, KEYFRAME_RATE)
    track = estimators.run("fg-isam2", seq)
    assert _slam_world_heading_spread_deg(track) < 0.5
    assert metrics.score(track, seq.truth, align_heading=True).total_rmse_deg < 1.4


def test_poses_before_the_first_offset_estimate_wait_for_it(camera_rate):
    """A pose stamped before the running clock offset's first estimate joins with the prior's
    offset (0 ± 50 ms; this stream lags 52 ms: fg-isam2's heading jumps by 3.3° in the SLAM's
    first second on camera-rate run 1). With ``slam_offset_wait_s`` (off by default) such a pose
    takes the first estimate, known from then (causal: it joins late); those stamped longer
    before it than the wait keep the prior's."""
    p = SmootherParams(covariance=False, slam_offset_wait_s=3.0)
    al = Problem(camera_rate, p, lookahead_s=0.0).slam_alignment
    hist = al.info["time_offset_history"]
    t_first, d_first = hist[0][0], hist[0][1]
    t = camera_rate.slam.t
    before = t < t_first
    assert before.sum() > 20  # ~2 s of poses at 20 Hz
    waits = before & (t_first - t <= 3.0)
    assert np.all(al.time_offset_track[waits] == d_first)
    assert np.all(al.known_t[waits] >= t_first)
    assert np.all(al.time_offset_track[before & ~waits] == 0.0)


def test_slam_heading_walk_is_about_the_vertical_only(camera_rate):
    """The A chain's link with a heading walk: a turn of A_j1 about the nav vertical costs
    θ/σ_h (σ_h = walk·√Δt), a tilt of it as much as the stiff link's θ/σ_a."""
    import gtsam

    from fgfusion.graph.builder import GraphBuilder, akey
    walk = 0.3 * np.pi / 180
    p = SmootherParams(covariance=False, slam_heading_walk_rad_per_sqrt_s=walk)
    prob = Problem(camera_rate, p, lookahead_s=0.0)
    assert prob.slam_heading_walk and set(prob.slam_heading_walk.values()) == {walk}
    A = rot.to_matrix(rot.exp(np.array([0.05, -0.1, 1.3])))  # a tilted world: the vertical is Aᵀ·up
    f = GraphBuilder(prob).drift_between(0, 1, A)[-1]
    dt = p.slam_drift_every_s
    theta = 1e-3
    u = A.T @ prob.up
    tilt = np.cross(u, [1.0, 0.0, 0.0])
    tilt /= np.linalg.norm(tilt)
    for axis, sigma in ((u, walk * np.sqrt(dt)), (tilt, p.nav_slam_walk_rad_per_sqrt_s * np.sqrt(dt))):
        v = gtsam.Values()
        v.insert(akey(0), gtsam.Rot3(A))
        v.insert(akey(1), gtsam.Rot3(A @ rot.exp_matrix(theta * axis)))
        assert np.isclose(np.sqrt(2 * f.error(v)), theta / sigma, rtol=1e-3)


def test_slam_heading_walk_estimate_from_the_poses_against_the_gyro(camera_rate, data_root, data):
    """``"estimate"``: the SLAM's heading walk measured against the gyro. The camera-rate stream's
    relative heading error against the truth grows 0.39° -> 0.56° rms from 1 s to 2 s apart (a
    walk of ~0.40°/√s); the keyframe-rate (bundle-adjusted) stream's is within the gyro's own
    (its relative heading against the gyro: 0.19° -> 0.23°)."""
    p = SmootherParams(covariance=False, slam_heading_walk_rad_per_sqrt_s="estimate")
    cam = Problem(camera_rate, p).slam_heading_walk  # batch: the whole stream's
    kf = Problem(_load(data_root, data, KEYFRAME_RATE, "body"), p).slam_heading_walk
    deg = 180 / np.pi
    assert 0.3 < deg * cam[max(cam)] < 0.55
    assert deg * kf[max(kf)] < 0.2
    # online: causal, stiff (0) until 20 pairs of each span are known, from the known pairs after
    on = Problem(camera_rate, p, lookahead_s=0.0).slam_heading_walk
    vals = np.array([on[j] for j in sorted(on)])
    assert vals[0] == 0.0 and np.all(vals[20:] > 0) and abs(vals[-1] - cam[max(cam)]) < 0.02 / deg


def test_camera_rate_heading_walk_from_the_first_link_only_on_camera_rate_poses(camera_rate, data_root, data):
    """fg-isam2's default ``"camera-rate"``: a 20 Hz tracker's poses get the fixed walk on every A
    link, from the first (decided on the poses known when it joins: causal); a keyframe-rate
    (~1.5 Hz, bundle-adjusted) stream none — the keyframe runs as before."""
    from fgfusion.graph.params import SLAM_HEADING_WALK_CAMERA_RATE
    p = SmootherParams(covariance=False).resolved(camera_rate, online=True)
    assert p.slam_heading_walk_rad_per_sqrt_s == "camera-rate"
    on = Problem(camera_rate, p, lookahead_s=0.0)
    keys = sorted(on.slam_heading_walk)
    assert len(keys) > 90 and set(on.slam_heading_walk.values()) == {SLAM_HEADING_WALK_CAMERA_RATE}
    # the decision reads the poses known when the first link joins (~1 s of the stream): a cut there
    first = int(np.searchsorted(on.slam_drift_key, keys[1]))
    assert on.slam_known_t[first] - on.slam_t[0] < 2.0
    kf = Problem(_load(data_root, data, KEYFRAME_RATE, "body"), p, lookahead_s=0.0)
    assert kf.slam_heading_walk is None


def test_isam2_at_or_below_the_slam_on_the_camera_rate_run(camera_rate):
    """Issue 30 item 2 on the dev camera-rate run: fg-isam2 over the SLAM's span at or below the
    SLAM (best constant heading). Old code (a stiff SLAM world: the heading follows the SLAM's slow
    heading error, 0.94° against its 0.74°): 1.350° against 1.259° (1.07x); with the camera-rate
    heading walk 1.233° (0.98x), its heading 0.76°; with the world's tilt held and the SLAM factors
    following their keys 1.048° (0.83x)."""
    slam = estimators.run("slam", camera_rate, sync="own-time")
    span = (camera_rate.truth.t >= slam.t[0]) & (camera_rate.truth.t <= slam.t[-1])
    ref = metrics.score(slam, camera_rate.truth, span, align_heading=True).total_rmse_deg
    est = metrics.score(estimators.run("fg-isam2", camera_rate), camera_rate.truth, span, align_heading=True)
    assert est.total_rmse_deg < 0.99 * ref


def test_isam2_below_the_slam_on_the_camera_rate_run_whatever_the_tree(camera_rate):
    """Issue 30 item 2, robustly: fg-isam2 on the dev camera-rate run at most 0.92x the SLAM with
    either grouping of the rows into factors and the keyframes' relinearisation threshold 20 %
    either side of its default. iSAM2's partial relinearisation check chooses the keys it
    relinearises from the cliques an update touched, i.e. from the tree's shape; its AHRS and
    gravity factors follow them, the SLAM factors (linearised) stayed where their poses joined,
    and the solve's heading went wherever that left it: on the old code 1.019 / 1.062 (a factor
    per row) / 1.406 (threshold 0.008) / 1.102° (0.012) against the SLAM's 1.259 (0.81-1.12x).
    Now the SLAM factors follow the keys iSAM2 relinearises (``online_slam_follow_rad``), with
    the camera-rate heading walk 0.25°/√s and the gyro bias walk 1e-3°/s/√s: 1.048 / 1.037 /
    1.120 / 1.046° (0.82-0.89x; covariance off as here: with it the 0.008 run is 1.092). Scored against the truth over the SLAM's span, best constant
    heading."""
    slam = estimators.run("slam", camera_rate, sync="own-time")
    span = (camera_rate.truth.t >= slam.t[0]) & (camera_rate.truth.t <= slam.t[-1])
    ref = metrics.score(slam, camera_rate.truth, span, align_heading=True).total_rmse_deg
    errs, followed = [], []
    for opts in ({}, {"online_stacked_rows": False}, {"isam2_relinearize_threshold": 0.008},
                 {"isam2_relinearize_threshold": 0.012}):
        r = estimators.run("fg-isam2", camera_rate, full=True, covariance=False, **opts)
        errs.append(metrics.score(r.track, camera_rate.truth, span, align_heading=True).total_rmse_deg)
        followed.append(r.info.get("slam_factors_followed", 0))
    assert max(errs) < 0.92 * ref, errs
    assert max(errs) - min(errs) < 0.1, errs
    assert min(followed) > 0  # (the SLAM factors did follow their keys)


def test_slam_factors_follow_only_in_the_camera_rate_regime(camera_rate, data_root, data):
    """The SLAM factors follow their keys by default only where the camera-rate heading walk is on
    (fg-isam2 on a camera-rate stream), and the gyro bias walk is the camera-rate one there only: a
    keyframe-rate stream (no walk), fg-fixed-lag (no A chain) and the simulator (no walk) run as
    before; an explicit threshold turns it on anywhere, 0 off."""
    from fgfusion.graph.params import DEG
    p = SmootherParams(covariance=False).resolved(camera_rate, online=True)
    on = Problem(camera_rate, p, lookahead_s=0.0)
    assert on.slam_camera_rate and on.bias_walk == pytest.approx(1e-3 * DEG)
    kf_seq = _load(data_root, data, KEYFRAME_RATE, "body")
    kf = Problem(kf_seq, SmootherParams(covariance=False).resolved(kf_seq, online=True), lookahead_s=0.0)
    assert not kf.slam_camera_rate and kf.bias_walk == pytest.approx(p.bias_walk_rad_s_per_sqrt_s)
    kf_run = estimators.run("fg-isam2", kf_seq, full=True, covariance=False)
    assert kf_run.info["slam_factors_followed"] == 0
    assert not kf_run.info["slam_regime"]["camera_rate"] and "Hz" in kf_run.info["slam_regime"]["why"]
    assert kf_run.params.online_slam_follow_rad == 0.0 and kf_run.params.slam_heading_walk_rad_per_sqrt_s == 0.0
    off = estimators.run("fg-isam2", camera_rate, full=True, covariance=False, online_slam_follow_rad=0.0)
    assert off.info["slam_factors_followed"] == 0
    forced = estimators.run("fg-isam2", camera_rate, full=True, covariance=False, online_slam_follow_rad=0.003)
    assert forced.info["slam_factors_followed"] > 59  # (the default's threshold, 0.01 rad: 59 factors)
    with pytest.raises(ValueError, match="online_slam_follow_rad: expected None or >= 0"):
        SmootherParams(online_slam_follow_rad=-0.01)


def test_the_regime_is_said_and_the_parameters_as_used_run_it_again(camera_rate):
    """The camera-rate regime is resolved once (graph.params.resolve_slam_regime) and said:
    ``info["slam_regime"]`` (whether, why, the three values) and ``SmootherResult.params`` with the
    values explicit (the heading walk a number, the bias walk the online modes' own, the follow's
    threshold); a run with those parameters is the same run, bit for bit."""
    from fgfusion.graph import smooth
    from fgfusion.graph.params import SLAM_HEADING_WALK_CAMERA_RATE
    first = estimators.run("fg-isam2", camera_rate, full=True, covariance=False)
    reg, used = first.info["slam_regime"], first.params
    assert reg["camera_rate"] and "20.0 Hz" in reg["why"]
    assert used.slam_heading_walk_rad_per_sqrt_s == reg["heading_walk_rad_per_sqrt_s"] == SLAM_HEADING_WALK_CAMERA_RATE
    assert used.bias_walk_online_rad_s_per_sqrt_s == reg["bias_walk_rad_s_per_sqrt_s"]
    assert used.bias_walk_camera_rate_rad_s_per_sqrt_s is None
    assert used.online_slam_follow_rad == reg["follow_rad"] == used.isam2_relinearize_threshold
    again = smooth(camera_rate, used, "isam2")
    assert np.array_equal(again.track.quat_wxyz, first.track.quat_wxyz)
    assert again.info["slam_factors_followed"] == first.info["slam_factors_followed"] > 0


@pytest.fixture(scope="module")
def camera_rate_unsaid(data_root, data):
    return _load(data_root, data, CAMERA_RATE, "unknown")


def test_unsaid_camera_rate_poses_join_at_the_gyros_choice(camera_rate_unsaid):
    """Camera-rate poses whose kind is not said (these are the IMU body's; the calibration is the
    fallback, 89° off). The gyro chooses identity, checked, in the SLAM's first seconds, on
    intervals of two steps turning 3° (no single 50 ms step does). Old code: judged single steps,
    never chose (the choice's time the end of the data, unchecked), and every pose waited for the
    hand-eye, 10 s after the first pose. A sample waits for the choice, not longer."""
    seq = camera_rate_unsaid
    al = Problem(seq, SmootherParams(covariance=False), lookahead_s=0.0).slam_alignment
    info, t = al.info, seq.slam.t
    assert al.camera_to_imu == "estimated" and info["provisional_mount_checked"]
    assert np.degrees(rot.angle_between(al.q_imu_cam_wxyz, np.array([1.0, 0.0, 0.0, 0.0]))) < 1e-9
    t_choice = info["provisional_mount_at_s"]
    assert t_choice - t[0] < 8.0 and t_choice < info["hand_eye_at_s"]
    usable = np.isfinite(al.known_t) & (al.known_t <= t[-1])
    assert usable.mean() > 0.95
    assert np.all(al.known_t[usable] >= t_choice)  # nothing joins before its mount is determined
    assert np.min(al.known_t) < t_choice + 1.0


def test_the_poses_join_at_the_gyros_choice_not_a_hand_eye_on_the_motion_so_far(data_root, data):
    """Once the gyro has chosen the provisional mount (identity for these body poses of unsaid kind)
    the online join's C is that mount: the candidates are exact where they hold. Old code: a join
    40 s in took the hand-eye on the keyframes so far, 1.9° off identity here (on camera run 4, 6 s in,
    4° off: fg-isam2 1.66° over the SLAM's span, at identity 1.24°)."""
    seq = _load(data_root, data, KEYFRAME_RATE, "unknown")
    prob = Problem(seq, SmootherParams(covariance=False), lookahead_s=0.0)
    assert prob.slam_alignment.info["provisional_mount_checked"]
    X0 = prob.initial_guess()
    for dt in (20.0, 40.0):
        A, C, ok = prob.handeye(X0, upto_t=seq.slam.t[0] + dt, mount_required=True)
        assert ok and np.degrees(rot.angle_between_matrices(C, np.eye(3))) < 1e-9


def test_fixed_lag_holds_the_slam_worlds_heading_at_its_join(camera_rate_unsaid):
    """No magnetometer, the mount estimated, poses at a camera's rate: the fixed-lag window's heading
    gauge (X_0's prior) is marginalised long before the SLAM joins, and with A's loose prior alone
    A's heading and the window's drifted together after the join (old code, camera run 4: 19° within
    3 s; run 1 here: 8.9° peak to peak). A's heading is now held at its fit (σ 1.1°; 1.25° peak to
    peak) and the estimate is below 0.9× the SLAM (old 1.641° against the SLAM's 1.636°)."""
    seq = camera_rate_unsaid
    track = estimators.run("fg-fixed-lag", seq)
    assert _slam_world_heading_spread_deg(track) < 2.5
    slam = estimators.run("slam", seq, sync="own-time")
    span = (seq.truth.t >= slam.t[0]) & (seq.truth.t <= slam.t[-1])
    err = metrics.score(track, seq.truth, span, align_heading=True).total_rmse_deg
    assert err < 0.9 * metrics.score(slam, seq.truth, span, align_heading=True).total_rmse_deg


def test_unsaid_camera_rate_poses_known_times_are_causal(camera_rate_unsaid):
    """The preparation of a stream cut at T (IMU and poses up to T) gives every sample it knows
    by T the same known time as the whole stream's: the hand-eye's time does not read ahead."""
    from conftest import causal_preparation_at
    seq = camera_rate_unsaid
    full = Problem(seq, SmootherParams(covariance=False), lookahead_s=0.0)
    t_he = full.slam_alignment.info["hand_eye_at_s"]
    # (between two poses: the cut's offset search re-runs at its end, which a pose stamped there
    # would take)
    for T in (t_he + 0.525, t_he + 15.025):
        cut = causal_preparation_at(full, T)
        keep = seq.slam.t <= T
        assert cut.info["hand_eye_at_s"] == t_he
        known = full.slam_alignment.known_t[keep]
        m = known <= T
        assert m.sum() > 5
        assert np.array_equal(cut.known_t[m], known[m])
