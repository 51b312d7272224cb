"""The online modes' hard and soft iron (issue 30 item 5; graph/iron_online.OnlineIron): a causal
recursive calibration where the raw field is refused, with its own regime decision, feeding
fg-isam2 / fg-fixed-lag's heading factors — no calibration given.

On BROAD's attached-magnet trials (the magnet comes at rest, ~40 s, and goes at ~100 s of the
motion) it recovers the magnet's offset found offline and cuts fg-isam2's error; it reads no
sample after the one it decides (the recording cut after it takes the calibration in use gives
the same estimates before the cut); a clean recording never takes one in use (the plain result)."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.bench import cut_sequence, future_cut_change

BROAD33 = ("broad", "33_disturbed_attached_magnet_2cm.hdf5")
BROAD35 = ("broad", "35_disturbed_attached_magnet_4cm.hdf5")
BROAD32 = ("broad", "32_disturbed_attached_magnet_1cm.hdf5")


def _total(track, seq):
    return metrics.score(track, seq.truth, seq.meta["score_mask"]).total_rmse_deg


@pytest.fixture(scope="module")
def broad33(data):
    from fgfusion.io.broad import load
    return cut_sequence(load(data(*BROAD33))[0], 80.0)  # the rest, the magnet, 35 s of motion with it


@pytest.mark.parametrize("method", ["fg-isam2", "fg-fixed-lag"])
def test_the_online_calibration_reads_no_future_sample(broad33, method):
    seq = broad33
    whole = estimators.run(method, seq, full=True)
    mc = whole.track.mag_calibration
    assert mc["applied"] == "estimated online", mc
    t_use = mc["in_use_from_s"]
    assert 45.0 < t_use < 75.0  # found during the motion, before the cut below
    # cut right after the magnet comes (the episode starts) and right after the calibration is in use
    for t_cut in (40.7, t_use + 0.3):
        d, full = future_cut_change(method, seq, t_cut)
        # round-off only (iSAM2's elimination over a shorter graph: 1.7e-6° at 40.7 s, the plain
        # online graph's own; a look-ahead would be degrees: the calibration moves the heading by ~1°)
        assert d <= 1e-5, (method, t_cut, d)


def test_the_online_calibration_finds_the_magnet_and_pays(data):
    """BROAD 35 (a magnet 4 cm from the sensor): the hard iron within 1 µT of the offline attitude
    fit over the whole recording (fgfusion calibrate --mag: (0.76, 0.20, −8.59) µT), and fg-isam2's
    error against the truth (the motion capture) down by more than half (2.62° -> 0.90°)."""
    from fgfusion.graph.imu_only import calibrate_sequence
    from fgfusion.io.broad import load
    seq = load(data(*BROAD35))[0]
    res = estimators.run("fg-isam2", seq, full=True)
    off = estimators.run("fg-isam2", seq, online_mag_calibration="off")
    mc = res.mag_calibration
    assert mc["applied"] == "estimated online"
    offline = calibrate_sequence(seq)
    assert np.abs(np.array(mc["hard_iron_uT"]) - offline.hard_iron_uT).max() < 1.0, (mc["hard_iron_uT"],
                                                                                     offline.hard_iron_uT)
    e_on, e_off = _total(res.track, seq), _total(off, seq)
    assert e_on < 0.5 * e_off, (e_on, e_off)
    assert res.params.online_mag_calibration == "auto"


def test_a_clean_recording_takes_no_calibration_in_use():
    seq = datasets.load("sim:random", duration_s=60.0)[0]
    res = estimators.run("fg-isam2", seq, full=True)
    off = estimators.run("fg-isam2", seq, online_mag_calibration="off")
    assert res.mag_calibration["applied"] == "none"
    assert np.max(rot.angle_between(res.track.quat_wxyz, off.quat_wxyz)) < 1e-6  # rad: the plain result


def test_online_mag_calibration_is_checked():
    seq = datasets.load("sim:random", duration_s=5.0)[0]
    with pytest.raises(ValueError, match="online_mag_calibration"):
        estimators.run("fg-isam2", seq, online_mag_calibration="on")


def test_the_calibrated_fields_heading_sigma_is_its_error_against_the_truth(data):
    """The heading σ the online calibration gives its field (its misfit in norm and dip, taken as
    large across the horizontal field) against that field's heading error measured with the
    truth's orientations (the motion capture) while the magnet is on the board, per keyframe: BROAD
    35, 4.7° vs 6.1° RMS. The fixed 2 % of the hard iron's field this replaced gave 0.67° (the
    field weighted ~80 times too strongly; the misfit was not reported)."""
    from fgfusion.io.broad import load
    from fgfusion.magnetometer.supervisor import delay_corrected_mag, estimate_mag_delay
    from fgfusion.types import OrientationTrack
    seq = load(data(*BROAD35))[0]
    mc = estimators.run("fg-isam2", seq, full=True).mag_calibration
    assert mc["applied"] == "estimated online"
    imu = seq.imu
    t = imu.t - imu.t[0]
    q, _, ok = metrics.resample(OrientationTrack(seq.truth.t, seq.truth.quat_wxyz), imu.t)
    R = rot.to_matrix(q)
    rest = ok & (t > 5.0) & (t < 30.0)
    up = np.median(np.einsum("kij,kj->ki", R[rest], imu.acc[rest]), axis=0)
    up /= np.linalg.norm(up)

    def horizontal(m):
        v = np.einsum("kij,kj->ki", R, m)
        return v - (v @ up)[:, None] * up
    h0 = np.median(horizontal(imu.mag)[rest], axis=0)  # the Earth's field's heading in the truth's frame
    n_rest = np.median(np.linalg.norm(imu.mag[rest], axis=1))
    on = np.abs(np.linalg.norm(imu.mag, axis=1) / n_rest - 1.0) > 0.05  # the magnet on the board
    score = np.interp(imu.t, seq.truth.t, seq.meta["score_mask"].astype(float)) > 0.5
    cal = np.linalg.solve(np.array(mc["soft_iron"]), (imu.mag - np.array(mc["hard_iron_uT"])).T).T
    fits = np.abs(np.linalg.norm(cal, axis=1) / n_rest - 1.0) < 0.04  # where the calibrated field is used
    # the magnetometer's delay against the gyro turned back (~10 ms: 2° at BROAD's 230 °/s)
    dt = np.append(np.diff(imu.t), np.median(np.diff(imu.t)))
    tau = estimate_mag_delay(imu.t, imu.gyr, dt, imu.mag)[-1]
    cal = delay_corrected_mag(imu.t, imu.gyr, dt, cal, tau)
    use = ok & on & fits & score & (t >= mc["in_use_from_s"])
    assert use.sum() > 10000
    v = horizontal(cal)[use]
    err = np.arctan2(np.cross(h0, v) @ up, v @ h0)
    # per keyframe (0.1 s: what one heading factor holds), the sample noise averaged as there
    kf = np.floor(t[use] / 0.1).astype(int)
    err_kf = np.bincount(kf - kf[0], err) / np.maximum(np.bincount(kf - kf[0]), 1)
    err_kf = err_kf[np.bincount(kf - kf[0]) > 0]
    actual = np.degrees(np.sqrt(np.mean(err_kf**2)))
    assert 0.5 < mc["heading_sigma_deg"] / actual < 2.0, (mc["heading_sigma_deg"], actual)


def _late_field_with_iron(b, tau):
    """sim:thesis at 200 Hz, its magnetometer τ late and a hard iron b on the board (no noise)."""
    from scipy.spatial.transform import Slerp

    from fgfusion.sim.thesis import simulate_thesis
    from fgfusion.types import ImuData
    seq = simulate_thesis(0, rate_hz=200.0, mag_hard_iron_uT=tuple(b), mag_sigma_mgauss=(0.0, 0.0, 0.0))
    imu, tr = seq.imu, seq.truth
    m_n = rot.rotate(tr.quat_wxyz[:1], imu.mag[:1] - b)[0]
    # the field each sample measured τ earlier, the iron with it
    slerp = Slerp(imu.t, rot.to_rotation(tr.quat_wxyz))
    q_meas = rot.from_rotation(slerp(np.clip(imu.t - tau, imu.t[0], imu.t[-1])))
    late = rot.rotate(rot.conj(q_meas), np.broadcast_to(m_n, (len(imu), 3))) + b
    imu = ImuData(imu.t, imu.gyr, imu.acc, late, frame=imu.frame, mag_unit=imu.mag_unit)
    return type(seq)(**{**seq.__dict__, "imu": imu}), m_n, slerp


def test_the_calibrated_field_is_turned_to_its_time_stamp_after_the_calibration():
    """A magnetometer τ late, a hard iron on the board: the delay's turn (the gyro's rotation over
    τ) applies to the Earth's part of the field — the calibrated one — and not to the iron, which
    turns with the body. At the true iron the online calibration's design (Problem.iron_design)
    gives the Earth's field in X_k's frame (0.03 µT); calibrating the turned raw field erred by θ×b
    (0.77 µT here: 58 µT of hard iron, 30 ms; BROAD 32's 58 µT at 9 ms and 4 rad/s: ~2 µT, ~8° of
    heading)."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.problem import Problem
    b, tau = np.array([30.0, -20.0, 45.0]), 0.03
    seq, m_n, slerp = _late_field_with_iron(b, tau)
    prob = Problem(seq, SmootherParams(profile="real", mag_delay_s=tau), lookahead_s=0.0)
    G, P = prob.iron_design()
    cal = G @ np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]) - P @ b  # T = I, c = b: the true iron
    ks = np.flatnonzero(prob.kf_mag_count > 0)
    R_kf = rot.to_matrix(rot.from_rotation(slerp(prob.kf_t[ks])))
    earth = np.einsum("kji,j->ki", R_kf, m_n)  # the Earth's field in X_k's frame
    err = np.linalg.norm(cal[ks] - earth, axis=1)
    assert err.max() < 0.05, err.max()


