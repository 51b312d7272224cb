"""The initial-rest detector (fgfusion.rest): its windows judged all at once give the decision of
the window-by-window walk in time order (the walk it replaced, issue 32 item 3, kept here as the
reference), on recordings and on constructed edge cases (a departure in one signal, NaN
windows of a slower magnetometer, a recording that ends at rest)."""

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import datasets, rest
from fgfusion.sim.thesis import simulate_thesis


def _walk(imu, window_s, max_s, use_mag):
    """rest._rest_end as it was: the windows in time order, the first departing one ends the rest
    (on the same windows and thresholds, rest.rest_windows: what is compared is the decision)."""
    setup = rest.rest_windows(imu, window_s, max_s, use_mag)
    if setup is None:
        return None
    w, n_max, sig = setup
    ref = []
    for x, s_floor, _, _ in sig:
        x0 = x[:w]
        ref.append((np.nanmean(x0, 0), np.maximum(np.nanstd(x0, 0), s_floor)))
    end = w
    for s in range(w, n_max - w + 1, w):
        for (x, _, m_floor, s_floor), (m0, s0) in zip(sig, ref):
            win = x[s:s + w]
            if np.isnan(win).all():
                continue
            with np.errstate(invalid="ignore"):
                mean, std = np.nanmean(win, 0), np.nanstd(win, 0)
            if (np.abs(mean - m0) > 6 * s0 / np.sqrt(w) + m_floor).any() or (std > 3 * s0 + s_floor).any():
                return end, s + w - 1, True
        end = s + w
    return end, min(end, n_max) - 1, False


def _cases():
    seq = simulate_thesis(2, rest_s=6.0, segment_s=3.0)
    imu = seq.imu
    yield "sim", imu
    still = simulate_thesis(1, rest_s=20.0, segment_s=1.0).imu
    yield "ends at rest", still.slice(0, int(15 * still.rate_hz))
    mag = imu.mag.copy()
    k = int(3.2 * imu.rate_hz)
    mag[k:] += 0.3 * np.linalg.norm(mag[0])  # a magnet: only the magnetometer departs
    yield "magnet", replace(imu, mag=mag)
    mask = np.zeros(len(imu), bool)
    mask[::10] = True
    mask[int(1.0 * imu.rate_hz):int(2.5 * imu.rate_hz)] = False  # whole windows without a magnetometer sample
    yield "slow magnetometer", replace(imu, mag_mask=mask)


@pytest.mark.parametrize("use_mag", [False, True])
@pytest.mark.parametrize("window_s,max_s", [(0.5, 60.0), (0.5, np.inf), (0.3, 4.0)])
def test_all_windows_at_once_decide_as_the_walk(use_mag, window_s, max_s):
    for name, imu in _cases():
        assert rest._rest_end(imu, window_s, max_s, use_mag) == _walk(imu, window_s, max_s, use_mag), name


def test_the_same_rests_on_broad(data):
    for trial in ("02_undisturbed_slow_rotation_B.hdf5", "11_undisturbed_slow_translation_B.hdf5"):
        for seq in datasets.load(f"broad:{data('broad', trial)}"):
            for use_mag in (False, True):
                got = rest._rest_end(seq.imu, 0.5, np.inf, use_mag)
                assert got == _walk(seq.imu, 0.5, np.inf, use_mag), (trial, use_mag)
                assert got[2]  # the board really leaves its rest: the walk stops early there


