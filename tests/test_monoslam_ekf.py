"""MonoSLAM end to end: on rendered images against the renderer's true camera orientation, with
injected outliers (1-point RANSAC and map deletion), through the registered ``monoslam`` method,
and on the real EuRoC V1_01 still frames (the estimate must stay still)."""


import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io.euroc import read_sensor_yaml
from fgfusion.sim import render
from fgfusion.types import CameraStream

cv2 = pytest.importorskip("cv2")
from kalman_baseline.monoslam import Camera, MonoSLAM, MonoSLAMParams  # noqa: E402

EUROC = data_path("euroc_v101_micro", "mav0", "cam0")


@pytest.fixture(scope="module")
def rendered():
    """4.5 s of hand-held-like rotation (1 s rest) at 320×240, 20 Hz, frames rendered once."""
    seq = render.make_rotation_sequence(duration_s=4.5, rate_hz=100.0, seed=2, rest_s=0.5)
    seq = render.add_camera(seq, width=320, height=240, rate_hz=20.0, seed=2)
    frames = [seq.camera.frame(i) for i in range(len(seq.camera))]
    cam = seq.camera
    cached = CameraStream(cam.t, frames.__getitem__, cam.K, cam.width, cam.height, cam.dist,
                          cam.q_imu_cam_wxyz, cam.p_imu_cam)
    seq.camera = cached
    return seq, frames


def _errors_deg(seq, q_wc):
    """Angle between the SLAM's camera orientation (world = first camera) and the truth."""
    qt = seq.meta["camera_truth"]["q_nav_cam_wxyz"][: len(q_wc)]
    return np.degrees(rot.angle_between(rot.mul(qt[0], q_wc), qt))


# the fixture's camera only rotates: a stiff translation prior (the thesis experiment's 0.6 m/s²)
# suits it; the default (3 m/s², for real hand-held motion) gives 0.60° here instead of 0.5°
PURE_ROTATION = MonoSLAMParams(sigma_a=0.6)


def _run(seq, frames, params=None, hook=None):
    slam = MonoSLAM(Camera(seq.camera.K, seq.camera.dist, 320, 240), params or PURE_ROTATION)
    if hook:
        hook(slam)
    out = [slam.step(f, t) for f, t in zip(frames, seq.camera.t[: len(frames)], strict=True)]
    return slam, out


def test_tracks_rendered_rotation(rendered):
    seq, frames = rendered
    total = np.degrees(rot.angle_between(seq.meta["camera_truth"]["q_nav_cam_wxyz"][0],
                                         seq.meta["camera_truth"]["q_nav_cam_wxyz"])).max()
    assert total > 20  # the motion is not trivial
    slam, out = _run(seq, frames)
    e = _errors_deg(seq, np.array([r.q_wc for r in out]))
    assert metrics.rmse(e) < 0.5, metrics.rmse(e)
    assert e.max() < 1.2
    n_inl = np.array([r.n_inliers for r in out[1:]])
    assert n_inl.min() >= 8
    assert max(r.n_features for r in out) <= slam.p.max_features
    # the reported 1σ is not far below the actual error (consistency in the conservative direction)
    sd = np.degrees(np.sqrt([np.trace(r.cov_rot) for r in out[5:]]))
    assert np.mean(e[5:] < 3 * sd) > 0.95


def test_constant_position_model_also_tracks(rendered):
    seq, frames = rendered
    _, out = _run(seq, frames, MonoSLAMParams(motion_model="constant_position", sigma_a=0.3, sigma_alpha=1.0))
    e = _errors_deg(seq, np.array([r.q_wc for r in out]))
    assert metrics.rmse(e) < 1.0, metrics.rmse(e)


def test_one_point_ransac_rejects_persistent_outliers(rendered):
    """Two features get a wrong match (12 px off) every frame: RANSAC must never accept them, the
    map must delete them, and the orientation must stay as accurate as without them."""
    seq, frames = rendered
    bad_uids = {1, 4}
    seen = {u: 0 for u in bad_uids}

    def hook(slam):
        orig = slam._match

        def match(i, img, tmpl, uv, S):
            z = orig(i, img, tmpl, uv, S)
            uid = slam.features[i].uid
            if uid in bad_uids and z is not None:
                seen[uid] += 1
                return z + np.array([12.0, -5.0])
            return z

        slam._match = match

    slam, out = _run(seq, frames, hook=hook)
    assert all(v >= 5 for v in seen.values()), seen  # the outliers were really injected
    assert not any(f.uid in bad_uids for f in slam.features)  # and deleted
    e = _errors_deg(seq, np.array([r.q_wc for r in out]))
    assert metrics.rmse(e) < 0.5, metrics.rmse(e)


def test_conversion_to_xyz_keeps_predictions(rendered):
    seq, frames = rendered
    slam, _ = _run(seq, frames[:30])
    idx = list(range(len(slam.features)))
    h0, _, H0 = slam._measure(idx)
    S0 = H0 @ slam.P @ H0.T
    n_id = sum(f.kind == "id" for f in slam.features)
    slam.p.linearity_threshold = np.inf  # convert every inverse-depth feature now
    assert slam._convert_certain() == n_id > 0
    h1, _, H1 = slam._measure(idx)
    np.testing.assert_allclose(h1, h0, atol=1e-8)
    # the covariance is transported by the conversion's Jacobian: same predicted innovation cov
    np.testing.assert_allclose(H1 @ slam.P @ H1.T, S0, rtol=1e-6, atol=1e-8)
    assert slam.x.shape[0] == 13 + 3 * len(slam.features)