def test_the_calibrated_fields_heading_information_is_per_orientation_not_per_keyframe():
    """The calibrated field's error is the model's at the field's direction in the body, so the
    keyframes that see one orientation repeat it: over a rest (up to ``error_max_s``) or a slow
    turn of less than ``error_angle_rad`` its heading factors together hold the heading as one
    orientation's σ does (their information 1/σ² sums to one orientation's), while in fast motion
    each keyframe is a new orientation (the σ per orientation). Before, each keyframe of a rest
    counted as an independent measurement (BROAD 36's 89 s pause, a calibrated field 2° off at
    the truth's attitude, turned the heading by 3° within a second)."""
    from fgfusion.graph import SmootherParams
    from fgfusion.graph.iron_online import online_iron
    from fgfusion.graph.problem import Problem
    seq, _, _ = _late_field_with_iron(np.array([30.0, -20.0, 45.0]), 0.0)
    prob = Problem(seq, SmootherParams(profile="real"), lookahead_s=0.0)
    iron = online_iron(prob, prob.mag_supervisor(np.eye(3)))
    iron.misfit_uT = 2.0
    s0 = iron.heading_sigma_extra()  # per orientation
    assert s0 == pytest.approx(2.0 / iron.H_n)
    dt = iron.dt_aid
    # a rest: error_max_s of keyframes hold one orientation's information
    n_rest = int(round(iron.error_max_s / dt))
    assert n_rest / iron.heading_sigma_extra(0.0) ** 2 == pytest.approx(1.0 / s0**2)
    # a slow turn at w: the keyframes within error_angle hold one orientation's information
    for w in (np.radians(20.0), np.radians(60.0), np.radians(150.0)):
        n_turn = iron.error_angle / (w * dt)
        assert n_turn / iron.heading_sigma_extra(w) ** 2 == pytest.approx(1.0 / s0**2)
    # fast: a new orientation each keyframe
    assert iron.heading_sigma_extra(2.0 * iron.error_angle / dt) == pytest.approx(s0)