def test_the_rest_window_does_not_depend_on_where_the_clock_started():
    """A live board's stamps are its counter / rate (the counter starts where the host caught it),
    the log's the same less the first: a sample 6.000 s after the first lands 1e-15 s either side
    of a 6 s rest's end depending on the counter's start. It failed: the EKF's characterisation
    took 300 or 301 samples (test_device_live saw the live EKF 6e-6 off the batch run on its log)."""
    from fgfusion.methods.baseline import run_ahrs_ekf
    seq = simulate_thesis(2, duration_s=20.0, rate_hz=50.0, rest_s=6.0)
    n = len(seq.imu)
    for rest_s in (5.0, 6.0, 10.0):
        counts = {rest.samples_within((np.arange(n) + k) / 50.0, rest_s) for k in range(200)}
        assert counts == {int(rest_s * 50) + 1}
    ref = run_ahrs_ekf(seq, rest_s=6.0, acc_offset="none", backend="python")
    # a counter start that puts the 6 s boundary a round-off below or above the sample (47 did)
    for k in (47, 72):
        shifted = replace(seq, imu=replace(seq.imu, t=(np.arange(n) + k) / 50.0))
        got = run_ahrs_ekf(shifted, rest_s=6.0, acc_offset="none", backend="python")
        np.testing.assert_allclose(np.abs(np.sum(got.quat_wxyz * ref.quat_wxyz, axis=1)), 1.0, atol=1e-14)


def test_the_level_mount_window_does_not_depend_on_where_the_clock_started():
    """ahrs-ekf's levelled body frame (methods/baseline._level_mount) is the mean specific force
    over the first 0.5 s: the window cut by :func:`rest.samples_within` like the rest's, so a
    sample 0.5 s after the first is in it whatever the board's counter started at. It failed: a
    bare searchsorted at t[0] + 0.5 took 25 or 26 samples depending on the counter's start."""
    from fgfusion import rotations as rot
    from fgfusion.methods.baseline import _level_mount

    seq = simulate_thesis(2, duration_s=10.0, rate_hz=50.0, rest_s=6.0)
    n = len(seq.imu)
    tilt = rot.to_matrix(rot.exp(np.radians([60.0, 20.0, 0.0])))  # a board mounted far from level
    imu = replace(seq.imu, acc=seq.imu.acc @ tilt.T)
    qs = [_level_mount(replace(seq, imu=replace(imu, t=(np.arange(n) + k) / 50.0)), "level") for k in range(200)]
    u = imu.acc[:26].mean(axis=0)  # the samples 0 to 0.5 s, both ends included
    pole = [0.0, 0.0, np.sign(u[2])]  # the nearest z pole of the body
    for q in qs:
        np.testing.assert_allclose(rot.to_matrix(q) @ u / np.linalg.norm(u), pole, atol=1e-12)
        np.testing.assert_allclose(q, qs[0], rtol=0, atol=1e-15)


def test_the_graph_and_protocol_rest_windows_do_not_depend_on_where_the_clock_started():
    """The graph's characterisation (graph/params.characterise: every graph mode's bias, noise and
    accelerometer offset) and the protocol's measured rest (sequence_setup.measured_rest: the
    peers' rest calibration) cut the rest by rest.samples_within, as the rest detector and ahrs-ekf
    do. It failed: `t <= t[0] + rest` took 1001 or 1000 samples of a 20 s rest at 50 Hz depending
    on the counter's start (fg-batch on sim:thesis moved by 2.8e-4° between starts 0 and 113)."""
    from fgfusion import sequence_setup
    from fgfusion.graph.params import SmootherParams, characterise

    seq = simulate_thesis(0, duration_s=30.0, rest_s=20.0)
    n = len(seq.imu)
    p = SmootherParams(rest_s=20.0).resolved(seq)
    for k in (0, 1, 47, 72, 113, 138, 163, 188):  # 113 + 25 j put the 20 s end a round-off below the sample
        shifted = replace(seq, imu=replace(seq.imu, t=(np.arange(n) + k) / 50.0), meta={**seq.meta, "rest_s": 20.0})
        assert characterise(shifted, p).samples == 1001, k
        rest_s, mask = sequence_setup.measured_rest(shifted)
        assert rest_s == 20.0 and mask.sum() == 1001 and mask[:1001].all(), k