def test_registered_method_in_nav_frame(rendered):
    seq, _ = rendered
    track = estimators.run("monoslam", seq, align="truth", window_s=1.0, sigma_a=PURE_ROTATION.sigma_a)
    in_span = (seq.imu.t >= seq.camera.t[0]) & (seq.imu.t <= seq.camera.t[-1])
    assert track.frame == "NED" and np.array_equal(track.t, seq.imu.t[in_span])
    s = metrics.score(track, seq.truth)
    assert s.total_rmse_deg < 0.5, s
    assert track.cov is not None and np.all(np.isfinite(track.cov))
    assert track.extras["n_features"].max() > 0


def _read_euroc():
    rows = [ln.split(",") for ln in (EUROC / "data.csv").read_text().splitlines() if ln and ln[0] != "#"]
    t = np.array([int(r[0]) for r in rows]) * 1e-9
    files = [EUROC / "data" / r[1].strip() for r in rows]
    info = read_sensor_yaml(EUROC / "sensor.yaml")  # the loader's reader of the ASL format
    fu, fv, cu, cv = info["intrinsics"]
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]])
    return t, files, K, np.array(info["distortion_coefficients"])


@pytest.mark.needs_data(EUROC / "data.csv", EUROC / "sensor.yaml")
def test_euroc_still_frames_stay_still():
    """The 95 EuRoC V1_01 frames with the vehicle on the ground. It is not perfectly still: the
    Vicon truth turns by ~0.28° over these 4.7 s and the images shift by ~1.9 px, so the checks
    are: no jitter, no wandering, agreement with the rotation the images show, no feature
    blow-up."""
    t, files, K, dist = _read_euroc()
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    h, w = frames[0].shape
    slam = MonoSLAM(Camera(K, dist, w, h), MonoSLAMParams())
    out = [slam.step(f, ti) for f, ti in zip(frames, t - t[0], strict=True)]
    q = np.array([r.q_wc for r in out])
    spread = np.degrees(rot.angle_between(q, rot.average(q)[None])).max()
    assert spread < 0.35, spread
    # jitter: residual about a quadratic trend, per axis
    ang = rot.log(rot.mul(rot.conj(q[0]), q))
    tt = t - t[0]
    jit = [np.std(ang[:, k] - np.polyval(np.polyfit(tt, ang[:, k], 2), tt)) for k in range(3)]
    assert np.degrees(max(jit)) < 0.05, np.degrees(jit)
    # the rotation the images show, by an independent route: KLT on 400 corners from frame 0 and
    # a rotation-only least-squares fit of the bearing vectors (the Vicon truth disagrees with the
    # images by ~0.1° about the optical axis here, so it is no reference at this level)
    p0 = cv2.goodFeaturesToTrack(frames[0], 400, 0.01, 8)
    for i in (30, 60, 94):
        p1, st, _ = cv2.calcOpticalFlowPyrLK(frames[0], frames[i], p0, None, winSize=(21, 21))
        ok = st.ravel() == 1
        b0, b1 = (np.column_stack([cv2.undistortPoints(p[ok], K, dist)[:, 0], np.ones(ok.sum())]) for p in (p0, p1))
        b0, b1 = b0 / np.linalg.norm(b0, axis=1, keepdims=True), b1 / np.linalg.norm(b1, axis=1, keepdims=True)
        r, _ = Rotation.align_vectors(b0, b1)
        keep = np.linalg.norm(b0 - r.apply(b1), axis=1) < 3 * np.median(np.linalg.norm(b0 - r.apply(b1), axis=1))
        r, _ = Rotation.align_vectors(b0[keep], b1[keep])  # R_c0_ci
        q_klt = rot.from_rotation(r)
        err = np.degrees(rot.angle_between(rot.mul(rot.conj(q[0]), q[i]), q_klt))
        assert err < 0.12, (i, err)
    n_feat = np.array([r.n_features for r in out])
    assert n_feat.max() <= 2 * slam.p.target_visible  # no feature blow-up on a still scene
    assert np.mean([r.n_inliers for r in out[1:]]) >= 10
    assert np.all(np.isfinite(slam.x)) and np.all(np.isfinite(slam.P))
    # inverse depths stay finite and within their prior's reach (no parallax: no information)
    rho = [slam.x[o + 5] for o, f in zip(slam._offsets(), slam.features, strict=True) if f.kind == "id"]
    assert np.all(np.abs(rho) < 5.0)


def test_raw_track_world_is_the_first_camera_frame(rendered):
    """The raw track (frame "slam", what Sequence.slam holds): fitting its world to the truth with
    fgfusion.alignment recovers q_nav_slam = the first true camera orientation."""
    from fgfusion.alignment import align
    from fgfusion.methods.monoslam import with_monoslam

    seq, _ = rendered
    s2 = with_monoslam(seq, sigma_a=PURE_ROTATION.sigma_a)
    tr = s2.slam
    assert tr.frame == "slam" and len(tr) == len(seq.camera) and tr.cov.shape == (len(tr), 3, 3)
    al = align(seq.truth, tr, window_s=4.0, q_imu_cam_wxyz=seq.camera.q_imu_cam_wxyz)
    q0 = seq.meta["camera_truth"]["q_nav_cam_wxyz"][0]
    assert np.degrees(rot.angle_between(al.q_nav_slam_wxyz, q0)) < 0.3
    # and the hand-eye fit from the images alone finds the true camera mount
    al2 = align(seq.truth, tr, window_s=4.0)
    assert np.degrees(rot.angle_between(al2.q_imu_cam_wxyz, seq.camera.q_imu_cam_wxyz)) < 1.0