def test_the_gyro_bias_walks_slower_in_a_disturbance_episode(data, monkeypatch):
    """BROAD 32 (a 58 µT magnet on the board through ~40-95 s of ~130 °/s, then the raw field): the
    heading factors are biased in that motion (the calibrated field's model error, then the raw
    field's ~13 ms lag: −1…−2° against the truth), and with the batch's walk (1e-2 °/s/√s)
    fg-isam2's gyro bias followed them: its heading drifted to +2.4° through 60-120 s (1.369°; the
    old code). In a disturbance episode the walk is 3e-3 (graph/iron_online.EPISODE_BIAS_WALK): 1.16°.
    ``bias_walk_online_rad_s_per_sqrt_s`` 3e-3 (everywhere online, an option: BROAD 04 and 11 lose
    0.23 / 0.25° with it, docs/magnetometer.md) gives 1.06°; the batch keeps its walk."""
    from fgfusion.graph import iron_online as iron
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.problem import Problem
    from fgfusion.io.broad import load
    seq = load(data(*BROAD32))[0]
    slow = np.radians(3e-3)
    # (the walk alone: the episode's wider gravity σ, its own test below, off)
    monkeypatch.setattr(iron, "EPISODE_GRAVITY_SIGMA_SCALE", 1.0)
    episode = _total(estimators.run("fg-isam2", seq), seq)
    everywhere = _total(estimators.run("fg-isam2", seq, bias_walk_online_rad_s_per_sqrt_s=slow), seq)
    monkeypatch.setattr(iron, "EPISODE_BIAS_WALK", None)
    before = _total(estimators.run("fg-isam2", seq), seq)
    assert before > 1.3  # the test has power: the old code's drift
    assert episode < before - 0.15, (episode, before)
    assert everywhere < episode, (everywhere, episode)
    p = SmootherParams(bias_walk_online_rad_s_per_sqrt_s=slow)
    assert Problem(seq, p).bias_walk == pytest.approx(np.radians(1e-2))  # batch: its own walk
    assert Problem(seq, p, lookahead_s=0.0).bias_walk == slow
    assert Problem(seq, SmootherParams(), lookahead_s=0.0).bias_walk == pytest.approx(np.radians(1e-2))