def test_the_loaders_rest_mask_is_the_graphs_rest_whatever_the_clock_start(tmp_path):
    """The loaders' ``meta["rest_mask"]`` (EuRoC's truth tilt fix, the benches' rest means) cuts the rest
    as the graph and the peers do (rest.rest_mask: rest.samples_within, the end included up to
    TIME_TOL_S). It failed: ``t < t[0] + rest_s`` left out the sample on the end — 1000 of the graph's
    1001 at a 20 s rest at 50 Hz from 0, and 1000 or 1001 by the counter's start."""
    from fgfusion.io import csvfile

    n = 1500
    rng = np.random.default_rng(0)
    g, a = rng.normal(0, 1e-3, (n, 3)), rng.normal([0, 0, 9.81], 1e-2, (n, 3))
    for k in (0, 113, 138):
        t = (np.arange(n) + k) / 50.0
        p = tmp_path / f"rest{k}.csv"
        np.savetxt(p, np.column_stack([t, g, a]), delimiter=",", header="time,gx,gy,gz,ax,ay,az", comments="")
        s = csvfile.load(p, gyr="rad/s", acc="m/s2", rest_s=20.0)[0]
        mask = s.meta["rest_mask"]
        assert mask.sum() == rest.samples_within(s.imu.t, 20.0) == 1001 and mask[:1001].all(), k
        np.testing.assert_array_equal(rest.rest_mask(s.imu.t, 20.0), mask)


def test_a_cut_recording_ends_on_its_boundary_whatever_the_clock_start():
    """bench.cut_sequence (the future-cut test's recording) keeps the samples within ``t_cut`` of the
    first, the end included up to TIME_TOL_S, as rest.samples_within: the same samples however the
    counter started. It failed: ``searchsorted(t, t0 + t_cut, "right")`` kept 1001 or 1000 samples of
    a 20 s cut at 50 Hz by the start (and the SLAM and truth cut by a bare ``<=`` alike)."""
    from fgfusion.bench import cut_sequence
    from fgfusion.types import OrientationTrack

    seq = simulate_thesis(0, duration_s=30.0, rest_s=5.0)
    n = len(seq.imu)
    for k in (0, 1, 47, 72, 113, 138, 163, 188):
        t = (np.arange(n) + k) / 50.0
        slam = OrientationTrack(t[::5], seq.truth.quat_wxyz[::5], frame="slam", name="slam")
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=slam)
        cut = cut_sequence(shifted, 20.0)
        assert len(cut.imu) == 1001 and len(cut.truth) == 1001 and len(cut.slam) == 201, k


