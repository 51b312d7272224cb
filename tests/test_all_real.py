"""The SLAM paths on real set-ups: frames (NED/ENU, a rotated SLAM world), what the SLAM's pose is,
the clock offset, SLAM failures, a tilted mount — each against an independent fact (the same
experiment expressed differently, an injected shift/jump, scipy)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import alignment, datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.types import ImuData, OrientationTrack

SLAM_FILTERS = ["slam", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex", "fuse-mtf"]
GRAPHS = ["fg-batch", "fg-isam2", "fg-fixed-lag"]
VISLAM = "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt"


@pytest.fixture(scope="module")
def sim():
    return datasets.load("sim:thesis:seed=1")[0]


def _as_enu(seq):
    """The same experiment with its navigation frame ENU: truth converted, sensors untouched
    (the body frame and the SLAM's own world do not depend on the navigation frame's name)."""
    tr = seq.truth
    truth = OrientationTrack(tr.t, rot.enu_from_ned(tr.quat_wxyz), frame="ENU", valid=tr.valid, name="truth")
    return replace(seq, nav_frame="ENU", truth=truth)


def _total(seq, method, **kw):
    track = estimators.run(method, seq, **kw)
    free = bool(np.asarray(track.extras.get("heading_free", False)).any())
    return metrics.score(track, seq.truth, align_heading=free).total_rmse_deg


@pytest.mark.parametrize("method", SLAM_FILTERS)
def test_filters_same_errors_in_ned_and_enu(sim, method):
    ned, enu = _total(sim, method), _total(_as_enu(sim), method)
    assert ned < 5.0  # the experiment is solved at all (upside down would be ~180°)
    assert abs(ned - enu) < 1e-6


@pytest.mark.parametrize("method", GRAPHS)
def test_graphs_same_errors_in_ned_and_enu(sim, method):
    ned, enu = _total(sim, method), _total(_as_enu(sim), method)
    assert ned < 1.0
    assert abs(ned - enu) < 1e-3


@pytest.mark.parametrize("method", ["slam", "fuse-mtf", "fuse-t2t-exact", "fg-batch"])
def test_rotated_slam_world_changes_nothing(sim, method):
    q_w = rot.from_rotation(Rotation.from_rotvec([0.7, -1.9, 2.4]))
    s = sim.slam
    turned = OrientationTrack(s.t, rot.mul(np.broadcast_to(q_w, s.quat_wxyz.shape), s.quat_wxyz), s.cov,
                              s.frame, s.valid, dict(s.extras), s.name)
    a, b = _total(sim, method), _total(replace(sim, slam=turned), method)
    assert abs(a - b) < (1e-6 if not method.startswith("fg") else 1e-3)


def test_best_z_rotation_against_brute_force():
    rng = np.random.default_rng(3)
    q_from = rot.from_rotation(Rotation.random(40, random_state=4))
    psi_true = 1.1
    noise = rot.exp(rng.normal(0, 0.02, (40, 3)))
    q_to = rot.mul(rot.mul(rot.z_rotation(psi_true), q_from), noise)
    psi = rot.best_z_rotation(q_from, q_to)
    grid = np.linspace(-np.pi, np.pi, 20001)
    cost = [np.sum(np.linalg.norm(rot.to_matrix(rot.mul(rot.z_rotation(g), q_from)) - rot.to_matrix(q_to),
                                  axis=(1, 2)) ** 2) for g in grid[::20]]
    assert abs(psi - grid[::20][int(np.argmin(cost))]) < 2 * (grid[20] - grid[0])
    assert abs(psi - psi_true) < 0.02


def test_heading_aligned_score_removes_only_a_constant_heading(sim):
    tr = sim.truth
    turned = OrientationTrack(tr.t, rot.mul(rot.z_rotation(0.8), tr.quat_wxyz), frame=tr.frame, name="est")
    assert metrics.score(turned, tr).total_rmse_deg == pytest.approx(np.degrees(0.8), rel=1e-6)
    sc = metrics.score(turned, tr, align_heading=True)
    assert sc.total_rmse_deg < 1e-6 and sc.heading_offset_deg == pytest.approx(-np.degrees(0.8), abs=1e-6)
    # a tilt is not a heading: it stays
    tilted = OrientationTrack(tr.t, rot.mul(rot.exp(np.array([0.05, 0, 0])), tr.quat_wxyz), frame=tr.frame)
    assert metrics.score(tilted, tr, align_heading=True).inclination_rmse_deg > 2.5


def test_tilted_mount_runs_levelled_and_rotates_back(sim):
    """The same motion seen by an IMU mounted 70° nose-up: mount='auto' levels the filter's body
    and rotates the result back, so the errors match the level IMU's; the thesis's filter without
    levelling is far off there (near its Euler singularity)."""
    q_bm = rot.from_rotation(Rotation.from_euler("y", 70, degrees=True))  # mounted body m -> b
    R_mb = rot.to_matrix(rot.conj(q_bm))
    imu = sim.imu
    imu_m = ImuData(imu.t, imu.gyr @ R_mb.T, imu.acc @ R_mb.T, imu.mag @ R_mb.T, frame="mounted")
    tr = sim.truth
    truth_m = OrientationTrack(tr.t, rot.mul(tr.quat_wxyz, q_bm), frame=tr.frame, valid=tr.valid)
    seq_m = replace(sim, imu=imu_m, truth=truth_m, slam=None)
    level = _total(sim, "ahrs-ekf")
    levelled = _total(seq_m, "ahrs-ekf")
    # not equal: b' is levelled from the first 0.5 s (the simulated start is 1.5° off level) and the
    # Euler filter is not invariant to that small turn; a wrong rotation back would be tens of degrees
    assert abs(levelled - level) < 1.0
    assert _total(seq_m, "ahrs-ekf", mount="none") > levelled + 1.0


def test_camchain_reader(tmp_path):
    R_ci = Rotation.from_euler("xyz", [10, -20, 95], degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_ci, [0.1, 0.0, -0.02]
    rows = "\n".join("  - [" + ", ".join(f"{v:.12f}" for v in r) + "]" for r in T)
    (tmp_path / "camchain-imucam.yaml").write_text(f"cam0:\n  T_cam_imu:\n{rows}\n  camera_model: pinhole\n")
    from fgfusion.io.camchain import read_camera_to_imu
    q = read_camera_to_imu(tmp_path / "camchain-imucam.yaml")
    assert rot.angle_between(q, rot.from_rotation(Rotation.from_matrix(R_ci.T))) < 1e-9
    (tmp_path / "bad.yaml").write_text("cam0:\n  intrinsics: [1, 2, 3, 4]\n")
    with pytest.raises(ValueError, match="T_cam_imu"):
        read_camera_to_imu(tmp_path / "bad.yaml")


# ---------------------------------------------------------------------------------------------
# the all-real case: EuRoC V1_01's IMU with a real VI-SLAM run

@pytest.fixture(scope="module")
def euroc(data_root, data):
    from fgfusion.bench import load_sequences
    for rel in ("euroc_v101_micro/mav0/imu0/data.csv", VISLAM):
        data(rel)  # skips naming the path (fails under FGFUSION_REQUIRE_DATA=1) when absent
    return load_sequences([f"euroc:{data_root / 'euroc_v101_micro'}:truth_tilt_fix=true"],
                          slam_file=str(data_root / VISLAM), slam_pose="body")[0]


@pytest.fixture(scope="module")
def gyro(euroc):
    from fgfusion.graph.params import SmootherParams, characterise
    bias = characterise(euroc, SmootherParams().resolved(euroc)).gyro_bias_rad_s
    return alignment.gyro_track(euroc.imu.t, euroc.imu.gyr, bias)


def _shifted(track, dt):
    return OrientationTrack(track.t + dt, track.quat_wxyz, track.cov, track.frame, track.valid,
                            dict(track.extras), track.name)


def test_time_offset_recovered(euroc, gyro):
    q_i = np.array([1.0, 0, 0, 0])
    base = alignment.estimate_time_offset(gyro, euroc.slam, q_i)
    assert abs(base["offset_s"]) < 0.02 and base["sigma_s"] < 0.005
    for shift in (-0.08, -0.02, 0.02, 0.08):
        # the SLAM stamped late by `shift`: the body was there at t_stamp - shift
        est = alignment.estimate_time_offset(gyro, _shifted(euroc.slam, shift), q_i)
        assert abs(est["offset_s"] - (base["offset_s"] - shift)) < 0.002, shift


def test_reinitialisation_and_outlier_detected(euroc, gyro):
    s = euroc.slam
    q = s.quat_wxyz.copy()
    jump = rot.from_rotation(Rotation.from_rotvec([0.3, -0.2, 0.9]))
    q[80:] = rot.mul(np.broadcast_to(jump, q[80:].shape), q[80:])  # the world re-initialised at 80
    q[40] = rot.mul(q[40], rot.from_rotation(Rotation.from_rotvec([np.pi, 0, 0])))  # one flipped pose
    bad = OrientationTrack(s.t, rot.normalize(q), frame=s.frame, name="slam")
    fd = alignment.detect_slam_failures(gyro, bad, np.array([1.0, 0, 0, 0]))
    assert fd["outliers"] == 1 and fd["outlier"][40]
    assert fd["segments"] == 2 and fd["breaks"] == [pytest.approx(s.t[80])]
    clean = alignment.detect_slam_failures(gyro, s, np.array([1.0, 0, 0, 0]))
    assert clean["segments"] == 1 and clean["outliers"] == 0
    # the graph aligns the two segments on their own: the result is as good as on the clean stream
    a = _total(euroc, "fg-batch")
    b = _total(replace(euroc, slam=bad), "fg-batch")
    assert a < 1.5 and b < a + 0.2


def test_slam_without_overlap_names_both_spans(euroc):
    far = _shifted(euroc.slam, 1e4)
    with pytest.raises(ValueError, match=r"SLAM stream .* and the IMU .* overlap"):
        estimators.run("slam", replace(euroc, slam=far))


def test_all_real_fg_batch_beats_both_inputs(euroc):
    """fg-batch on the real IMU + the real VI-SLAM: the camera-to-IMU rotation is identity (body
    poses), the SLAM is used (not dropped), and the result is far below the SLAM alone."""
    slam = _total(euroc, "slam", sync="own-time")
    track = estimators.run("fg-batch", euroc)
    fg = metrics.score(track, euroc.truth, align_heading=True).total_rmse_deg
    assert track.alignment.camera_to_imu == "identity"
    assert fg < 0.7 * min(slam, 2.0)


def test_one_axis_motion_names_the_axis_and_falls_back(caplog):
    """Rotation about one axis only leaves the mount's rotation about it unobservable: without a
    fallback a one-line error names the axis; with one, a warning names it and the fallback is used
    (never a silent drop)."""
    t = np.arange(0, 30, 0.01)
    yaw = 0.6 * np.sin(0.5 * t)
    q = rot.from_rotation(Rotation.from_euler("z", yaw[:, None]))
    body = OrientationTrack(t, q, frame="NED", name="ref")
    slam = OrientationTrack(t[::10], q[::10], frame="slam", name="slam")
    with pytest.raises(ValueError, match=r"camera axis \[.*\].*camera_to_imu='known'"):
        alignment.align(body, slam, time_offset="none", failures=False)
    with caplog.at_level("WARNING"):
        al = alignment.align(body, slam, time_offset="none", failures=False,
                             fallback_q_imu_cam_wxyz=np.array([1.0, 0, 0, 0]))
    assert "one axis only" in caplog.text and al.camera_to_imu == "fallback-identity"
    assert abs(abs(al.info["hand_eye_undetermined_axis_cam"][2]) - 1.0) < 1e-6  # the z axis


def test_wrong_quaternion_order_is_warned_about(euroc, caplog):
    s = euroc.slam
    swapped = OrientationTrack(s.t, rot.normalize(s.quat_wxyz[:, [1, 2, 3, 0]]), frame=s.frame, name="slam")
    with caplog.at_level("WARNING"):
        estimators.run("slam", replace(euroc, slam=swapped), camera_to_imu="identity")
    assert "quaternion order" in caplog.text