def test_the_gravity_sigma_is_wider_in_a_disturbance_episode_online(data, monkeypatch):
    """BROAD 32: in a disturbance episode fg-isam2's gravity factors (its window trailing: no
    look-ahead) take 1.6 times their σ (graph/iron_online.EPISODE_GRAVITY_SIGMA_SCALE): 1.157 → 0.89°
    (the old code's 1.157 is the scale 1); fg-fixed-lag, whose window is centred within its
    look-ahead, is left as it was (bit for bit), and so is a clean trial (no episode)."""
    from fgfusion.graph import iron_online as iron
    from fgfusion.io.broad import load
    seq = load(data(*BROAD32))[0]
    now = {m: estimators.run(m, seq) for m in ("fg-isam2", "fg-fixed-lag")}
    monkeypatch.setattr(iron, "EPISODE_GRAVITY_SIGMA_SCALE", 1.0)
    old = {m: estimators.run(m, seq) for m in ("fg-isam2", "fg-fixed-lag")}
    assert _total(old["fg-isam2"], seq) > 1.1  # the test has power: the old code's figure
    assert _total(now["fg-isam2"], seq) < 0.95, _total(now["fg-isam2"], seq)
    np.testing.assert_array_equal(now["fg-fixed-lag"].quat_wxyz, old["fg-fixed-lag"].quat_wxyz)