def test_the_rest_fields_reference_does_not_depend_on_where_the_clock_started():
    """The magnetometer's reference from the rest window's keyframes (the online supervisor's norm and
    dip, the joint iron fit's Earth field) takes the keyframe on the window's end up to TIME_TOL_S, as
    rest.samples_within: the same reference whatever the counter's start (ns, 50 Hz). Failed before:
    a bare ``kf_t <= kf_t[0] + window_s`` kept 200 or 201 keyframes of the 20 s rest (start
    4122222181 ns: the reference norm 40.9981 vs 40.9967 µT)."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.iron_joint import nav_field
    from fgfusion.graph.problem import Problem

    seq = simulate_thesis(0)
    p = SmootherParams(profile="real")
    refs, fields = [], []
    for start_ns in (0, 113_000_000, 4_122_222_181, 1_403_636_579_758_555_392):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=None,
                          meta={k: v for k, v in seq.meta.items() if k != "rest_mask"})
        prob = Problem(shifted, p, lookahead_s=0.0)
        refs.append(prob.mag_supervisor(np.eye(3)).ref_first)
        R = np.broadcast_to(np.eye(3), (len(prob.kf_t), 3, 3))
        fields.append(nav_field(prob, R, np.arange(len(prob.kf_t))))
    for r, f in zip(refs[1:], fields[1:]):
        np.testing.assert_allclose(r, refs[0], rtol=1e-9)
        np.testing.assert_allclose(f, fields[0], rtol=1e-9)


def test_the_slams_jitter_at_rest_does_not_depend_on_where_the_clock_started():
    """slam_cov="rest" measures the SLAM's jitter over the poses of the rest window (up to
    ``char.window_s`` after the IMU's first sample), the pose on its end included up to TIME_TOL_S:
    the same σ whatever the counter's start (IMU at 50 Hz, poses at 20 Hz, in ns, no clock offset).
    Failed before: a bare ``ts <= t[0] + window_s`` kept that pose or not (start 4122222181 ns: the
    whitening 325.64 vs 326.01 /rad)."""
    from fgfusion import alignment as al
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.types import OrientationTrack

    seq = simulate_thesis(0)
    p = SmootherParams(slam_cov="rest", slam_time_offset=0.0)
    k = np.arange(int((seq.slam.t[-1] - 0.1) * 20))
    q = al.TrackInterpolator(seq.slam)(k / 20.0)
    W = []
    for start_ns in (0, 113_000_000, 4_122_222_181, 1_403_636_579_758_555_392):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        slam = OrientationTrack((start_ns + k * 50_000_000) / 1e9, q, frame="slam", name="slam")
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=slam,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        W.append(Problem(shifted, p, lookahead_s=0.0).slam_W)
    for w in W[1:]:
        np.testing.assert_allclose(w, W[0], rtol=1e-9)


@pytest.mark.parametrize("lookahead_s, mode, edge", [(0.0, "isam2", "start"), (0.5, "fixed_lag", "start"),
                                                      (0.5, "fixed_lag", "end")])
def test_the_rest_keyframes_do_not_depend_on_where_the_clock_started(lookahead_s, mode, edge):
    """The online modes' rest detection (``rest_sigma_rad``) judges each keyframe on the samples of
    [t_k − (rest_min_s − h), t_k + h], both ends included up to TIME_TOL_S: a gyro spike on the sample
    on that window's start (or end) is in it — the keyframe is not at rest — whatever the counter's
    start (ns, 50 Hz). Failed before: the bare ``searchsorted`` bounds left the sample out or kept it
    by the start (the start's spike: keyframe 22 at rest at 0 ns, not at 4122222181 ns; the end's:
    keyframe 17 at rest at 113000000 ns)."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem

    seq = simulate_thesis(0)
    p = SmootherParams(rest_sigma_rad=1e-3)
    h = min(0.5 * p.rest_min_s, lookahead_s)
    k = 22 if edge == "start" else 17  # (in the initial rest; keyframes every 5 samples)
    j = 5 * k + (round(50 * h) if edge == "end" else -round(50 * (p.rest_min_s - h)))
    gyr = seq.imu.gyr.copy()
    gyr[j] += 0.5  # rad/s on one sample: the window's 2σ far above rest_gyr_rad_s
    verdicts = []
    for start_ns in (0, 113_000_000, 4_122_222_181, 1_403_636_579_758_555_392):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        shifted = replace(seq, imu=replace(seq.imu, t=t, gyr=gyr), truth=replace(seq.truth, t=t), slam=None,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        prob = Problem(shifted, p, lookahead_s=lookahead_s, mode=mode)
        # the neighbour whose window the spike is just outside of is at rest, k is not
        assert prob.kf_idx[k] == 5 * k and prob.rest_kf[k + 1 if edge == "start" else k - 1], start_ns
        assert not prob.rest_kf[k], start_ns
        verdicts.append(prob.rest_kf)
    for v in verdicts[1:]:
        np.testing.assert_array_equal(v, verdicts[0])


def test_the_bias_blocks_and_drift_slots_do_not_depend_on_where_the_clock_started():
    """Problem's bias keys (one per ``bias_every_s`` from the first keyframe) and the SLAM's drift
    slots (one per ``slam_drift_every_s`` from its first sample) take a keyframe or sample on a
    block's start up to TIME_TOL_S into that block: with 0.3 s blocks (not a power-of-two multiple
    of an absolute stamp's ulp) every keyframe's block is the one its stamp in integer ns gives,
    whatever the counter's start. Failed before: ``floor(Δt / every + 1e-9)`` — 1e-9 is below one ulp
    of a stamp ~1.4e9 s — put 87 of 651 keyframes and 86 SLAM samples in the block before theirs at
    the EuRoC-like start."""
    from fgfusion import alignment as al
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.types import OrientationTrack

    seq = simulate_thesis(0)
    k = np.arange(int((seq.slam.t[-1] - 0.1) * 20))
    q = al.TrackInterpolator(seq.slam)(k / 20.0)
    p = SmootherParams(slam_time_offset=0.0, bias_every_s=0.3, slam_drift_every_s=0.3,
                       slam_drift_rad_per_sqrt_s=np.radians(0.05))
    for start_ns in (0, 4_122_222_181, 1_403_636_579_758_555_392):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        slam = OrientationTrack((start_ns + k * 50_000_000) / 1e9, q, frame="slam", name="slam")
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=slam,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        prob = Problem(shifted, p)
        kf_ns = (prob.kf_idx - prob.kf_idx[0]) * 20_000_000
        np.testing.assert_array_equal(prob.bias_of_kf, kf_ns // 300_000_000, err_msg=str(start_ns))
        j = np.round((prob.slam_t - start_ns / 1e9) * 20).astype(int)  # each sample's index on the 20 Hz grid
        np.testing.assert_array_equal(prob.slam_mount_key, (j - j[0]) * 50_000_000 // 300_000_000,
                                      err_msg=str(start_ns))


def test_the_window_helpers_select_what_the_integer_stamps_do_whatever_the_clock_start():
    """rest.count_before / count_upto / upto_mask / from_mask / leading_mask against the same windows
    in integer nanoseconds (the recording's own clock): the samples of [a, b] (both ends in) and of
    the first span_s, for windows whose ends lie on samples, at starts where the float stamps
    (ns / 1e9) land either side of those ends."""
    n = 1000
    for start_ns in (0, 113_000_000, 2_255_555_533, 4_122_222_181, 1_403_636_579_758_555_392):
        ns = start_ns + np.arange(n) * 20_000_000
        t = ns / 1e9
        for i, j in ((3, 40), (17, 500), (250, 999)):
            a_ns, b_ns = int(ns[0]) + i * 20_000_000, int(ns[0]) + j * 20_000_000
            a, b = t[0] + i * 0.02, t[0] + j * 0.02  # (the float windows a caller computes)
            inside = (ns >= a_ns) & (ns <= b_ns)
            assert np.array_equal(np.arange(n)[rest.count_before(t, a):rest.count_upto(t, b)], np.flatnonzero(inside))
            np.testing.assert_array_equal(rest.from_mask(t, a) & rest.upto_mask(t, b), inside)
            np.testing.assert_array_equal(rest.leading_mask(t, j * 0.02), ns - ns[0] <= j * 20_000_000)
        np.testing.assert_array_equal(rest.count_upto(t, t[[5, 50]] + 0.1), [11, 56])  # (arrays of ends)
        np.testing.assert_array_equal(rest.count_before(t, t[[5, 50]] - 0.1), [0, 45])


@pytest.mark.parametrize("edge", ["start", "end"])
def test_the_gravity_window_does_not_depend_on_where_the_clock_started(edge):
    """The real profile's gravity direction of keyframe k integrates the specific force over
    [t_k − (gravity_window_s − h), t_k + h], both ends' samples in up to TIME_TOL_S: a 10 m/s² spike
    on the sample on that window's start (or end) is in it whatever the counter's start (ns, 50 Hz;
    batch, h = 1 s). Failed before: the bare ``searchsorted`` bounds kept it or left it out by the
    start (the start's spike, keyframe 22: out at 0 and 113000000 ns, in at 4122222181 ns; the end's,
    keyframe 17: in at 113000000 ns only), the gravity direction 0.58° apart."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params

    seq = simulate_thesis(0)
    k = 22 if edge == "start" else 17  # (keyframes every 5 samples)
    j = 5 * k + (50 if edge == "end" else -50)
    acc = seq.imu.acc.copy()
    acc[j] += (10.0, 0.0, 0.0)
    grav = []
    for start_ns in (0, 113_000_000, 4_122_222_181):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        shifted = replace(seq, imu=replace(seq.imu, t=t, acc=acc), truth=replace(seq.truth, t=t), slam=None,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        p, look, _ = mode_params(shifted, SmootherParams(profile="real"), "batch")
        assert p.gravity_window_s == 2.0 and look is None
        prob = Problem(shifted, p, lookahead_s=look, mode="batch")
        assert prob.kf_idx[k] == 5 * k
        grav.append(prob.kf_grav[k] / np.linalg.norm(prob.kf_grav[k]))
    for g in grav[1:]:
        assert np.degrees(np.arctan2(np.linalg.norm(np.cross(g, grav[0])), g @ grav[0])) < 1e-6, (grav, edge)


def test_the_slams_heading_walk_estimate_does_not_depend_on_where_the_clock_started():
    """slam_heading_walk_rad_per_sqrt_s="estimate" fits the SLAM's heading walk over pose pairs ~1 s
    and ~2 s apart, a pose exactly that far on taken up to TIME_TOL_S (alignment.lag_pairs): with
    noisy 20 Hz poses the walk per drift key is the same whatever the counter's start. Failed before:
    a bare ``searchsorted(ts, ts + span)`` paired a pose with the one 1 s later or the next by the
    start, the walk up to 1.4e-4 rad/√s (~5 %) apart between five starts."""
    from fgfusion import alignment as al
    from fgfusion import rotations as rot
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.types import OrientationTrack

    seq = simulate_thesis(0)
    k = np.arange(int((seq.slam.t[-1] - 0.1) * 20))
    q = rot.mul(al.TrackInterpolator(seq.slam)(k / 20.0),
                rot.exp(np.random.default_rng(5).normal(0, np.radians(0.2), (len(k), 3))))
    q_imu_cam = np.asarray(seq.meta["sim"]["q_imu_cam_wxyz"], float)
    p = SmootherParams(slam_time_offset=0.0, slam_heading_walk_rad_per_sqrt_s="estimate",
                       slam_drift_rad_per_sqrt_s=np.radians(0.05))
    walks = []
    for start_ns in (0, 113_000_000, 2_255_555_533, 4_122_222_181, 8_244_444_362):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        slam = OrientationTrack((start_ns + k * 50_000_000) / 1e9, q, frame="slam", name="slam")
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=slam,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        walk = Problem(shifted, p)._slam_heading_walk(q_imu_cam)
        walks.append(np.array([walk[j] for j in sorted(walk)]))
    assert len(walks[0]) > 10 and (walks[0] > 0).all()
    for w in walks[1:]:
        np.testing.assert_allclose(w, walks[0], rtol=1e-9)


def test_the_online_magnetometer_delay_does_not_depend_on_where_the_clock_started():
    """mag_delay_s="estimate" online: sample i takes the running delay estimate of the last sample j
    known by t_i (+ the look-ahead), known from t_j + reach_s on (one 50 Hz period), the sample on
    that bound up to TIME_TOL_S: the delay rotations are the same whatever the counter's start (fg-isam2,
    real profile). Failed before: a bare ``searchsorted(t, t + look - reach_s, "right")`` took sample
    i − 1's or i − 2's estimate by the start (4122222181 ns: a quaternion component 0.017 apart where the
    estimate switches from 0 to 60 ms)."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params

    seq = simulate_thesis(0)
    qs = []
    for start_ns in (0, 113_000_000, 4_122_222_181):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=None,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        p, look, _ = mode_params(shifted, SmootherParams(profile="real", mag_delay_s="estimate"), "isam2")
        prob = Problem(shifted, p, lookahead_s=look, mode="isam2")
        assert prob.mag_delay_s > 0.01  # (an estimate, not 0 throughout)
        qs.append(prob.mag_delay_q)
    for q in qs[1:]:
        np.testing.assert_allclose(q, qs[0], atol=1e-12)


def test_the_fixed_lag_covariances_do_not_depend_on_where_the_clock_started():
    """fg-fixed-lag reads the marginals of the keyframes leaving within ``covariance_every_s`` (0.3 s)
    from one state, a keyframe exactly that far on up to TIME_TOL_S starting the next group: the
    covariances are the same whatever the counter's start. Failed before: ``< covariance_every_s −
    1e-9``, 1e-9 below one ulp of a stamp ~2e7 s (a counter 231 days after boot, in ns), grouped by
    the stamps' round-off: 225 of 1501 samples' covariances up to 25 % apart from start 0's (now
    within 2e-6, the stamps' own round-off in the steps)."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.smoother import smooth

    seq = simulate_thesis(0, duration_s=30.0)
    covs = []
    for start_ns in (0, 20_000_000_000_000_000):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=None,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        covs.append(smooth(shifted, SmootherParams(), mode="fixed_lag").track.cov)
    rel = np.abs(covs[1] - covs[0]).max(axis=(1, 2)) / np.abs(covs[0]).max(axis=(1, 2))
    assert rel.max() < 1e-4, (rel.max(), int((rel > 1e-4).sum()))


def test_the_fixed_lag_field_norms_ahead_do_not_depend_on_where_the_clock_started():
    """fg-fixed-lag's magnetometer supervisor checks the field norms of the keyframes up to
    ``span_s`` after t_i (graph.online._norms_ahead), a keyframe exactly that far on included up to
    TIME_TOL_S: the lowest and highest norms ahead are the same whatever the counter's start (real
    profile, 50 Hz, 0.5 s). Failed before: a bare ``searchsorted(t, t + span_s, "right")`` kept or left
    out that keyframe by the start, the lowest norm ahead 0.17 / 0.26 / 0.33 µT apart from start 0's at
    three of the four other starts."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.online import _norms_ahead
    from fgfusion.graph.problem import Problem
    from fgfusion.graph.smoother import mode_params

    seq = simulate_thesis(0)
    out = []
    for start_ns in (0, 113_000_000, 2_255_555_533, 4_122_222_181, 8_244_444_362):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=None,
                          meta={key: v for key, v in seq.meta.items() if key != "rest_mask"})
        p, look, _ = mode_params(shifted, SmootherParams(profile="real"), "fixed_lag")
        prob = Problem(shifted, p, lookahead_s=look, mode="fixed_lag")
        out.append(_norms_ahead(prob, prob.aiding_due(), 0.5))
    assert np.isfinite(out[0][0]).sum() > 500
    for lo, hi in out[1:]:
        np.testing.assert_allclose(lo, out[0][0], rtol=1e-12)
        np.testing.assert_allclose(hi, out[0][1], rtol=1e-12)


def test_a_slice_and_a_bags_head_do_not_depend_on_where_the_clock_started():
    """magnetometer.estimators.slice_sequence (``t_from <= t − t0 <= t_to``, the calibration's span)
    and io.rosbag.head (the first ``seconds``) keep the samples on their bounds up to TIME_TOL_S:
    the same samples whatever the counter's start (ns, 50 Hz; poses every 5th sample). Failed
    before: bare searchsorted / ``<=`` bounds gave 520 or 519 of the 521 samples of 10.3-20.7 s at
    two of six starts, and 1195 of the 1196 samples (239 of 240 poses) of a 23.9 s head at three."""
    from fgfusion.io import rosbag
    from fgfusion.magnetometer.estimators import slice_sequence
    from fgfusion.types import OrientationTrack

    seq = simulate_thesis(0, duration_s=30.0, rest_s=5.0)
    for start_ns in (0, 113_000_000, 2_255_555_533, 4_122_222_181, 8_244_444_362, 1_403_636_579_758_555_392):
        t = (start_ns + np.arange(len(seq.imu)) * 20_000_000) / 1e9
        slam = OrientationTrack(t[::5], seq.truth.quat_wxyz[::5], frame="slam", name="slam")
        shifted = replace(seq, imu=replace(seq.imu, t=t), truth=replace(seq.truth, t=t), slam=slam)
        assert len(slice_sequence(shifted, 10.3, 20.7).imu) == 521, start_ns
        head = rosbag.head(shifted, 23.9)
        assert (len(head.imu), len(head.truth), len(head.slam)) == (1196, 1196, 240), start_ns
